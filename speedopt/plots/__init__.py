"""Figures (matplotlib, headless Agg backend, saved to files), one module per kind of study."""

from __future__ import annotations

import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

DRIVE_COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:red")


def save(fig: plt.Figure, path: str | os.PathLike) -> None:
    """Save at a resolution readable at 100 % and close the figure."""
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
