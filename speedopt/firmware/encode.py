"""Encode a timed path for Klipper: the geometry it follows, a peak speed and an acceleration per line.

Klipper treats F as a cap and plans trapezoids at the toolhead's acceleration, with junction speeds
from the neighbouring moves.  To make it run speedopt's profile:

* **geometry**: every circular segment of the blended path (corner blends, G2/G3 arcs) is written as
  the polygon *circumscribed* about it, one vertex per ``chord_angle`` of turn.  Each vertex is
  the intersection of two tangents, so the first and last polygon sides lie on the neighbouring
  straight lines (there is no short chord beside a turning vertex: the line body runs straight
  into the first full chord), and a blend's polygon lies between the arc and the original corner,
  within the blend's tolerance.  On such a polygon Klipper's "approximated centripetal" junction
  speed is ``v^2 = accel * r`` whatever the chord angle; the junction-deviation speed
  ``v^2 = scv^2 (sqrt2 - 1) cos(d/2) / (1 - cos(d/2))`` must not bind (a square corner velocity
  set for that in the file's prologue).  On a G2/G3 arc the polygon lies outside the arc by
  ``r (1 / cos(d/2) - 1)``: the turn per chord is reduced there to keep that within the tolerance;
* **speed**: F of a line is the peak of speedopt's profile along it;
* **acceleration**: a line's acceleration (written as ``M204 S`` when it changes) is the largest
  that every drive allows along the line's direction, at its ends (and its middle and every
  :data:`SAMPLE_STEP` on a line longer than :data:`MIDDLE_FROM`): force, power and drive
  acceleration, from the exact path coefficients of the inverse dynamics
  (``Dynamics.path_coefficients``) and the friction model, solved for directly
  (:class:`_LineLoads`), within :data:`LOAD_MARGIN` of each limit, and rounded down to a
  geometric grid so that the value changes rarely.  It holds for either sign over the speeds
  from rest to F (both ends, just off rest with full friction, and where a drive's speed terms
  peak in between), or, where the profile only speeds up (or slows down) along the line, for
  that sign over its speed range -- kept only where Klipper's own plan of the written lines does
  the same there (see :class:`ChainEncoder`).

SI inside; the entry handed to the writer (:class:`PolylineEntry`) is in G-code units.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from itertools import chain, repeat
from typing import NamedTuple

import numpy as np

from ..arrays import data_address, unique
from ..dynamics import dynamics_for
from ..gcode.reader import Move
from ..kinematics import pose_from_tip
from ..machine import Limits, Machine
from ..paths.base import ROTATION_RADIUS
from ..paths.blend import ARC, SegmentPath
from ..paths.concat import ConcatPath
from ..timing.travel import StackedLaws, linspaces
from .kernel import hold_kernel, load_kernel, release_kernel
from .klipper import (
    EXTRUDE_ONLY_ACCEL,
    MIN_MOVE_MM,
    NO_JUNCTION_LIMIT,
    SQRT2_MINUS_1,
    KlipperSettings,
    MoveTable,
    _flush_current,
    _junction_caps,
    _move_setup,
)

DEFAULT_CHORD_ANGLE_DEG = 10.0
ACCEL_GRID = 1.05  # accelerations are rounded down to powers of this ratio
MIN_ACCEL = 0.05  # m/s^2: floor of a written acceleration (Klipper needs > 0)
BISECT_STEPS = 9  # where a cap is searched for, on a log scale from MIN_ACCEL to MAX_ACCEL: 1.8 % steps
MAX_ACCEL = 500.0  # m/s^2: highest acceleration written
SPEED_GRID = 1.005  # end pieces' highest speeds are rounded down to powers of this ratio
CORNER_MARGIN = 1.5  # an end piece's acceleration is this much above what the corner rule needs
END_PIECE = 0.5e-3  # m: longest cruising end piece of a cut line (a quarter of the line at most)
MIN_CUT = 0.2e-3  # m: shorter lines are not cut (their rounded pieces would turn)
BAND = 1.3  # a long line is cut (collinearly) where the profile's speed moves by this ratio ...
BAND_PIECE = 1.0e-3  # m: ... into pieces no shorter than this, each with its own cap
JOINT_STEP = 1e-12  # m: how far inside a move its ends are evaluated
VERTEX_EPS = 1e-9  # m of s: a vertex or joint this close to a move's end is at its end
MIN_PIECE = 0.01e-3  # m: a polygon side is not cut at a move's end closer than this to its ends
MIN_CHORD = 0.05e-3  # m: shortest full chord of a blend polygon (3-decimal coordinates)
SAMPLE_STEP = 5e-3  # m: a line's caps are checked at points this far apart at most (and its ends)
MIDDLE_FROM = 1e-3  # m: shorter lines are checked at their ends only (over 1e5 random lines below 1 mm the
# middle never bound; at 5 mm it bound 0.2 % of the lines, by 4e-5 at most)
LOAD_MARGIN = 0.995  # caps hold each limit times this at the points sampled: between them (and between the
# two speeds) the loads measured up to 0.3 % higher (the windows solve within the same margin)


class PolylineEntry(NamedTuple):
    """A move written as a polyline: ``points`` are (fraction of the move's E at the point,
    x, y, z mm, A deg, F mm/min, accel mm/s^2), in order; the last is where the move's lines end.
    ``duration`` (s) is speedopt's time for the move: what the written lines are meant to take.
    (A named tuple: a release makes one per move, :func:`_entries` all of them without a Python
    call each.)"""

    points: tuple[tuple[float, float, float, float, float, float, float], ...]
    duration: float = 0.0

    @property
    def peak_feed(self) -> float:
        """The highest F written (mm/min; 0 for no lines)."""
        return max((p[5] for p in self.points), default=0.0)


def _entries(lines: list[int], points: list[tuple], bounds: list[int], durations: list[float]) -> dict:
    """``{lines[i]: PolylineEntry(tuple(points[bounds[i]:bounds[i + 1]]), durations[i])}`` built by
    C-level iteration (tuple.__new__ on the named tuple's class: the same object its constructor
    makes, some 0.5 us a move cheaper)."""
    slices = map(tuple, map(points.__getitem__, map(slice, bounds, bounds[1:])))
    return dict(zip(lines, map(tuple.__new__, repeat(PolylineEntry), zip(slices, durations))))


def _segment_tables(path) -> list[tuple[SegmentPath, float]]:
    if isinstance(path, ConcatPath):
        return [(p, float(o)) for p, o in zip(path.parts, path.offsets[:-1], strict=True)]
    return [(path, 0.0)]


def chord_counts(turn: np.ndarray, radius: np.ndarray, chord_angle: np.ndarray, min_chord: float) -> np.ndarray:
    """Vertices of the circumscribed polygon of arcs turning ``turn`` (rad) at ``radius`` (m).

    Each vertex turns at most ``chord_angle``, unless the full chords (``2 r tan(d/2)``) would be
    shorter than ``min_chord``: 3-decimal coordinates would turn such a chord's direction.  A
    turn of more than one chord angle keeps at least two vertices, so that Klipper's
    "approximated centripetal" rule on the short sides gives the blend's own speed ``v^2 = a r``
    (one vertex is the slicer's sharp corner, taken at the square corner velocity)."""
    turn, radius = np.asarray(turn, float), np.asarray(radius, float)
    # (no division by zero: 2 r is positive where r is, and 2 elsewhere)
    widest = np.where(radius > 0, 2.0 * np.arctan(min_chord / (2.0 * np.where(radius > 0, radius, 1.0))), math.pi)
    n = np.maximum(1, np.ceil(turn / np.maximum(chord_angle, widest) - 1e-9)).astype(int)
    return np.where(turn > chord_angle, np.maximum(n, 2), n)


def polygon_vertices(path, chord_angle: float, tolerance: float, original_arcs: bool = True,
                     min_chord: float = 0.0, kernel: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vertices of the circumscribed polygons of every circular segment of ``path`` (a blended
    path or a concatenation of them): s in the path's own coordinate (the middle of the arc
    piece each vertex stands for), (n, 4) tip x, y, z m and theta rad, and the turn (rad) at each.
    By the compiled loops where there are some and ``kernel`` (the same floats: numpy's arccos,
    arctan, cos and sin between them), else in numpy."""
    lib = load_kernel() if kernel else None
    out = None if lib is None else _polygon_compiled(lib, path, chord_angle, tolerance, original_arcs, min_chord)
    if out is not None:
        s, p, d = out
        if len(s) < 2 or (s[1:] >= s[:-1]).all():  # (as below)
            return s, p, d
        order = np.argsort(s, kind="stable")
        return s[order], p.take(order, axis=0), d[order]
    out_s, out_p, out_d = [], [], []
    stacked = path.segment_table if isinstance(path, ConcatPath) else None
    # every part's segments in one table: one pass (the same values, in the same order)
    tables = [(stacked[0], path.offsets[stacked[1]])] if stacked is not None else _segment_tables(path)
    for sp, off in tables:
        i = ((sp.kind == ARC) & (sp.seg_length > 0) & (np.abs(sp._omega) > 0)).nonzero()[0]
        if not len(i):
            continue
        if isinstance(off, np.ndarray):
            off = off[i]
        length, w, r = sp.seg_length[i], sp._omega[i], sp._r[i]
        turn = np.abs(w) * length
        d_max = np.full(len(i), chord_angle)
        if original_arcs:  # a G2/G3 arc: the polygon outside it stays within half the tolerance
            wide = (r > 0) & (r * (1 / math.cos(chord_angle / 2) - 1) > 0.5 * tolerance)
            d_max = np.where(wide, 2 * np.arccos(1 / (1 + 0.5 * tolerance / np.where(r > 0, r, 1.0))), d_max)
        n = chord_counts(turn, r, d_max, min_chord)
        d = turn / n
        arc = np.arange(len(i)).repeat(n)
        k = np.arange(len(arc)) - (n.cumsum() - n).repeat(n)
        sl = (k + 0.5) * (length / n)[arc]
        j = i[arc]
        phi = sp._phi0[j] + w[arc] * sl
        rad = (sp._r[j] + sp._rr[j] * sl) / np.cos(d[arc] / 2)
        q = sp._c[j] + rad[:, None] * (np.cos(phi)[:, None] * sp._e1[j] + np.sin(phi)[:, None] * sp._e2[j]) \
            + sp._v[j] * sl[:, None]
        q[:, 3] /= ROTATION_RADIUS
        out_s.append((off[arc] if isinstance(off, np.ndarray) else off) + sp.s0[j] + sl)
        out_p.append(q)
        out_d.append(d[arc])
    if not out_s:
        return np.zeros(0), np.zeros((0, 4)), np.zeros(0)
    if len(out_s) == 1:  # (one table, as a rule: its arrays themselves)
        s, p, d = out_s[0], out_p[0], out_d[0]
    else:
        s, p, d = np.concatenate(out_s), np.vstack(out_p), np.concatenate(out_d)
    if len(s) < 2 or (s[1:] >= s[:-1]).all():  # already in order (as a rule; NaN never is): the stable sort's order
        return s, p, d
    order = np.argsort(s, kind="stable")
    return s[order], p.take(order, axis=0), d[order]


def _polygon_compiled(lib, path, chord_angle: float, tolerance: float, original_arcs: bool,
                      min_chord: float) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """:func:`polygon_vertices`' vertices in the order of the segment table, by the compiled loops
    (None: a path without one table, or counts numpy would not make)."""
    if isinstance(path, ConcatPath):
        stacked = path.segment_table
        if stacked is None:
            return None
        sp, row_part = stacked
        offsets, per_row = np.ascontiguousarray(path.offsets, dtype=float), 1
        row_part = np.ascontiguousarray(row_part, dtype=np.intp)
    elif isinstance(path, SegmentPath):
        sp, row_part, offsets, per_row = path, np.zeros(1, np.intp), np.zeros(1), 0
    else:
        return None
    if sp.kind.dtype != np.int8:
        return None
    f64 = lambda x: np.ascontiguousarray(x, dtype=float)  # noqa: E731
    rows, half_tol = len(sp.kind), 0.5 * tolerance
    r = f64(sp._r)
    # numpy's arccos and arctan of their arguments on every row (the arcs' are read: numpy's
    # values, element by element, as on the arcs alone)
    r_or_one = np.where(r > 0, r, 1.0)
    with np.errstate(over="ignore"):  # (a row that is no arc may have a tiny radius: nothing to warn of)
        acos = np.arccos(1 / (1 + half_tol / r_or_one)) if original_arcs else r_or_one  # (read for G2/G3 arcs only)
        atan = np.arctan(min_chord / (2.0 * r_or_one))
    capacity = 2 * rows + 16
    while True:
        floats, row = np.empty(6 * capacity), np.empty(capacity, np.intp)
        count = lib.polygon_points(rows, np.ascontiguousarray(sp.kind), ARC, f64(sp.seg_length), f64(sp._omega), r,
                                   acos, atan, int(original_arcs), chord_angle, 1 / math.cos(chord_angle / 2) - 1,
                                   half_tol, f64(sp._phi0), f64(sp.s0), offsets, row_part, per_row, capacity,
                                   floats[:capacity], floats[capacity:2 * capacity], floats[2 * capacity:4 * capacity],
                                   floats[4 * capacity:5 * capacity], row)
        if count >= 0:
            break
        if count == -1:
            return None
        capacity = -2 - count
    s, sl, d = floats[:count], floats[capacity:capacity + count], floats[4 * capacity:4 * capacity + count]
    angles = floats[2 * capacity:2 * capacity + 2 * count]  # phi, then half the turns
    cos = np.cos(angles)  # (numpy's values, element by element, of a contiguous array)
    q = np.empty((count, 4))
    lib.polygon_place(count, row, sl, cos[:count], np.sin(angles[:count]), cos[count:], r, f64(sp._rr), f64(sp._c),
                      f64(sp._e1), f64(sp._e2), f64(sp._v), ROTATION_RADIUS, q)
    return s, q, d


_PART_TABLES: list[tuple] = []  # the last path's (path, its _segment_tables, their offsets and lengths)


def _part_tables(path) -> tuple[list[tuple[SegmentPath, float]], np.ndarray, np.ndarray]:
    """``_segment_tables(path)``, the parts' offsets and lengths: kept for the last path asked
    about (a window's releases ask about the same path again and again)."""
    if _PART_TABLES and _PART_TABLES[0][0] is path:
        return _PART_TABLES[0][1:]
    tables = _segment_tables(path)
    entry = (path, tables, np.array([o for _, o in tables]), np.array([sp.length for sp, _ in tables]))
    _PART_TABLES[:] = [entry]
    return entry[1:]


_ARC_TABLES: list[tuple] = []  # the last path's segment table as the compiled inside_arcs takes it (or None)


def _arc_table(path) -> tuple | None:
    """The segments of ``path`` (a blended path, or a concatenation of them with a stacked table)
    as the compiled :func:`inside_arcs` takes them: part offsets and lengths, each row's kind,
    s0, length and part, each part's first row and row count (None: another kind of path)."""
    if _ARC_TABLES and _ARC_TABLES[0][0] is path:
        return _ARC_TABLES[0][1]
    table = None
    if isinstance(path, ConcatPath):
        stacked = path.segment_table
        if stacked is not None:
            sp, row_part = stacked
            parts = len(path.parts)
            first = np.ascontiguousarray(row_part.searchsorted(np.arange(parts + 1)), dtype=np.intp)
            table = (parts, np.ascontiguousarray(path.offsets[:-1], dtype=float),
                     np.array([p.length for p in path.parts], dtype=float), sp,
                     np.ascontiguousarray(row_part, dtype=np.intp), first[:-1], first[1:] - first[:-1])
    elif isinstance(path, SegmentPath):
        rows = len(path.s0)
        table = (1, np.zeros(1), np.array([path.length], dtype=float), path, np.zeros(rows, np.intp),
                 np.zeros(1, np.intp), np.full(1, rows, np.intp))
    if table is not None:
        sp = table[3]
        if not (table[6] > 0).all() or sp.kind.dtype != np.int8:
            table = None
        else:
            table = (*table[:3], *(np.ascontiguousarray(x, dtype=d) for x, d in (
                (sp.kind, np.int8), (sp.s0, float), (sp.seg_length, float))), *table[4:])
    _ARC_TABLES[:] = [(path, table)]
    return table


def inside_arcs(path, s: np.ndarray, eps: float = 1e-12, kernel: bool = True) -> np.ndarray:
    """For each ``s``: True if it lies inside a circular segment of ``path`` or at a join between
    two of them (a point at a joint of a concatenation belongs to the part before it).  By the
    compiled loop where there is one and ``kernel`` (the same verdicts), else in numpy."""
    s = np.asarray(s, float)
    lib = load_kernel() if kernel and len(s) else None
    table = _arc_table(path) if lib is not None else None
    if table is not None:
        parts, offsets, lengths, kind, s0, seg_length, row_part, first, count = table
        out = np.empty(len(s), np.uint8)
        lib.inside_arcs(len(s), np.ascontiguousarray(s), eps, parts, offsets, lengths, kind, s0, seg_length,
                        row_part, first, count, ARC, out)
        return out.view(bool)
    out = np.zeros(len(s), bool)
    tables, offsets, lengths = _part_tables(path)
    part = np.minimum(np.maximum(offsets.searchsorted(s - eps, "left") - 1, 0), len(tables) - 1)
    stacked = path.segment_table if isinstance(path, ConcatPath) else None
    if stacked is not None and len(s):  # every part at once on the stacked table (the same verdicts)
        (table, row_part), local = stacked, s - offsets[part]
        i = path.segment_rows(part, local)
        before = np.maximum(i - 1, 0)
        is_arc = table.kind[i] == ARC
        inside = is_arc & (table.s0[i] + eps < local) & (local < table.s0[i] + table.seg_length[i] - eps)
        at_join = (np.abs(local - table.s0[i]) <= eps) & (i > 0) & (row_part[before] == part) & is_arc \
            & (table.kind[before] == ARC)  # (row i - 1 of the same part: i is not the part's first)
        return (inside | at_join) & (local >= -eps) & (local <= lengths[part] + eps)
    for k in unique(part):
        sp, off = tables[k]
        sel = (part == k).nonzero()[0]
        local = s[sel] - off
        i = np.clip(sp.s0.searchsorted(local, side="right") - 1, 0, len(sp.s0) - 1)
        is_arc = sp.kind[i] == ARC
        inside = is_arc & (sp.s0[i] + eps < local) & (local < sp.s0[i] + sp.seg_length[i] - eps)
        at_join = (np.abs(local - sp.s0[i]) <= eps) & (i > 0) & is_arc & (sp.kind[np.maximum(i - 1, 0)] == ARC)
        out[sel] = (inside | at_join) & (local >= -eps) & (local <= sp.length + eps)
    return out


TABLE = 11  # values per point and drive in _LineLoads.table
_TABLE_EXACT: list[bool] = []  # (compiled_table_exact's verdict, once made)


def _check_values(seed: int, shape: tuple[int, ...]) -> np.ndarray:
    """Deterministic values in [-1, 1) (a multiplicative hash of each index; numpy.random costs
    some 20 ms of import per process for the same purpose)."""
    count = math.prod(shape)
    h = (np.arange(count, dtype=np.uint64) + np.uint64(seed * count + 1)) * np.uint64(0x9E3779B97F4A7C15)
    h ^= h >> np.uint64(29)
    h *= np.uint64(0xBF58476D1CE4E5B9)
    h ^= h >> np.uint64(32)
    return ((h >> np.uint64(11)).astype(float) * 2.0**-52 - 1.0).reshape(shape)


def compiled_table_exact() -> bool:
    """Whether the compiled table's dot products are einsum's on this machine, bit for bit (einsum's
    order of summation is numpy's own choice, which can depend on the build and the processor):
    checked once per process on hashed vectors of several magnitudes, with zeros of both signs."""
    if not _TABLE_EXACT:
        m = 61
        cols = [_check_values(q, (m, 4)) for q in range(5)]
        for q in range(5, 8):
            pick = _check_values(q + 10, (m, 12))
            x = _check_values(q, (m, 12)) * np.where(pick < -1 / 3, 1e-9, np.where(pick < 1 / 3, 1.0, 1e7))
            x[np.abs(pick - 0.5) < 0.1] = 0.0
            x[np.abs(pick + 0.9) < 0.1] = -0.0
            cols.append(x)
        compiled = _LineLoads._table(*cols, exact_checked=True)
        _TABLE_EXACT.append(compiled.tobytes() == _LineLoads._table(*cols, kernel=False).tobytes())
    return _TABLE_EXACT[0]


_MARGINS: list[tuple[Limits, Limits]] = []  # the last limits asked about, with LOAD_MARGIN applied


def _with_margin(limits: Limits) -> Limits:
    """``limits`` with the force, power and acceleration limits times :data:`LOAD_MARGIN` (kept
    for the last limits object: every cut of a run asks with the same one)."""
    if _MARGINS and _MARGINS[0][0] is limits:
        return _MARGINS[0][1]
    out = limits.replace(**{name: None if value is None else LOAD_MARGIN * value for name, value in
                            (("force", limits.force), ("power", limits.power), ("acceleration", limits.acceleration))})
    _MARGINS[:] = [(limits, out)]
    return out


def _limit_values(lim: Limits, fr) -> tuple[float, ...]:
    """The limits ``lim`` and friction ``fr`` as the compiled cap loops take them (-1: no limit)."""
    return (-1.0 if lim.force is None else lim.force, -1.0 if lim.power is None else lim.power,
            -1.0 if lim.acceleration is None else lim.acceleration, fr.coulomb, fr.normal_coefficient,
            fr.viscous, fr.sign_velocity_scale, MIN_ACCEL, MAX_ACCEL)


_INNER_POINTS = [0.5]  # points per line inside the lines the last _LineLoads had (times 1.25), for its capacity


class _LineLoads:
    """The drive loads along straight lines as functions of the acceleration along them.

    The path coefficients are evaluated once for each point of each line p0 -> p1 (its ends, and
    on a line longer than :data:`MIDDLE_FROM` points at most :data:`SAMPLE_STEP` apart, its middle
    among them, ``extra`` naming their lines); :meth:`at` gives the speeds and signs to check.  Along a
    straight line at path speed sd and acceleration x, drive i's force is
    ``f = a x + beta + m |N1 x + N0|`` (``beta``: the speed terms, Coulomb and viscous friction;
    ``m = mu tanh(qd / scale)``; N the rail's normal reaction, affine in x) and its acceleration
    ``k x + k2 sd^2``: :meth:`ok` tests accelerations, :meth:`largest` solves for
    the largest directly (``f = +-L`` is a quadratic in x once the norm is squared away)."""

    def __init__(self, machine: Machine, limits: Limits, p0: np.ndarray, p1: np.ndarray):
        n = len(p0)
        self._line_extra = None  # (made by lines())
        self._block = None  # (made by _source_block)
        points = self._points(p0, p1)
        if points is not None:
            tip, dtip = points
        else:
            tip, dtip = self._points_numpy(p0, p1)
        pose, pose_d, pose_dd = pose_from_tip(machine, [tip, dtip, np.zeros_like(tip)])
        dyn = dynamics_for(machine)
        a, b, c, na, nb, nc, k, k2 = dyn.evaluate("path_coefficients", pose, pose_d, pose_dd)
        # |N|^2 = |N1 x + N0|^2 with N0 = nb sd^2 + nc, from the dot products of each drive's three
        # normal vectors (4 values per point instead of 12 for every speed and acceleration tried).
        self.table = self._table(a, b, c, k, k2, na, nb, nc)
        self.n, self.m = n, 2 * n + len(self.extra)
        self.friction = machine.friction
        self.limits = _with_margin(limits)
        self._no_speeds()

    def _points(self, p0: np.ndarray, p1: np.ndarray, kernel: bool = True) -> tuple | None:
        """:meth:`_points_numpy` by the compiled loop where there is one and ``kernel`` (the same
        floats), else None."""
        lib = load_kernel() if kernel else None
        n = len(p0)
        if lib is None or not n:
            return None
        p0, p1 = np.ascontiguousarray(p0, dtype=float), np.ascontiguousarray(p1, dtype=float)
        # (room for as many points inside each line as the last lines had, and some: a second call
        # only where these need more)
        capacity = 2 * n + int(n * _INNER_POINTS[0]) + 8
        while True:
            length, tip, dtip, extra = np.empty(n), np.empty((capacity, 4)), np.empty((capacity, 4)), \
                np.empty(max(capacity - 2 * n, 1), np.intp)
            m = lib.line_points(n, p0, p1, 2.0 * SAMPLE_STEP, MIDDLE_FROM, capacity, length, tip, dtip, extra)
            if m >= 0:
                break
            capacity = -m
        _INNER_POINTS[0] = min(max(0.5, 1.25 * (m - 2 * n) / n), 64.0)
        self.length, self.extra = length, extra[:m - 2 * n]
        return tip[:m], dtip[:m]

    def _points_numpy(self, p0: np.ndarray, p1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The points the loads are evaluated at: tips and unit directions (sets ``length`` and ``extra``)."""
        d = p1 - p0
        self.length = ln = np.linalg.norm(d[:, :3], axis=1)
        dp = np.divide(d, ln[:, None], out=np.zeros_like(d), where=ln[:, None] > 0)
        # A longer line is sampled inside too (the loads change with the position): its middle and
        # every SAMPLE_STEP at most, these points coming after the ends.
        half = np.maximum(np.ceil(ln / (2.0 * SAMPLE_STEP)), 1).astype(int)  # 2 half + 1 points along the line
        more = (ln >= MIDDLE_FROM).nonzero()[0]
        per = 2 * half[more] - 1
        self.extra = extra = more.repeat(per)
        step = np.arange(len(extra)) - (per.cumsum() - per).repeat(per) + 1  # 1 .. 2 half - 1
        u = step / (2.0 * half[extra])
        # (rows gathered by take: several times faster than indexing for (n, 4) arrays)
        tip = np.vstack([p0, p1, p0.take(extra, axis=0) + u[:, None] * d.take(extra, axis=0)])
        dtip = np.vstack([dp, dp, dp.take(extra, axis=0)])
        return tip, dtip

    @staticmethod
    def _table(a, b, c, k, k2, na, nb, nc, kernel: bool = True, exact_checked: bool = False) -> np.ndarray:
        """(m, TABLE, 4): the path coefficients a, b, c, k, k2 ((m, 4) each) and the dot products
        of the normal vectors na, nb, nc ((m, 12) each): by the compiled loop where there is one,
        ``kernel`` and it sums as einsum does on this machine (:func:`compiled_table_exact`), else
        by einsum."""
        lib = load_kernel() if kernel else None
        if lib is not None and not exact_checked and not compiled_table_exact():
            lib = None
        cols = [np.ascontiguousarray(x, dtype=float) for x in (a, b, c, k, k2, na, nb, nc)]
        m = len(cols[0])
        if lib is not None and m and all(x.shape == (m, 4) for x in cols[:5]) \
                and all(x.shape == (m, 12) for x in cols[5:]):
            table = np.empty((m, TABLE, 4))
            lib.line_table(m, *cols, table)
            return table
        na, nb, nc = (v.reshape(-1, 4, 3) for v in (na, nb, nc))
        dots = [np.einsum("ijk,ijk->ij", u, w) for u, w in ((na, na), (na, nb), (na, nc), (nb, nb), (nb, nc), (nc, nc))]
        return np.ascontiguousarray(np.stack([a, b, c, k, k2, *dots], axis=1))

    def _copy(self) -> _LineLoads:
        """A shallow copy (copy.copy goes through __reduce_ex__, some 25 us)."""
        out = object.__new__(_LineLoads)
        out.__dict__.update(self.__dict__)
        return out

    def _no_speeds(self) -> None:
        """Rest, either sign, no speed terms yet: what :meth:`at` replaces."""
        self.sign, self.low, self.high = np.zeros((3, self.m))  # (one allocation for the three)
        self._by_speed = None

    def at(self, v: np.ndarray, v_low: np.ndarray | None = None, sign: np.ndarray | None = None) -> _LineLoads:
        """These lines run at speeds from ``v_low`` (None: rest) to ``v`` (m/s, one per line) with
        an acceleration of the ``sign`` (+1, -1, 0: both; None: both) on each: a copy that checks
        those (the terms that do not depend on the acceleration are made where numpy needs them)."""
        out = self._copy()
        extra = self.extra
        points = lambda x: np.concatenate([x, x, x[extra]])  # noqa: E731  (a value per line, per point)
        out.sign = np.zeros(self.m) if sign is None else points(sign).astype(float)
        out.low = np.zeros(self.m) if v_low is None else points(np.asarray(v_low, dtype=float))
        out.high = points(np.asarray(v, dtype=float))
        out._by_speed = None
        return out

    @property
    def by_speed(self) -> list[tuple]:
        """The terms that do not depend on the acceleration, per speed checked (made on first use)."""
        if self._by_speed is None:
            self._by_speed = self._speed_terms()
        return self._by_speed

    def _columns(self) -> list[np.ndarray]:
        """(m, 4) each: a, b, c, k, k2, then the normal vectors' dot products aa, ab, ac, bb, bc, cc."""
        return [self.table[:, q] for q in range(TABLE)]

    def _speed_terms(self) -> list[tuple]:
        a, b, c, k, k2, _, ab, ac, bb, bc, cc = self._columns()
        fr = self.friction
        # Once per speed: the lowest (rest or v_low), the highest, and per drive where its speed
        # terms b sd^2 + viscous qd peak in between (an extremum of f inside the range: at a drive
        # with b < 0 the force can be 1 % above both ends).  Starting from rest, friction rises
        # from 0 to its full value in the direction of motion within a few mm/s: both states are
        # checked there.
        low, high = self.low, self.high
        with np.errstate(divide="ignore", invalid="ignore"):
            turn = np.where(b != 0, -fr.viscous * k / (2.0 * b), 0.0)
        inner = np.clip(turn, low[:, None], high[:, None])
        speeds = [(low[:, None], False), (high[:, None], False), (inner, False)]
        if (low == 0).any():
            speeds.append((low[:, None], True))
        terms = []
        for sd, moving_off in speeds:
            qd = k * sd
            sign_qd = np.tanh(qd / fr.sign_velocity_scale)
            if moving_off:
                sign_qd = np.where(sd > 0, sign_qd, np.sign(k))
            sd2 = sd**2
            beta = b * sd2 + c + fr.coulomb * sign_qd + fr.viscous * qd
            q1 = ab * sd2 + ac  # N1 . N0
            q0 = (bb * sd2 + 2.0 * bc) * sd2 + cc  # |N0|^2
            terms.append((qd, beta, fr.normal_coefficient * sign_qd, q1, q0, k2 * sd2, self._bound(qd)))
        return terms

    def _extra_runs(self) -> tuple[np.ndarray, np.ndarray]:
        """Each line's first extra point and count (extra is sorted by line), made on first use."""
        if self._line_extra is None:
            first = self.extra.searchsorted(np.arange(self.n + 1))
            self._line_extra = first[:-1], np.diff(first)
        return self._line_extra

    def lines(self, idx: np.ndarray) -> _LineLoads:
        """The loads of the lines ``idx`` only (in that order, repeats allowed), without their speeds."""
        n = self.n
        first, per = self._extra_runs()
        count = per[idx]
        start = (first[idx] - count.cumsum() + count).repeat(count)
        extra_points = 2 * n + start + np.arange(count.sum())
        points = np.concatenate([idx, n + idx, extra_points]).astype(int)
        out = self._copy()
        out.n, out.m, out.length = len(idx), len(points), self.length[idx]
        out.extra = np.arange(len(idx)).repeat(count)
        out.table = self.table.take(points, axis=0)
        out._line_extra = None
        out._no_speeds()
        return out

    @staticmethod
    def joined(parts: list[_LineLoads], machine: Machine, limits: Limits) -> _LineLoads:
        """The lines of ``parts`` in that order, as one (without their speeds)."""
        if not parts:
            return _LineLoads(machine, limits, np.zeros((0, 4)), np.zeros((0, 4)))
        if len(parts) == 1:
            return parts[0]
        sizes = [p.n for p in parts]
        start = np.cumsum([0, *sizes])

        def order(values: list[np.ndarray]) -> np.ndarray:  # ends p0 of every part, then ends p1, then the rest
            pairs = list(zip(values, parts, strict=True))
            return np.concatenate([v[:p.n] for v, p in pairs] + [v[p.n:2 * p.n] for v, p in pairs]
                                  + [v[2 * p.n:] for v, p in pairs])

        out = parts[0]._copy()
        out.n = int(start[-1])
        out.table = order([p.table for p in parts])
        out.extra = np.concatenate([p.extra + s for p, s in zip(parts, start[:-1], strict=True)])
        out._line_extra = None
        out.length = np.concatenate([p.length for p in parts])
        out.m = 2 * out.n + len(out.extra)
        out._no_speeds()
        return out

    @staticmethod
    def picked(picks: list[tuple[_LineLoads, np.ndarray | None]], machine: Machine, limits: Limits) -> _LineLoads:
        """``joined`` of ``loads.lines(idx)`` for each ``(loads, idx)`` of ``picks`` (idx None: the
        loads as they are): the same loads, each part's rows gathered once into place instead of
        copied twice."""
        if len(picks) < 2:
            return _LineLoads.joined([s if idx is None else s.lines(idx) for s, idx in picks], machine, limits)
        # Each part's rows gathered straight into their places in one table: every part's ends p0,
        # then every part's ends p1, then the points inside.
        parts, lengths, extras = [], [], []
        start = inner_total = 0
        for s, idx in picks:
            n = s.n
            if idx is None:
                parts.append((s.table, n, None, n, None, len(s.table) - 2 * n))
                lengths.append(s.length)
                extras.append(s.extra + start)
                start += n
                inner_total += len(s.table) - 2 * n
                continue
            first, per = s._extra_runs()
            count = per[idx]
            inner = 2 * n + (first[idx] - count.cumsum() + count).repeat(count) + np.arange(count.sum())
            parts.append((s.table, n, idx, len(idx), inner, len(inner)))
            lengths.append(s.length[idx])
            extras.append(np.arange(len(idx)).repeat(count) + start)
            start += len(idx)
            inner_total += len(inner)
        table = np.empty((2 * start + inner_total, TABLE, 4))
        head, inside = 0, 2 * start
        for rows, n, idx, k, inner, r in parts:
            if idx is None:
                table[head:head + k] = rows[:n]
                table[start + head:start + head + k] = rows[n:2 * n]
                table[inside:inside + r] = rows[2 * n:]
            else:  # (mode "clip": not buffered; every index is in range)
                np.take(rows, idx, axis=0, out=table[head:head + k], mode="clip")
                np.take(rows, n + idx, axis=0, out=table[start + head:start + head + k], mode="clip")
                np.take(rows, inner, axis=0, out=table[inside:inside + r], mode="clip")
            head += k
            inside += r
        out = picks[0][0]._copy()
        out.n = start
        out.table = table
        out.extra = np.concatenate(extras)
        out._line_extra = None
        out.length = np.concatenate(lengths)
        out.m = 2 * out.n + len(out.extra)
        out._no_speeds()
        return out

    def _limit_args(self) -> tuple[float, ...]:
        """The limits and friction as the compiled cap loops take them (-1: no limit)."""
        return _limit_values(self.limits, self.friction)

    def caps_two(self, v: np.ndarray, v_low: np.ndarray, sign: np.ndarray,
                 kernel: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """``at(v).caps()`` and ``at(v, v_low, sign).caps()``: by one compiled pass where there is
        a compiled kernel and ``kernel`` (the same floats; the reference where cruising breaks a
        limit somewhere, which the bisection of :meth:`largest` handles)."""
        lib = load_kernel() if kernel else None
        if lib is not None and self.n:
            n = self.n
            line = np.concatenate([np.arange(n), np.arange(n), self.extra])
            rest, ranged = np.empty(n), np.empty(n)
            if lib.line_caps_two(n, self.m, line, self.table, np.ascontiguousarray(v_low, dtype=float),
                                 np.ascontiguousarray(v, dtype=float), np.ascontiguousarray(sign, dtype=float),
                                 self.length, *self._limit_args(), rest, ranged) == 0:
                return rest, ranged
        return self.at(v).caps(), self.at(v, v_low, sign).caps()

    def holds_lines(self, idx: np.ndarray, v: np.ndarray, v_low: np.ndarray, sign: np.ndarray,
                    accel: np.ndarray, kernel: bool = True) -> np.ndarray:
        """``lines(idx).at(v, v_low, sign).holds(accel)``: by one compiled pass over the lines'
        points in this table where there is a compiled kernel and ``kernel`` (the same verdicts;
        the reference where the caps alone do not decide)."""
        lib = load_kernel() if kernel else None
        if lib is not None and len(idx):
            n = self.n
            if self._line_extra is None:
                first = self.extra.searchsorted(np.arange(n + 1))
                self._line_extra = first[:-1], np.diff(first)
            first, per = self._line_extra
            count = per[idx]
            lines = np.arange(len(idx))
            start = (first[idx] - count.cumsum() + count).repeat(count)
            point = np.concatenate([idx, n + idx, 2 * n + start + np.arange(count.sum())]).astype(np.intp)
            line = np.concatenate([lines, lines, lines.repeat(count)])
            good = np.empty(len(idx), np.uint8)
            if lib.line_holds(len(idx), len(point), point, line, self.table, np.ascontiguousarray(v_low, dtype=float),
                              np.ascontiguousarray(v, dtype=float), np.ascontiguousarray(sign, dtype=float),
                              np.ascontiguousarray(accel, dtype=float), self.length[idx], *self._limit_args(),
                              good) == 0:
                return good.view(bool)
        return self.lines(idx).at(v, v_low, sign).holds(accel)

    def holds(self, accel: np.ndarray, kernel: bool = True) -> np.ndarray:
        """Whether the acceleration ``accel`` (m/s^2, one per line) keeps every drive within its
        limits at all the line's points (a line without length always holds); ``kernel``: by the
        compiled caps where there are some, else by :meth:`ok`."""
        x = np.concatenate([accel, accel, accel[self.extra]])
        lib = load_kernel() if kernel else None
        if lib is None:
            good = self.ok(x)
        else:  # within the cap, which is the first limit crossing from cruise (ok() where that is not so)
            cap, broken = self._largest_compiled(lib)
            good = x <= cap
            odd = (broken | (cap <= MIN_ACCEL) | (x > MAX_ACCEL)).nonzero()[0]
            if len(odd):
                good[odd] = self._take(odd).ok(x[odd])
        return self.per_line(good, np.logical_and) | (self.length == 0)

    def caps(self) -> np.ndarray:
        """The largest acceleration (m/s^2) per line (see :func:`accel_caps`)."""
        cap, ln = self.per_line(self.largest(), np.minimum), self.length
        # A line too short to have a direction gets the smallest cap of the others (it moves nowhere).
        return np.where(ln > 0, cap, cap[ln > 0].min() if (ln > 0).any() else MIN_ACCEL)

    def per_line(self, values: np.ndarray, reduce: np.ufunc) -> np.ndarray:
        """One value per line from one per point, ``reduce`` (np.minimum, np.logical_and) over its points."""
        n = self.n
        out = reduce(values[:n], values[n:2 * n])
        reduce.at(out, self.extra, values[2 * n:])
        return out

    def _force(self, x: np.ndarray, beta: np.ndarray, m_coef: np.ndarray, q1: np.ndarray,
               q0: np.ndarray) -> np.ndarray:
        """Drive forces at the accelerations x along the line ((m, 1), or one per drive), with
        the terms of one speed (see :meth:`at`)."""
        normal2 = (self.table[:, 5] * x + 2.0 * q1) * x + q0
        return self.table[:, 0] * x + beta + m_coef * np.sqrt(np.maximum(normal2, 0.0))

    def _bound(self, qd: np.ndarray) -> np.ndarray | None:
        """The bound on |f| (m, 4) from the force and power limits at drive velocities qd (None: none)."""
        lim = self.limits
        bound = np.full(qd.shape, np.inf if lim.force is None else float(lim.force))
        if lim.power is not None:
            with np.errstate(divide="ignore"):
                bound = np.minimum(bound, np.where(qd != 0, lim.power / np.abs(qd), np.inf))
        return None if np.isinf(bound).all() else bound

    def ok(self, acc: np.ndarray) -> np.ndarray:
        """Whether the acceleration ``acc`` (m/s^2, one per point) keeps every drive within its limits."""
        lim = self.limits
        k = self.table[:, 3]
        good = np.ones(self.m, bool)
        for direction in (1.0, -1.0):
            use = self.sign * direction >= 0  # this sign matters for the line
            x = direction * acc[:, None]
            for _, beta, m_coef, q1, q0, k2_sd2, bound in self.by_speed:
                fine = np.ones(self.m, bool)
                if bound is not None:
                    fine &= np.all(np.abs(self._force(x, beta, m_coef, q1, q0)) <= bound, axis=1)
                if lim.acceleration is not None:
                    fine &= np.all(np.abs(k * x + k2_sd2) <= lim.acceleration, axis=1)
                good &= fine | ~use
        return good

    def largest(self, kernel: bool = True) -> np.ndarray:
        """The largest acceleration (m/s^2) per point, of the signs that matter, that keeps every drive
        within its limits at every speed checked (at most MAX_ACCEL).

        Where f crosses +-L, ``(a x + beta -+ L)^2 = m^2 |N1 x + N0|^2``: of the roots of that
        quadratic, those where |f| is at the bound are kept (the other branch's roots are not, but
        for a touch within rounding, which can only lower the cap); the nearest of each sign
        bounds the cap.  Where cruising already breaks a limit, see :meth:`bisected`.  Computed
        by the compiled loop (:mod:`speedopt.firmware.kernel`) where there is one and ``kernel``, else in numpy."""
        lib = load_kernel() if kernel else None
        cap, broken = self._largest_numpy() if lib is None else self._largest_compiled(lib)
        at = broken.nonzero()[0]
        if len(at):
            # Cruising breaks a limit there, which the one sign that matters may still mend (slowing
            # down sheds a power excess): those few points are searched for by bisection.
            cap[at] = self._take(at).bisected()
        return cap

    def _largest_compiled(self, lib) -> tuple[np.ndarray, np.ndarray]:
        lim, fr = self.limits, self.friction
        cap, broken = np.zeros(self.m), np.zeros(self.m, np.uint8)
        none = -1.0
        lib.line_caps(self.m, self.table, self.low, self.high, self.sign,
                      none if lim.force is None else lim.force, none if lim.power is None else lim.power,
                      none if lim.acceleration is None else lim.acceleration, fr.coulomb, fr.normal_coefficient,
                      fr.viscous, fr.sign_velocity_scale, MIN_ACCEL, MAX_ACCEL, cap, broken)
        return cap, broken.astype(bool)

    def _largest_numpy(self) -> tuple[np.ndarray, np.ndarray]:
        lim = self.limits
        a, k, q2 = self.table[:, 0], self.table[:, 3], self.table[:, 5]
        m = self.m
        up, down = np.full(m, MAX_ACCEL), np.full(m, MAX_ACCEL)  # the caps for speeding up and slowing down
        broken = np.zeros(m, bool)  # a limit broken while cruising
        sides = np.array([1.0, -1.0])[:, None, None]
        for _, beta, m_coef, q1, q0, k2_sd2, bound in self.by_speed:
            if bound is not None:
                broken |= np.any(np.abs(beta + m_coef * np.sqrt(q0)) > bound, axis=1)
                finite = np.isfinite(bound)
                mm = m_coef**2
                quad = a * a - mm * q2
                shift = np.where(finite, beta - sides * bound, 0.0)  # (2, m, 4): f = +L and f = -L
                half_b = a * shift - mm * q1
                const = shift * shift - mm * q0
                root = np.sqrt(np.maximum(half_b * half_b - quad * const, 0.0))
                qq = -(half_b + np.where(half_b >= 0, root, -root))  # stable: x = qq / A and C / qq
                with np.errstate(divide="ignore", invalid="ignore"):
                    x = np.stack([qq / quad, const / qq])
                x = np.where(np.isfinite(x) & finite, x, 0.0)
                f = a * x + beta + m_coef * np.sqrt(np.maximum((q2 * x + 2.0 * q1) * x + q0, 0.0))
                at_bound = (np.abs(f) >= bound * (1.0 - 1e-6)) & (x != 0.0)
                up = np.minimum(up, np.where(at_bound & (x > 0), x, np.inf).min(axis=(0, 1, 3)))
                down = np.minimum(down, np.where(at_bound & (x < 0), -x, np.inf).min(axis=(0, 1, 3)))
            if lim.acceleration is not None:
                broken |= np.any(np.abs(k2_sd2) > lim.acceleration, axis=1)
                with np.errstate(divide="ignore", invalid="ignore"):
                    hi, lo = (lim.acceleration - k2_sd2) / k, (-lim.acceleration - k2_sd2) / k
                top, bottom = np.where(k > 0, hi, lo), np.where(k > 0, lo, hi)  # k x + k2 sd^2 within +-A
                up = np.minimum(up, np.where(k != 0, top, np.inf).min(axis=1))
                down = np.minimum(down, np.where(k != 0, -bottom, np.inf).min(axis=1))
        cap = np.clip(np.minimum(np.where(self.sign >= 0, up, np.inf), np.where(self.sign <= 0, down, np.inf)),
                      MIN_ACCEL, MAX_ACCEL)
        return cap, broken

    def _take(self, at: np.ndarray) -> _LineLoads:
        """The loads at the points ``at`` only (for :meth:`ok` and :meth:`bisected`)."""
        out = self._copy()
        out.m, out.sign, out.low, out.high = len(at), self.sign[at], self.low[at], self.high[at]
        out.table = self.table.take(at, axis=0)
        out._by_speed = None if self._by_speed is None else \
            [tuple(None if t is None else t.take(at, axis=0) for t in terms) for terms in self._by_speed]
        return out

    def bisected(self) -> np.ndarray:
        """The largest acceleration passing :meth:`ok`, by bisection on a log scale from MIN_ACCEL to
        MAX_ACCEL (1.8 % steps, finer than the written grid; MIN_ACCEL where none passes)."""
        lo, hi = np.full(self.m, math.log(MIN_ACCEL)), np.full(self.m, math.log(MAX_ACCEL))
        for _ in range(BISECT_STEPS):
            mid = 0.5 * (lo + hi)
            good = self.ok(np.exp(mid))
            lo, hi = np.where(good, mid, lo), np.where(good, hi, mid)
        return np.exp(lo)


def accel_caps(machine: Machine, limits: Limits, p0: np.ndarray, p1: np.ndarray, v: np.ndarray,
               v_low: np.ndarray | None = None, sign: np.ndarray | None = None) -> np.ndarray:
    """Largest acceleration (m/s^2) along each straight line p0 -> p1 (tip x, y, z m, theta rad;
    (n, 4) each) that every drive allows with either sign, at both ends (and inside, see
    :class:`_LineLoads`), over the speeds from rest to v (m/s): a Klipper trapezoid on the line
    stays within every limit.  ``v_low`` (m/s) replaces rest as the lower speed and ``sign`` (+1
    speeding up, -1 slowing down, 0 either) restricts the sign, for a piece whose speed only
    moves one way between the two."""
    if len(p0) == 0:
        return np.zeros(0)
    return _LineLoads(machine, limits, p0, p1).at(v, v_low, sign).caps()


def _floor_to_grid(x: np.ndarray, ratio: float) -> np.ndarray:
    """``x`` (> 0) rounded down to a power of ``ratio``."""
    return ratio ** np.floor(np.log(x) / math.log(ratio) + 1e-9)


def grid_accel(accel_m_s2: np.ndarray) -> np.ndarray:
    """Accelerations rounded down to the geometric grid, in mm/s^2 (whole numbers)."""
    return np.floor(_floor_to_grid(np.maximum(np.asarray(accel_m_s2) * 1e3, MIN_ACCEL * 1e3), ACCEL_GRID))


def grid_speed(v: np.ndarray) -> np.ndarray:
    """Speeds (m/s) rounded down to the geometric grid of :data:`SPEED_GRID`: the highest speed an
    end piece is planned for, which sets its corner acceleration (see :class:`ChainEncoder`)."""
    return _floor_to_grid(np.maximum(np.asarray(v, dtype=float), 1e-6), SPEED_GRID)


def peak_speeds(S: np.ndarray, V: np.ndarray, s0: np.ndarray, s1: np.ndarray) -> np.ndarray:
    """The peak of the profile V(S) over each [s0, s1] (m/s), ends interpolated."""
    out = np.maximum(np.interp(s0, S, V), np.interp(s1, S, V))
    i0, i1 = S.searchsorted(s0, "right"), S.searchsorted(s1, "left")
    inner = (i1 > i0).nonzero()[0]
    if len(inner):
        # The profile's own samples inside each interval: one reduction over (start, end) pairs.
        padded = np.append(V, V[-1])
        pairs = np.ravel(np.column_stack([i0[inner], i1[inner]]))
        out[inner] = np.maximum(out[inner], np.maximum.reduceat(padded, pairs)[::2])
    return out


def line_speeds(S: np.ndarray, V: np.ndarray, s0: np.ndarray, s1: np.ndarray,
                kernel: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The profile V(S)'s peak and lowest speed over each [s0, s1] (m/s) and its speeds at both
    ends: by the compiled loop where there is one and ``kernel`` (the same floats; numpy where a
    maximum of zeros or a NaN could make the two differ)."""
    lib = load_kernel() if kernel else None
    n = len(s0)
    if lib is not None and len(S) >= 2 and n:
        out = np.empty((4, n))
        if lib.line_speeds(n, np.ascontiguousarray(s0, dtype=float), np.ascontiguousarray(s1, dtype=float), len(S),
                           np.ascontiguousarray(S, dtype=float), np.ascontiguousarray(V, dtype=float),
                           *out) == 0:
            return out[0], out[1], out[2], out[3]
    return peak_speeds(S, V, s0, s1), -peak_speeds(S, -V, s0, s1), np.interp(s0, S, V), np.interp(s1, S, V)


def band_split(S: np.ndarray, V: np.ndarray, s0: np.ndarray, s1: np.ndarray, p0: np.ndarray, p1: np.ndarray,
               d0: np.ndarray, d1: np.ndarray, owner: np.ndarray, first: np.ndarray, kernel: bool = True):
    """Lines longer than two :data:`BAND_PIECE` cut collinearly where the profile V(S) crosses a
    power of :data:`BAND` (pieces no shorter than ``BAND_PIECE``): each piece then gets the cap of
    its own speed range (the power limit makes the cap fall with speed).  Interior joins turn 0;
    ``owner`` (the move of each line) is kept for every piece, ``first`` for the first only."""
    i0, i1 = S.searchsorted(s0, "right"), S.searchsorted(s1, "left")
    long = ((s1 - s0 > 2 * BAND_PIECE) & (i1 > i0 + 1)).nonzero()[0]
    if not len(long):
        return s0, s1, p0, p1, d0, d1, owner, first
    # The samples where the profile's band changes, once for all the long lines' samples: a line's
    # crossings are those strictly inside its samples i0 .. i1 - 1.
    start = int(i0[long].min())
    band = np.floor(np.log(np.maximum(V[start:int(i1[long].max())], 1e-4)) / math.log(BAND))
    change = (np.diff(band) != 0).nonzero()[0] + 1 + start
    lib = load_kernel() if kernel else None
    if lib is not None:  # the rest by the compiled loop (the same floats)
        out = _band_pieces(lib, S, s0, s1, p0, p1, d0, d1, owner, first, i0, i1, long, change)
        return (s0, s1, p0, p1, d0, d1, owner, first) if out is None else out
    left, right = change.searchsorted(i0[long], "right"), change.searchsorted(i1[long], "left")
    per = right - left
    at = (left - per.cumsum() + per).repeat(per) + np.arange(per.sum())
    line = long.repeat(per)
    c = S[change[at]]
    keep = s1[line] - c >= BAND_PIECE
    # A crossing is cut where it is BAND_PIECE past the line's last cut (or its start): in order.
    cut_line, cut_at = [], []
    prev, since = -1, 0.0
    for j, x, line_start in zip(line[keep].tolist(), c[keep].tolist(), s0[line[keep]].tolist(), strict=True):
        if j != prev:
            prev, since = j, line_start
        if x - since >= BAND_PIECE:
            cut_line.append(j)
            cut_at.append(x)
            since = x
    if not cut_line:
        return s0, s1, p0, p1, d0, d1, owner, first
    count = np.ones(len(s0), int)
    np.add.at(count, cut_line, 1)
    line = np.arange(len(s0)).repeat(count)
    begin = count.cumsum() - count
    piece = np.arange(len(line)) - begin.repeat(count)
    a, b = s0[line].copy(), s1[line].copy()
    cut_line = np.array(cut_line)
    rank = np.arange(len(cut_line)) - cut_line.searchsorted(cut_line)  # 0 for a line's first cut
    a[begin[cut_line] + rank + 1] = cut_at
    b[begin[cut_line] + rank] = cut_at
    last = piece == count[line] - 1
    span = s1[line] - s0[line]
    u0, u1 = (a - s0[line]) / span, (b - s0[line]) / span
    p0_line, p1_line = p0.take(line, axis=0), p1.take(line, axis=0)
    q0 = p0_line + u0[:, None] * (p1_line - p0_line)
    q1 = np.where(last[:, None], p1_line, p0_line + u1[:, None] * (p1_line - p0_line))
    return (a, b, q0, q1, np.where(piece == 0, d0[line], 0.0), np.where(last, d1[line], 0.0), owner[line],
            first[line] & (piece == 0))



def _band_pieces(lib, S, s0, s1, p0, p1, d0, d1, owner, first, i0, i1, long, change) -> tuple | None:
    """:func:`band_split`'s cuts and pieces by the compiled loop (None: nothing is cut)."""
    n = len(s0)
    is_long = np.zeros(n, np.uint8)
    is_long[long] = 1
    f64 = lambda x: np.ascontiguousarray(x, dtype=float)  # noqa: E731
    ints = lambda x: np.ascontiguousarray(x, dtype=np.intp)  # noqa: E731
    args = (n, f64(s0), f64(s1), f64(p0), f64(p1), f64(d0), f64(d1), ints(owner),
            np.ascontiguousarray(first, dtype=np.uint8), ints(i0), ints(i1), is_long, len(change), ints(change),
            f64(S), BAND_PIECE)
    capacity = n + len(change)
    while True:
        out = (np.empty(capacity), np.empty(capacity), np.empty((capacity, 4)), np.empty((capacity, 4)),
               np.empty(capacity), np.empty(capacity), np.empty(capacity, np.intp), np.empty(capacity, np.uint8))
        pieces = lib.band_pieces(*args, capacity, *out)
        if pieces >= 0:
            break
        capacity = -pieces
    if pieces == 0:
        return None
    a, b, q0, q1, e0, e1, owners, firsts = (x[:pieces] for x in out)
    return a, b, q0, q1, e0, e1, owners, firsts.view(bool)


END, MONO = 1, 2  # piece kinds: a cruising end piece at a vertex; a middle piece between two of them
PLAN_SHARE = 0.98  # share of a piece's acceleration the level plan uses (slack for F written rounded down)
TAIL = 0.05  # m: the last moves of this length wait for the next release (their levels need what follows)
FEED_STEP = 0.1  # mm/min: the resolution of a written F
MAX_ROUNDS = 6  # plans of a release checked against Klipper's look-ahead (the last with two-sided caps)


class _Pieces:
    """A move's pieces: rows ``x`` to ``y`` of the table of the batch it was cut with (a view, so
    that a window's moves share one table instead of a dictionary of slices each)."""

    __slots__ = ("table", "x", "y")

    def __init__(self, table: dict[str, np.ndarray], x: int, y: int):
        self.table, self.x, self.y = table, x, y

    def __getitem__(self, key: str) -> np.ndarray:
        return self.table[key][self.x:self.y]

    def __len__(self) -> int:
        return self.y - self.x


def _gathered(parts: list, keys: tuple[str, ...]) -> dict[str, np.ndarray]:
    """The rows of ``parts`` (:class:`_Pieces`, or dictionaries of whole rows) one after another,
    per key; neighbouring views of one table are taken as one slice (the arrays may be views of
    the tables: not to be written to)."""
    runs: list[list] = []  # [table, x, y]
    for part in parts:
        if isinstance(part, _Pieces):
            if runs and runs[-1][0] is part.table and runs[-1][2] == part.x:
                runs[-1][2] = part.y
            else:
                runs.append([part.table, part.x, part.y])
        else:
            runs.append([part, 0, len(part["kind"])])
    if len(runs) == 1:  # one slice of one table (as a rule: a release's moves were cut together): views of it
        table, x, y = runs[0]
        return {k: table[k][x:y] for k in keys}
    return {k: np.concatenate([table[k][x:y] for table, x, y in runs]) for k in keys}


_ROW_KEYS = ("xyz", "a_deg", "frac", "feed", "accel", "accel_two", "kind", "sign", "tip", "whole_line")
_LINE_COLUMNS = ("s0", "s1", "p0", "p1", "d0", "d1", "peak", "low", "v0", "v1")
_NO_LINES = {k: np.zeros((0, 4)) if k in ("p0", "p1") else np.zeros(0) for k in _LINE_COLUMNS}


@dataclass(frozen=True)
class _MoveView:
    """One move of a :class:`_Moves` group, for inspection (the tests): its fields, and its lines'
    columns (``_LINE_COLUMNS``) as views of the group's table."""

    line: int
    duration: float
    e_delta: float
    restart: bool
    length: float
    top: float
    count: int
    columns: dict[str, np.ndarray]

    def __getattr__(self, name: str) -> np.ndarray:
        if name in _LINE_COLUMNS:
            return self.columns[name]
        raise AttributeError(name)


@dataclass(slots=True)
class _Moves:
    """Consecutive timed moves of one group (one path and one profile, see
    :meth:`ChainEncoder._group`) as arrays, one value per move: no Python object per move.

    Move i's written lines (chain s m; written tip points, machine frame m and rad) are rows
    ``bounds[i]`` to ``bounds[i + 1]`` of ``table``, with the columns ``_LINE_COLUMNS``: start
    and end s, start and end points, turns at both ends, the profile's peak and lowest speed along
    each line and its speeds at both ends.  Once cut (:meth:`ChainEncoder._cut`), its pieces are
    rows ``piece_bounds[i]`` to ``piece_bounds[i + 1]`` of ``pieces`` (a table shared by the
    groups cut together), and ``loads`` the loads of the lines cut with them (for pieces that are
    whole lines)."""

    lines: list[int]
    durations: list[float]  # s
    e_delta: np.ndarray  # mm
    restart: np.ndarray  # bool: the toolhead starts the move from rest (a chain's start)
    table: dict[str, np.ndarray]
    bounds: np.ndarray  # intp, one more than moves
    length: list[float]  # m, written (0 for a move without lines)
    top: np.ndarray  # m/s: highest F of each move's lines (its speed cap, see ChainEncoder.speed_cap)
    pieces: dict[str, np.ndarray] | None = None
    piece_bounds: np.ndarray | None = None
    loads: _LineLoads | None = None

    def after(self, count: int) -> _Moves:
        """The moves from ``count`` on (views of these arrays and tables)."""
        return _Moves(self.lines[count:], self.durations[count:], self.e_delta[count:], self.restart[count:],
                      self.table, self.bounds[count:], self.length[count:], self.top[count:], self.pieces,
                      None if self.piece_bounds is None else self.piece_bounds[count:], self.loads)

    def views(self) -> list[_MoveView]:
        """Each move as a :class:`_MoveView` (for inspection)."""
        b = self.bounds.tolist()
        return [_MoveView(self.lines[i], self.durations[i], float(self.e_delta[i]), bool(self.restart[i]),
                          self.length[i], float(self.top[i]), b[i + 1] - b[i],
                          {k: self.table[k][b[i]:b[i + 1]] for k in _LINE_COLUMNS}) for i in range(len(self.lines))]


def _timed_moves(cols: tuple, restart: np.ndarray, table: dict[str, np.ndarray], bounds: np.ndarray,
                 written: np.ndarray) -> _Moves:
    """The :class:`_Moves` of a group of :meth:`ChainEncoder.add` records (``cols``: their fields,
    transposed), with their lines (``table``, ``bounds``) and written lengths.  A move's F cap
    ``top`` is its speed cap, or for a flow cap that times its written length over the length its
    E was written for (the same operations as on each move's floats)."""
    count = bounds[1:] - bounds[:-1]
    has = count > 0
    length = np.where(has, written, 0.0)
    e_delta, cap, per = np.array((cols[3], cols[8], cols[9]), dtype=float)  # (one conversion for the three)
    flow = per > 0
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        top = np.where(flow, cap * length / np.where(flow, per, 1.0), cap)
    top[~has] = math.inf
    moves = _Moves(list(cols[0]), list(cols[4]), e_delta, np.asarray(restart, dtype=bool),
                   table, np.asarray(bounds, dtype=np.intp), length.tolist(), top)
    if not has.any():  # nothing to cut: no pieces
        moves.pieces, moves.piece_bounds = ChainEncoder._no_pieces(), np.zeros(len(count) + 1, np.intp)
    return moves


class _RowLoads:
    """The loads of a release's rows that may be checked (see :meth:`ChainEncoder._row_loads`):
    the tables they are in (``sources``: cut batches' loads, then those evaluated for the release),
    and per row its line among the sources' lines one after another (``slot``, -1: none).  The
    compiled rounds read the rows' lines from their sources; :meth:`joined` gives them as one
    table, each row's place in it, for the reference code (the rows of each source gathered,
    then the evaluated ones)."""

    __slots__ = ("sources", "slot", "_picks", "_joined")

    def __init__(self, sources: list[_LineLoads], slot: np.ndarray, lines: list[np.ndarray], uses: list[np.ndarray],
                 fresh: np.ndarray, maybe: np.ndarray, machine: Machine, limits: Limits):
        self.sources, self.slot = sources, slot
        self._picks = (lines, uses, fresh, maybe, machine, limits)
        self._joined: tuple[_LineLoads, np.ndarray] | None = None

    def joined(self) -> tuple[_LineLoads, np.ndarray]:
        """One table of the rows' loads and each row's place in it (-1: none; made on first use)."""
        if self._joined is None:
            lines, uses, fresh, maybe, machine, limits = self._picks
            if len(uses) == 1 and not len(fresh):  # all of one batch's lines: its loads, by its line numbers
                self._joined = self.sources[0], self.slot
            else:
                picks = [(s, line) for s, line in zip(self.sources[:len(lines)], lines, strict=True)]
                order = list(uses)
                if len(fresh):
                    picks.append((self.sources[-1], None))
                    order.append(fresh)
                slot = np.full(len(self.slot), -1)
                if picks:
                    slot[maybe[np.concatenate(order)]] = np.arange(len(maybe))
                self._joined = _LineLoads.picked(picks, machine, limits), slot
        return self._joined

    def block(self) -> np.ndarray:
        """The sources as the compiled rounds take them: per source the addresses of its table,
        its inner points' lines and its lines' lengths, and its numbers of lines and inner points."""
        blocks = [_source_block(s) for s in self.sources]
        return blocks[0][1] if len(blocks) == 1 else np.concatenate([b for _, b in blocks]) if blocks else _NO_SOURCE


def _source_block(loads: _LineLoads) -> tuple[tuple, np.ndarray]:
    """:meth:`_RowLoads.block`'s values of one source, kept on it with the arrays they are the
    addresses of (made again where one of those is not the loads' own any more)."""
    kept = loads._block
    if kept is not None and kept[0][0] is loads.table and kept[0][1] is loads.extra and kept[0][2] is loads.length:
        return kept
    arrays = (np.ascontiguousarray(loads.table, dtype=float),
              np.ascontiguousarray(loads.extra if len(loads.extra) else _NO_EXTRA, dtype=np.intp),
              np.ascontiguousarray(loads.length, dtype=float))
    block = np.array([*(data_address(a) for a in arrays), loads.n, len(loads.extra)], dtype=np.uintp)
    # (the loads' own arrays first, for the test above; the converted ones, whose addresses these are, held)
    loads._block = kept = ((loads.table, loads.extra, loads.length, arrays), block)
    return kept


_NO_EXTRA = np.zeros(1, np.intp)  # (the inner points' lines of loads without any, as passed)
_NO_SOURCE = np.zeros(5, np.uintp)  # (the block of no sources, as passed: never read)
_DEFAULT_PRINTER = KlipperSettings()
_ROUND_CONSTANTS: list = []  # (limits, friction, printer, square corner velocity), their constants for the rounds


class ChainEncoder:
    """Builds the :class:`PolylineEntry` of each move of one chain's (or batch's) timed path.

    ``set_path(path, offset, has_arcs, valid_end)``: the blended path of the moves to come;
    ``add(move, a, b, S, V, duration)``: a move is timed; ``release(final)``: the entries of the moves
    whose lines are final.

    Each written line gets F = the peak of the profile along it and the drive cap of its
    acceleration (:func:`accel_caps`, on the coordinates as written).  Klipper's corner rule
    ``v^2 <= 0.5 d accel cot(turn / 2)`` makes a line's acceleration its centripetal limit too: at
    a vertex the profile passes faster than the cap allows, the line is cut in collinear pieces:
    short end pieces with the acceleration the corner rule needs, which must only cruise, and a
    middle piece at the drive cap, where the speed changes (collinear joins cost Klipper nothing).

    The end pieces' cruise speeds (their F) are planned the way Klipper plans, on the lines as
    written (its junction rules, the extruder's among them), with the end pieces unable to change
    speed: a profile P that Klipper's look-ahead can follow, constant on every end piece.
    Klipper's profile is the largest it can follow, so it is at least P everywhere, and at most F
    on an end piece: it cruises there, and changes speed only where the acceleration written is
    the drive cap.  A move's levels depend on the moves after it, so the last :data:`TAIL` of
    moves wait for the next release.
    """

    def __init__(self, machine: Machine, limits: Limits, tolerance: float,
                 chord_angle: float = math.radians(DEFAULT_CHORD_ANGLE_DEG),
                 gcode_offset: tuple[float, float, float] = (0.0, 0.0, 0.0),
                 printer: KlipperSettings | None = None,
                 speed_cap: Callable[[Move], tuple[float, float]] | None = None):
        self.machine, self.limits, self.tolerance, self.chord_angle = machine, limits, tolerance, chord_angle
        printer = printer or _DEFAULT_PRINTER
        # (a chain's encoder each: the settings themselves where they are already so, frozen as they are)
        self.printer = printer if printer.lookahead == "current" else printer.updated(lookahead="current")
        # A move's speed cap (m/s) and, for a flow cap, the length (m) its E was written for: F of
        # its lines is capped at cap * (written length / that length), their E per length being
        # the move's E over its written length.  0: a plain speed cap.
        self.speed_cap = speed_cap
        self.square_corner_velocity = chord_scv(chord_angle)  # mm/s, as the prologue sets it
        self.gcode_offset = np.array([*gcode_offset, 0.0])  # machine minus G-code coordinates (m)
        self.paths: list[tuple] = []  # (path, offset, vertex s, points, turns, valid end), oldest first
        self.last_s: float | None = None
        self.last_p: np.ndarray | None = None  # as written
        self.last_turn = 0.0  # turn (rad) at the last written vertex
        self.timed: list[tuple] = []  # moves timed since the last release (see add)
        self.pending: list[_Moves] = []  # the moves not released, group by group
        # The last written piece (a row), and its end speed^2 in the level plan and in Klipper's plan.
        self.carry: tuple[dict[str, np.ndarray], float, float] | None = None
        self._counts = np.zeros(0, np.intp)  # the pieces of each pending move, as the last _rows found them
        self.e_written = 0.0  # mm of E of the released moves (the planner sees differences only)

    @property
    def first_pending_line(self) -> float:
        """The line of the first move whose entry is not released yet (inf: none)."""
        return self.pending[0].lines[0] if self.pending else self.timed[0][0] if self.timed else math.inf

    def reset(self) -> None:
        """Forget the moves not released (their chain is timed again another way)."""
        self.pending.clear()
        self.timed.clear()
        self.carry, self.last_s, self.last_p, self.last_turn = None, None, None, 0.0

    def set_path(self, path, offset: float, has_arcs: bool, valid_end: float = math.inf) -> None:
        """The blended path of the moves to come (chain s = path s + ``offset``); its geometry is
        the chain's up to ``valid_end`` (chain s: a long chain's part ends at its last move's
        start), and the moves before that are still read from the path before it."""
        s, p, d = polygon_vertices(path, self.chord_angle, self.tolerance, has_arcs, MIN_CHORD)
        self.paths.append((path, offset, s + offset, p, d, valid_end))

    def _use_path(self, b: float) -> tuple:
        """The oldest path whose geometry holds up to ``b`` (chain s): the one to read."""
        while len(self.paths) > 1 and b > self.paths[0][5] + JOINT_STEP:
            self.paths.pop(0)
        return self.paths[0]

    def _written(self, p: np.ndarray, kernel: bool = True) -> np.ndarray:
        """Tip points (machine frame, m and rad) as the file writes them (0.001 mm, 0.001 deg); by
        the compiled loop where there is one and ``kernel`` (the same floats)."""
        lib = load_kernel() if kernel else None
        if lib is not None and len(p):
            out = np.empty((len(p), 4))
            lib.written_points(len(p), np.ascontiguousarray(p, dtype=float), self.gcode_offset, out)
            return out
        g = p - self.gcode_offset
        g = np.column_stack([(g[:, :3] * 1e3).round(3) * 1e-3, np.radians(np.degrees(g[:, 3]).round(3))])
        return g + self.gcode_offset

    def add(self, m: Move, a: float, b: float, S: np.ndarray, V: np.ndarray, duration: float) -> None:
        """The move ``m`` occupying [a, b] (chain s, m) of the profile V(S) (m/s) is timed, taking
        ``duration`` (s).  Its lines are made at the next release, with the other moves timed on
        the same path and profile (the arrays are not changed later)."""
        cap, per_length = self.speed_cap(m) if self.speed_cap is not None else (math.inf, 0.0)
        paths = self.paths  # (the oldest path holds, as a rule: _use_path only where one may not)
        path = self._use_path(b) if len(paths) > 1 and b > paths[0][5] + JOINT_STEP else paths[0]
        self.timed.append((m.line, a, b, m.e_delta, duration, path, S, V, cap, per_length))

    def add_many(self, moves: list[Move], a: list[float], b: list[float], S: np.ndarray, V: np.ndarray,
                 durations: list[float], caps: tuple[list[float], list[float]] | None = None) -> None:
        """:meth:`add` of several moves of one profile, in order, the same records made by C-level
        iteration (no Python per move); ``caps``: each move's speed cap and per-length value as
        :attr:`speed_cap` gives them, where the caller has them (None: asked of it move by move)."""
        from itertools import repeat  # (here: the module's imports as they were)
        from operator import attrgetter

        paths = self.paths
        if len(paths) > 1 and any(map((paths[0][5] + JOINT_STEP).__lt__, b)):  # (an older path may give way)
            for m, lo, hi, duration in zip(moves, a, b, durations, strict=True):
                self.add(m, lo, hi, S, V, duration)
            return
        if caps is not None:
            cap, per_length = caps
        elif self.speed_cap is None:
            cap, per_length = repeat(math.inf), repeat(0.0)
        else:
            pairs = list(map(self.speed_cap, moves))
            cap, per_length = [c for c, _ in pairs], [p for _, p in pairs]
        self.timed.extend(zip(map(attrgetter("line"), moves), a, b, map(attrgetter("e_delta"), moves), durations,
                              repeat(paths[0]), repeat(S), repeat(V), cap, per_length))

    def _geometry(self) -> None:
        """The written lines of the moves timed since the last release (see :meth:`add`)."""
        timed, self.timed = self.timed, []
        k = 0
        while k < len(timed):
            e = k + 1
            while e < len(timed) and timed[e][5] is timed[k][5] and timed[e][6] is timed[k][6]:
                e += 1
            self._group(timed[k:e])
            k = e

    @staticmethod
    def _side_cut(b: np.ndarray, s_u: np.ndarray, p_u: np.ndarray, s_w: np.ndarray,
                  p_w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Moves ending at ``b`` (chain s) on polygon sides from (s_u, p_u) to (s_w, p_w): whether each
        side is cut there (neither piece shorter than :data:`MIN_PIECE`) and the point."""
        with np.errstate(divide="ignore", invalid="ignore"):
            lam = np.where(s_w > s_u, (b - s_u) / (s_w - s_u), 0.0)
        side = np.linalg.norm((p_w - p_u)[:, :3], axis=1)
        return np.minimum(lam, 1.0 - lam) * side >= MIN_PIECE, p_u + lam[:, None] * (p_w - p_u)

    def _group(self, group: list[tuple]) -> None:
        """:meth:`_geometry` for consecutive moves on one path and one profile: by one compiled
        call (points, band splits, speeds, lengths) where there is a compiled kernel (the same
        floats), else by :meth:`_group_numpy`."""
        lib = load_kernel()
        if lib is None:
            self._group_numpy(group)
            return
        path, offset, vs, vp, vd, _ = group[0][5]
        S, V = group[0][6], group[0][7]
        n = len(group)
        cols = tuple(zip(*group))  # (the records' fields, each for every move at once)
        ab, flags, se = np.array(cols[1:3], dtype=float), np.zeros((2, n), np.uint8), np.zeros((2, n, 4))
        a, b = ab[0], ab[1]
        restart, arc = self._move_ends(path, offset, a, b, se[0], se[1])
        flags[0], flags[1] = restart, arc
        have_last = self.last_s is not None
        last = np.array([self.last_s, *self.last_p, self.last_turn] if have_last else [0.0] * 5 + [self.last_turn])
        change = self._band_changes(S, V, min(float(a.min()), self.last_s if have_last else math.inf),
                                    float(b.max()) + VERTEX_EPS)
        cap1 = int(len(vs)) + n
        cap2 = cap1 + len(change)
        after, need = np.empty(6), np.zeros(2, np.intp)
        S, V = np.ascontiguousarray(S, dtype=float), np.ascontiguousarray(V, dtype=float)
        while True:
            lines_f, lines_p = np.empty((9, cap2)), np.empty((2, cap2, 4))
            owner, first = np.empty(cap2, np.intp), np.empty(cap2, np.uint8)
            bounds, written = np.empty(n + 1, np.intp), np.empty(n)
            got = lib.group_lines(n, ab, flags, se, len(vs), vs, vp, vd, int(have_last), last, self.gcode_offset,
                                  VERTEX_EPS, MIN_PIECE, len(S), S, V, len(change), change, BAND_PIECE,
                                  2 * BAND_PIECE, cap1, cap2, np.empty(10 * n + 12 * cap1),
                                  np.empty(2 * n + 3 * cap1, np.intp), np.empty(2 * n + 2 * cap1, np.uint8), lines_f,
                                  lines_p, owner, first, bounds, written, after, need)
            if got != -1:
                break
            cap1 = max(cap1, int(need[0]))
            cap2 = max(cap2, int(need[1]), cap1 + len(change))
        last_s, last_p, last_turn = float(after[0]), after[1:5], float(after[5])
        if not got:
            self.pending.append(_timed_moves(cols, restart, _NO_LINES, np.zeros(n + 1, np.intp), np.zeros(n)))
            self.last_s, self.last_p, self.last_turn = last_s, last_p, last_turn
            return
        L = got if got > 0 else -2 - got
        s0, s1, d0, d1, peak, low, v0, v1 = (x[:L] for x in lines_f[:8])
        p0, p1 = lines_p[0, :L], lines_p[1, :L]
        if got < 0:  # (the speeds where the compiled loop could differ from numpy's)
            peak, low, v0, v1 = line_speeds(S, V, s0, s1)
        table = {"s0": s0, "s1": s1, "p0": p0, "p1": p1, "d0": d0, "d1": d1, "peak": peak, "low": low, "v0": v0,
                 "v1": v1}
        self.pending.append(_timed_moves(cols, restart, table, bounds, written))
        self.last_s, self.last_p, self.last_turn = last_s, last_p, last_turn

    @staticmethod
    def _band_changes(S: np.ndarray, V: np.ndarray, s_low: float, s_high: float) -> np.ndarray:
        """The samples of the profile V(S) where its band (see :func:`band_split`) changes, among
        those between ``s_low`` and ``s_high``: where every line of a group lies (the changes
        inside a line's samples are band_split's, element by element)."""
        start, end = int(S.searchsorted(s_low, "right")), int(S.searchsorted(s_high, "left"))
        if end - start < 2:
            return np.zeros(0, np.intp)
        band = np.floor(np.log(np.maximum(V[start:end], 1e-4)) / math.log(BAND))
        return (((band[1:] - band[:-1]) != 0).nonzero()[0] + (1 + start)).astype(np.intp)  # (np.diff's steps)

    def _move_ends(self, path, offset: float, a: np.ndarray, b: np.ndarray, starts: np.ndarray,
                   ends: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Which moves [a, b] (chain s) restart (from rest at P(a)) and which end inside a blend
        (``inside_arcs``); the restarted moves' starts and the ends off the blends evaluated into
        ``starts`` and ``ends`` ((n, 4) each, zeros elsewhere)."""
        n = len(a)
        # A chain's start, or the next chain of a batch (at a joint of its path): the toolhead is
        # at P(a), at rest.  At a joint a concatenated path evaluates to the next part's start,
        # so a move's end is taken just before it.
        joints = np.asarray(getattr(path, "joints", np.zeros(0)), float)
        restart = np.zeros(n, bool)
        if len(joints):
            j = np.minimum(np.maximum(joints.searchsorted(a - offset), 1), len(joints)) - 1
            near = np.minimum(np.abs(joints[j] - (a - offset)),
                              np.abs(joints[np.minimum(j + 1, len(joints) - 1)] - (a - offset)))
            restart = near <= VERTEX_EPS
        if self.last_s is None:
            restart[0] = True
        arc = inside_arcs(path, b - offset)
        # Restarted moves' starts (as the file has it: the line before ends there with the
        # slicer's digits) and the ends of moves off the blends, in one evaluation.
        at_start, at_end = restart.nonzero()[0], (~arc).nonzero()[0]
        if len(at_start) or len(at_end):
            points = path.evaluate(np.concatenate([a[at_start] - offset + JOINT_STEP,
                                                   b[at_end] - offset - JOINT_STEP]), 0)
            starts[at_start], ends[at_end] = points[:len(at_start)], points[len(at_start):]
        return restart, arc

    def _group_numpy(self, group: list[tuple]) -> None:
        """:meth:`_group` in numpy (the reference)."""
        path, offset, vs, vp, vd, _ = group[0][5]
        S, V = group[0][6], group[0][7]
        a = np.array([g[1] for g in group])
        b = np.array([g[2] for g in group])
        n = len(group)
        # A vertex at a move's end (within rounding of s) is the move's own, not the next one's.
        lo = vs.searchsorted(a + VERTEX_EPS, "right")
        hi = vs.searchsorted(b + VERTEX_EPS, "right")
        starts, ends = np.zeros((n, 4)), np.zeros((n, 4))
        restart, arc = self._move_ends(path, offset, a, b, starts, ends)
        # The points of each move, in order: its vertices, then off the blends its own end, or where
        # it ends on a polygon side a cut of the side there (a collinear join, free for Klipper), so
        # that each move's E lies on its own lines, in proportion to length.
        nv = hi - lo
        extra, extra_p = ~arc, ends.copy()  # a point after the vertices (at s = b), and where it is
        on_side = arc & (hi < len(vs))
        own = (on_side & (nv > 0)).nonzero()[0]  # the side from the move's last vertex
        if len(own):
            w = hi[own]
            extra[own], point = self._side_cut(b[own], vs[w - 1], vp.take(w - 1, axis=0), vs[w], vp.take(w, axis=0))
            extra_p[own] = point
        # The last point of each move with points (s, point, turn there): where it leaves the toolhead.
        out_s, out_p, out_d = b.copy(), extra_p.copy(), np.zeros(n)
        at_vertex = (~extra & (nv > 0)).nonzero()[0]
        out_s[at_vertex], out_p[at_vertex], out_d[at_vertex] = (x.take(hi[at_vertex] - 1, axis=0) for x in (vs, vp, vd))
        has_points = extra | (nv > 0)

        def before(i: int) -> tuple:
            """Where the toolhead is before move ``i``'s points (after a restart there: its start): the
            point rounded as written, but a move's own end off the blends as evaluated."""
            moved, rest = has_points[:i].nonzero()[0], restart[:i + 1].nonzero()[0]
            j, k = moved[-1] if len(moved) else -1, rest[-1] if len(rest) else -1
            if k > j:
                return float(a[k]), starts[k], 0.0
            if j < 0:
                return self.last_s, self.last_p, self.last_turn
            return out_s[j], self._written(out_p[j:j + 1])[0] if arc[j] else out_p[j], out_d[j]

        # A move with no vertex of its own ends on the side from the point before it: in order, as
        # that point may be such a cut too (rare: the fixtures have none).
        for i in (on_side & (nv == 0)).nonzero()[0]:
            s_u, p_u, _ = before(i)
            cut, point = self._side_cut(b[i:i + 1], np.array([s_u]), p_u[None, :], vs[hi[i]:hi[i] + 1],
                                        vp[hi[i]:hi[i] + 1])
            if cut[0]:
                extra[i] = has_points[i] = True
                extra_p[i] = out_p[i] = point[0]
        last_s, last_p, last_turn = before(n)
        count = nv + extra
        owner = np.arange(n).repeat(count)
        cols = tuple(zip(*group))
        if not len(owner):
            self.pending.append(_timed_moves(cols, restart, _NO_LINES, np.zeros(n + 1, np.intp), np.zeros(n)))
            self.last_s, self.last_p, self.last_turn = last_s, last_p, last_turn
            return
        pos = np.arange(len(owner)) - (count.cumsum() - count).repeat(count)
        s1, p1, d1 = b[owner], extra_p.take(owner, axis=0), np.zeros(len(owner))
        vertex = (pos < nv[owner]).nonzero()[0]
        v = lo[owner[vertex]] + pos[vertex]
        s1[vertex], p1[vertex], d1[vertex] = vs[v], vp.take(v, axis=0), vd[v]
        p1 = self._written(p1)
        first = restart[owner] & (pos == 0)
        # Each line starts where the one before it ends, a restarted move's first at its start.
        init_s = self.last_s if self.last_s is not None else float(a[0])
        init_p = self.last_p if self.last_p is not None else starts[0]
        s0 = np.concatenate([[init_s], s1[:-1]])
        p0 = np.vstack([init_p[None, :], p1[:-1]])
        d0 = np.concatenate([[self.last_turn], d1[:-1]])
        s0[first], p0[first], d0[first] = a[owner[first]], starts.take(owner[first], axis=0), 0.0
        s0, s1, p0, p1, d0, d1, owner, first = band_split(S, V, s0, s1, p0, p1, d0, d1, owner, first)
        p1 = self._written(p1)  # the cut points as written (the vertices were already)
        # A move's own end (not on a blend) is written with the slicer's digits (see the writer).
        own_end = ~arc[owner] & (s1 == b[owner])
        p1[own_end] = ends.take(owner[own_end], axis=0)
        p0 = np.vstack([init_p[None, :], p1[:-1]])
        p0[first] = starts.take(owner[first], axis=0)
        peak, low, v0, v1 = line_speeds(S, V, s0, s1)
        seg = np.linalg.norm((p1 - p0)[:, :3], axis=1)
        # (plain ints and floats: slicing by them is faster; a move's one line is its own sum)
        bounds = owner.searchsorted(np.arange(n + 1))
        table = {"s0": s0, "s1": s1, "p0": p0, "p1": p1, "d0": d0, "d1": d1, "peak": peak, "low": low, "v0": v0,
                 "v1": v1}
        written, seg_length = np.zeros(n), seg.tolist()
        for i, (x, y) in enumerate(zip(bounds.tolist(), bounds[1:].tolist())):
            if y - x >= 8:
                written[i] = seg[x:y].sum()
            elif y > x:  # numpy's sum of fewer than 8 values: in order, from 0 (lengths are >= 0)
                total = 0.0
                for length in seg_length[x:y]:
                    total += length
                written[i] = total
        self.pending.append(_timed_moves(cols, restart, table, bounds, written))
        self.last_s, self.last_p, self.last_turn = last_s, last_p, last_turn

    def _cut(self, groups: list[_Moves]) -> None:
        """Cut the lines of the moves of ``groups`` into pieces (see the class docstring), caps for all at once."""
        # (the moves' lines: each group's table rows, one run per group)
        cat = _gathered([_Pieces(g.table, int(g.bounds[0]), int(g.bounds[-1])) for g in groups], _LINE_COLUMNS)
        lines_all = np.concatenate([g.bounds[1:] - g.bounds[:-1] for g in groups]) if len(groups) > 1 else \
            groups[0].bounds[1:] - groups[0].bounds[:-1]
        has = lines_all > 0
        lines_of = lines_all[has]  # (the moves with lines)
        p0, p1 = cat["p0"], cat["p1"]
        top = (np.concatenate([g.top for g in groups]) if len(groups) > 1 else groups[0].top).repeat(lines_all)
        # F of a line is at most its move's cap (a line can reach into the next move's interval).
        d0, d1, peak = cat["d0"], cat["d1"], np.minimum(cat["peak"], top)
        v0, v1 = np.minimum(cat["v0"], top), np.minimum(cat["v1"], top)
        # Both caps in one evaluation: two-sided at rest and at the peak, and one-way (see below).
        low = np.minimum(cat["low"], top)
        tol = 1e-9
        rising = (v1 > v0) & (peak <= v1 * (1 + tol)) & (low >= v0 * (1 - tol))
        falling = (v0 > v1) & (peak <= v0 * (1 + tol)) & (low >= v1 * (1 - tol))
        sign = rising.astype(float) - falling
        loads = _LineLoads(self.machine, self.limits, p0, p1)  # the path coefficients once for both caps
        cap, one_way = loads.caps_two(peak, low, sign)
        table, bounds = self._pieces(lines_of, cat, p0, p1, d0, d1, v0, v1, peak, cap, one_way, sign)
        count = np.zeros(len(lines_all), np.intp)
        count[has] = np.diff(bounds)
        piece_bounds = np.concatenate([np.zeros(1, np.intp), count.cumsum()])
        start = 0
        for g in groups:
            n = len(g.lines)
            g.pieces, g.piece_bounds, g.loads = table, piece_bounds[start:start + n + 1], loads
            start += n

    def _pieces(self, lines_of: np.ndarray, cat: dict[str, np.ndarray], p0, p1, d0, d1,
                v0, v1, peak, cap, one_way, sign, kernel: bool = True) -> tuple[dict[str, np.ndarray], list[int]]:
        """The pieces of the lines ``cat`` of moves of ``lines_of`` lines each (none without; see
        :meth:`_cut`) as a table, and each move's first piece (and the end): by the compiled loop
        where there is one and ``kernel`` (the same floats; the tangents and the geometric grids
        stay numpy's), else in numpy."""
        lib = load_kernel() if kernel else None
        if lib is not None:
            return self._pieces_compiled(lib, lines_of, cat, p0, p1, d0, d1, v0, v1, peak, cap, one_way, sign)
        length = np.linalg.norm((p1 - p0)[:, :3], axis=1)
        # What Klipper's corner rule needs of each line at its start and end vertex (m/s^2).
        with np.errstate(divide="ignore", invalid="ignore"):
            need0 = np.where(length > 0, 2.0 * v0**2 * np.tan(0.5 * d0) / length, 0.0)
            need1 = np.where(length > 0, 2.0 * v1**2 * np.tan(0.5 * d1) / length, 0.0)
        # The rule applies to the piece next to each vertex: cutting an end piece off shortens the
        # piece at the other end, so the test is repeated with the lengths after the cut.
        cut = length >= MIN_CUT
        eps = np.minimum(END_PIECE, 0.25 * length)
        bound0 = bound1 = np.zeros(len(length), bool)
        for _ in range(2):
            first = length - eps * bound1
            last = length - eps * bound0
            bound0 = (need0 * length / np.maximum(first, 1e-12) * CORNER_MARGIN > cap) & (d0 > 0) & cut
            bound1 = (need1 * length / np.maximum(last, 1e-12) * CORNER_MARGIN > cap) & (d1 > 0) & cut
        # Where the profile only speeds up (or only slows down) along a line, the cap for that sign
        # between its lowest and highest speed is written, usually well above the two-sided one at
        # rest and at the peak; :meth:`release` checks it against what Klipper's plan does there
        # and writes the two-sided cap where that plan differs.
        one_way = np.maximum(cap, one_way)
        level0, level1 = grid_speed(v0), grid_speed(v1)
        # The pieces of every line at once: [end piece at its start], middle, [end piece at its end].
        count = 1 + bound0.astype(int) + bound1
        line = np.arange(len(length)).repeat(count)
        pos = np.arange(len(line)) - (count.cumsum() - count).repeat(count)
        end0 = bound0[line] & (pos == 0)
        end1 = bound1[line] & (pos == count[line] - 1)
        is_end = end0 | end1
        e, ln = eps[line], length[line]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = np.where(end0, e / ln, np.where(end1 | ~bound1[line], 1.0, 1.0 - e / ln))
            acc0 = CORNER_MARGIN * 2.0 * level0**2 * np.tan(0.5 * d0) / eps
            acc1 = CORNER_MARGIN * 2.0 * level1**2 * np.tan(0.5 * d1) / eps
        kind = np.where(is_end, END, np.where((bound0 & bound1)[line], MONO, 0))
        speed = np.where(end0, level0[line], np.where(end1, level1[line], peak[line]))
        accel = np.where(end0, acc0[line], np.where(end1, acc1[line], one_way[line]))
        accel_two = np.where(is_end, accel, cap[line])
        # E in proportion to the written length along each move.
        moves = len(lines_of)
        move_of_line = np.arange(moves).repeat(lines_of)
        first_line = move_of_line.searchsorted(np.arange(moves))
        cum = length.cumsum()
        before = np.where(first_line > 0, cum[np.maximum(first_line - 1, 0)], 0.0)
        total = cum[np.append(first_line[1:], len(length)) - 1] - before
        with np.errstate(divide="ignore", invalid="ignore"):
            frac_end = (cum - before[move_of_line]) / total[move_of_line]
        for i in (total <= 0).nonzero()[0]:  # no written length: by s instead
            x, y = first_line[i], first_line[i] + lines_of[i]
            s0, s1 = cat["s0"][x], cat["s1"][x:y]
            frac_end[x:y] = np.clip((s1 - s0) / (s1[-1] - s0), 0.0, 1.0) if s1[-1] > s0 else 1.0
        last_line = np.append(first_line[1:], len(length)) - 1
        frac_end[last_line] = 1.0
        frac_start = np.concatenate([[0.0], frac_end[:-1]])
        frac_start[first_line] = 0.0
        p0_line, p1_line = p0.take(line, axis=0), p1.take(line, axis=0)
        q = p0_line + u[:, None] * (p1_line - p0_line)
        q = np.where((u >= 1.0)[:, None], p1_line, self._written(q))
        g = q - self.gcode_offset
        table = {"xyz": (g[:, :3] * 1e3).round(3), "a_deg": np.degrees(g[:, 3]),
                 "frac": frac_start[line] + u * (frac_end[line] - frac_start[line]),
                 "feed": np.maximum((speed * 6e4 / FEED_STEP).round() * FEED_STEP, FEED_STEP),
                 "accel": grid_accel(accel), "accel_two": grid_accel(accel_two), "kind": kind,
                 "sign": np.where(is_end, 0.0, sign[line]), "tip": q,
                 "whole_line": np.where(count[line] == 1, line, -1)}  # its line in ``loads``, if it is one
        bounds = move_of_line[line].searchsorted(np.arange(moves + 1)).tolist()
        return table, bounds

    def _pieces_compiled(self, lib, lines_of, cat, p0, p1, d0, d1, v0, v1, peak, cap, one_way, sign):
        n, count = len(p0), len(lines_of)
        f64 = lambda x: np.ascontiguousarray(x, dtype=float)  # noqa: E731
        # tan(d0 / 2) and tan(d1 / 2), and the grid speeds of v0 and v1, each pair at once (numpy's
        # values, element by element; turns are finite: no warning to silence)
        tan = np.tan(np.multiply(0.5, np.concatenate([d0, d1])))  # (d0's, then d1's: the kernel's 2 x n)
        level = grid_speed(np.concatenate([v0, v1]))
        first_line = np.concatenate([np.zeros(1, np.intp), lines_of.cumsum()]).astype(np.intp, copy=False)
        size = 3 * n
        fout, iout = np.empty(2 * n + 13 * size), np.empty(2 * size + count + 1, np.intp)  # (see cut_pieces_packed)
        pieces = lib.cut_pieces_packed(n, count, first_line, f64(p0), f64(p1), *(f64(x) for x in (
            d0, d1, v0, v1, peak, cap, np.maximum(cap, one_way), sign, tan, level, cat["s0"], cat["s1"],
            self.gcode_offset)), MIN_CUT, END_PIECE, CORNER_MARGIN, CORNER_MARGIN * 2.0, FEED_STEP, END, MONO,
            fout, iout)
        rest = 2 * n + 3 * size
        xyz = fout[2 * n:rest].reshape(size, 3)[:pieces]
        a_deg, frac, feed = (fout[rest + k * size:rest + k * size + pieces] for k in range(3))
        accel, accel_two = grid_accel(fout[rest + 3 * size:rest + 5 * size].reshape(2, size)[:, :pieces])
        psign = fout[rest + 5 * size:rest + 5 * size + pieces]
        tip = fout[rest + 6 * size:].reshape(size, 4)[:pieces]
        table = {"xyz": xyz, "a_deg": a_deg, "frac": frac, "feed": feed, "accel": accel,
                 "accel_two": accel_two, "kind": iout[:pieces], "sign": psign, "tip": tip,
                 "whole_line": iout[size:size + pieces]}
        return table, iout[2 * size:].tolist()

    @staticmethod
    def _no_pieces() -> _Pieces:
        """The pieces of a move without lines."""
        return _Pieces({"xyz": np.zeros((0, 3)), "a_deg": np.zeros(0), "frac": np.zeros(0), "feed": np.zeros(0),
                        "accel": np.zeros(0), "accel_two": np.zeros(0), "kind": np.zeros(0, int),
                        "sign": np.zeros(0), "tip": np.zeros((0, 4)), "whole_line": np.zeros(0, int)}, 0, 0)

    def _pending_moves(self) -> tuple[list, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The pending moves (all cut), group by group: their pieces (one part per group, after
        the carried row), each move's piece count and E (mm), the moves that start from rest (a
        chain's start) with pieces, and the start of their first lines ((k, 4))."""
        groups = self.pending
        parts: list = [_Pieces(g.pieces, int(g.piece_bounds[0]), int(g.piece_bounds[-1])) for g in groups]
        if self.carry is not None:
            parts.insert(0, self.carry[0])
        if len(groups) == 1:
            g = groups[0]
            counts, e_delta, restart = g.piece_bounds[1:] - g.piece_bounds[:-1], g.e_delta, g.restart
        else:
            counts = np.concatenate([g.piece_bounds[1:] - g.piece_bounds[:-1] for g in groups])
            e_delta = np.concatenate([g.e_delta for g in groups])
            restart = np.concatenate([g.restart for g in groups])
        opens = (restart & (counts > 0)).nonzero()[0]
        tips, start = [], 0
        for g in groups:
            n = len(g.lines)
            at = opens[(opens >= start) & (opens < start + n)] - start
            if len(at):
                tips.append(g.table["p0"].take(g.bounds[at], axis=0))
            start += n
        open_tip = tips[0] if len(tips) == 1 else np.concatenate(tips) if tips else np.zeros((0, 4))
        return parts, counts, e_delta, opens, open_tip

    def _rows(self, kernel: bool = True) -> tuple[dict[str, np.ndarray], int]:
        """The pieces of the pending moves as rows of Klipper's move queue, after the last written
        piece (row 0 when there is one, ``base`` 1), with the lines that round to no motion left
        out (the writer skips them): positions (mm), E (mm), restarts, tip points (machine frame).
        By the compiled loop where there is one and ``kernel`` (the same floats), else in numpy."""
        lib = load_kernel() if kernel else None
        if lib is None:
            return self._rows_numpy()
        parts, counts, e_delta, opens, open_tip = self._pending_moves()
        rows = _gathered(parts, _ROW_KEYS)
        base = 1 if self.carry is not None else 0
        self._counts = counts  # (each move's pieces, for release)
        total = len(rows["frac"])
        floats, flags = np.empty(9 * total), np.empty(2 * total, np.uint8)
        e_start, e_end = floats[:total], floats[total:2 * total]
        tip_start, xyz_start = floats[2 * total:6 * total].reshape(total, 4), floats[6 * total:].reshape(total, 3)
        open_count = len(opens)
        if not open_count:  # (the kernel reads no row of these)
            opens, open_tip = np.zeros(1, np.intp), np.zeros((1, 4))
        if base:
            c = self.carry[0]
            carry = np.array([float(c["e_end"][0]), float(c["e_start"][0]), *c["tip_start"][0].tolist()])
        else:
            carry = np.zeros(6)
        lib.release_rows(total, base, len(counts), np.ascontiguousarray(counts, dtype=np.intp),
                         np.ascontiguousarray(e_delta, dtype=float), open_count,
                         np.ascontiguousarray(opens, dtype=np.intp), np.ascontiguousarray(open_tip, dtype=float),
                         *(np.ascontiguousarray(rows[k], dtype=float) for k in ("frac", "tip", "xyz")), carry,
                         float(self.e_written),
                         self.gcode_offset, floats, flags)
        rows.update(tip_start=tip_start, xyz_start=xyz_start, e_start=e_start, e_end=e_end,
                    restart=flags[:total].view(bool), moving=flags[total:].view(bool))
        return rows, base

    def _rows_numpy(self) -> tuple[dict[str, np.ndarray], int]:
        """:meth:`_rows` in numpy (the reference)."""
        parts, counts, e_delta, opens, open_tip = self._pending_moves()
        rows = _gathered(parts, _ROW_KEYS)
        base = 1 if self.carry is not None else 0
        self._counts = counts  # (each move's pieces, for release)
        count = np.asarray(counts, dtype=int)
        e0 = np.concatenate([[self.e_written], e_delta]).cumsum()[:-1]  # E written before each move (sequential)
        owner = np.arange(len(count)).repeat(count)
        e_end = np.concatenate([self.carry[0]["e_end"] if base else np.zeros(0),
                                e0[owner] + rows["frac"][base:] * e_delta[owner]])
        start_row = base + count.cumsum() - count
        restart = np.zeros(base + int(count.sum()), bool)
        restart[start_row[opens]] = True
        first = [(int(start_row[i]), tip) for i, tip in zip(opens, open_tip, strict=True)]
        tip_start = np.vstack([self.carry[0]["tip_start"] if base else rows["tip"][:1], rows["tip"][:-1]])
        e_start = np.concatenate([[self.e_written], e_end[:-1]])  # (the carry row starts at its own, below)
        if base:
            e_start[0] = self.carry[0]["e_start"][0]
        for r, tip in first:  # a chain's start: from its own first point, at rest
            tip_start[r] = tip
        xyz_start = ((tip_start[:, :3] - self.gcode_offset[:3]) * 1e3).round(3)
        rows.update(tip_start=tip_start, xyz_start=xyz_start, e_start=e_start, e_end=e_end, restart=restart)
        moving = np.any(xyz_start != rows["xyz"], axis=1)
        moving[:base] = True
        for j in (restart & ~moving).nonzero()[0]:
            nxt = moving[j:].nonzero()[0]
            if len(nxt):
                restart[j + nxt[0]] = True
        rows["moving"] = moving
        return rows, base

    def _junctions(self, r: dict[str, np.ndarray], feed: np.ndarray, accel: np.ndarray, kernel: bool = True):
        """Klipper's junction caps ((mm/s)^2, at each row's start), the rows' 2 d accel and their
        squared cruise caps, for the rows ``r`` written with ``feed`` (mm/min) and ``accel`` (mm/s^2).
        By the compiled loop where there is one and ``kernel``, else by the planner's own
        :func:`~speedopt.firmware.klipper._move_setup` and :func:`~speedopt.firmware.klipper._junction_caps`."""
        n = len(feed)
        pr = self.printer
        lib = load_kernel() if kernel else None
        if lib is not None:
            cap, delta, cruise = np.empty(n), np.empty(n), np.empty(n)
            ends = (np.ascontiguousarray(r[k], dtype=float) for k in ("xyz_start", "e_start", "xyz", "e_end"))
            lib.junction_table(n, *ends, np.ascontiguousarray(feed, dtype=float),
                               np.ascontiguousarray(accel, dtype=float), pr.max_velocity,
                               self.square_corner_velocity**2 * SQRT2_MINUS_1, pr.extrude_only_velocity,
                               pr.extrude_only_accel, pr.instant_corner_velocity, MIN_MOVE_MM, EXTRUDE_ONLY_ACCEL,
                               NO_JUNCTION_LIMIT, 0.0, cap, delta, cruise)  # (0 for NaN: the caps are finite)
            return cap, delta, cruise
        table = MoveTable(np.column_stack([r["xyz_start"], r["e_start"]]), np.column_stack([r["xyz"], r["e_end"]]),
                          np.zeros((n, 2)), feed / 60.0, np.full(n, pr.max_velocity), accel,
                          self.square_corner_velocity**2 * SQRT2_MINUS_1 / accel, accel, r["restart"],
                          np.zeros(n, int), pr)
        setup = _move_setup(table)
        return np.nan_to_num(_junction_caps(table, setup), nan=0.0), setup["delta_v2"], setup["max_cruise_v2"]

    @staticmethod
    def _level_plan(cap, delta, top, restart, base: int, carry: float, final: bool, kernel: bool = True) -> np.ndarray:
        """The largest profile through the junction caps with the rows' speed changes ``delta``
        ((mm/s)^2 per row; 0 for a row that must cruise): speed^2 at every row's start and at the end.
        By the compiled loop where there is one and ``kernel``."""
        n = len(cap)
        lib = load_kernel() if kernel else None
        if lib is not None:
            out = np.zeros(n + 1)
            lib.level_plan(n, *(np.ascontiguousarray(x, dtype=float) for x in (cap, delta, top)),
                           np.ascontiguousarray(restart, dtype=np.uint8), base, float(carry), int(final), out)
            return out
        cap, delta, top = cap.tolist(), delta.tolist(), top.tolist()
        f = [0.0] * (n + 1)
        f[base] = min(cap[base], carry) if base and not restart[base] else 0.0
        for j in range(base + 1, n):
            f[j] = 0.0 if restart[j] else min(cap[j], f[j - 1] + delta[j - 1])
        f[n] = 0.0 if final else min(top[n - 1], f[n - 1] + delta[n - 1])
        for j in range(n - 1, base - 1, -1):
            f[j] = min(f[j], f[j + 1] + delta[j])
        return np.array(f)

    @staticmethod
    def _klipper_profile(cap, delta, top, restart, base: int, carry: float, final: bool, free: bool = False,
                         kernel: bool = True):
        """Klipper's look-ahead over the rows (from row ``base``, which starts at most at ``carry``;
        at rest at the end if ``final``, else free): squared start, cruise and end speeds.  At a
        restart (a chain's start) the toolhead is at rest; with ``free`` the row before it may end
        and the chain start at any speed instead (the file goes on through a travel there, which
        Klipper need not stop at).  By the compiled loop where there is one and ``kernel``."""
        n = len(cap)
        lib = load_kernel() if kernel else None
        if lib is not None:
            out = [np.zeros(n) for _ in range(3)]
            f64 = [np.ascontiguousarray(x, dtype=float) for x in (cap, delta, top)]
            if lib.klipper_profile(n, *f64, np.ascontiguousarray(restart, dtype=np.uint8), base, float(carry),
                                   int(final), int(free), *out) != 0:
                raise MemoryError("firmware kernel: out of memory")
            return out[0], out[1], out[2]
        cap, delta, top = cap.tolist(), delta.tolist(), top.tolist()
        # Rows that can stop from any speed at once stand for what is not in the plan: the file
        # after the last row, and with ``free`` the travel before each restart.
        rows = []
        for j in range(base, n):
            if free and restart[j] and j > base:
                rows.append(-1)
            rows.append(j)
        if not final:
            rows.append(-1)
        ms, dl, tp = [], [], []
        for i, j in enumerate(rows):
            if j < 0:
                ms.append(min(tp[-1], ms[-1] + dl[-1]))
                dl.append(1e30)
                tp.append(1e30)
                continue
            if restart[j] or (i == 0 and not base):
                v2 = top[j] if free else 0.0  # free: the travel before it may run into it
            elif i == 0:
                v2 = min(cap[j], carry)
            else:
                v2 = min(cap[j], ms[-1] + dl[-1])
            ms.append(v2)
            dl.append(delta[j])
            tp.append(top[j])
        m = len(rows)
        s2, c2, e2 = [0.0] * m, [0.0] * m, [0.0] * m
        _flush_current(range(m), dl, dl, ms, ms, tp, s2, c2, e2)
        out = [np.zeros(n) for _ in range(3)]
        for i, j in enumerate(rows):
            if j >= 0:
                out[0][j], out[1][j], out[2][j] = s2[i], c2[i], e2[i]
        return out[0], out[1], out[2]

    def _row_loads(self, rows: dict[str, np.ndarray], r: dict[str, np.ndarray], idx: np.ndarray, maybe: np.ndarray,
                   base: int) -> _RowLoads:
        """The loads of the rows ``maybe`` (of ``r``, the moving rows ``idx`` of the pending
        pieces' ``rows`` after ``base`` carried ones, see :meth:`_rows`), each row's source and
        line there: a piece that is a whole line reuses the loads its line was cut with, the
        others are evaluated here."""
        sources: list[_LineLoads] = []  # each cut batch's loads, in order of first use
        seen: dict[int, int] = {}  # id of a cut batch's loads -> its number in ``sources``
        source, pieces = [-1], [base]  # per pending group (-1: none), after the carried rows
        for g in self.pending:
            if g.loads is None:
                source.append(-1)
            else:
                source.append(seen.setdefault(id(g.loads), len(sources)))
                if source[-1] == len(sources):
                    sources.append(g.loads)
            pieces.append(int(g.piece_bounds[-1] - g.piece_bounds[0]))
        batch = np.array(source).repeat(pieces)
        line = rows["whole_line"]  # (-1 on the carried row)
        line = np.where(batch < 0, -1, line)  # (a move without loads has no lines of its own)
        batch, line = batch[idx[maybe]], line[idx[maybe]]
        batch[line < 0] = -1
        uses = [(s, use) for s, use in ((s, (batch == i).nonzero()[0]) for i, s in enumerate(sources)) if len(use)]
        fresh = (batch < 0).nonzero()[0]
        slot = np.full(len(r["kind"]), -1)
        used, before = [], 0  # (the sources' lines one after another: the lines of those before)
        for s, use in uses:
            slot[maybe[use]] = line[use] + before if before else line[use]
            used.append(s)
            before += s.n
        if len(fresh):
            slot[maybe[fresh]] = np.arange(before, before + len(fresh))
            used.append(_LineLoads(self.machine, self.limits, r["tip_start"][maybe[fresh]], r["tip"][maybe[fresh]]))
        return _RowLoads(used, slot, [line[use] for _, use in uses], [use for _, use in uses], fresh, maybe,
                         self.machine, self.limits)

    def _violations(self, r: dict[str, np.ndarray], kind, accel, s2, c2, e2, base: int,
                    loads: tuple[_LineLoads | None, np.ndarray]) -> tuple:
        """Rows where Klipper's plan breaks the encoding: end pieces that change speed, and lines
        whose acceleration above their two-sided cap breaks a limit at the speeds and sign Klipper
        gives them there (``s2``, ``c2``, ``e2``: the lowest start, highest cruise and lowest end
        speed^2 of each row over the plans that may happen).  ``loads``: the loads of the rows
        that may be checked, and each row's place among them."""
        end_bad = (kind == END) & ((c2 > s2) | (c2 > e2))
        end_bad[:base] = False
        line_bad = np.zeros(len(kind), bool)
        check = (kind != END) & (accel > r["accel_two"])
        check[:base] = False
        up, down = (check & (c2 > s2)).nonzero()[0], (check & (c2 > e2)).nonzero()[0]
        j = np.concatenate([up, down])  # speeding up from the start, slowing down to the end: one evaluation
        if len(j):
            rows, slot = loads
            low = np.sqrt(np.concatenate([s2[up], e2[down]])) * 1e-3
            sign = np.concatenate([np.ones(len(up)), -np.ones(len(down))])
            good = rows.holds_lines(slot[j], np.sqrt(c2[j]) * 1e-3, low, sign, accel[j] * 1e-3)
            line_bad[j[~good]] = True
        return end_bad, line_bad

    def _rounds(self, r: dict[str, np.ndarray], kind: np.ndarray, accel: np.ndarray, base: int, final: bool,
                carry_p: float, carry_k: float, loads: tuple[_LineLoads, np.ndarray], kernel: bool = True) -> tuple:
        """:meth:`release`'s rounds on the rows ``r``: F and the accelerations written, the level
        plan (speed^2 at each row's start and the end) and the lowest end speed^2 of Klipper's
        plans of the last round.  By one compiled call where there is a compiled kernel and
        ``kernel`` (the same floats; the numpy code where a check is not decided by the caps)."""
        lib = load_kernel() if kernel else None
        if lib is not None:
            out = self._rounds_compiled(lib, r, kind, accel, base, final, carry_p, carry_k, loads)
            if out is not None:
                return out
        if isinstance(loads, _RowLoads):  # (the reference reads one table)
            loads = loads.joined()
        end_cap = np.full(len(kind), np.inf)
        is_end = kind == END
        mono = (kind == MONO).nonzero()[0]
        for attempt in range(MAX_ROUNDS):
            if attempt == MAX_ROUNDS - 1:  # the last attempt: every line at its two-sided cap
                accel = np.where(kind == END, accel, r["accel_two"])
            cap, delta, top = self._junctions(r, np.minimum(r["feed"], end_cap), accel)
            v2 = self._level_plan(cap, delta * np.where(is_end, 0.0, PLAN_SHARE), top, r["restart"], base,
                                  carry_p, final)
            # F of an end piece: its planned speed, rounded down as written (1e-9 relative: the
            # level can be a written F read back, squared and rooted); of a one-way middle
            # piece: the higher of its two levels.
            feed = r["feed"].copy()
            level = np.floor(np.sqrt(v2[:-1]) * (60.0 / FEED_STEP) * (1 + 1e-9)) * FEED_STEP
            feed[is_end] = np.maximum(np.minimum(level[is_end], end_cap[is_end]), FEED_STEP)
            feed[mono] = np.maximum(feed[mono - 1], feed[mono + 1])
            cap, delta, top = self._junctions(r, feed, accel)
            # Klipper's plan, with a stop at every chain's start and end, and with the travels
            # there (not in the plan) free: the realised plan lies between the two, and both
            # bound what is checked.
            stop = self._klipper_profile(cap, delta, top, r["restart"], base, carry_k, final)
            if final or not base or r["restart"].any():
                s2, c2, e2 = self._klipper_profile(cap, delta, top, r["restart"], base, carry_k, False, free=True)
                s2, c2, e2 = np.minimum(s2, stop[0]), np.maximum(c2, stop[1]), np.minimum(e2, stop[2])
            else:  # no chain starts or ends here: the two plans are one
                s2, c2, e2 = stop
            end_bad, line_bad = self._violations(r, kind, accel, s2, c2, e2, base, loads)
            if not (end_bad.any() or line_bad.any()):
                break
            low = np.sqrt(np.minimum(s2, e2)[end_bad]) * (60.0 / FEED_STEP)
            end_cap[end_bad] = np.maximum(np.floor(low) * FEED_STEP - FEED_STEP, FEED_STEP)
            accel = np.where(line_bad, r["accel_two"], accel)
        return feed, accel, v2, e2

    def _round_constants(self) -> np.ndarray:
        """The printer's settings, the rounds' steps and the limits as :meth:`_rounds_compiled` passes
        them (one block: 9, 4 and 9 values), kept for the last limits, friction, printer and square
        corner velocity (every chain's encoder of a run asks with the same)."""
        limits = _with_margin(self.limits)  # (the loads' limits: every _LineLoads of this encoder has them)
        key = (limits, self.machine.friction, self.printer, self.square_corner_velocity)
        if _ROUND_CONSTANTS and all(a is b for a, b in zip(_ROUND_CONSTANTS[0][:3], key[:3], strict=True)) \
                and _ROUND_CONSTANTS[0][3] == key[3]:
            return _ROUND_CONSTANTS[1]
        pr = self.printer
        printer = np.array([pr.max_velocity, self.square_corner_velocity**2 * SQRT2_MINUS_1,
                            pr.extrude_only_velocity, pr.extrude_only_accel, pr.instant_corner_velocity,
                            MIN_MOVE_MM, EXTRUDE_ONLY_ACCEL, NO_JUNCTION_LIMIT, 0.0])
        steps = np.array([PLAN_SHARE, FEED_STEP, 60.0 / FEED_STEP, 1 + 1e-9])
        _ROUND_CONSTANTS[:] = [key, np.concatenate([printer, steps, _limit_values(limits, self.machine.friction)])]
        return _ROUND_CONSTANTS[1]

    def _rounds_compiled(self, lib, r, kind, accel, base, final, carry_p, carry_k, loads: _RowLoads) -> tuple | None:
        n = len(kind)
        constants = self._round_constants()
        both = bool(final or not base or r["restart"].any())
        out = np.empty(6 * n + 1)  # feed, accel, v2 (n + 1), s2, c2, e2: one block
        f64 = lambda x: np.ascontiguousarray(x, dtype=float)  # noqa: E731
        made = lib.release_rounds(n, *(f64(r[k]) for k in ("xyz_start", "e_start", "xyz", "e_end", "feed")), f64(accel),
                                  f64(r["accel_two"]), np.ascontiguousarray(kind, dtype=np.intp),
                                  np.ascontiguousarray(r["restart"], dtype=np.uint8), constants, base, float(carry_p),
                                  float(carry_k), int(final), int(both), MAX_ROUNDS, END, MONO, len(loads.sources),
                                  loads.block(), np.ascontiguousarray(loads.slot, dtype=np.intp), out)
        if made == -1:
            raise MemoryError("firmware kernel: out of memory")
        return None if made < 0 else (out[:n], out[n:2 * n], out[2 * n:3 * n + 1], out[5 * n + 1:])

    def release(self, final: bool) -> dict[int, PolylineEntry]:
        """The entries of the moves whose levels are final (all of them with ``final``: the chain ends).

        The end pieces' F is planned (:meth:`_level_plan`), then Klipper's look-ahead is run on
        the lines as they will be written (:meth:`_klipper_profile`) and checked
        (:meth:`_violations`): an end piece that would change speed gets a lower F, a line whose
        one-way cap does not hold for what Klipper does there gets its two-sided cap, and the
        plan is made again, until no row breaks the encoding.  (The kernel's switch is read once
        for the whole release.)"""
        hold_kernel()
        try:
            return self._release(final)
        finally:
            release_kernel()

    def _release(self, final: bool) -> dict[int, PolylineEntry]:
        """:meth:`release` (the kernel's switch held)."""
        self._geometry()
        pending = self.pending
        lengths = pending[0].length if len(pending) == 1 else list(chain.from_iterable(g.length for g in pending))
        total = sum(lengths)
        if not pending or (not final and total < 2 * TAIL):
            return {}
        new = [g for g in pending if g.pieces is None]  # (the groups timed since the last cut: the last ones)
        if new:
            self._cut(new)
        count, tail = len(lengths), 0.0
        while not final and count > 0 and tail < TAIL:
            count -= 1
            tail += lengths[count]
        if count == 0:
            return {}
        rows, base = self._rows()
        idx = rows["moving"].nonzero()[0]
        # (every row moves, as a rule: then the rows themselves, which nothing below changes)
        r = dict(rows) if len(idx) == len(rows["moving"]) else {k: v.take(idx, axis=0) for k, v in rows.items()}
        kind, accel = r["kind"].copy(), r["accel"].copy()
        feed = r["feed"].copy()
        if len(idx) > base:
            carry_p, carry_k = (self.carry[1], self.carry[2]) if base else (0.0, 0.0)
            # The rows :meth:`_violations` may check (their accelerations only fall to the two-sided
            # caps, which are not checked): their path coefficients once for every round.
            maybe = ((kind != END) & (accel > r["accel_two"]) & (np.arange(len(kind)) >= base)).nonzero()[0]
            loads = self._row_loads(rows, r, idx, maybe, base)
            feed, accel, v2, e2 = self._rounds(r, kind, accel, base, final, carry_p, carry_k, loads)
        full_feed, full_accel = rows["feed"].copy(), rows["accel"].copy()
        full_feed[idx], full_accel[idx] = feed, accel
        # Every released point as a tuple of plain floats at once (frac, x, y, z, A, F, accel): the
        # rows of the moves released (the tail's are made again at the next release).
        bounds = np.concatenate([np.zeros(1, np.intp), self._counts[:count].cumsum()]).tolist()
        end = base + bounds[-1]
        xyz = rows["xyz"][base:end]
        points = list(zip(rows["frac"][base:end].tolist(), xyz[:, 0].tolist(), xyz[:, 1].tolist(),
                          xyz[:, 2].tolist(), rows["a_deg"][base:end].tolist(), full_feed[base:end].tolist(),
                          full_accel[base:end].tolist()))
        released = self._take(count)
        lines = released[0].lines if len(released) == 1 else list(chain.from_iterable(g.lines for g in released))
        durations = released[0].durations if len(released) == 1 else \
            list(chain.from_iterable(g.durations for g in released))
        out = _entries(lines, points, bounds, durations)
        e_written = self.e_written
        for g in released:  # (move by move, in order, as the rows' E was summed)
            for e_delta in g.e_delta.tolist():
                e_written += e_delta
        self.e_written = e_written
        j = bounds[-1] + base
        written = idx[(idx >= base) & (idx < j)]
        if len(written):  # the last written line that moves carries the plans on
            last = int(written[-1])
            c = int(idx.searchsorted(last))
            row = {key: rows[key][last:last + 1] for key in ("xyz", "a_deg", "frac", "sign", "tip", "tip_start",
                                                             "e_start", "e_end")}
            row.update(feed=full_feed[last:last + 1], accel=full_accel[last:last + 1],
                       accel_two=full_accel[last:last + 1], kind=np.zeros(1, int), whole_line=np.full(1, -1))
            self.carry = (row, float(v2[c + 1]), float(e2[c]))
        return out

    def _take(self, count: int) -> list[_Moves]:
        """The first ``count`` pending moves, group by group, taken off the pending ones."""
        taken, pending = [], self.pending
        while count:
            g = pending[0]
            n = len(g.lines)
            if n <= count:
                taken.append(pending.pop(0))
                count -= n
            else:
                taken.append(_Moves(g.lines[:count], g.durations[:count], g.e_delta[:count], g.restart[:count],
                                    g.table, g.bounds[:count + 1], g.length[:count], g.top[:count], g.pieces,
                                    g.piece_bounds[:count + 1], g.loads))
                pending[0] = g.after(count)
                count = 0
        return taken


DESIGN_SPEED = 0.5  # m/s: chord junctions up to this speed are not limited by the square corner velocity


def chord_scv(chord_angle: float, speed: float = DESIGN_SPEED) -> float:
    """Square corner velocity (mm/s) under which Klipper's junction-deviation rule does not bind at
    ``speed`` (m/s) on chords turning ``chord_angle`` (rad) each."""
    c = math.cos(0.5 * chord_angle)
    r_jd = c / (1.0 - c)
    return math.ceil(speed * 1e3 / math.sqrt(r_jd * (math.sqrt(2.0) - 1.0)))


def klipper_prologue(printer, chord_angle: float) -> list[str]:
    """Settings the encoding needs, at the start of the file (both Klipper versions: each ignores
    the other's parameter)."""
    top = max(printer.max_accel, 1e6)
    return ["; speedopt --firmware klipper: chords on the blends, F = peak speed, M204 S per line",
            f"SET_VELOCITY_LIMIT MINIMUM_CRUISE_RATIO=0 ACCEL_TO_DECEL={top:.0f} "
            f"SQUARE_CORNER_VELOCITY={chord_scv(chord_angle):.0f}"]


def klipper_epilogue(printer) -> list[str]:
    """The printer.cfg values back, at the end of the file."""
    a2d = printer.max_accel_to_decel if printer.max_accel_to_decel is not None else 0.5 * printer.max_accel
    return ["; speedopt: the printer's own limits back",
            f"SET_VELOCITY_LIMIT ACCEL={printer.max_accel:g} ACCEL_TO_DECEL={a2d:g} "
            f"SQUARE_CORNER_VELOCITY={printer.square_corner_velocity:g} "
            f"MINIMUM_CRUISE_RATIO={printer.minimum_cruise_ratio:g}"]


def travel_entries(machine: Machine, limits: Limits, start: np.ndarray, end: np.ndarray, laws,
                   offset: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> list[PolylineEntry]:
    """Straight travels (tip start/end (n, 4) in machine coordinates, m and rad), each written as
    one line (G-code coordinates: minus ``offset``): F = the peak speed of its planned law, the
    acceleration the lower of the law's own peak (checked along the whole line) and the drives'
    cap along it (one evaluation for all of them)."""
    if len(laws) == 0:
        return []
    stacked = StackedLaws.of(list(laws))
    if stacked is not None:  # every law's 65 samples in one pass (the same arithmetic as law.state)
        n = len(laws)
        _, sd, sdd = stacked.state(np.arange(n).repeat(65), linspaces(stacked.duration, 65).ravel())
        peak_v, peak_a = sd.reshape(n, 65).max(axis=1), np.abs(sdd).reshape(n, 65).max(axis=1)
    else:
        peak_v, peak_a = np.zeros(len(laws)), np.zeros(len(laws))
        for i, law in enumerate(laws):
            state = law.state(np.linspace(0.0, law.duration, 65))
            peak_v[i], peak_a[i] = float(np.max(state[1])), float(np.max(np.abs(state[2])))
    cap = accel_caps(machine, limits, start, end, peak_v)
    acc = grid_accel(np.where(peak_a > 0, np.minimum(cap, peak_a), cap))
    g = end[:, :3] - np.asarray(offset)[None, :]
    return [PolylineEntry(((1.0, float(x * 1e3), float(y * 1e3), float(z * 1e3), math.degrees(th),
                            max(float(v) * 6e4, 1e-3), float(a)),), float(law.duration))
            for (x, y, z), th, v, a, law in zip(g, end[:, 3], peak_v, acc, laws, strict=True)]
