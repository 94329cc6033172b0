"""Figures of design sweeps: duration against peak force, power and energy; limits against time."""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

import matplotlib.pyplot as plt
import numpy as np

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


def plot_duration_sweep(rows: Sequence[dict[str, Any]], path: str | os.PathLike, knee: float | None = None,
                        title: str = "") -> None:
    """Peak force and power per drive, drive work and friction loss against duration; knee marked."""
    ok = _feasible(rows)
    t = np.array([r["duration_s"] for r in ok])
    fig, axes = plt.subplots(3, 1, figsize=(7.5, 9.5), sharex=True)
    for ax, key, label in ((axes[0], "peak_force_N", "peak drive force |f| [N]"),
                           (axes[1], "peak_power_W", "peak drive power |f qd| [W]")):
        vals = np.array([r[key] for r in ok])
        for i in range(vals.shape[1] if vals.ndim == 2 else 0):
            ax.plot(t, vals[:, i], color=DRIVE_COLOURS[i], marker=".", lw=1.2, label=f"drive {i + 1}")
        ax.set_ylabel(label)
        ax.set_yscale("log")
        ax.grid(True, which="both", alpha=0.3)
    axes[2].plot(t, [r["energy_J"] for r in ok], color="k", marker=".", label="work delivered by the drives")
    axes[2].plot(t, [r["friction_loss_J"] for r in ok], color="tab:purple", marker=".", label="friction loss")
    axes[2].set_ylabel("energy [J]")
    axes[2].set_yscale("log")
    axes[2].grid(True, which="both", alpha=0.3)
    axes[2].set_xlabel("duration [s]")
    if knee is not None:
        for ax in axes:
            ax.axvline(knee, color="grey", ls="--", lw=1, label=f"knee {knee:g} s")
    axes[0].legend(loc="upper right", fontsize=8)
    axes[2].legend(loc="upper right", fontsize=8)
    fig.suptitle(title or "Peak drive force, power and energy against duration")
    save(fig, path)


def plot_limit_sweep(rows: Sequence[dict[str, Any]], path: str | os.PathLike, knee: float | None = None,
                     title: str = "") -> None:
    """Shortest time against the force limit, one curve per power limit; infeasible limits marked
    along the bottom, the Pareto rows circled."""
    fig, ax = plt.subplots(figsize=(7.5, 5))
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
            ax.plot([r[x_key] for r in bad], [0] * len(bad), ls="none", marker="x", color="tab:red", ms=8,
                    clip_on=False, transform=ax.get_xaxis_transform())
    ax.plot([], [], ls="none", marker="o", ms=9, mfc="none", mec="k", label="Pareto (non-dominated)")
    if any(r.get("infeasible") for r in rows):
        ax.plot([], [], ls="none", marker="x", color="tab:red", label="infeasible")
    if knee is not None:
        ax.axvline(knee, color="grey", ls="--", lw=1, label=f"knee {knee:g} N")
    ax.set_xlabel(_label(x_key))
    ax.set_ylabel("shortest traversal time [s]")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(title or "Shortest time against the drive limits")
    save(fig, path)


def plot_machine_sweep(rows: Sequence[dict[str, Any]], path: str | os.PathLike, varied: Sequence[str],
                       objectives: Sequence[str], title: str = "") -> None:
    """Left: each objective against the (first) varied parameter; right: the first two objectives
    against each other, coloured by the parameter, Pareto rows circled."""
    ok = _feasible(rows)
    key = varied[0]
    x = np.array([r[key] for r in ok])
    objs = list(objectives)[:3]
    fig = plt.figure(figsize=(12, 3.2 * len(objs) + 0.5))
    grid = fig.add_gridspec(len(objs), 2)
    others = [k for k in varied[1:]]
    groups = sorted({tuple(r[k] for k in others) for r in ok}) or [()]
    colours = plt.cm.viridis(np.linspace(0, 0.9, max(1, len(groups))))
    for j, obj in enumerate(objs):
        ax = fig.add_subplot(grid[j, 0])
        for g, c in zip(groups, colours):
            sel = [i for i, r in enumerate(ok) if tuple(r[k] for k in others) == g]
            # Several durations per machine: one curve per duration.
            by = "duration_s" if obj != "duration_s" and len({ok[i]["duration_s"] for i in sel}) > 1 else None
            subs = sorted({ok[i][by] for i in sel}) if by else [None]
            for d in subs:
                idx = [i for i in sel if by is None or ok[i][by] == d]
                lab = ", ".join(f"{k} {v:g}" for k, v in zip(others, g)) + (f" T={d:g} s" if by else "")
                ax.plot(x[idx], [ok[i][obj] for i in idx], marker=".", color=c, alpha=1.0 if not by else 0.6,
                        label=lab or None)
        ax.set_ylabel(_label(obj))
        ax.set_xlabel(_label(key))
        ax.grid(True, alpha=0.3)
        if j == 0 and (others or len(groups) > 1):
            ax.legend(fontsize=7)
    ax = fig.add_subplot(grid[:, 1])
    if len(objs) >= 2:
        a, b = objs[0], objs[1]
        sc = ax.scatter([r[a] for r in ok], [r[b] for r in ok], c=x, cmap="plasma", s=25)
        par = sorted([r for r in ok if r.get("pareto")], key=lambda r: r[a])
        ax.plot([r[a] for r in par], [r[b] for r in par], ls="-", lw=0.8, color="k", marker="o", ms=10,
                mfc="none", label="Pareto (non-dominated in " + ", ".join(_label(o).split(" [")[0] for o in objectives)
                + ")")
        fig.colorbar(sc, ax=ax, label=_label(key))
        ax.set_xlabel(_label(a))
        ax.set_ylabel(_label(b))
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle(title or f"What {key} buys")
    save(fig, path)


def plot_sweep(result: Any, path: str | os.PathLike, title: str = "") -> None:
    """The figure for a :class:`speedopt.studies.sweep.SweepResult` of any kind."""
    if result.varied:
        plot_machine_sweep(result.rows, path, result.varied, result.objectives, title)
    elif result.kind == "duration":
        plot_duration_sweep(result.rows, path, result.knee, title)
    else:
        plot_limit_sweep(result.rows, path, result.knee, title)
