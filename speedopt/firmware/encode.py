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
  that every drive allows, with either sign along the line's direction, at both of its ends, at
  rest and at F: force, power and drive acceleration, from the exact path coefficients of the
  inverse dynamics (``Dynamics.path_coefficients``) and the friction model, rounded down to a
  geometric grid so that the value changes rarely.

SI inside; the entry handed to the writer (:class:`PolylineEntry`) is in G-code units.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..dynamics import dynamics_for
from ..kinematics import pose_from_tip
from ..machine import Limits, Machine
from ..paths.base import ROTATION_RADIUS
from ..paths.blend import ARC, SegmentPath
from ..paths.concat import ConcatPath
from .klipper import SQRT2_MINUS_1, KlipperSettings, MoveTable, _junction_caps, _move_setup

DEFAULT_CHORD_ANGLE_DEG = 10.0
ACCEL_GRID = 1.05  # accelerations are rounded down to powers of this ratio
MIN_ACCEL = 0.05  # m/s^2: floor of a written acceleration (Klipper needs > 0)
BISECT_STEPS = 9  # on a log scale from MIN_ACCEL to MAX_ACCEL: 1.7 % steps, finer than ACCEL_GRID
MAX_ACCEL = 500.0  # m/s^2: upper end of the search
SPEED_GRID = 1.005  # cruise speeds of cut lines are rounded down to powers of this ratio
CORNER_MARGIN = 1.5  # an end piece's acceleration is this much above what the corner rule needs
END_PIECE = 0.5e-3  # m: longest cruising end piece of a cut line (a quarter of the line at most)
MIN_CUT = 0.2e-3  # m: shorter lines are not cut (their rounded pieces would turn)
BAND = 1.3  # a long line is cut (collinearly) where the profile's speed moves by this ratio ...
BAND_PIECE = 1.0e-3  # m: ... into pieces no shorter than this, each with its own cap
JOINT_STEP = 1e-12  # m: how far inside a move its ends are evaluated
VERTEX_EPS = 1e-9  # m of s: a vertex or joint this close to a move's end is at its end
MIN_PIECE = 0.01e-3  # m: a polygon side is not cut at a move's end closer than this to its ends
MIN_CHORD = 0.05e-3  # m: shortest full chord of a blend polygon (3-decimal coordinates)


@dataclass(frozen=True)
class PolylineEntry:
    """A move written as a polyline: ``points`` are (fraction of the move's E at the point,
    x, y, z mm, A deg, F mm/min, accel mm/s^2), in order; the last is where the move's lines end.
    ``duration`` (s) is speedopt's time for the move: what the written lines are meant to take."""

    points: tuple[tuple[float, float, float, float, float, float, float], ...]
    duration: float = 0.0

    @property
    def peak_feed(self) -> float:
        """The highest F written (mm/min; 0 for no lines)."""
        return max((p[5] for p in self.points), default=0.0)


def _segment_tables(path) -> list[tuple[SegmentPath, float]]:
    if isinstance(path, ConcatPath):
        return [(p, float(o)) for p, o in zip(path.parts, path.offsets[:-1], strict=True)]
    return [(path, 0.0)]


def chord_count(turn: float, radius: float, chord_angle: float, min_chord: float) -> int:
    """Vertices of the circumscribed polygon of an arc turning ``turn`` (rad) at ``radius`` (m).

    Each vertex turns at most ``chord_angle``, unless the full chords (``2 r tan(d/2)``) would be
    shorter than ``min_chord``: 3-decimal coordinates would turn such a chord's direction.  A
    turn of more than one chord angle keeps at least two vertices, so that Klipper's
    "approximated centripetal" rule on the short sides gives the blend's own speed ``v^2 = a r``
    (one vertex is the slicer's sharp corner, taken at the square corner velocity)."""
    d_max = max(chord_angle, 2.0 * math.atan(min_chord / (2.0 * radius)) if radius > 0 else math.pi)
    n = max(1, math.ceil(turn / d_max - 1e-9))
    return max(n, 2) if turn > chord_angle else n


def polygon_vertices(path, chord_angle: float, tolerance: float, original_arcs: bool = True,
                     min_chord: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vertices of the circumscribed polygons of every circular segment of ``path`` (a blended
    path or a concatenation of them): s in the path's own coordinate (the middle of the arc
    piece each vertex stands for), (n, 4) tip x, y, z m and theta rad, and the turn (rad) at each."""
    out_s, out_p, out_d = [], [], []
    for sp, off in _segment_tables(path):
        arcs = np.flatnonzero((sp.kind == ARC) & (sp.seg_length > 0) & (np.abs(sp._omega) > 0))
        for i in arcs:
            length, w, r = float(sp.seg_length[i]), float(sp._omega[i]), float(sp._r[i])
            turn = abs(w) * length
            d_max = chord_angle
            if r > 0 and original_arcs and r * (1 / math.cos(d_max / 2) - 1) > 0.5 * tolerance:
                d_max = 2 * math.acos(1 / (1 + 0.5 * tolerance / r))
            n = chord_count(turn, r, d_max, min_chord)
            d = turn / n
            sl = (np.arange(n) + 0.5) * (length / n)
            phi = sp._phi0[i] + w * sl
            rad = (sp._r[i] + sp._rr[i] * sl) / math.cos(d / 2)
            q = sp._c[i] + rad[:, None] * (np.cos(phi)[:, None] * sp._e1[i] + np.sin(phi)[:, None] * sp._e2[i]) \
                + sp._v[i] * sl[:, None]
            q[:, 3] /= ROTATION_RADIUS
            out_s.append(off + sp.s0[i] + sl)
            out_p.append(q)
            out_d.append(np.full(n, d))
    if not out_s:
        return np.zeros(0), np.zeros((0, 4)), np.zeros(0)
    s, p, d = np.concatenate(out_s), np.vstack(out_p), np.concatenate(out_d)
    order = np.argsort(s, kind="stable")
    return s[order], p[order], d[order]


def inside_arc(path, s: float, eps: float = 1e-12) -> bool:
    """True if ``s`` lies inside a circular segment or at a join between two of them."""
    for sp, off in _segment_tables(path):
        local = s - off
        if local < -eps or local > sp.length + eps:
            continue
        i = int(np.clip(np.searchsorted(sp.s0, local, side="right") - 1, 0, len(sp.s0) - 1))
        if sp.kind[i] == ARC and sp.s0[i] + eps < local < sp.s0[i] + sp.seg_length[i] - eps:
            return True
        at_start = abs(local - sp.s0[i]) <= eps
        if at_start and i > 0 and sp.kind[i] == ARC and sp.kind[i - 1] == ARC:
            return True
        return False
    return False


def accel_caps(machine: Machine, limits: Limits, p0: np.ndarray, p1: np.ndarray, v: np.ndarray,
               v_low: np.ndarray | None = None, sign: np.ndarray | None = None) -> np.ndarray:
    """Largest acceleration (m/s^2) along each straight line p0 -> p1 (tip x, y, z m, theta rad;
    (n, 4) each) that every drive allows with either sign, at both ends and its middle, at rest
    and at speed v (m/s): a Klipper trapezoid on the line stays within every limit.  ``v_low``
    (m/s) replaces rest as the lower speed and ``sign`` (+1 speeding up, -1 slowing down, 0
    either) restricts the sign, for a piece whose speed only moves one way between the two."""
    n = len(p0)
    if n == 0:
        return np.zeros(0)
    d = p1 - p0
    ln = np.linalg.norm(d[:, :3], axis=1)
    dp = np.divide(d, ln[:, None], out=np.zeros_like(d), where=ln[:, None] > 0)
    tip = np.vstack([p0, p1, 0.5 * (p0 + p1)])
    dtip = np.vstack([dp, dp, dp])
    pose, pose_d, pose_dd = pose_from_tip(machine, [tip, dtip, np.zeros_like(tip)])
    dyn = dynamics_for(machine)
    a, b, c, na, nb, nc, k, k2 = dyn.evaluate(dyn.path_coefficients, pose, pose_d, pose_dd)
    fr = machine.friction
    vv = np.concatenate([v, v, v])
    m = 3 * n
    low = np.zeros((m, 1)) if v_low is None else np.concatenate([v_low, v_low, v_low])[:, None]
    sg = np.zeros(m) if sign is None else np.concatenate([sign, sign, sign]).astype(float)

    # The speed terms do not depend on the acceleration searched for: computed once per speed.
    by_speed = []
    for sd in (low, vv[:, None]):
        qd = k * sd
        by_speed.append((b * sd**2, nb * sd**2, qd, np.tanh(qd / fr.sign_velocity_scale), fr.viscous * qd,
                         k2 * sd**2))

    def ok(acc: np.ndarray) -> np.ndarray:
        good = np.ones(m, bool)
        for direction in (1.0, -1.0):
            use = sg * direction >= 0  # this sign matters for the line
            sdd = direction * acc[:, None]
            for b_sd2, nb_sd2, qd, sign_qd, viscous_qd, k2_sd2 in by_speed:
                nv = (na * sdd + nb_sd2 + nc).reshape(-1, 4, 3)
                f = a * sdd + b_sd2 + c + (fr.coulomb + fr.normal_coefficient * np.linalg.norm(nv, axis=2)) * \
                    sign_qd + viscous_qd
                qdd = k * sdd + k2_sd2
                fine = np.ones(m, bool)
                if limits.force is not None:
                    fine &= np.all(np.abs(f) <= limits.force, axis=1)
                if limits.power is not None:
                    fine &= np.all(np.abs(f * qd) <= limits.power, axis=1)
                if limits.acceleration is not None:
                    fine &= np.all(np.abs(qdd) <= limits.acceleration, axis=1)
                good &= fine | ~use
        return good

    # Bisection on a log scale: the written value is rounded down to a 5 % grid anyway.
    lo, hi = np.full(m, math.log(MIN_ACCEL)), np.full(m, math.log(MAX_ACCEL))
    for _ in range(BISECT_STEPS):
        mid = 0.5 * (lo + hi)
        g = ok(np.exp(mid))
        lo, hi = np.where(g, mid, lo), np.where(g, hi, mid)
    cap = np.exp(np.minimum(np.minimum(lo[:n], lo[n:2 * n]), lo[2 * n:]))
    # A line too short to have a direction gets the smallest cap of the others (it moves nowhere).
    return np.where(ln > 0, cap, cap[ln > 0].min() if (ln > 0).any() else MIN_ACCEL)


def _floor_to_grid(x: np.ndarray, ratio: float) -> np.ndarray:
    """``x`` (> 0) rounded down to a power of ``ratio``."""
    return ratio ** np.floor(np.log(x) / math.log(ratio) + 1e-9)


def grid_accel(accel_m_s2: np.ndarray) -> np.ndarray:
    """Accelerations rounded down to the geometric grid, in mm/s^2 (whole numbers)."""
    return np.floor(_floor_to_grid(np.maximum(np.asarray(accel_m_s2) * 1e3, MIN_ACCEL * 1e3), ACCEL_GRID))


def grid_speed(v: np.ndarray) -> np.ndarray:
    """Speeds (m/s) rounded down to the geometric grid of :data:`SPEED_GRID`: the cruise speed of
    a run of lines that Klipper must not change (see :class:`ChainEncoder`)."""
    return _floor_to_grid(np.maximum(np.asarray(v, dtype=float), 1e-6), SPEED_GRID)


def peak_speeds(S: np.ndarray, V: np.ndarray, s0: np.ndarray, s1: np.ndarray) -> np.ndarray:
    """The peak of the profile V(S) over each [s0, s1] (m/s), ends interpolated."""
    v0, v1 = np.interp(s0, S, V), np.interp(s1, S, V)
    out = np.maximum(v0, v1)
    i0, i1 = np.searchsorted(S, s0, "right"), np.searchsorted(S, s1, "left")
    for j in np.flatnonzero(i1 > i0):
        out[j] = max(out[j], float(V[i0[j]:i1[j]].max()))
    return out


def band_split(S: np.ndarray, V: np.ndarray, s0: np.ndarray, s1: np.ndarray, p0: np.ndarray, p1: np.ndarray,
               d0: np.ndarray, d1: np.ndarray):
    """Lines longer than two :data:`BAND_PIECE` cut collinearly where the profile V(S) crosses a
    power of :data:`BAND` (pieces no shorter than ``BAND_PIECE``): each piece then gets the cap of
    its own speed range (the power limit makes the cap fall with speed).  Interior joins turn 0."""
    out = ([], [], [], [], [], [])
    for j in range(len(s0)):
        cuts = []
        if s1[j] - s0[j] > 2 * BAND_PIECE:
            i0, i1 = np.searchsorted(S, s0[j], "right"), np.searchsorted(S, s1[j], "left")
            if i1 > i0 + 1:
                lv = np.floor(np.log(np.maximum(V[i0:i1], 1e-4)) / math.log(BAND))
                last = s0[j]
                for k in np.flatnonzero(np.diff(lv) != 0) + 1:
                    c = float(S[i0 + k])
                    if c - last >= BAND_PIECE and s1[j] - c >= BAND_PIECE:
                        cuts.append(c)
                        last = c
        ends = [*cuts, float(s1[j])]
        starts = [float(s0[j]), *cuts]
        for k, (a, b) in enumerate(zip(starts, ends, strict=True)):
            u0, u1 = (a - s0[j]) / (s1[j] - s0[j]), (b - s0[j]) / (s1[j] - s0[j])
            out[0].append(a)
            out[1].append(b)
            out[2].append(p0[j] + u0 * (p1[j] - p0[j]))
            out[3].append(p0[j] + u1 * (p1[j] - p0[j]) if k < len(cuts) else p1[j])
            out[4].append(d0[j] if k == 0 else 0.0)
            out[5].append(d1[j] if k == len(cuts) else 0.0)
    return (np.array(out[0]), np.array(out[1]), np.array(out[2]), np.array(out[3]), np.array(out[4]),
            np.array(out[5]))


END, MONO = 1, 2  # piece kinds: a cruising end piece at a vertex; a middle piece between two of them
PLAN_SHARE = 0.98  # share of a piece's acceleration the level plan uses (slack for F written rounded down)
TAIL = 0.05  # m: the last moves of this length wait for the next release (their levels need what follows)
FEED_STEP = 0.1  # mm/min: the resolution of a written F


@dataclass
class _MoveLines:
    """A move's written lines (chain s m; written tip points, machine frame m and rad), and the
    pieces they are cut into (filled when the move is first planned)."""

    line: int
    duration: float
    e_delta: float  # mm
    restart: bool  # the toolhead starts this move from rest (a chain's start)
    s0: np.ndarray
    s1: np.ndarray
    p0: np.ndarray
    p1: np.ndarray
    d0: np.ndarray
    d1: np.ndarray
    peak: np.ndarray
    v0: np.ndarray
    v1: np.ndarray
    length: float = 0.0  # m, written
    pieces: dict[str, np.ndarray] | None = None


class ChainEncoder:
    """Builds the :class:`PolylineEntry` of each move of one chain's (or batch's) timed path.

    ``set_path(path, offset, has_arcs, valid_end)``: the blended path of the moves to come;
    ``add(line, a, b, e_delta, S, T, V)``: a move is timed; ``release(final)``: the
    entries of the moves whose lines are final.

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
                 printer: KlipperSettings | None = None):
        self.machine, self.limits, self.tolerance, self.chord_angle = machine, limits, tolerance, chord_angle
        self.printer = (printer or KlipperSettings()).updated(lookahead="current")
        self.square_corner_velocity = chord_scv(chord_angle)  # mm/s, as the prologue sets it
        self.gcode_offset = np.array([*gcode_offset, 0.0])  # machine minus G-code coordinates (m)
        self.path, self.offset = None, 0.0
        self.vs, self.vp, self.vd = np.zeros(0), np.zeros((0, 4)), np.zeros(0)
        self.paths: list[tuple] = []  # (path, offset, vertex s, points, turns, valid end), oldest first
        self.last_s: float | None = None
        self.last_p: np.ndarray | None = None  # as written
        self.last_turn = 0.0  # turn (rad) at the last written vertex
        self.pending: list[_MoveLines] = []
        self.carry: tuple[dict[str, np.ndarray], float] | None = None  # last written piece, its end speed^2
        self.e_written = 0.0  # mm of E of the released moves (the planner sees differences only)
        self.boundary_drops = 0  # releases whose plan could not keep the speed left by the last one

    @property
    def first_pending_line(self) -> float:
        """The line of the first move whose entry is not released yet (inf: none)."""
        return self.pending[0].line if self.pending else math.inf

    def reset(self) -> None:
        """Forget the moves not released (their chain is timed again another way)."""
        self.pending.clear()
        self.carry, self.last_s, self.last_p, self.last_turn = None, None, None, 0.0

    def set_path(self, path, offset: float, has_arcs: bool, valid_end: float = math.inf) -> None:
        """The blended path of the moves to come (chain s = path s + ``offset``); its geometry is
        the chain's up to ``valid_end`` (chain s: a long chain's part ends at its last move's
        start), and the moves before that are still read from the path before it."""
        s, p, d = polygon_vertices(path, self.chord_angle, self.tolerance, has_arcs, MIN_CHORD)
        self.paths.append((path, offset, s + offset, p, d, valid_end))

    def _use_path(self, b: float) -> None:
        """The oldest path whose geometry holds up to ``b`` (chain s) is the one to read."""
        while len(self.paths) > 1 and b > self.paths[0][5] + JOINT_STEP:
            self.paths.pop(0)
        self.path, self.offset, self.vs, self.vp, self.vd, _ = self.paths[0]

    def _written(self, p: np.ndarray) -> np.ndarray:
        """Tip points (machine frame, m and rad) as the file writes them (0.001 mm, 0.001 deg)."""
        g = p - self.gcode_offset
        g = np.column_stack([np.round(g[:, :3] * 1e3, 3) * 1e-3, np.radians(np.round(np.degrees(g[:, 3]), 3))])
        return g + self.gcode_offset

    def add(self, line: int, a: float, b: float, e_delta: float, S: np.ndarray, T: np.ndarray,
            V: np.ndarray) -> None:
        """The move of G-code ``line`` occupying [a, b] (chain s, m) of the profile V(S), T(S)
        (m/s, s) is timed; ``e_delta``: its E (mm)."""
        duration = float(np.interp(b, S, T) - np.interp(a, S, T))
        self._use_path(b)
        # A vertex at a move's end (within rounding of s) is the move's own, not the next one's.
        lo, hi = np.searchsorted(self.vs, a + VERTEX_EPS, "right"), np.searchsorted(self.vs, b + VERTEX_EPS, "right")
        s_pts, p_pts, turns = list(self.vs[lo:hi]), list(self.vp[lo:hi]), list(self.vd[lo:hi])
        # A chain's start, or the next chain of a batch (at a joint of its path): the toolhead is
        # at P(a), at rest.  At a joint a concatenated path evaluates to the next part's start,
        # so a move's end is taken just before it.
        joints = getattr(self.path, "joints", np.zeros(0))
        restart = self.last_s is None or bool(np.any(np.abs(joints - (a - self.offset)) <= VERTEX_EPS))
        if restart:
            start = self._written(self.path.evaluate(np.array([a - self.offset + JOINT_STEP]), 0))[0]
            self.last_s, self.last_p, self.last_turn = a, start, 0.0
        if not inside_arc(self.path, b - self.offset):
            s_pts.append(b)
            p_pts.append(self.path.evaluate(np.array([b - self.offset - JOINT_STEP]), 0)[0])
            turns.append(0.0)
        elif hi < len(self.vs):
            # The move ends on a polygon side: cut the side there (a collinear join, free for
            # Klipper), so that each move's E lies on its own lines, in proportion to length.
            s_u, p_u = (s_pts[-1], p_pts[-1]) if s_pts else (self.last_s, self.last_p)
            s_w, p_w = float(self.vs[hi]), self.vp[hi]
            lam = (b - s_u) / (s_w - s_u) if s_w > s_u else 0.0
            side = float(np.linalg.norm((p_w - p_u)[:3]))
            if min(lam, 1.0 - lam) * side >= MIN_PIECE:
                s_pts.append(b)
                p_pts.append(p_u + lam * (p_w - p_u))
                turns.append(0.0)
        if not s_pts:
            z = np.zeros(0)
            self.pending.append(_MoveLines(line, duration, e_delta, restart, z, z, np.zeros((0, 4)),
                                           np.zeros((0, 4)), z, z, z, z, z))
            return
        s1 = np.array(s_pts)
        s0 = np.concatenate([[self.last_s], s1[:-1]])
        p1 = self._written(np.array(p_pts))
        p0 = np.vstack([self.last_p[None, :], p1[:-1]])
        d1 = np.array(turns)
        d0 = np.concatenate([[self.last_turn], d1[:-1]])
        s0, s1, p0, p1, d0, d1 = band_split(S, V, s0, s1, p0, p1, d0, d1)
        p1 = self._written(p1)  # the cut points as written (the vertices were already)
        p0 = np.vstack([self.last_p[None, :], p1[:-1]])
        self.pending.append(_MoveLines(line, duration, e_delta, restart, s0, s1, p0, p1, d0, d1,
                                       peak_speeds(S, V, s0, s1), np.interp(s0, S, V), np.interp(s1, S, V),
                                       float(np.linalg.norm((p1 - p0)[:, :3], axis=1).sum())))
        self.last_s, self.last_p, self.last_turn = float(s1[-1]), p1[-1], float(d1[-1])

    def _cut(self, moves: list[_MoveLines]) -> None:
        """Cut the lines of ``moves`` into pieces (see the class docstring), caps for all at once."""
        cat = {k: np.concatenate([getattr(m, k) for m in moves]) for k in ("s0", "s1", "d0", "d1", "peak", "v0",
                                                                          "v1")}
        p0 = np.vstack([m.p0 for m in moves])
        p1 = np.vstack([m.p1 for m in moves])
        d0, d1, peak, v0, v1 = cat["d0"], cat["d1"], cat["peak"], cat["v0"], cat["v1"]
        cap = accel_caps(self.machine, self.limits, p0, p1, peak)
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
        # A middle piece between two end pieces only speeds up or only slows down (its F is the
        # higher level): its cap for that sign (the profile's) is written, usually well above the
        # two-sided one; if the planned levels turn the other way, the two-sided cap replaces it.
        mono = bound0 & bound1
        sign = np.sign(v1 - v0)
        one_way = cap.copy()
        if mono.any():
            one_way[mono] = np.maximum(cap[mono], accel_caps(self.machine, self.limits, p0[mono], p1[mono],
                                                             peak[mono], None, sign[mono]))
        level0, level1 = grid_speed(v0), grid_speed(v1)
        k = 0
        for m in moves:
            n = len(m.s0)
            rows = []  # (fraction along the line, kind, F m/s, accel m/s^2, two-sided accel, sign, line)
            for j in range(k, k + n):
                e, ln = float(eps[j]), float(length[j])
                if bound0[j]:
                    acc = CORNER_MARGIN * 2.0 * level0[j] ** 2 * math.tan(0.5 * d0[j]) / e
                    rows.append((e / ln, END, level0[j], acc, acc, 0.0, j - k))
                if bound1[j]:
                    kind = MONO if bound0[j] else 0
                    rows.append((1.0 - e / ln, kind, peak[j], one_way[j] if kind else cap[j], cap[j], sign[j], j - k))
                    acc = CORNER_MARGIN * 2.0 * level1[j] ** 2 * math.tan(0.5 * d1[j]) / e
                    rows.append((1.0, END, level1[j], acc, acc, 0.0, j - k))
                else:
                    rows.append((1.0, 0, peak[j], cap[j], cap[j], 0.0, j - k))
            k += n
            m.pieces = self._pieces(m, rows)

    def _pieces(self, m: _MoveLines, rows: list[tuple]) -> dict[str, np.ndarray]:
        """The pieces of a move as written: end points (G-code mm, deg), E fractions, F and
        acceleration as the file writes them (mm/min, mm/s^2)."""
        if not rows:
            return {"xyz": np.zeros((0, 3)), "a_deg": np.zeros(0), "frac": np.zeros(0), "feed": np.zeros(0),
                    "accel": np.zeros(0), "accel_two": np.zeros(0), "kind": np.zeros(0, int), "sign": np.zeros(0)}
        u = np.array([r[0] for r in rows])
        j = np.array([r[6] for r in rows])
        q = m.p0[j] + u[:, None] * (m.p1[j] - m.p0[j])
        q = np.where((u >= 1.0)[:, None], m.p1[j], self._written(q))
        seg = np.linalg.norm((m.p1 - m.p0)[:, :3], axis=1)
        written = np.cumsum(seg)
        if written[-1] > 0:
            frac_end = written / written[-1]
        else:
            frac_end = np.clip((m.s1 - m.s0[0]) / (m.s1[-1] - m.s0[0]), 0.0, 1.0) if m.s1[-1] > m.s0[0] \
                else np.ones(len(seg))
        frac_end[-1] = 1.0
        frac_start = np.concatenate([[0.0], frac_end[:-1]])
        g = q - self.gcode_offset
        return {"xyz": np.round(g[:, :3] * 1e3, 3), "a_deg": np.degrees(g[:, 3]),
                "frac": frac_start[j] + u * (frac_end[j] - frac_start[j]),
                "feed": np.maximum(np.round(np.array([r[2] for r in rows]) * 6e4 / FEED_STEP) * FEED_STEP, FEED_STEP),
                "accel": grid_accel(np.array([r[3] for r in rows])),
                "accel_two": grid_accel(np.array([r[4] for r in rows])),
                "kind": np.array([r[1] for r in rows], int), "sign": np.array([r[5] for r in rows])}

    def _plan(self, moves: list[_MoveLines], final: bool) -> tuple[dict[str, np.ndarray], np.ndarray, int]:
        """Klipper's junction caps on the pieces of ``moves`` (after the last written piece) and the
        largest profile through them with the end pieces at constant speed: speed^2 at every
        piece's start and end ((mm/s)^2), and the number of rows before the first pending one."""
        parts = [m.pieces for m in moves]
        if self.carry is not None:
            parts = [self.carry[0], *parts]
        rows = {k: np.concatenate([p[k] for p in parts]) for k in parts[-1]}
        base = 1 if self.carry is not None else 0
        restart, e_end, first = [np.zeros(base, bool)], [self.carry[0]["e_end"] if base else np.zeros(0)], []
        e0, row = self.e_written, base
        for m in moves:
            k = len(m.pieces["kind"])
            r = np.zeros(k, bool)
            if k and m.restart:
                r[0] = True
                first.append((row, np.round((m.p0[0, :3] - self.gcode_offset[:3]) * 1e3, 3)))
            restart.append(r)
            e_end.append(e0 + m.pieces["frac"] * m.e_delta)
            e0 += m.e_delta
            row += k
        restart, e_end = np.concatenate(restart), np.concatenate(e_end)
        xyz_start = np.vstack([self.carry[0]["xyz_start"] if base else rows["xyz"][:1], rows["xyz"][:-1]])
        e_start = np.concatenate([self.carry[0]["e_start"] if base else e_end[:1], e_end[:-1]])
        for r, xyz in first:  # a chain's start: from its own first point, at rest
            xyz_start[r] = xyz
        rows["xyz_start"], rows["e_start"], rows["e_end"] = xyz_start, e_start, e_end
        start, end = np.column_stack([xyz_start, e_start]), np.column_stack([rows["xyz"], e_end])
        # Lines that round to no motion are not written (see the writer): left out of the plan.
        moving = np.any(start[:, :3] != end[:, :3], axis=1)
        moving[:base] = True
        for j in np.flatnonzero(restart & ~moving):
            nxt = np.flatnonzero(moving[j:])
            if len(nxt):
                restart[j + nxt[0]] = True
        idx = np.flatnonzero(moving)
        before = np.concatenate([[0], np.cumsum(moving)])  # kept rows before each junction
        nc = len(idx)
        accel, kind, sign = rows["accel"][idx], rows["kind"][idx], rows["sign"][idx]
        start, end, restart, feed = start[idx], end[idx], restart[idx], rows["feed"][idx]
        pr = self.printer
        while nc > base:
            table = MoveTable(start, end, np.zeros((nc, 2)), feed / 60.0, np.full(nc, pr.max_velocity), accel,
                              self.square_corner_velocity**2 * SQRT2_MINUS_1 / accel, accel, restart,
                              np.zeros(nc, int), pr)
            setup = _move_setup(table)
            cap = np.nan_to_num(_junction_caps(table, setup), nan=0.0).tolist()
            delta = (setup["delta_v2"] * np.where(kind == END, 0.0, PLAN_SHARE)).tolist()
            top = setup["max_cruise_v2"].tolist()
            f = [0.0] * (nc + 1)
            f[base] = min(cap[base], self.carry[1]) if base and not restart[base] else 0.0
            for j in range(base + 1, nc):
                f[j] = 0.0 if restart[j] else min(cap[j], f[j - 1] + delta[j - 1])
            f[nc] = 0.0 if final else min(top[nc - 1], f[nc - 1] + delta[nc - 1])
            for j in range(nc - 1, base - 1, -1):
                f[j] = min(f[j], f[j + 1] + delta[j])
            v2c = np.array(f)
            # A one-way middle piece whose planned levels turn the other way gets its two-sided cap.
            wrong = (kind == MONO) & (sign * (v2c[1:] - v2c[:-1]) < -1e-9 * (v2c[1:] + v2c[:-1]))
            wrong[:base] = False
            if not wrong.any():
                break
            accel = np.where(wrong, rows["accel_two"][idx], accel)
            kind = np.where(wrong, 0, kind)
        else:
            v2c = np.full(nc + 1, self.carry[1] if base else 0.0)
        if base and v2c[base] < self.carry[1] * (1 - 1e-9):
            self.boundary_drops += 1
        rows["accel"], rows["kind"], rows["moving"] = rows["accel"].copy(), rows["kind"].copy(), moving
        rows["accel"][idx], rows["kind"][idx] = accel, kind
        return rows, v2c[before], base

    def release(self, final: bool) -> dict[int, PolylineEntry]:
        """The entries of the moves whose levels are final (all of them with ``final``: the chain ends)."""
        total = sum(m.length for m in self.pending)
        if not self.pending or (not final and total < 2 * TAIL):
            return {}
        new = [m for m in self.pending if m.pieces is None and len(m.s0)]
        if new:
            self._cut(new)
        for m in self.pending:
            if m.pieces is None:
                m.pieces = self._pieces(m, [])
        count, tail = len(self.pending), 0.0
        while not final and count > 0 and tail < TAIL:
            count -= 1
            tail += self.pending[count].length
        if count == 0:
            return {}
        rows, v2, base = self._plan(self.pending, final)
        level = np.sqrt(v2)
        feed = rows["feed"].copy()
        kind = rows["kind"]
        # F of an end piece: its planned speed, rounded down as written; of a one-way middle: the higher level.
        is_end = kind == END
        # (1e-9 relative: the level can be a written F read back, squared and rooted)
        feed[is_end] = np.maximum(np.floor(level[:-1][is_end] * (60.0 / FEED_STEP) * (1 + 1e-9)) * FEED_STEP,
                                  FEED_STEP)
        mono = np.flatnonzero(kind == MONO)
        feed[mono] = np.maximum(feed[mono - 1], feed[mono + 1])
        out: dict[int, PolylineEntry] = {}
        j = base
        for m in self.pending[:count]:
            p = m.pieces
            k = len(p["kind"])
            pts = tuple((float(p["frac"][i]), float(p["xyz"][i, 0]), float(p["xyz"][i, 1]), float(p["xyz"][i, 2]),
                         float(p["a_deg"][i]), float(feed[j + i]), float(rows["accel"][j + i])) for i in range(k))
            out[m.line] = PolylineEntry(pts, m.duration)
            j += k
            self.e_written += m.e_delta
        moved = np.flatnonzero(rows["moving"][base:j]) + base
        if len(moved):  # the last written line that moves carries the plan on
            last = int(moved[-1])
            row = {key: rows[key][last:last + 1] for key in ("xyz", "a_deg", "frac", "accel", "accel_two", "sign",
                                                             "xyz_start", "e_start", "e_end")}
            row["feed"], row["kind"] = feed[last:last + 1], np.zeros(1, int)
            self.carry = (row, float(v2[last + 1]))
        del self.pending[:count]
        return out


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


def travel_entry(machine: Machine, limits: Limits, start: np.ndarray, end: np.ndarray, law,
                 offset: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> PolylineEntry:
    """A straight travel (tip start/end (4,) in machine coordinates, m and rad) written as one line
    (G-code coordinates: minus ``offset``): F = the peak speed of its planned law, the acceleration
    the lower of the law's own peak (checked along the whole line) and the drives' cap at its ends
    and middle."""
    t = np.linspace(0.0, law.duration, 65)
    state = law.state(t)
    v = float(np.max(state[1]))
    law_accel = float(np.max(np.abs(state[2])))
    cap = float(accel_caps(machine, limits, start[None, :], end[None, :], np.array([v]))[0])
    acc = grid_accel(np.array([min(cap, law_accel) if law_accel > 0 else cap]))[0]
    x, y, z = (end[i] - offset[i] for i in range(3))
    return PolylineEntry(((1.0, x * 1e3, y * 1e3, z * 1e3, math.degrees(end[3]),
                           max(v * 6e4, 1e-3), float(acc)),), float(law.duration))
