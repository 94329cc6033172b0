"""Figures of the paper's print-speed study (its Figs. 12, 13, 15-18) and the peak-force trade-off.

Every figure names the time law; SI units on the axes except path coordinates in mm (readability).
The overlays of the four durations (Figs. 15-18) use the normalised time t/T on the x axis for
velocity, acceleration and force, so that the same place on the path lines up for every duration
and the amplitudes compare turn by turn; position uses absolute time, because against t/T the
four position curves coincide exactly (same path, same law).
"""

from __future__ import annotations

import os

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.ticker import NullFormatter
from PIL import Image

from ..studies.paper import PaperStudy
from . import DRIVE_COLOURS, save

DURATION_STYLES = {0: ("tab:red", "-"), 1: ("tab:blue", "-"), 2: ("tab:green", "--"), 3: ("k", ":")}
QUANTITIES = {
    "position": ("q", "slider position q [mm]", 1e3),
    "velocity": ("qd", "slider velocity qd [m/s]", 1.0),
    "acceleration": ("qdd", "slider acceleration qdd [m/s²]", 1.0),
    "force": ("f", "drive force f [N]", 1.0),
}
FIGURE_NUMBERS = {"position": 15, "velocity": 16, "acceleration": 17, "force": 18}
MAX_PNG_BYTES = 200_000


def _save(fig: plt.Figure, path: str | os.PathLike) -> None:
    """Save; re-encode with a 64-colour palette if large (20 turns of anti-aliased lines compress badly)."""
    save(fig, path)
    if os.path.getsize(path) > MAX_PNG_BYTES:
        with Image.open(path) as im:
            small = im.convert("RGB").quantize(colors=64, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE)
        small.save(path, optimize=True)


def plot_nozzle_path(study: PaperStudy, path: str | os.PathLike) -> None:
    """Fig. 12: the nozzle tip path in 3D (mm)."""
    smp = next(iter(study.results.values())).samples
    tip = smp.tip * 1e3
    fig = plt.figure(figsize=(6.5, 5.5))
    ax = fig.add_subplot(projection="3d")
    ax.plot(tip[:, 0], tip[:, 1], tip[:, 2], color="tab:blue", lw=0.8, label="nozzle tip path")
    ax.scatter(*tip[0, :3], color="tab:green", s=30, label="start")
    ax.scatter(*tip[-1, :3], color="tab:red", s=30, label="end")
    ax.set_xlabel("x [mm]")
    ax.set_ylabel("y [mm]")
    ax.set_zlabel("z [mm]")
    ax.set_box_aspect((1, 1, 0.4))
    ax.legend(loc="upper left", fontsize=8)
    ax.set_title("Nozzle path (Fig. 12): 20-turn helix, r = 50 mm, 10 mm high", fontsize=10)
    _save(fig, path)


def plot_sliders(study: PaperStudy, duration: float, path: str | os.PathLike) -> None:
    """Fig. 13: position, velocity and acceleration of the four sliders at one duration (s)."""
    smp = study.results[duration].samples
    fig, axes = plt.subplots(3, 1, figsize=(9, 8.5), sharex=True)
    for ax, name in zip(axes, ("position", "velocity", "acceleration")):
        attr, label, scale = QUANTITIES[name]
        values = getattr(smp, attr) * scale
        for i in range(4):
            ax.plot(smp.t, values[:, i], color=DRIVE_COLOURS[i], lw=0.8, label=f"slider {i + 1}")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="lower center", bbox_to_anchor=(0.5, 1.0), ncol=4, fontsize=8)
    axes[-1].set_xlabel("time t [s]")
    fig.suptitle(f"Sliders at T = {duration:g} s (Fig. 13), {study.law} time law")
    _save(fig, path)


def plot_overlay(study: PaperStudy, quantity: str, path: str | os.PathLike, normalised: bool | None = None) -> None:
    """Figs. 15-18: one quantity of each drive (2x2 subplots), the study's durations overlaid.

    ``normalised``: t/T on the x axis (default for everything but position) or absolute t in s.
    """
    attr, label, scale = QUANTITIES[quantity]
    if normalised is None:
        normalised = quantity != "position"
    fig, axes = plt.subplots(2, 2, figsize=(11, 7.5), sharex=True)
    for k, (T, res) in enumerate(study.results.items()):
        colour, ls = DURATION_STYLES[k % len(DURATION_STYLES)]
        smp = res.samples
        x = smp.t / T if normalised else smp.t
        values = getattr(smp, attr) * scale
        for i, ax in enumerate(axes.flat):
            ax.plot(x, values[:, i], color=colour, ls=ls, lw=0.8, label=f"T = {T:g} s")
    if quantity == "force" and study.limits.force is not None:
        for ax in axes.flat:
            for sign in (1, -1):
                ax.axhline(sign * study.limits.force, color="grey", ls="-.", lw=1,
                           label="force limit" if sign > 0 else None)
    for i, ax in enumerate(axes.flat):
        ax.set_title(f"drive {i + 1}", fontsize=10)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    for ax in axes[1]:
        ax.set_xlabel("normalised time t/T [-]" if normalised else "time t [s]")
    axes[0, 0].legend(loc="best", fontsize=8)
    fig.suptitle(f"Drive {quantity} at {', '.join(f'{T:g}' for T in study.results)} s "
                 f"(Fig. {FIGURE_NUMBERS[quantity]}), {study.law} time law")
    _save(fig, path)


def plot_peak_force_curve(study: PaperStudy, path: str | os.PathLike) -> None:
    """Peak |f| against duration (log x): per drive, the maximum, knee, min duration and limits."""
    T, curve = study.curve_durations_s, study.curve_peak_force_N
    fig, ax = plt.subplots(figsize=(8, 5.5))
    for i in range(4):
        ax.plot(T, curve[:, i], color=DRIVE_COLOURS[i], lw=0.8, alpha=0.7, label=f"drive {i + 1}")
    ax.plot(T, curve.max(axis=1), color="k", lw=1.8, label="max over drives")
    studied = list(study.results)
    ax.plot(studied, [study.results[d].peak_force_N.max() for d in studied], "ko", ms=6,
            mfc="white", label="paper's durations")
    ax.axhline(study.quasi_static_peak_N.max(), color="tab:purple", ls=":", lw=1.2,
               label=f"quasi-static {study.quasi_static_peak_N.max():.2f} N")
    if study.limits.force is not None:
        ax.axhline(study.limits.force, color="grey", ls="-.", lw=1.2, label=f"force limit {study.limits.force:g} N")
    if study.knee_s is not None:
        ax.axvline(study.knee_s, color="tab:orange", ls="--", lw=1.2,
                   label=f"knee {study.knee_s:.1f} s (Kneedle, {study.knee_range_s[0]:g}-{study.knee_range_s[1]:g} s)")
    if study.min_duration_s is not None:
        ax.axvline(study.min_duration_s, color="tab:red", ls="-", lw=1.2,
                   label=f"min duration {study.min_duration_s:.2f} s ({study.min_duration_binding} binds)")
    ax.set_xscale("log")
    ax.set_xticks([3, 5, 10, 20, 40, 60], labels=["3", "5", "10", "20", "40", "60"])
    ax.xaxis.set_minor_formatter(NullFormatter())
    ax.set_xlabel("print duration T [s] (log scale)")
    ax.set_ylabel("peak drive force |f| [N]")
    ax.set_ylim(0, min(curve.max() * 1.05, 4 * (study.limits.force or curve.max())))
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8, loc="upper right")
    ax.set_title(f"Peak drive force against print duration, {study.law} time law")
    _save(fig, path)


def figure_names(law: str) -> dict[str, str]:
    """File stem of every figure (the CSV with the data behind it has the same stem)."""
    return {"path": "paper-fig12-nozzle-path",
            "sliders": f"paper-fig13-sliders-10s-{law}",
            **{q: f"paper-fig{n}-{q}-{law}" for q, n in FIGURE_NUMBERS.items()},
            "peak": f"paper-peak-force-vs-duration-{law}"}


def overlay_table(study: PaperStudy, quantity: str) -> tuple[list[str], np.ndarray]:
    """Long-format data behind an overlay figure: duration, t, t/T and the four drives (SI)."""
    attr = QUANTITIES[quantity][0]
    rows = [np.column_stack([np.full_like(r.samples.t, T), r.samples.t, r.samples.t / T, getattr(r.samples, attr)])
            for T, r in study.results.items()]
    unit = {"position": "m", "velocity": "m_s", "acceleration": "m_s2", "force": "N"}[quantity]
    return ["duration_s", "t_s", "t_over_T", *(f"{attr}{i}_{unit}" for i in range(1, 5))], np.vstack(rows)
