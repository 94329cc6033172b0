"""G-code geometry as a :class:`ToolPath`: lines, helical arcs, and corner blending.

Everything here is SI (metres, radians).  Internally a path lives in the scaled space
``q = (x, y, z, ROTATION_RADIUS * theta)`` and ``s`` is Euclidean arc length in that space, so a
pure A rotation advances ``s`` by ``ROTATION_RADIUS * |dtheta|`` and ``|d tip/ds| = 1`` wherever
theta is constant.

Every segment is stored in flat arrays and evaluated with one formula::

    q(s) = C + r(s) (cos phi e1 + sin phi e2) + v s,   phi = phi0 + omega s,   r(s) = r0 + rr s

with ``s`` local to the segment.  A line has ``r = 0`` and ``v`` its unit direction; a G2/G3
arc has ``e1, e2`` the (signed) XY axes and ``v`` its Z/theta slope (a helix); a blend arc is a
planar circle in q-space.  ``rr`` absorbs the small start/end radius mismatch the reader
tolerates on I/J arcs, so that the path stays continuous.

Why one file of this length: the segment table, its evaluation and the corner blends share one
flat representation (``_Seg``) and one join rule; split, each half would need the other's internals.
"""

from __future__ import annotations

import ctypes
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import path_kernel
from ..arrays import clip, unique
from ..gcode.reader import Move
from .base import ROTATION_RADIUS, PathSource, ToolPath
from .geometry import arc_shape, polyline_distance

LINE, ARC = 0, 1
DEFAULT_TOLERANCE = 0.02e-3  # m
# The join rule.  A join between two moves is
#   straight  when it turns less than COLLINEAR_ANGLE (ARC_JOIN_ANGLE if an arc is involved): no blend;
#   a blend   when an arc (a biarc next to an arc move) within the tolerance, setting back at most half
#             of each move, has a radius of MIN_RADIUS at least;
#   a cusp    otherwise: the path keeps the corner and the timing stops there (sd = 0).
# The radius of the tightest blend shrinks continuously to 0 as a join approaches a reversal (or
# as its moves get shorter), and the speed through a blend of radius r is at most sqrt(A r) for a
# path acceleration A: near MIN_RADIUS a blend is a stop in all but name (sqrt(A r) < 5 mm/s at
# A = 20 m/s^2), so switching to a cusp there changes the time by well under a millisecond, and
# no blend that the timing cannot resolve (a nanometre U-turn at 179.99 degrees) is ever made.
# A move arc of radius below MIN_RADIUS is its chord (it lies within 2 MIN_RADIUS of it).
COLLINEAR_ANGLE = 1e-6  # rad: line-line joins straighter than this need no blend
ARC_JOIN_ANGLE = 1e-3  # rad: joins involving an arc straighter than this need no blend
MIN_RADIUS = 1e-6  # m: no arc on a blended path is tighter (the G-code's own resolution, 0.001 mm)
CUSP_ANGLE = math.pi - 1e-6  # rad: a reversal this sharp is a cusp whatever the radius rule says
_CONTINUITY_TOL = 1e-9  # m


@dataclass(slots=True)
class _Seg:
    kind: int
    length: float
    c: np.ndarray  # (4,)
    e1: np.ndarray
    e2: np.ndarray
    v: np.ndarray
    r: float = 0.0
    rr: float = 0.0
    phi0: float = 0.0
    omega: float = 0.0

    def point(self, sl: float) -> np.ndarray:
        phi = self.phi0 + self.omega * sl
        return self.c + (self.r + self.rr * sl) * (math.cos(phi) * self.e1 + math.sin(phi) * self.e2) + self.v * sl

    def tangent(self, sl: float) -> np.ndarray:
        phi = self.phi0 + self.omega * sl
        cs = math.cos(phi) * self.e1 + math.sin(phi) * self.e2
        p = -math.sin(phi) * self.e1 + math.cos(phi) * self.e2
        t = self.rr * cs + (self.r + self.rr * sl) * self.omega * p + self.v
        return t / np.linalg.norm(t)

    def sub(self, a: float, b: float) -> _Seg:
        """The part between local arc lengths a and b."""
        return _Seg(self.kind, b - a, self.c + self.v * a, self.e1, self.e2, self.v,
                    self.r + self.rr * a, self.rr, self.phi0 + self.omega * a, self.omega)


_ZERO4 = np.zeros(4)


def _q(p: Sequence[float], theta: float) -> np.ndarray:
    return np.array([p[0], p[1], p[2], ROTATION_RADIUS * theta], dtype=float)


def _line_seg(p0: np.ndarray, p1: np.ndarray) -> _Seg:
    d = p1 - p0
    length = float(np.linalg.norm(d))
    v = d / length if length > 0 else _ZERO4
    return _Seg(LINE, length, p0.copy(), _ZERO4, _ZERO4, v)


def _arc_through(p: np.ndarray, t: np.ndarray, end: np.ndarray) -> _Seg:
    """Circular arc (in q-space) starting at p with unit tangent t and ending at end."""
    chord = end - p
    along = float(chord @ t)
    perp = chord - along * t
    h = float(np.linalg.norm(perp))
    c2 = float(chord @ chord)
    if h <= 1e-12 * math.sqrt(c2):
        return _line_seg(p, end)
    n = perp / h
    r = c2 / (2 * h)
    sweep = 2 * math.atan2(h, along)
    return _Seg(ARC, r * sweep, p + r * n, -n, t.copy(), _ZERO4, r, 0.0, 0.0, 1.0 / r)


def _move_seg(m: Move) -> _Seg | None:
    """The segment of one move in q-space, or None when it has zero length."""
    q0, q1 = _q(m.start, m.theta_start), _q(m.end, m.theta_end)
    if m.arc is None:
        seg = _line_seg(q0, q1)
        return seg if seg.length > 0 else None
    (cx, cy), cw = m.arc
    arc = arc_shape(m.start, m.end, (cx, cy), cw)
    sweep, r0, r1, phi_s = abs(arc.sweep), arc.r_start, arc.r_end, arc.phi_start
    if max(r0, r1) < MIN_RADIUS:  # the join rule: no arc tighter than MIN_RADIUS; this one is its chord
        seg = _line_seg(q0, q1)
        return seg if seg.length > 0 else None
    dz, dq = q1[2] - q0[2], q1[3] - q0[3]
    length = math.sqrt(arc.xy_length ** 2 + (r1 - r0) ** 2 + dz * dz + dq * dq)
    sign = -1.0 if cw else 1.0
    return _Seg(ARC, length, np.array([cx, cy, q0[2], q0[3]]), np.array([1.0, 0, 0, 0]),
                np.array([0, sign, 0, 0]), np.array([0, 0, dz / length, dq / length]),
                r0, (r1 - r0) / length, sign * phi_s, sweep / length)


@dataclass
class SegmentTable:
    """Segments as the flat arrays a :class:`SegmentPath` keeps (one row per segment; the fields
    of :class:`_Seg`), so that a whole chain can be built without a ``_Seg`` per segment."""

    kind: np.ndarray  # (n,) int8
    length: np.ndarray
    c: np.ndarray  # (n, 4)
    e1: np.ndarray
    e2: np.ndarray
    v: np.ndarray
    r: np.ndarray  # (n,)
    rr: np.ndarray
    phi0: np.ndarray
    omega: np.ndarray

    @classmethod
    def of(cls, segments: Sequence[_Seg]) -> SegmentTable:
        return cls(np.array([sg.kind for sg in segments], dtype=np.int8), np.array([sg.length for sg in segments]),
                   *(np.array([getattr(sg, k) for sg in segments]) for k in ("c", "e1", "e2", "v", "r", "rr", "phi0",
                                                                              "omega")))


class SegmentPath(ToolPath):
    """A ToolPath made of line and arc segments held in flat arrays (vectorised evaluate)."""

    def __init__(self, segments: Sequence[_Seg] | SegmentTable, name: str = "path", origin: np.ndarray | None = None,
                 description: str | None = None):
        self.name = name
        self.description = description
        if not isinstance(segments, SegmentTable):
            if not segments:
                p = origin if origin is not None else np.zeros(4)
                segments = [_Seg(LINE, 0.0, p, _ZERO4, _ZERO4, _ZERO4)]
            segments = SegmentTable.of(segments)
        t = segments
        self.kind = t.kind
        self.seg_length = t.length
        ends = self.seg_length.cumsum()  # sequential sums, as blend_corners accumulates s
        self.s0 = np.concatenate([[0.0], ends[:-1]])
        self._length = float(ends[-1])
        self._c, self._e1, self._e2, self._v = t.c, t.e1, t.e2, t.v
        self._r, self._rr, self._phi0, self._omega = t.r, t.rr, t.phi0, t.omega

    @property
    def length(self) -> float:
        """Total path parameter (m)."""
        return self._length

    def _kernel(self):
        """(library, table) of the compiled evaluation (:mod:`speedopt.path_kernel`; the table
        made on first use), or None: numpy evaluates."""
        return path_kernel.table_of(self, path_kernel.segment_table)

    def evaluate(self, s: np.ndarray, order: int = 0) -> np.ndarray:
        """Tip ``(x, y, z, theta)`` or its ``order``-th s-derivative (0..3), shape ``(len(s), 4)``; m, rad."""
        out = self._compiled_orders(s, (order,))
        if out is not None:
            return out[0]
        if order not in (0, 1, 2, 3):
            raise ValueError(f"order must be 0..3, not {order}")
        s = clip(np.asarray(s, dtype=float).reshape(-1), 0.0, self._length)
        i = clip(self.s0.searchsorted(s, side="right") - 1, 0, len(self.s0) - 1)
        return self.evaluate_segments(i, np.minimum(s - self.s0[i], self.seg_length[i]), order)

    def evaluate_orders(self, s: np.ndarray, orders: Sequence[int] = (0, 1, 2)) -> list[np.ndarray]:
        """:meth:`evaluate` for each of ``orders``, each s's segment found once."""
        out = self._compiled_orders(s, orders)
        if out is not None:
            return out
        s = clip(np.asarray(s, dtype=float).reshape(-1), 0.0, self._length)
        i = clip(self.s0.searchsorted(s, side="right") - 1, 0, len(self.s0) - 1)
        return self.evaluate_segments_orders(i, np.minimum(s - self.s0[i], self.seg_length[i]), orders)

    def evaluate_segments(self, i: np.ndarray, sl: np.ndarray, order: int = 0) -> np.ndarray:
        """:meth:`evaluate` at local arc lengths ``sl`` (m) on segments ``i`` (indices)."""
        return self.evaluate_segments_orders(i, sl, (order,))[0]

    def evaluate_segments_orders(self, i: np.ndarray, sl: np.ndarray, orders: Sequence[int]) -> list[np.ndarray]:
        """:meth:`evaluate_segments` for each of ``orders``: the angles and radii once for all."""
        for order in orders:
            if order not in (0, 1, 2, 3):
                raise ValueError(f"order must be 0..3, not {order}")
        # (take: the same rows as indexing, several times faster for (n, 4) tables; the method,
        # as np.take's wrapper costs twice the gather itself here)
        omega = self._omega.take(i)
        phi = self._phi0.take(i) + omega * sl
        cos, sin = np.cos(phi)[:, None], np.sin(phi)[:, None]
        e1, e2 = self._e1.take(i, axis=0), self._e2.take(i, axis=0)
        c = cos * e1 + sin * e2  # radial unit vector
        p = cos * e2 - sin * e1  # its derivative with respect to phi
        rr, w = self._rr.take(i)[:, None], omega[:, None]
        r = self._r.take(i)[:, None] + rr * sl[:, None]
        v = self._v.take(i, axis=0)
        outs = []
        for order in orders:
            if order == 0:
                out = self._c.take(i, axis=0) + r * c + v * sl[:, None]
            elif order == 1:
                out = rr * c + r * w * p + v
            elif order == 2:
                out = 2 * rr * w * p - r * w * w * c
            else:
                out = -3 * rr * w * w * c - r * w ** 3 * p
            out[:, 3] /= ROTATION_RADIUS
            outs.append(out)
        return outs

    def breakpoints(self) -> np.ndarray:
        """All segment joins, including 0 and length (m)."""
        return unique(np.concatenate([self.s0, [self._length]]))

    @classmethod
    def stacked(cls, paths: Sequence[SegmentPath]) -> SegmentPath:
        """One table of every segment of ``paths`` (for evaluation by segment index only: its s0
        and length are those of the parts, not of a path)."""
        out = cls.__new__(cls)
        out.kind = np.concatenate([p.kind for p in paths])
        # The float columns side by side in one block (each a contiguous view of it, the same
        # values as concatenated alone): the compiled evaluation finds them all from one address.
        n = len(out.kind)
        block = np.empty(n * path_kernel.BLOCK_WIDTH)
        at = 0
        for name, width in zip(path_kernel.COLUMNS, path_kernel.COLUMN_WIDTHS, strict=True):
            column = block[at:at + n * width].reshape((n, width) if width > 1 else n)
            np.concatenate([getattr(p, name) for p in paths], out=column)
            setattr(out, name, column)
            at += n * width
        out._block = block
        out._length, out.name, out.description = 0.0, "segments", None
        return out

    def source(self, s: float) -> PathSource:
        """The description given at construction, else the default."""
        if self.description is not None:
            return PathSource(self.description)
        return super().source(s)


class BlendedPath(SegmentPath):
    """A print chain with blended corners.

    ``moves[k]`` occupies ``intervals[k] = (s_start, s_end)`` (m); zero-length moves get empty
    intervals.  ``max_deviation_m`` is the largest measured tip distance from the original
    moves (given, or measured on first use by a function of no arguments, with
    ``deviation_bound_m`` bounding it: see :meth:`may_deviate_beyond`); ``cusps`` lists the s of
    joins left unblended by the join rule (reversals and joins too tight to blend: the tangent
    jumps there and the timing stops).
    """

    def __init__(self, segments: Sequence[_Seg] | SegmentTable, moves: Sequence[Move], intervals: np.ndarray,
                 max_deviation_m: float | Callable[[], float], cusps: np.ndarray, tolerance: float,
                 file: str | None, origin: np.ndarray | None = None, deviation_bound_m: float = math.inf):
        super().__init__(segments, name=file or "G-code", origin=origin)
        self.moves = list(moves)
        self.intervals = intervals
        if callable(max_deviation_m):
            self._measure, self._max_deviation, self.deviation_bound_m = max_deviation_m, None, deviation_bound_m
        else:
            self._measure, self._max_deviation = None, float(max_deviation_m)
            self.deviation_bound_m = self._max_deviation
        self.cusps = cusps
        self.tolerance = tolerance
        self.file = file
        keep = (intervals[:, 1] > intervals[:, 0]).nonzero()[0] if len(intervals) else np.array([], int)
        if len(keep) == 0 and len(intervals):
            keep = np.array([0])
        self._lookup = keep
        self._lookup_s = intervals[keep, 0] if len(keep) else np.array([0.0])

    @property
    def max_deviation_m(self) -> float:
        """The largest tip distance (m) of the path from the original moves (measured on first use)."""
        if self._max_deviation is None:
            self._max_deviation, self._measure = self._measure(), None
        return self._max_deviation

    def may_deviate_beyond(self, deviation_m: float) -> bool:
        """Whether :attr:`max_deviation_m` may exceed ``deviation_m`` (m): False without measuring
        where its bound is below (a running maximum over many paths measures few of them)."""
        if self._max_deviation is None:
            return self.deviation_bound_m >= deviation_m
        return self._max_deviation > deviation_m

    def move_at(self, s: float) -> Move:
        """The original move whose interval contains s."""
        j = int(np.clip(self._lookup_s.searchsorted(s, side="right") - 1, 0, len(self._lookup) - 1))
        return self.moves[int(self._lookup[j])]

    def source(self, s: float) -> PathSource:
        """G-code file and line of the move at s."""
        if not self.moves:
            return super().source(s)
        return PathSource(self.file or "G-code", self.move_at(s).line)


def line_path(start: Sequence[float], end: Sequence[float], theta0: float = 0.0, theta1: float = 0.0,
              *, name: str = "line", description: str | None = None) -> SegmentPath:
    """A single straight ToolPath from ``start`` to ``end`` (m), A from theta0 to theta1 (rad)."""
    q0, q1 = _q(start, theta0), _q(end, theta1)
    seg = _line_seg(q0, q1)
    return SegmentPath([seg] if seg.length > 0 else [], name=name, origin=q0, description=description)


def _tip_distance(points: np.ndarray, poly: np.ndarray) -> float:
    """Largest distance (xyz) from points (M, 4) to the polyline through poly (K, 4)."""
    return float(polyline_distance(points[:, :3], poly[:, :3]).max())


def _q_distance(points: np.ndarray, poly: np.ndarray) -> float:
    """Largest distance in q-space from points (M, 4) to the polyline through poly (K, 4)."""
    return float(polyline_distance(points, poly).max())


def _sample(segs: Sequence[_Seg], n: int) -> np.ndarray:
    return np.array([sg.point(sg.length * k / (n - 1)) for sg in segs for k in range(n)])


def _original_near(a: _Seg, b: _Seg, d: float, n: int) -> np.ndarray:
    """Polyline of the original path from d before the join to d after it."""
    if a.kind == LINE and b.kind == LINE:
        return np.array([a.point(a.length - d), a.point(a.length), b.point(d)])
    na = n if a.kind == ARC else 2
    nb = n if b.kind == ARC else 2
    first = [a.point(a.length - d + d * k / (na - 1)) for k in range(na)]
    second = [b.point(d * k / (nb - 1)) for k in range(1, nb)]
    return np.array(first + second)


def _biarc(p1: np.ndarray, t1: np.ndarray, p2: np.ndarray, t2: np.ndarray) -> list[_Seg]:
    """Two tangent-continuous circular arcs from (p1, t1) to (p2, t2), equal tangent lengths."""
    v = p2 - p1
    t = t1 + t2
    c = 1.0 - float(t1 @ t2)
    vt = float(v @ t)
    # a solves 2 c a^2 + 2 vt a - v.v = 0; this form of its positive root also holds for parallel
    # tangents (c = 0: a = v.v / (2 vt)).
    root = vt + math.sqrt(vt * vt + 2 * c * float(v @ v))
    if not root > 0:
        return []  # tangents parallel and pointing apart: no biarc
    a = float(v @ v) / root
    q1, q2 = p1 + a * t1, p2 - a * t2
    mid = 0.5 * (q1 + q2)
    tm = q2 - q1
    norm = float(np.linalg.norm(tm))
    tm = tm / norm if norm > 0 else t1
    return [_arc_through(p1, t1, mid), _arc_through(mid, tm, p2)]


def _blend_join(a: _Seg, b: _Seg, tolerance: float) -> tuple[float, list[_Seg], float] | None | str:
    """Set-back d, blend segments and measured tip deviation for the join a->b; None: no blend."""
    t1, t2 = a.tangent(a.length), b.tangent(0.0)
    cosang = float(np.clip(t1 @ t2, -1.0, 1.0))
    angle = math.atan2(float(np.linalg.norm(t2 - cosang * t1)), cosang)
    lines = a.kind == LINE and b.kind == LINE
    if angle < (COLLINEAR_ANGLE if lines else ARC_JOIN_ANGLE):
        return None
    if angle > CUSP_ANGLE:
        return "cusp"
    # Set-back at which the arc midpoint is `tolerance` from the corner: d = tol * cot(angle / 4).
    d = min(tolerance / math.tan(angle / 4), 0.5 * a.length, 0.5 * b.length)
    if lines:
        corner = a.point(a.length)
        segs = [_arc_through(corner - d * t1, t1, corner + d * t2)]
        if _tightest(segs) < MIN_RADIUS:
            return "cusp"
        dev = _tip_distance(_sample(segs, 17), _original_near(a, b, d, 2))
        return d, segs, dev
    for _ in range(40):
        p1, p2 = a.point(a.length - d), b.point(d)
        segs = _biarc(p1, a.tangent(a.length - d), p2, b.tangent(d))
        if not segs or _tightest(segs) < MIN_RADIUS:
            return "cusp"  # a smaller set-back only makes it tighter
        pts = _sample(segs, 33)
        orig = _original_near(a, b, d, 129)
        if _q_distance(pts, orig) <= tolerance:
            return d, segs, _tip_distance(pts, orig)
        d *= 0.5
    return "cusp"


def _tightest(segs: Sequence[_Seg]) -> float:
    """The smallest radius (m) among blend segments (a line counts as infinite)."""
    return min((sg.r for sg in segs if sg.kind == ARC), default=math.inf)


_SCALAR = object()  # _line_joins: this join goes through _blend_join
STRAIGHT, CUSP, BLEND, SCALAR = 0, 1, 2, 3  # _line_join_table's verdicts


def _line_join_table(t1: np.ndarray, t2: np.ndarray, la: np.ndarray, lb: np.ndarray, corner: np.ndarray,
                     tolerance: float, every_dev: bool = True) -> dict[str, np.ndarray]:
    """:func:`_blend_join` for J line-line joins at once: unit directions t1, t2 (J, 4) of the
    lines before and after, their lengths la, lb (J,) and the corners (J, 4).  Same formulas: one
    arc tangent to both lines, its tip deviation measured on 17 points against the two lines.
    ``verdict`` is STRAIGHT (no blend), CUSP, BLEND (``d``, the arc's ``centre``, ``n``, ``r``,
    ``sweep`` and ``dev``), or SCALAR (a degenerate arc: for :func:`_blend_join`).

    Without ``every_dev`` the deviations are not measured: ``dev`` is a bound on each, r (1 -
    cos(sweep / 2)), the distance of the arc's middle from the lines in q-space, which no tip
    point of the arc exceeds (a projection to xyz shortens distances); ``max_bound`` bounds the
    largest (a picometre of rounding slack included) and ``max_dev()`` measures it.  The joins
    it measures are those whose bound reaches (within that slack) what the join of the largest
    bound measures: none of the others can deviate more."""
    cosang = clip(np.einsum("ij,ij->i", t1, t2), -1.0, 1.0)
    angle = np.arctan2(np.linalg.norm(t2 - cosang[:, None] * t1, axis=1), cosang)
    blend = (angle >= COLLINEAR_ANGLE) & (angle <= CUSP_ANGLE)
    with np.errstate(divide="ignore", invalid="ignore"):
        d = np.minimum(np.minimum(tolerance / np.tan(angle / 4), 0.5 * la), 0.5 * lb)
        p0, p1 = corner - d[:, None] * t1, corner + d[:, None] * t2
        chord = p1 - p0
        along = np.einsum("ij,ij->i", chord, t1)
        perp = chord - along[:, None] * t1
        h = np.linalg.norm(perp, axis=1)
        c2 = np.einsum("ij,ij->i", chord, chord)
        n = perp / h[:, None]
        r = c2 / (2 * h)
        sweep = 2 * np.arctan2(h, along)
        centre = p0 + r[:, None] * n
        geometry = (t1, t2, corner, d, r, sweep, centre, n)
        dev = _measured(slice(None), *geometry) if every_dev else 2.0 * r * np.sin(0.25 * sweep) ** 2
        # (the bound: r (1 - cos(sweep / 2)))
        sound = blend & (h > 1e-12 * np.sqrt(c2)) & np.isfinite(dev) & np.isfinite(centre).all(axis=1)
    verdict = np.where(sound, BLEND, SCALAR)
    verdict = np.where((angle > CUSP_ANGLE) | (np.isfinite(r) & (r < MIN_RADIUS)), CUSP, verdict)
    verdict = np.where(angle < COLLINEAR_ANGLE, STRAIGHT, verdict)
    out = {"verdict": verdict, "d": d, "centre": centre, "n": n, "r": r, "sweep": sweep, "dev": dev}
    blends = (verdict == BLEND).nonzero()[0]
    if not every_dev and len(blends):
        top = int(np.argmax(dev[blends]))
        # (the slack covers the roundings of the bound and of the measurement: a picometre)
        out["max_bound"] = float(dev[blends[top]]) * (1.0 + 1e-9) + 1e-12
        out["max_dev"] = lambda: _largest_deviation(verdict, dev, top, geometry)
    return out


def _measured(j, t1: np.ndarray, t2: np.ndarray, corner: np.ndarray, d: np.ndarray, r: np.ndarray,
              sweep: np.ndarray, centre: np.ndarray, n: np.ndarray) -> np.ndarray:
    """The tip deviations of the blend arcs of joins ``j`` (an index or slice into the join
    arrays of :func:`_line_join_table`), measured on 17 points along each arc, as
    ``_sample(segs, 17)`` takes them, against the two lines."""
    p0, p1 = corner[j] - d[j, None] * t1[j], corner[j] + d[j, None] * t2[j]
    phi = (r[j] * sweep[j])[:, None] * (np.arange(17) / 16.0)[None, :] * (1.0 / r[j])[:, None]
    pts = centre[j, None, :] + r[j, None, None] * (np.cos(phi)[..., None] * -n[j, None, :]
                                                   + np.sin(phi)[..., None] * t1[j, None, :])
    return _tip_distance_many(pts, np.stack([p0, corner[j], p1], axis=1))


def _largest_deviation(verdict: np.ndarray, dev: np.ndarray, top: int, geometry: tuple) -> float:
    """The largest measured deviation of the blends (``verdict`` BLEND) whose bound ``dev`` reaches
    (within a picometre) the measurement of the blend of the largest bound (``top``-th blend)."""
    blends = (verdict == BLEND).nonzero()[0]
    bound = dev[blends]
    reached = float(_measured(blends[[top]], *geometry)[0])
    near = bound * (1.0 + 1e-9) + 1e-12 >= reached
    near[top] = True
    return float(_measured(blends[near], *geometry).max())


def _line_joins(pairs: Sequence[tuple[_Seg, _Seg]], tolerance: float) -> list:
    """:func:`_blend_join`'s result for every line-line join (:func:`_line_join_table`);
    ``_SCALAR`` for the others."""
    out: list = [_SCALAR] * len(pairs)
    idx = [i for i, (a, b) in enumerate(pairs) if a.kind == LINE and b.kind == LINE]
    if not idx:
        return out
    t1 = np.array([pairs[i][0].v for i in idx])
    la = np.array([pairs[i][0].length for i in idx])
    table = _line_join_table(t1, np.array([pairs[i][1].v for i in idx]), la,
                             np.array([pairs[i][1].length for i in idx]),
                             np.array([pairs[i][0].c for i in idx]) + t1 * la[:, None], tolerance)
    verdict, d, centre, n, r, sweep, dev = (table[k] for k in ("verdict", "d", "centre", "n", "r", "sweep", "dev"))
    for j, i in enumerate(idx):
        if verdict[j] == STRAIGHT:
            out[i] = None
        elif verdict[j] == CUSP:
            out[i] = "cusp"
        elif verdict[j] == BLEND:
            seg = _Seg(ARC, float(r[j] * sweep[j]), centre[j], -n[j], t1[j].copy(), _ZERO4, float(r[j]), 0.0,
                       0.0, float(1.0 / r[j]))
            out[i] = (float(d[j]), [seg], float(dev[j]))
    return out


def _tip_distance_many(points: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """:func:`_tip_distance` for J point sets (J, M, 4) against J polylines (J, K, 4)."""
    return polyline_distance(points[..., :3], poly[..., :3]).max(axis=1)


def _line_chain(moves: Sequence[Move], starts: np.ndarray, ends: np.ndarray, tolerance: float,
                file: str | None) -> BlendedPath | None:
    """:func:`blend_corners` of a chain of straight moves in arrays (``starts``, ``ends``: the
    moves' q-space points, (n, 4)), to the last bit the path of the move-by-move route; None when
    a move is an arc, no move has a length, or a join needs :func:`_blend_join` (a degenerate arc)."""
    if any(m.arc is not None for m in moves):
        return None
    delta = ends - starts
    length = np.linalg.norm(delta, axis=1)
    prims = (length > 0).nonzero()[0]  # the moves with a segment (_move_seg gives None for the others)
    if not len(prims):
        return None
    ln, c = length[prims], starts.take(prims, axis=0)  # (take: rows several times faster than indexing)
    v = delta.take(prims, axis=0) / ln[:, None]
    table = _line_join_table(v[:-1], v[1:], ln[:-1], ln[1:], c[:-1] + v[:-1] * ln[:-1, None], tolerance,
                             every_dev=False)
    verdict = np.append(table["verdict"], STRAIGHT)  # per prim: the join after it
    if (verdict == SCALAR).any():
        return None
    blended = verdict == BLEND
    d, r, sweep, centre, normal = (np.concatenate([table[k], np.zeros((1, *table[k].shape[1:]))])
                                   for k in ("d", "r", "sweep", "centre", "n"))
    d = np.where(blended, d, 0.0)  # set-back at the prim's end
    trim_start = np.concatenate([[0.0], d[:-1]])
    trimmed = (trim_start != 0.0) | (d != 0.0)
    body_length = np.where(trimmed, (ln - d) - trim_start, ln)
    body = body_length > 0
    arc_length = np.zeros(len(prims))
    arc_length[blended] = r[blended] * sweep[blended]
    # Elements in order: each prim's body (if longer than 0), then its blend arc; s after each
    # slot by one sequential sum, as the move-by-move route accumulates it.
    present = np.column_stack([body, blended])
    s_slot = np.concatenate([[0.0], np.column_stack([body_length, arc_length])[present].cumsum()])
    s_slot = s_slot[present.ravel().cumsum()].reshape(-1, 2)
    after_body = s_slot[:, 0]
    prim_end = np.where(blended, after_body + 0.5 * arc_length, after_body)
    last = prims.searchsorted(np.arange(len(moves)), "right") - 1  # the last prim up to each move
    end = np.where(last >= 0, prim_end[np.maximum(last, 0)], 0.0)  # a move without a segment: where the last ended
    intervals = np.column_stack([np.concatenate([[0.0], end[:-1]]), end])
    kind = np.zeros((len(prims), 2), np.int8)
    kind[:, 1] = ARC
    zeros4 = np.zeros((len(prims), 4))
    omega = np.zeros(len(prims))
    omega[blended] = 1.0 / r[blended]
    cols = {
        "kind": kind,
        "length": np.column_stack([body_length, arc_length]),
        "c": np.stack([np.where(trimmed[:, None], c + v * trim_start[:, None], c), centre], axis=1),
        "e1": np.stack([zeros4, -normal], axis=1),
        "e2": np.stack([zeros4, v], axis=1),
        "v": np.stack([v, zeros4], axis=1),
        "r": np.column_stack([np.zeros(len(prims)), r]),
        "rr": np.zeros((len(prims), 2)),
        "phi0": np.zeros((len(prims), 2)),
        "omega": np.column_stack([np.zeros(len(prims)), omega]),
    }
    columns = {k: val[present] for k, val in cols.items()}
    cusps = after_body[verdict == CUSP]
    if "max_dev" in table:
        measure = table["max_dev"]
        max_dev, bound = (lambda: max(0.0, measure())), max(0.0, table["max_bound"])
    else:
        max_dev, bound = 0.0, 0.0
    return BlendedPath(SegmentTable(**columns), moves, intervals, max_dev, cusps, tolerance, file,
                       starts[0].copy(), deviation_bound_m=bound)


# The compiled line-chain blending (blend_kernel.c): the offsets (multiples of the number of moves
# n) of its outputs in one float64 buffer, in the kernel's order; then the origin (4 values) and
# the largest deviation bound.
_OUT = dict(intervals=0, length=2, v=3, c=7, d=11, r=12, sweep=13, dev=14, centre=15, normal=19,
            seg_length=23, seg_c=25, seg_e1=33, seg_e2=41, seg_v=49, seg_r=57, seg_rr=59, seg_phi0=61,
            seg_omega=63, cusps=65, origin=67)
_KERNEL_SOURCE = Path(__file__).with_name("blend_kernel.c")
_KERNEL_STATE: list = []  # [library or None] once decided


def _declare(lib: ctypes.CDLL) -> None:
    from ..numeric import array_pointer

    lib.line_chain.restype = ctypes.c_int
    lib.line_chain.argtypes = [ctypes.c_long, array_pointer(np.float64), *[ctypes.c_double] * 6,
                               array_pointer(np.float64), array_pointer(np.int8), array_pointer(np.int64)]
    lib.trig.restype = None
    lib.trig.argtypes = [ctypes.c_long, *[array_pointer(np.float64)] * 3]


def blend_kernel() -> ctypes.CDLL | None:
    """The compiled line-chain blending, or None: no C compiler, ``SPEEDOPT_BLEND_KERNEL=0``, or
    its results are not the numpy reference's on this machine (:func:`compiled_blending_exact`).
    Decided once per process (the check itself runs once per machine)."""
    if not _KERNEL_STATE:
        from ..numeric import NUMPY_LOOPS, CKernel, checked_once

        kernel = CKernel(_KERNEL_SOURCE, "blend_kernel", "SPEEDOPT_BLEND_KERNEL", _declare,
                         "numpy blends the corners", prelude=(NUMPY_LOOPS,))
        lib = kernel.load()
        exact = lib is not None and checked_once("blend_kernel", lambda: compiled_blending_exact(lib), kernel.code())
        _KERNEL_STATE.append(lib if exact else None)
    return _KERNEL_STATE[0]


def compiled_blending_exact(lib: ctypes.CDLL) -> bool:
    """Whether the kernel's blends are :func:`_line_chain`'s bit for bit here.  Its arithmetic is
    numpy's operation by operation, and its tan, atan2 and sin are numpy's own loops where they
    could be read off the ufuncs (else libm's, which numpy's SIMD versions, e.g. on AVX-512
    machines, may not match): checked on 3,000 values of each over the ranges a join uses, and on
    random chains with straight, sharp, reversing and empty moves (a few ms, once per machine:
    :func:`speedopt.numeric.checked_once`)."""
    rng = np.random.default_rng(0)
    x = np.concatenate([rng.uniform(0.0, math.pi / 4, 1000), rng.uniform(0.0, 2 * math.pi, 1000),
                        10.0 ** rng.uniform(-9, 0, 1000)])
    y = rng.normal(size=len(x)) * 10.0 ** rng.uniform(-6, 0, len(x))
    out = np.empty((3, len(x)))
    lib.trig(len(x), x, y, out)
    if not (np.array_equal(out[0], np.tan(x)) and np.array_equal(out[1], np.arctan2(y, x))
            and np.array_equal(out[2], np.sin(x))):
        return False
    for n in (1, 2, 3, 9, 60, 150):
        steps = rng.normal(size=(n, 4)) * 10.0 ** rng.uniform(-6, -2, size=(n, 1))
        steps[rng.random(n) < 0.1] = 0.0  # moves without a length
        turn, straight = rng.random(n - 1) < 0.2, rng.random(n - 1) < 0.2
        steps[1:][turn] = -steps[:-1][turn] * rng.uniform(0.5, 2.0, size=(int(turn.sum()), 1))  # reversals
        steps[1:][straight] = steps[:-1][straight] * (1 + 1e-9)  # (nearly) straight on
        steps[:, 3] *= 0.1 / ROTATION_RADIUS  # theta, rad
        points = np.concatenate([np.zeros((1, 4)), steps.cumsum(axis=0)])
        moves = [_ProbeMove() for _ in range(n)]
        want = _line_chain(moves, points[:-1] * _Q_SCALE, points[1:] * _Q_SCALE, DEFAULT_TOLERANCE, None)
        got = _line_chain_compiled(lib, moves, np.concatenate([points[:-1], points[1:]], axis=1),
                                   DEFAULT_TOLERANCE, None)
        if not _same_path(want, got):
            return False
    return True


class _ProbeMove:
    """A straight move of the probe chains (what :func:`_line_chain` reads of a Move)."""

    arc = None


_Q_SCALE = np.array([1.0, 1.0, 1.0, ROTATION_RADIUS])  # (x, y, z, theta) -> q-space


def _same_path(a: BlendedPath | None, b: BlendedPath | None) -> bool:
    if a is None or b is None:
        return a is None and b is None
    arrays = ("kind", "seg_length", "_c", "_e1", "_e2", "_v", "_r", "_rr", "_phi0", "_omega", "intervals", "cusps")
    return (all(np.array_equal(getattr(a, k), getattr(b, k)) for k in arrays)
            and a.deviation_bound_m == b.deviation_bound_m and a.max_deviation_m == b.max_deviation_m)


def _line_chain_compiled(lib: ctypes.CDLL, moves: Sequence[Move], points: np.ndarray, tolerance: float,
                         file: str | None) -> BlendedPath | None:
    """:func:`_line_chain` by the kernel: ``points`` (n, 8) each move's start and end (x, y, z m,
    theta rad; scaled to q-space in place).  Raises ValueError where moves do not connect."""
    n = len(moves)
    out, small, counts = np.empty(67 * n + 5), np.empty(4 * n, np.int8), np.zeros(5, np.int64)
    status = lib.line_chain(n, points, tolerance, ROTATION_RADIUS, _CONTINUITY_TOL, COLLINEAR_ANGLE, CUSP_ANGLE,
                            MIN_RADIUS, out, small, counts)
    if status == 1:
        k = int(counts[4])
        raise ValueError(f"moves at lines {moves[k].line} and {moves[k + 1].line} do not connect")
    if status != 0:
        return None
    prims, m, n_cusps, top, _ = counts.tolist()
    o = {k: v * n for k, v in _OUT.items()}

    def rows(key: str, count: int, width: int = 1) -> np.ndarray:
        part = out[o[key]:o[key] + count * width]
        return part.reshape(count, width) if width > 1 else part

    table = SegmentTable(small[n:n + m], rows("seg_length", m), rows("seg_c", m, 4), rows("seg_e1", m, 4),
                         rows("seg_e2", m, 4), rows("seg_v", m, 4), rows("seg_r", m), rows("seg_rr", m),
                         rows("seg_phi0", m), rows("seg_omega", m))
    if top >= 0:
        joins = prims - 1
        v, c, ln = rows("v", prims, 4), rows("c", prims, 4), rows("length", prims)
        verdict, dev = small[:joins], rows("dev", joins)
        geometry = (v[:-1], v[1:], None, rows("d", joins), rows("r", joins), rows("sweep", joins),
                    rows("centre", joins, 4), rows("normal", joins, 4))

        def measure() -> float:
            corner = c[:-1] + v[:-1] * ln[:-1, None]
            return max(0.0, _largest_deviation(verdict, dev, top, (*geometry[:2], corner, *geometry[3:])))

        max_dev, bound = measure, max(0.0, float(out[o["origin"] + 4]) * (1.0 + 1e-9) + 1e-12)
    else:
        max_dev, bound = 0.0, 0.0
    return BlendedPath(table, moves, rows("intervals", n, 2), max_dev, rows("cusps", n_cusps), tolerance, file,
                       out[o["origin"]:o["origin"] + 4], deviation_bound_m=bound)


def blend_corners(moves: Sequence[Move], tolerance: float = DEFAULT_TOLERANCE, *,
                  file: str | None = None) -> BlendedPath:
    """Blend the corners of a continuous chain of moves into a C1 path (tolerance in m).

    Each corner is replaced by a circular arc (a biarc where an arc is involved) that stays within
    ``tolerance`` of the corner and sets back at most half of each adjacent segment.  ``file``
    names the G-code for :meth:`BlendedPath.source`.
    """
    if moves and not any(m.arc is not None for m in moves) and (lib := blend_kernel()) is not None:
        points = np.array([(*m.start, m.theta_start, *m.end, m.theta_end) for m in moves], dtype=float)
        path = _line_chain_compiled(lib, moves, points.reshape(-1, 8), tolerance, file)
        return path if path is not None else _blend_moves(moves, tolerance, file)
    start = np.array([(*m.start, m.theta_start) for m in moves], dtype=float).reshape(-1, 4)
    end = np.array([(*m.end, m.theta_end) for m in moves], dtype=float).reshape(-1, 4)
    gap = (np.abs(end[:-1] - start[1:]) > _CONTINUITY_TOL).any(axis=1).nonzero()[0]
    if len(gap):
        prev, cur = moves[gap[0]], moves[gap[0] + 1]
        raise ValueError(f"moves at lines {prev.line} and {cur.line} do not connect")
    if len(moves):
        start[:, 3] *= ROTATION_RADIUS  # q-space, as _q
        end[:, 3] *= ROTATION_RADIUS
        path = _line_chain(moves, start, end, tolerance, file)
        if path is not None:
            return path
    return _blend_moves(moves, tolerance, file)


def _blend_moves(moves: Sequence[Move], tolerance: float, file: str | None) -> BlendedPath:
    """:func:`blend_corners` move by move (arcs, and joins :func:`_line_chain` leaves to :func:`_blend_join`)."""
    segs = [_move_seg(m) for m in moves]
    prims = [k for k, sg in enumerate(segs) if sg is not None]
    blends: dict[int, tuple[float, list[_Seg]]] = {}  # keyed by the move before the join
    cusp_after: set[int] = set()
    # arcs tighter than MIN_RADIUS became their chords: each is within its diameter of the chord
    max_dev = max((2 * math.hypot(m.start[0] - m.arc[0][0], m.start[1] - m.arc[0][1])
                   for m, sg in zip(moves, segs, strict=True) if m.arc is not None and (sg is None or sg.kind == LINE)),
                  default=0.0)
    pairs = list(zip(prims, prims[1:], strict=False))
    line_joins = _line_joins([(segs[ka], segs[kb]) for ka, kb in pairs], tolerance)
    for (ka, kb), quick in zip(pairs, line_joins, strict=True):
        result = quick if quick is not _SCALAR else _blend_join(segs[ka], segs[kb], tolerance)
        if result == "cusp":
            cusp_after.add(ka)
        elif result is not None:
            d, bsegs, dev = result
            blends[ka] = (d, bsegs)
            max_dev = max(max_dev, dev)

    out: list[_Seg] = []
    intervals = np.zeros((len(moves), 2))
    cusps: list[float] = []
    s = 0.0
    cur = 0.0
    trim_start = 0.0
    for k, sg in enumerate(segs):
        if sg is None:
            intervals[k] = cur, cur
            continue
        trim_end = blends[k][0] if k in blends else 0.0
        body = sg.sub(trim_start, sg.length - trim_end) if (trim_start or trim_end) else sg
        if body.length > 0:
            out.append(body)
            s += body.length
        if k in blends:
            bsegs = blends[k][1]
            total = sum(b.length for b in bsegs)
            intervals[k] = cur, s + 0.5 * total
            cur = s + 0.5 * total
            out.extend(bsegs)
            for b in bsegs:
                s += b.length
            trim_start = blends[k][0]
        else:
            intervals[k] = cur, s
            cur = s
            trim_start = 0.0
            if k in cusp_after:
                cusps.append(s)
    origin = _q(moves[0].start, moves[0].theta_start) if moves else None
    return BlendedPath(out, moves, intervals, max_dev, np.array(cusps), tolerance, file, origin)
