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

DEFAULT_CHORD_ANGLE_DEG = 10.0
ACCEL_GRID = 1.05  # accelerations are rounded down to powers of this ratio
MIN_ACCEL = 0.05  # m/s^2: floor of a written acceleration (Klipper needs > 0)
BISECT_STEPS = 9  # on a log scale from MIN_ACCEL to MAX_ACCEL: 1.7 % steps, finer than ACCEL_GRID
MAX_ACCEL = 500.0  # m/s^2: upper end of the search
SPEED_GRID = 1.005  # cruise speeds of cut lines are rounded down to powers of this ratio
CORNER_MARGIN = 1.5  # an end piece's acceleration is this much above what the corner rule needs
END_PIECE = 0.5e-3  # m: longest cruising end piece of a cut line (a quarter of the line at most)
MIN_CUT = 0.2e-3  # m: shorter lines are not cut (their rounded pieces would turn)
FEASIBLE = 0.9  # share of a middle piece's cap its planned speed change may use
BAND = 1.3  # a long line is cut (collinearly) where the profile's speed moves by this ratio ...
BAND_PIECE = 1.0e-3  # m: ... into pieces no shorter than this, each with its own cap
JOINT_STEP = 1e-12  # m: how far inside a move its ends are evaluated
JOINT_GAP = 10e-6  # m: beyond the blend tolerance (a move's start on its blend vs the polygon vertex
#   written before it), a move starting this far from the last written point starts a new chain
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


class ChainEncoder:
    """Builds the :class:`PolylineEntry` of each move of one chain's (or batch's) timed path, in order.

    ``set_path(path, offset)``: the blended path of the moves to come (chain s = path s + offset).

    Each written line gets F = the peak of the profile along it and the drive cap of its
    acceleration (:func:`accel_caps`, on the coordinates as written).  Klipper's corner rule
    ``v^2 <= 0.5 d accel cot(turn / 2)`` makes a line's acceleration its centripetal limit too: at
    a vertex the profile passes faster than the cap allows, the line is cut in three collinear
    pieces: short end pieces that only cruise (at the vertex speed rounded down to a 0.5 % grid,
    the same on both sides of the vertex, with the acceleration the corner rule needs) and a
    middle piece at the drive cap, where the speed changes.  Collinear joins cost Klipper nothing.
    """

    def __init__(self, machine: Machine, limits: Limits, tolerance: float,
                 chord_angle: float = math.radians(DEFAULT_CHORD_ANGLE_DEG),
                 gcode_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)):
        self.machine, self.limits, self.tolerance, self.chord_angle = machine, limits, tolerance, chord_angle
        self.square_corner_velocity = chord_scv(chord_angle)  # mm/s, as the prologue sets it
        self.gcode_offset = np.array([*gcode_offset, 0.0])  # machine minus G-code coordinates (m)
        self.path, self.offset = None, 0.0
        self.vs, self.vp, self.vd = np.zeros(0), np.zeros((0, 4)), np.zeros(0)
        self.last_s: float | None = None
        self.last_p: np.ndarray | None = None  # as written
        self.last_turn = 0.0  # turn (rad) at the last written vertex
        self.last_level = 0.0  # cruise speed (m/s) of the end piece before it, 0 if none

    def set_path(self, path, offset: float, has_arcs: bool) -> None:
        self.path, self.offset = path, offset
        s, p, d = polygon_vertices(path, self.chord_angle, self.tolerance, has_arcs, MIN_CHORD)
        self.vs, self.vp, self.vd = s + offset, p, d

    def _written(self, p: np.ndarray) -> np.ndarray:
        """Tip points (machine frame, m and rad) as the file writes them (0.001 mm, 0.001 deg)."""
        g = p - self.gcode_offset
        g = np.column_stack([np.round(g[:, :3] * 1e3, 3) * 1e-3, np.radians(np.round(np.degrees(g[:, 3]), 3))])
        return g + self.gcode_offset

    def entry(self, a: float, b: float, S: np.ndarray, T: np.ndarray, V: np.ndarray) -> PolylineEntry:
        """The lines of the move occupying [a, b] (chain s, m) on the profile V(S), T(S) (m/s, s)."""
        duration = float(np.interp(b, S, T) - np.interp(a, S, T))
        lo, hi = np.searchsorted(self.vs, a, "right"), np.searchsorted(self.vs, b, "right")
        s_pts, p_pts, turns = list(self.vs[lo:hi]), list(self.vp[lo:hi]), list(self.vd[lo:hi])
        # A chain's start, or the next chain of a batch (its path jumps at the joint): the toolhead
        # is at P(a), at rest.  At a joint a concatenated path evaluates to the next part's start,
        # so a move's end is taken just before it.
        start = self._written(self.path.evaluate(np.array([a - self.offset + JOINT_STEP]), 0))[0]
        if self.last_s is None or float(np.linalg.norm((start - self.last_p)[:3])) > JOINT_GAP + 2.0 * self.tolerance:
            self.last_s, self.last_p, self.last_turn, self.last_level = a, start, 0.0, 0.0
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
            return PolylineEntry((), duration)
        s1 = np.array(s_pts)
        s0 = np.concatenate([[self.last_s], s1[:-1]])
        p1 = self._written(np.array(p_pts))
        p0 = np.vstack([self.last_p[None, :], p1[:-1]])
        d1 = np.array(turns)
        d0 = np.concatenate([[self.last_turn], d1[:-1]])
        s0, s1, p0, p1, d0, d1 = band_split(S, V, s0, s1, p0, p1, d0, d1)
        p1 = self._written(p1)  # the cut points as written (the vertices were already)
        p0 = np.vstack([self.last_p[None, :], p1[:-1]])
        peak = peak_speeds(S, V, s0, s1)
        cap = accel_caps(self.machine, self.limits, p0, p1, peak)
        length = np.linalg.norm((p1 - p0)[:, :3], axis=1)
        v0, v1 = np.interp(s0, S, V), np.interp(s1, S, V)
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
        # E in proportion to the written length (Klipper limits a junction where E per mm changes).
        written = np.cumsum(length)
        if written[-1] > 0:
            frac_end = written / written[-1]
        else:
            frac_end = np.clip((s1 - a) / (b - a), 0.0, 1.0) if b > a else np.ones(len(s1))
        frac_end[-1] = 1.0
        frac_start = np.concatenate([[0.0], frac_end[:-1]])
        # Cruise levels of the end pieces, checked so that every middle piece can make its change
        # at its cap (Klipper would otherwise change speed on an end piece, at its corner
        # acceleration): forward, then backward within the move.
        n = len(s1)
        mid = length - eps * (bound0.astype(float) + bound1)
        # Klipper's speed at a start vertex without an end piece: at most the corner rule of the
        # piece after it (at its cap) and the junction deviation of the file's square corner velocity.
        with np.errstate(divide="ignore", invalid="ignore"):
            cot = np.where(d0 > 0, 1.0 / np.tan(0.5 * np.maximum(d0, 1e-9)), np.inf)
            r_jd = np.where(d0 > 0, np.cos(0.5 * d0) / np.maximum(1.0 - np.cos(0.5 * d0), 1e-300), np.inf)
        corner_in = np.sqrt(np.minimum(0.5 * (length - eps * bound1) * cap * cot,
                                       r_jd * (self.square_corner_velocity * 1e-3) ** 2 * (math.sqrt(2) - 1)))
        level = np.where(bound1, grid_speed(v1), 0.0)
        start = np.concatenate([[self.last_level], level[:-1]])
        for j in range(n):
            v_in = start[j] if bound0[j] and start[j] > 0 else min(v0[j], corner_in[j])
            if level[j] > 0:
                level[j] = min(level[j], float(grid_speed(math.sqrt(v_in**2 + 2 * FEASIBLE * cap[j] * mid[j]))))
                if j + 1 < n:
                    start[j + 1] = level[j]
        for j in range(n - 1, 0, -1):
            if bound0[j] and start[j] > 0:
                v_out = level[j] if level[j] > 0 else v1[j]
                top = math.sqrt(v_out**2 + 2 * FEASIBLE * cap[j] * mid[j])
                if start[j] > top:
                    level[j - 1] = start[j] = float(grid_speed(top))
        # The first line's start level was written with the move before: if its middle piece
        # cannot slow down from it, its end level rises instead (the speed then falls over the
        # next lines, each at its cap).
        for j in range(n):
            if not (bound0[j] and start[j] > 0 and level[j] > 0):
                break
            low = math.sqrt(max(start[j] ** 2 - 2 * FEASIBLE * cap[j] * mid[j], 0.0))
            if level[j] >= low:
                break
            level[j] = float(grid_speed(low) * SPEED_GRID)
            if j + 1 < n:
                start[j + 1] = level[j]
        # A middle piece between two cruise levels only speeds up or only slows down: its cap for
        # that sign between the two speeds is written (F the higher level, so no bump), usually
        # well above the two-sided cap at rest and at the peak.
        mono = bound0 & bound1 & (start > 0) & (level > 0)
        if mono.any():
            hi_v, lo_v = np.maximum(start, level), np.minimum(start, level)
            one_way = accel_caps(self.machine, self.limits, p0[mono], p1[mono], hi_v[mono], lo_v[mono],
                                 np.sign(level - start)[mono])
            cap = cap.copy()
            cap[mono] = np.maximum(cap[mono], one_way)
            peak = peak.copy()
            peak[mono] = hi_v[mono]
        out = []
        for j in range(n):
            pieces = []  # (fraction along the line, F m/s, accel m/s^2)
            start_level = float(start[j]) if bound0[j] and start[j] > 0 else 0.0
            end_level = float(level[j])
            e = float(eps[j])
            if start_level and e > 0:
                pieces.append((e / length[j], start_level, CORNER_MARGIN * 2.0 * start_level**2 *
                               math.tan(0.5 * d0[j]) / e))
            if end_level and e > 0:
                pieces.append((1.0 - e / length[j], float(peak[j]), float(cap[j])))
                pieces.append((1.0, end_level, CORNER_MARGIN * 2.0 * end_level**2 * math.tan(0.5 * d1[j]) / e))
            else:
                pieces.append((1.0, float(peak[j]), float(cap[j])))
            for u, speed, acc in pieces:
                q = self._written(p0[j][None, :] + u * (p1[j] - p0[j])[None, :])[0] if u < 1.0 else p1[j]
                f = frac_start[j] + u * (frac_end[j] - frac_start[j])
                g = q - self.gcode_offset
                out.append((float(f), float(g[0] * 1e3), float(g[1] * 1e3), float(g[2] * 1e3), math.degrees(g[3]),
                            float(max(speed * 6e4, 1e-3)), float(grid_accel(np.array([acc]))[0])))
        self.last_s, self.last_p, self.last_turn, self.last_level = float(s1[-1]), p1[-1], float(d1[-1]), \
            float(level[-1])
        return PolylineEntry(tuple(out), duration)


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
