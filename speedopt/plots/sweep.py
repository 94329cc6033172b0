"""Figures of design sweeps: duration against peak force, power and energy; limits against time."""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from typing import Any

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.ticker import LogLocator, NullFormatter, ScalarFormatter

from ..studies.knee import knee_of
from . import DRIVE_COLOURS, save

LABELS = {
    "duration_s": "duration [s]",
    "peak_force_max_N": "largest peak drive force |f| [N]",
    "peak_power_max_W": "largest peak drive power |f qd| [W]",
    "energy_J": "work delivered by the drives [J]",
    "friction_loss_J": "friction loss [J]",
    "force_limit_N": "drive force limit [N]",
    "power_limit_W": "drive power limit [W]",
    "link_length": "link length [m]",
    "link_spacing": "link spacing [m]",
    "link_mass": "link mass [kg]",
    "slider_mass": "slider mass [kg]",
    "connector_mass": "connector mass [kg]",
    "platform_mass": "platform mass [kg]",
    "friction.coulomb": "Coulomb friction [N]",
    "friction.normal_coefficient": "friction coefficient on the normal force [-]",
    "friction.viscous": "viscous friction [N s/m]",
    "friction.sign_velocity_scale": "friction sign velocity scale [m/s]",
}


def _label(key: str) -> str:
    return LABELS.get(key, key)


def _feasible(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    return [r for r in rows if not r.get("infeasible")]


def _log_axis(ax) -> None:
    """Log scale with plain numbers at 1, 2, 5 per decade (readable without 10^k notation)."""
    ax.set_yscale("log")
    ax.yaxis.set_major_locator(LogLocator(subs=(1.0, 2.0, 5.0)))
    fmt = ScalarFormatter()
    fmt.set_scientific(False)
    ax.yaxis.set_major_formatter(fmt)
    ax.yaxis.set_minor_formatter(NullFormatter())
    ax.grid(True, which="both", alpha=0.3)


def plot_duration_sweep(rows: Sequence[dict[str, Any]], path: str | os.PathLike, knee: float | None = None,
                        title: str = "", limits: dict[str, float | None] | None = None) -> None:
    """Peak force and power per drive (with the limits, if given), drive work and friction loss
    against duration; knee marked."""
    ok = _feasible(rows)
    t = np.array([r["duration_s"] for r in ok])
    limits = limits or {}
    fig, axes = plt.subplots(3, 1, figsize=(7.5, 9.5), sharex=True, layout="constrained")
    for ax, key, lim, label in ((axes[0], "peak_force_N", limits.get("force"), "peak drive force |f| [N]"),
                                (axes[1], "peak_power_W", limits.get("power"), "peak drive power |f qd| [W]")):
        vals = np.array([r[key] for r in ok])
        for i in range(vals.shape[1] if vals.ndim == 2 else 0):
            ax.plot(t, vals[:, i], color=DRIVE_COLOURS[i], marker=".", lw=1.2, label=f"drive {i + 1}")
        if lim is not None:
            ax.axhline(lim, color="k", ls=":", lw=1.2, label=f"machine limit {lim:g}")
        ax.set_ylabel(label)
        _log_axis(ax)
        ax.tick_params(labelbottom=True)
        ax.legend(loc="upper right", fontsize=8)
    axes[2].plot(t, [r["energy_J"] for r in ok], color="k", marker=".", label="work delivered by the drives")
    axes[2].plot(t, [r["friction_loss_J"] for r in ok], color="tab:purple", marker=".", label="friction loss")
    axes[2].set_ylabel("energy [J]")
    _log_axis(axes[2])
    for ax in axes:
        ax.set_xlabel("duration [s]")
        if knee is not None:
            ax.axvline(knee, color="grey", ls="--", lw=1, label=f"knee {knee:g} s (largest peak force)")
        ax.legend(loc="upper right", fontsize=8)
    fig.suptitle(title or "Peak drive force, power and energy against duration")
    save(fig, path)


def plot_limit_sweep(rows: Sequence[dict[str, Any]], path: str | os.PathLike, knee: float | None = None,
                     title: str = "") -> None:
    """Shortest time against the force limit, one curve per power limit; infeasible limits marked
    along the bottom, the Pareto rows circled."""
    fig, ax = plt.subplots(figsize=(7.5, 5), layout="constrained")
    powers = sorted({r["power_limit_W"] for r in rows}, key=lambda p: (p is None, p or 0))
    colours = plt.cm.viridis(np.linspace(0, 0.9, max(1, len(powers))))
    x_key = "force_limit_N"
    if len({r[x_key] for r in rows}) <= 1 and len(powers) > 1:
        # Only the power limit varies: put it on the x axis.
        x_key, powers, colours = "power_limit_W", [None], ["tab:blue"]
    for p, c in zip(powers, colours):
        sel = rows if x_key == "power_limit_W" else [r for r in rows if r["power_limit_W"] == p]
        ok = [r for r in _feasible(sel) if r[x_key] is not None]
        name = ("power " + ("unlimited" if p is None else f"{p:g} W")) if x_key == "force_limit_N" else None
        ax.plot([r[x_key] for r in ok], [r["duration_s"] for r in ok], marker="o", ms=4, color=c,
                label=name or "shortest time")
        par = [r for r in ok if r.get("pareto")]
        ax.plot([r[x_key] for r in par], [r["duration_s"] for r in par], ls="none", marker="o", ms=9,
                mfc="none", mec="k", mew=1)
        bad = [r for r in sel if r.get("infeasible") and r[x_key] is not None]
        if bad:
            ax.plot([r[x_key] for r in bad], [0.02] * len(bad), ls="none", marker="x", color=c, ms=8, mew=2,
                    clip_on=False, transform=ax.get_xaxis_transform())
        k = knee_of([r[x_key] for r in ok], [r["duration_s"] for r in ok]) if len(powers) > 1 else knee
        if k is not None:
            y = next(r["duration_s"] for r in ok if r[x_key] == k)
            ax.plot([k], [y], ls="none", marker="*", ms=14, color=c, mec="k", zorder=5)
    ax.plot([], [], ls="none", marker="o", ms=9, mfc="none", mec="k", label="Pareto (non-dominated)")
    ax.plot([], [], ls="none", marker="*", ms=12, color="w", mec="k", label="knee of the curve")
    if any(r.get("infeasible") for r in rows):
        ax.plot([], [], ls="none", marker="x", mew=2, color="grey", label="infeasible (at the bottom)")
    ax.set_xlabel(_label(x_key))
    ax.set_ylabel("shortest traversal time [s]")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(title or "Shortest time against the drive limits")
    save(fig, path)


def plot_machine_sweep(rows: Sequence[dict[str, Any]], path: str | os.PathLike, varied: Sequence[str],
                       objectives: Sequence[str], title: str = "", kind: str = "limits") -> None:
    """Left: each objective against the (first) varied parameter, one curve per value of the other
    swept inputs (durations, limits, further parameters); right: the first objective against
    energy (or the second objective), coloured by the parameter, Pareto rows circled."""
    ok = _feasible(rows)
    key = varied[0]
    inputs = list(varied[1:]) + (["duration_s"] if kind == "duration" else ["force_limit_N", "power_limit_W"])
    group_keys = [k for k in inputs if len({r.get(k) for r in ok}) > 1]
    panels = [o for o in objectives if o not in group_keys and o != key] or ["duration_s"]
    groups = sorted({tuple(r.get(k) for k in group_keys) for r in ok},
                    key=lambda g: tuple(math.inf if v is None else v for v in g)) or [()]
    colours = plt.cm.viridis(np.linspace(0, 0.9, max(1, len(groups))))
    fig = plt.figure(figsize=(12.5, max(4.5, 3.2 * len(panels))), layout="constrained")
    grid = fig.add_gridspec(len(panels), 2)
    for j, obj in enumerate(panels):
        ax = fig.add_subplot(grid[j, 0])
        for g, c in zip(groups, colours):
            sel = sorted((r for r in ok if tuple(r.get(k) for k in group_keys) == g), key=lambda r: r[key])
            lab = ", ".join(f"{_short(k)} {_fmt(v, k)}" for k, v in zip(group_keys, g))
            ax.plot([r[key] for r in sel], [r[obj] for r in sel], marker=".", color=c, label=lab or None)
        ax.set_ylabel(_label(obj))
        ax.set_xlabel(_label(key))
        ax.grid(True, alpha=0.3)
        if j == 0 and group_keys:
            ax.legend(fontsize=7, ncol=2 if len(groups) > 6 else 1)
    ax = fig.add_subplot(grid[:, 1])
    a = objectives[0]
    b = "energy_J" if "energy_J" in objectives and a != "energy_J" else (objectives[1] if len(objectives) > 1
                                                                         else "energy_J")
    sc = ax.scatter([r[a] for r in ok], [r[b] for r in ok], c=[r[key] for r in ok], cmap="plasma", s=25)
    par = [r for r in ok if r.get("pareto")]
    ax.plot([r[a] for r in par], [r[b] for r in par], ls="none", marker="o", ms=10, mfc="none", mec="k")
    ax.set_title("circled: the Pareto set, non-dominated in\n" + ", ".join(_short(o) for o in objectives),
                 fontsize=9)
    fig.colorbar(sc, ax=ax, label=_label(key))
    ax.set_xlabel(_label(a))
    ax.set_ylabel(_label(b))
    ax.grid(True, alpha=0.3)
    fig.suptitle(title or f"What the {_short(key)} buys")
    save(fig, path)


def _short(key: str) -> str:
    return _label(key).split(" [")[0]


def _fmt(v: Any, key: str = "") -> str:
    """A value with the unit from its axis label ('20 N'); None is unlimited."""
    label = _label(key)
    unit = label[label.index("[") + 1:-1] if label.endswith("]") else ""
    return "unlimited" if v is None else f"{v:g} {unit}".strip()


def plot_sweep(result: Any, path: str | os.PathLike, title: str = "") -> None:
    """The figure for a :class:`speedopt.studies.sweep.SweepResult` of any kind."""
    if result.varied:
        plot_machine_sweep(result.rows, path, result.varied, result.objectives, title, result.kind)
    elif result.kind == "duration":
        plot_duration_sweep(result.rows, path, result.knee, title, getattr(result, "limits", None))
    else:
        plot_limit_sweep(result.rows, path, result.knee, title)
