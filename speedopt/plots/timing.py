"""Figures of timing results: speed along the path, drive forces and powers against limits."""

from __future__ import annotations

import os
from collections.abc import Sequence

import matplotlib.pyplot as plt
import numpy as np

from ..timing.result import TimingResult
from . import DRIVE_COLOURS, save


def plot_timing_results(results: Sequence[TimingResult], path: str | os.PathLike, samples: int = 3000) -> None:
    """Per method (one column each): path speed along s, each drive's |force| and |power| with the limit."""
    n = len(results)
    fig, axes = plt.subplots(3, n, figsize=(4.2 * n + 1, 9), squeeze=False, sharex="col")
    for col, res in enumerate(results):
        smp = res.trajectory.sample(res.trajectory.law.check_times(samples))
        s_mm = smp.s * 1e3
        ax = axes[0, col]
        ax.plot(s_mm, smp.sd, color="k")
        ax.set_title(f"{res.method}: {res.duration:.3f} s ({res.trajectory.law.name})")
        ax.set_ylabel("nozzle speed along path [m/s]")
        rows = [(smp.f, res.limits.force, "drive force |f| [N]"),
                (smp.power, res.limits.power, "drive power |f qd| [W]")]
        for row, (values, limit, label) in enumerate(rows, start=1):
            ax = axes[row, col]
            for i in range(4):
                ax.plot(s_mm, np.abs(values[:, i]), color=DRIVE_COLOURS[i], lw=0.8, label=f"drive {i + 1}")
            if limit is not None:
                ax.axhline(limit, color="k", ls="--", lw=1, label="limit")
            ax.set_ylabel(label)
        axes[2, col].set_xlabel("path position s [mm]")
    axes[1, 0].legend(loc="upper right", fontsize=8)
    fig.suptitle(f"{results[0].trajectory.path.name}: speed, drive forces and powers against their limits")
    save(fig, path)
