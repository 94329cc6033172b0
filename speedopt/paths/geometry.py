"""Small geometric rules shared by the path code: distances to polylines and the shape of a G2/G3 arc.

Units are whatever the caller's points are in (m inside speedopt, mm for a G-code move's own
coordinates); angles are radians.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..gcode.reader import arc_sweep


def segment_distance(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance from ``points`` to the straight segments from ``a`` to ``b`` (coordinates on the
    last axis, the other axes broadcast); a zero-length segment is its point."""
    ab = b - a
    den = np.maximum(np.sum(ab * ab, axis=-1), 1e-300)
    t = np.clip(np.sum((points - a) * ab, axis=-1) / den, 0.0, 1.0)
    return np.linalg.norm(points - (a + t[..., None] * ab), axis=-1)


def polyline_distance(points: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Distance from each of ``points`` (..., M, d) to the polyline through ``poly`` (..., K, d),
    (..., M): the nearest of its K - 1 segments."""
    pts = points[..., :, None, :]
    return segment_distance(pts, poly[..., None, :-1, :], poly[..., None, 1:, :]).min(axis=-1)


@dataclass(frozen=True)
class ArcShape:
    """A G2/G3 arc about ``centre`` in XY: signed ``sweep`` (rad, negative clockwise; a full turn
    where start and end coincide), start and end radii (they may differ a little, as the reader
    tolerates) and the start's angle ``phi_start`` about the centre."""

    centre: tuple[float, float]
    sweep: float
    r_start: float
    r_end: float
    phi_start: float

    @property
    def xy_length(self) -> float:
        """Arc length in XY at the mean radius."""
        return 0.5 * (self.r_start + self.r_end) * abs(self.sweep)


def arc_shape(start: tuple[float, ...], end: tuple[float, ...], centre: tuple[float, float],
              clockwise: bool) -> ArcShape:
    """The :class:`ArcShape` of the arc from ``start`` to ``end`` (x, y, ...) about ``centre``."""
    cx, cy = centre
    return ArcShape((cx, cy), arc_sweep(start, end, (cx, cy), clockwise),
                    math.hypot(start[0] - cx, start[1] - cy), math.hypot(end[0] - cx, end[1] - cy),
                    math.atan2(start[1] - cy, start[0] - cx))
