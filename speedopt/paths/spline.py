"""Tip paths through given points: a cubic spline for CSV input (SI units: m and rad)."""

from __future__ import annotations

from pathlib import Path as FilePath

import numpy as np

from ..errors import SpeedoptError
from .base import ROTATION_RADIUS, PathSource, ToolPath


class PathFileError(SpeedoptError):
    """A path file is malformed; the message names the file and line."""


# Points closer than this are one point (a repeated row); a path shorter than MIN_LENGTH_M has
# nothing to time (toppra needs a grid along it). Coordinates beyond MAX_COORDINATE_M are no
# printer's (the machine file's lengths have the same bound) and would overflow the spline.
REPEAT_TOLERANCE_M = 1e-9
MIN_LENGTH_M = 1e-6
MAX_COORDINATE_M = 10.0
MAX_THETA_RAD = 2 * np.pi


class SplinePath(ToolPath):
    """C2 cubic spline through points (N, 4) = (x, y, z, theta), parameterised by chord length.

    Chord length (with rotation counted as ROTATION_RADIUS * dtheta) approximates arc length
    closely for densely sampled paths; s is still exact for the timing, which uses dp/ds as given.
    """

    def __init__(self, points: np.ndarray, name: str = "spline", lines: list[int] | None = None):
        pts = np.asarray(points, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 4 or len(pts) < 2:
            raise PathFileError(f"{name}: need at least two points of (x, y, z, theta)")
        if not np.all(np.isfinite(pts)) or np.abs(pts[:, :3]).max() > MAX_COORDINATE_M \
                or np.abs(pts[:, 3]).max() > MAX_THETA_RAD:
            raise PathFileError(f"{name}: coordinates must be finite and within +-{MAX_COORDINATE_M:g} m "
                                f"(theta within +-{MAX_THETA_RAD:.4g} rad)")
        step = pts[1:] - pts[:-1]
        step[:, 3] *= ROTATION_RADIUS
        seg = np.linalg.norm(step, axis=1)
        keep = np.concatenate([[True], seg > REPEAT_TOLERANCE_M])  # drop repeated points
        pts, seg = pts[keep], seg[keep[1:]]
        if len(pts) < 2:
            raise PathFileError(f"{name}: all points coincide (within {REPEAT_TOLERANCE_M:g} m): no path to time")
        if seg.sum() < MIN_LENGTH_M:
            raise PathFileError(f"{name}: the path is {seg.sum():.4g} m long; the shortest path speedopt times is "
                                f"{MIN_LENGTH_M:g} m")
        self._s = np.concatenate([[0.0], np.cumsum(seg)])
        self._lines = None if lines is None else np.asarray(lines)[keep]
        from scipy.interpolate import CubicSpline  # here: importing scipy costs G-code re-timing 0.4 s for nothing

        self._spline = CubicSpline(self._s, pts, bc_type="natural")
        self.name = name

    @property
    def length(self) -> float:
        return float(self._s[-1])

    def evaluate(self, s: np.ndarray, order: int = 0) -> np.ndarray:
        s = np.clip(np.atleast_1d(np.asarray(s, dtype=float)), 0.0, self.length)
        return self._spline(s, order)

    def source(self, s: float) -> PathSource:
        if self._lines is None:
            return super().source(s)
        i = int(np.clip(np.searchsorted(self._s, s), 0, len(self._lines) - 1))
        return PathSource(self.name, int(self._lines[i]))


def read_csv_path(path: str | FilePath) -> SplinePath:
    """Read a tip path from CSV with a header naming columns x, y, z and optionally theta (m, rad)."""
    fp = FilePath(path)
    try:
        text = fp.read_text("utf-8-sig").splitlines()  # a byte-order mark (Windows editors) is not a column
    except (OSError, UnicodeDecodeError) as exc:
        raise PathFileError(f"{fp}: cannot be read: {exc}") from None
    if not text:
        raise PathFileError(f"{fp}:1: empty file")
    header = [h.strip().lower() for h in text[0].split(",")]
    for col in ("x", "y", "z"):
        if col not in header:
            raise PathFileError(f"{fp}:1: header must name columns x, y, z (and optionally theta), got {text[0]!r}")
    idx = [header.index(c) for c in ("x", "y", "z")] + ([header.index("theta")] if "theta" in header else [])
    rows, lines = [], []
    for n, line in enumerate(text[1:], start=2):
        if not line.strip():
            continue
        cells = line.split(",")
        try:
            vals = [float(cells[i]) for i in idx]
        except (ValueError, IndexError):
            raise PathFileError(f"{fp}:{n}: expected numbers in columns {', '.join(header)}, got {line!r}") from None
        if not np.all(np.isfinite(vals)):
            raise PathFileError(f"{fp}:{n}: non-finite value in {line!r}")
        if max(abs(v) for v in vals[:3]) > MAX_COORDINATE_M or (len(vals) > 3 and abs(vals[3]) > MAX_THETA_RAD):
            raise PathFileError(f"{fp}:{n}: coordinates must be within +-{MAX_COORDINATE_M:g} m (theta within "
                                f"+-{MAX_THETA_RAD:.4g} rad), got {line.strip()!r}")
        rows.append(vals + ([0.0] if len(idx) == 3 else []))
        lines.append(n)
    if len(rows) < 2:
        raise PathFileError(f"{fp}: need at least two points")
    try:
        return SplinePath(np.array(rows), name=fp.name, lines=lines)
    except PathFileError as exc:  # name the file as given, not only its base name
        raise PathFileError(f"{fp}: {str(exc).removeprefix(fp.name + ': ')}") from None
