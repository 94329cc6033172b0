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
BISECT_STEPS = 14
MAX_ACCEL = 200.0  # m/s^2: upper end of the search


@dataclass(frozen=True)
class PolylineEntry:
    """A move written as a polyline: ``points`` are (fraction of the move's E at the point,
    x, y, z mm, A deg, F mm/min, accel mm/s^2), in order; the last is where the move's lines end."""

    points: tuple[tuple[float, float, float, float, float, float, float], ...]


def _segment_tables(path) -> list[tuple[SegmentPath, float]]:
    if isinstance(path, ConcatPath):
        return [(p, float(o)) for p, o in zip(path.parts, path.offsets[:-1], strict=True)]
    return [(path, 0.0)]


def polygon_vertices(path, chord_angle: float, tolerance: float, original_arcs: bool = True
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Vertices of the circumscribed polygons of every circular segment of ``path`` (a blended
    path or a concatenation of them): (s, (n, 4) tip x, y, z m and theta rad), s in the path's own
    coordinate (the middle of the arc piece each vertex stands for)."""
    out_s, out_p = [], []
    for sp, off in _segment_tables(path):
        arcs = np.flatnonzero((sp.kind == ARC) & (sp.seg_length > 0) & (np.abs(sp._omega) > 0))
        for i in arcs:
            length, w, r = float(sp.seg_length[i]), float(sp._omega[i]), float(sp._r[i])
            turn = abs(w) * length
            d_max = chord_angle
            if r > 0 and original_arcs and r * (1 / math.cos(d_max / 2) - 1) > 0.5 * tolerance:
                d_max = 2 * math.acos(1 / (1 + 0.5 * tolerance / r))
            n = max(1, math.ceil(turn / d_max - 1e-9))
            d = turn / n
            sl = (np.arange(n) + 0.5) * (length / n)
            phi = sp._phi0[i] + w * sl
            rad = (sp._r[i] + sp._rr[i] * sl) / math.cos(d / 2)
            q = sp._c[i] + rad[:, None] * (np.cos(phi)[:, None] * sp._e1[i] + np.sin(phi)[:, None] * sp._e2[i]) \
                + sp._v[i] * sl[:, None]
            q[:, 3] /= ROTATION_RADIUS
            out_s.append(off + sp.s0[i] + sl)
            out_p.append(q)
    if not out_s:
        return np.zeros(0), np.zeros((0, 4))
    s, p = np.concatenate(out_s), np.vstack(out_p)
    order = np.argsort(s, kind="stable")
    return s[order], p[order]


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


def accel_caps(machine: Machine, limits: Limits, p0: np.ndarray, p1: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Largest acceleration (m/s^2) along each straight line p0 -> p1 (tip x, y, z m, theta rad;
    (n, 4) each) that every drive allows with either sign, at both ends, at rest and at speed v (m/s)."""
    n = len(p0)
    if n == 0:
        return np.zeros(0)
    d = p1 - p0
    ln = np.linalg.norm(d[:, :3], axis=1)
    dp = np.divide(d, ln[:, None], out=np.zeros_like(d), where=ln[:, None] > 0)
    tip = np.vstack([p0, p1])
    dtip = np.vstack([dp, dp])
    pose, pose_d, pose_dd = pose_from_tip(machine, [tip, dtip, np.zeros_like(tip)])
    dyn = dynamics_for(machine)
    a, b, c, na, nb, nc, k, k2 = dyn.evaluate(dyn.path_coefficients, pose, pose_d, pose_dd)
    fr = machine.friction
    vv = np.concatenate([v, v])
    speeds = np.stack([np.zeros_like(vv), vv], axis=1)  # (2n, 2)

    def ok(acc: np.ndarray) -> np.ndarray:
        good = np.ones(2 * n, bool)
        for sign in (1.0, -1.0):
            for j in range(2):
                sd, sdd = speeds[:, j:j + 1], sign * acc[:, None]
                f = a * sdd + b * sd**2 + c
                nv = (na * sdd + nb * sd**2 + nc).reshape(-1, 4, 3)
                qd = k * sd
                f = f + (fr.coulomb + fr.normal_coefficient * np.linalg.norm(nv, axis=2)) * \
                    np.tanh(qd / fr.sign_velocity_scale) + fr.viscous * qd
                qdd = k * sdd + k2 * sd**2
                if limits.force is not None:
                    good &= np.all(np.abs(f) <= limits.force, axis=1)
                if limits.power is not None:
                    good &= np.all(np.abs(f * qd) <= limits.power, axis=1)
                if limits.acceleration is not None:
                    good &= np.all(np.abs(qdd) <= limits.acceleration, axis=1)
        return good

    lo, hi = np.zeros(2 * n), np.full(2 * n, MAX_ACCEL)
    for _ in range(BISECT_STEPS):
        mid = 0.5 * (lo + hi)
        g = ok(mid)
        lo, hi = np.where(g, mid, lo), np.where(g, hi, mid)
    cap = np.maximum(np.minimum(lo[:n], lo[n:]), MIN_ACCEL)
    # A line too short to have a direction gets the smallest cap of the others (it moves nowhere).
    return np.where(ln > 0, cap, cap[ln > 0].min() if (ln > 0).any() else MIN_ACCEL)


def grid_accel(accel_m_s2: np.ndarray) -> np.ndarray:
    """Accelerations rounded down to the geometric grid, in mm/s^2 (whole numbers)."""
    a = np.maximum(np.asarray(accel_m_s2) * 1e3, MIN_ACCEL * 1e3)
    g = ACCEL_GRID ** np.floor(np.log(a) / math.log(ACCEL_GRID) + 1e-9)
    return np.floor(g)


def peak_speeds(S: np.ndarray, V: np.ndarray, s0: np.ndarray, s1: np.ndarray) -> np.ndarray:
    """The peak of the profile V(S) over each [s0, s1] (m/s), ends interpolated."""
    v0, v1 = np.interp(s0, S, V), np.interp(s1, S, V)
    out = np.maximum(v0, v1)
    i0, i1 = np.searchsorted(S, s0, "right"), np.searchsorted(S, s1, "left")
    for j in np.flatnonzero(i1 > i0):
        out[j] = max(out[j], float(V[i0[j]:i1[j]].max()))
    return out


class ChainEncoder:
    """Builds the :class:`PolylineEntry` of each move of one chain's (or batch's) timed path, in order.

    ``set_path(path, offset)``: the blended path of the moves to come (chain s = path s + offset).
    """

    def __init__(self, machine: Machine, limits: Limits, tolerance: float,
                 chord_angle: float = math.radians(DEFAULT_CHORD_ANGLE_DEG),
                 gcode_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)):
        self.machine, self.limits, self.tolerance, self.chord_angle = machine, limits, tolerance, chord_angle
        self.gcode_offset = np.array([*gcode_offset, 0.0])  # machine minus G-code coordinates (m)
        self.path, self.offset = None, 0.0
        self.vs, self.vp = np.zeros(0), np.zeros((0, 4))
        self.last_s: float | None = None
        self.last_p: np.ndarray | None = None

    def set_path(self, path, offset: float, has_arcs: bool) -> None:
        self.path, self.offset = path, offset
        s, p = polygon_vertices(path, self.chord_angle, self.tolerance, has_arcs)
        self.vs, self.vp = s + offset, p

    def entry(self, a: float, b: float, S: np.ndarray, V: np.ndarray) -> PolylineEntry:
        """The lines of the move occupying [a, b] (chain s, m) on the profile V(S) (m/s)."""
        lo, hi = np.searchsorted(self.vs, a, "right"), np.searchsorted(self.vs, b, "right")
        s_pts = list(self.vs[lo:hi])
        p_pts = list(self.vp[lo:hi])
        if not inside_arc(self.path, b - self.offset):
            s_pts.append(b)
            p_pts.append(self.path.evaluate(np.array([b - self.offset]), 0)[0])
        if self.last_s is None:  # the chain's start: the toolhead is at P(a)
            self.last_s, self.last_p = a, self.path.evaluate(np.array([a - self.offset]), 0)[0]
        if not s_pts:
            return PolylineEntry(())
        s1 = np.array(s_pts)
        s0 = np.concatenate([[self.last_s], s1[:-1]])
        p1 = np.array(p_pts)
        p0 = np.vstack([self.last_p[None, :], p1[:-1]])
        v = peak_speeds(S, V, s0, s1)
        acc = grid_accel(accel_caps(self.machine, self.limits, p0, p1, v))
        frac = np.clip((s1 - a) / (b - a), 0.0, 1.0) if b > a else np.ones(len(s1))
        if not inside_arc(self.path, b - self.offset):
            frac[-1] = 1.0
        self.last_s, self.last_p = float(s1[-1]), p1[-1]
        g = p1 - self.gcode_offset
        pts = tuple((float(f), float(q[0] * 1e3), float(q[1] * 1e3), float(q[2] * 1e3), math.degrees(q[3]),
                     float(max(vi * 6e4, 1e-3)), float(ai)) for f, q, vi, ai in zip(frac, g, v, acc, strict=True))
        return PolylineEntry(pts)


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
    its drives allow along it (at both ends, at rest and at F)."""
    t = np.linspace(0.0, law.duration, 65)
    v = float(np.max(law.state(t)[1]))
    acc = grid_accel(accel_caps(machine, limits, start[None, :], end[None, :], np.array([v])))[0]
    x, y, z = (end[i] - offset[i] for i in range(3))
    return PolylineEntry(((1.0, x * 1e3, y * 1e3, z * 1e3, math.degrees(end[3]),
                           max(v * 6e4, 1e-3), float(acc)),))
