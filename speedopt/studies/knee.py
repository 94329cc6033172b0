"""The knee of a decreasing, convex trade-off curve (peak drive force against duration).

Uses the Kneedle algorithm (package ``kneed``): the point of maximum curvature-like distance from
the chord of the normalised curve, i.e. where making the print longer stops buying a meaningful
force reduction.  Returns None when the curve has no knee (for example fewer than three points).
"""

from __future__ import annotations

import numpy as np


def knee_of(x: np.ndarray, y: np.ndarray, curve: str = "convex", direction: str = "decreasing") -> float | None:
    """x at the knee of y(x) (x ascending); None if there is none."""
    from kneed import KneeLocator  # imports scipy.signal: half a second, so only when needed

    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    order = np.argsort(x)
    x, y = x[order], y[order]
    if len(x) < 3 or np.ptp(y) <= 0:
        return None
    knee = KneeLocator(x, y, curve=curve, direction=direction, interp_method="interp1d").knee
    return None if knee is None else float(knee)
