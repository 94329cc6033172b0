"""Travel moves: straight, jerk-limited rest-to-rest motions planned with ruckig.

A travel (G0, or a G1 without extrusion) is a straight line in tip space.  Its time law is a
one-degree-of-freedom ruckig trajectory of the arc length s, from rest to rest, under a path
velocity, acceleration and jerk ``(v, a, j)``.  The triple starts from the drive limits mapped
onto the line (``limit / max |dq/ds|``) and is scaled as ``(lam v, lam^2 a, lam^3 j)`` -- a pure
time scaling of the same profile -- with ``lam`` found by bisection so that the exact inverse
dynamics (force, power, velocity, acceleration, and drive jerk against ``limits.jerk``, else
``machine.limits.jerk``) stay within the limits.  Because the profile is only time-scaled, every
candidate passes through the same poses, and its exact inverse dynamics follow from two CasADi
evaluations of the base profile (see :class:`_ScaledProfile`).  The chosen law is then re-checked
by sampling it with the exact inverse dynamics (:func:`~speedopt.timing.check.check_samples`,
the core of ``check_trajectory``, jerk included), like every other timing.

Units SI: m, s, m/s, m/s^2, m/s^3.
"""

from __future__ import annotations

import ctypes
import math
import threading
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from functools import cached_property
from pathlib import Path

import numpy as np
import ruckig

from ..arrays import data_address, row_all, row_any, row_max, row_sums, union
from ..dynamics import dynamics_for
from ..dynamics.friction import NORMAL_EPS
from ..errors import InfeasibleError, TimingError
from ..kinematics import _rot_yz, kinematics_for, pose_from_tip
from ..machine import Extruder, Limits, Machine
from ..numeric import NUMPY_SUM, VECTOR_CHOICE, CKernel, array_pointer
from ..paths.base import ROTATION_RADIUS, ToolPath
from ..paths.blend import LINE, SegmentPath
from .check import LimitCheck, beyond, check_samples, jerk_by_differences, limit_magnitudes
from .grid import SPEED_CAP
from .laws import TimeLaw
from .trajectory import Samples, Trajectory, states_from_tip

ACCEL_CAP = 500.0  # m/s^2 likewise
JERK_CAP = 1e6  # m/s^3 likewise
N_PROBE = 9  # points along the line where dq/ds is probed for the starting triple
N_SAMPLES = 96  # time samples of the profile for the bisection (plus the phase boundaries)
N_CHECK = 96  # time samples of the final exact re-check (plus the phase boundaries)
BISECTION_TOL = 2e-3  # relative width of the final bracket on lam
BACKOFF, BACKOFFS = 0.99, 6  # lam is reduced by this factor if the final re-check fails
NARROW_AT = (3, 6)  # bisection steps after which the samples that may bind are found again, under each travel's hi
MIN_SCALE = 1e-4  # smallest lam tried: a travel slower than this fraction of the drive-limit profile is infeasible


def _declare(lib: ctypes.CDLL) -> None:
    dp, lp, bp = array_pointer(np.float64), array_pointer(np.int64), array_pointer(np.uint8)
    d, n = ctypes.c_double, ctypes.c_long
    lib.travel_prune.restype = None
    lib.travel_prune.argtypes = [n, *[dp] * 6, lp, *[d] * 3, d, d, d, n, lp, lp, bp]
    lib.travel_group_checks.restype = lib.travel_group_peaks.restype = None
    lib.travel_group_checks.argtypes = [n, lp, *[dp] * 12]
    lib.travel_group_peaks.argtypes = [n, lp, *[dp] * 6]
    lib.travel_sum.restype = d
    lib.travel_sum.argtypes = [dp, n]
    lib.travel_states.restype = ctypes.c_long
    lib.travel_states.argtypes = [n, n, *[dp] * 12, d, *[dp] * 3, lp, *[dp] * 8]
    lib.travel_advance.restype = ctypes.c_long
    lib.travel_advance.argtypes = [n, lp, dp, n]
    lib.travel_law_state.restype = ctypes.c_long
    lib.travel_law_state.argtypes = [n, n, lp, dp, dp, dp]
    lib.travel_coefficients.restype = None
    lib.travel_coefficients.argtypes = [n, *[dp] * 9]
    lib.travel_vectors.restype = ctypes.c_int
    lib.travel_vectors.argtypes = [ctypes.c_int]


KERNEL = CKernel(Path(__file__).with_name("travel_kernel.c"), "travel_kernel", "SPEEDOPT_TRAVEL_KERNEL", _declare,
                 "numpy bisects the travels' scales", prelude=(NUMPY_SUM, VECTOR_CHOICE))


def travel_kernel() -> ctypes.CDLL | None:
    """The compiled bisections (``travel_kernel.c``), or None: no C compiler,
    ``SPEEDOPT_TRAVEL_KERNEL=0``, or a numpy whose tanh is not exactly +-1 from TANH_ONE on (then
    :meth:`_ScaledProfiles.largest_scales` bisects in numpy)."""
    return KERNEL.load() if _TANH_SATURATES else None


class RuckigLaw(TimeLaw):
    """s(t) from a one-DoF ruckig :class:`ruckig.Trajectory` (rest to rest, s from 0 to length).

    ``state`` is vectorised from the profile's seven constant-jerk phases.
    """

    name = "ruckig"

    def __init__(self, trajectory: ruckig.Trajectory, length: float):
        self.trajectory = trajectory
        self.length = float(length)
        self.duration = float(trajectory.duration)
        prof = trajectory.profiles[0][0]
        # The constant-jerk phases: durations, start position, velocity, acceleration, and jerk
        # (lists; the arrays below are made on first use, many laws' at once by StackedLaws).
        self.phases = phases = (prof.t, prof.p, prof.v, prof.a, prof.j)
        # A rest start has no braking pre-phase; keep the slow exact path otherwise.
        self._vectorised = prof.brake.duration == 0.0 and len(phases[4]) == 7

    @cached_property
    def _t(self) -> np.ndarray:
        return np.concatenate([[0.0], np.cumsum(self.phases[0])])  # phase start times

    @cached_property
    def _pvaj(self) -> tuple[np.ndarray, ...]:
        return tuple(np.array(x) for x in self.phases[1:])  # each phase's start p, v, a and its jerk

    def at_time(self, t: float) -> tuple[float, float, float]:
        """ruckig's own (s, sd, sdd) at time t (s)."""
        p, v, a = self.trajectory.at_time(min(max(float(t), 0.0), self.duration))
        return p[0], v[0], a[0]

    def state(self, t):
        t = np.clip(np.asarray(t, dtype=float), 0.0, self.duration)
        if not self._vectorised:
            out = np.array([self.at_time(x) for x in np.ravel(t)]).reshape(*np.shape(t), 3)
            return out[..., 0], out[..., 1], out[..., 2]
        k = np.clip(self._t.searchsorted(t, side="right") - 1, 0, 6)
        d = t - self._t[k]
        p, v, a, j = (x[k] for x in self._pvaj)
        s = p + d * (v + d * (a / 2 + d * j / 6))
        return np.clip(s, 0.0, self.length), v + d * (a + d * j / 2), a + d * j

    def check_times(self, n: int) -> np.ndarray:
        return union(np.linspace(0.0, self.duration, n), np.clip(self._t, 0.0, self.duration))

    def jerk_times(self, n: int) -> np.ndarray:
        return self.check_times(n)

    def time_at(self, s: float) -> float:
        """First time (s) the law reaches position s (m)."""
        if s <= 0.0:
            return 0.0
        if s >= self.length:
            return self.duration
        t = self.trajectory.get_first_time_at_position(0, float(s))
        if t is None:  # rounding at the very end
            return self.duration
        return float(t)


# ruckig (0.19) fails ("error in step 1") exactly on the border between two profile shapes, e.g.
# a rest-to-rest length of exactly 2 a^3 / j^2, where the profile just touches the acceleration
# limit (10.000 mm at 50 m/s^2 and 5000 m/s^3).  That border is the same for every time scaling
# (lam v, lam^2 a, lam^3 j), so the bisection cannot step off it; a jerk limit lower by a relative
# 1e-9 moves the border off the length and changes the duration by about 1e-9 of it (and a lower
# limit is always within the limits).
RUCKIG_NUDGES = (0.0, 1e-9, 1e-6)


_RUCKIG = threading.local()


def _rest_to_rest() -> tuple[ruckig.Ruckig, ruckig.InputParameter]:
    """This thread's one-DoF ruckig planner and its input from rest to rest (the target position
    and limits are set per law): made once, not per law (an offline calculate reads only its
    input; the same trajectories)."""
    got = getattr(_RUCKIG, "planner", None)
    if got is None:
        otg, inp = ruckig.Ruckig(1), ruckig.InputParameter(1)
        inp.current_position, inp.current_velocity, inp.current_acceleration = [0.0], [0.0], [0.0]
        inp.target_velocity, inp.target_acceleration = [0.0], [0.0]
        got = _RUCKIG.planner = (otg, inp)
    return got


def ruckig_law(length: float, v: float, a: float, j: float, place: str | None = None) -> RuckigLaw:
    """Time-optimal rest-to-rest law over ``length`` (m) under path limits v, a, j (see RUCKIG_NUDGES).

    Raises TimingError (naming ``place``) if ruckig cannot plan it at all."""
    otg, inp = _rest_to_rest()
    inp.target_position = [float(length)]
    inp.max_velocity, inp.max_acceleration = [float(v)], [float(a)]
    result: object = None
    for nudge in RUCKIG_NUDGES:
        inp.max_jerk = [float(j) * (1.0 - nudge)]
        traj = ruckig.Trajectory(1)
        try:
            result = otg.calculate(inp, traj)
        except ruckig.RuckigError as exc:
            result = str(exc).strip().splitlines()[0]
            continue
        if result in (ruckig.Result.Working, ruckig.Result.Finished):
            return RuckigLaw(traj, length)
    where = f" at {place}" if place else ""
    raise TimingError(f"ruckig could not plan a {length * 1e3:.3f} mm travel{where} ({result})", None, None, place)


@dataclass
class TravelResult:
    """A planned travel: its ruckig law, trajectory, exact re-check and the chosen path limits."""

    trajectory: Trajectory
    check: LimitCheck
    v: float  # m/s along the line
    a: float  # m/s^2
    j: float  # m/s^3
    scale: float  # lam: fraction of the drive-limit triple kept
    info: dict = field(default_factory=dict)

    @property
    def duration(self) -> float:
        return self.trajectory.duration

    @property
    def law(self) -> RuckigLaw:
        return self.trajectory.law

    def sample(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Path states (s m, sd m/s, sdd m/s^2) at times t (s)."""
        return self.trajectory.law.state(np.asarray(t, dtype=float))


def travel_limits(machine: Machine, limits: Limits) -> Limits:
    """The limits a travel is checked against: ``limits`` with jerk from the machine if unset."""
    return limits if limits.jerk is not None else replace(limits, jerk=machine.limits.jerk)


def _base_triples(paths: list[ToolPath], machine: Machine, limits: Limits, max_speeds: Sequence[float | None],
                  lines: LineTable | None = None, lengths: Sequence[float] | None = None
                  ) -> list[tuple[float, float, float]]:
    """Path (v, a, j) per line at which the drive velocity/acceleration/jerk limits would just
    bind if dq/ds were constant: ``limit / max_i |dq_i/ds|`` along the line (dq/ds by differences
    of the inverse kinematics, one CasADi call for every line; ``lines``: the paths' table)."""
    if lines is None:
        tips = np.vstack([p.evaluate(np.linspace(0.0, p.length, N_PROBE)) for p in paths])
        poses = pose_from_tip(machine, [tips])[0]
    else:
        g, s = np.arange(len(paths)).repeat(N_PROBE), linspaces(lines.length, N_PROBE).ravel()
        poses = lines.poses(machine, g, s, orders=1)[0]
    q = kinematics_for(machine).drive_positions(poses).reshape(len(paths), N_PROBE, 4)
    length = np.array([path.length for path in paths] if lengths is None else lengths)  # (lengths: the paths')
    slopes = np.abs(np.diff(q, axis=1)).max(axis=(1, 2)) / np.maximum(length / (N_PROBE - 1), 1e-15)
    out = []
    for k, max_speed in zip(slopes.tolist(), max_speeds, strict=True):
        k = max(k, 1e-9) if math.isfinite(k) else 1.0
        v = SPEED_CAP if limits.velocity is None else min(SPEED_CAP, limits.velocity / k)
        if max_speed is not None:
            v = min(v, max_speed)
        a = ACCEL_CAP if limits.acceleration is None else min(ACCEL_CAP, limits.acceleration / k)
        j = JERK_CAP if limits.jerk is None else min(JERK_CAP, limits.jerk / k)
        out.append((v, a, j))
    return out


def _full_batched(machine: Machine, states: list[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> list[dict]:
    """``dynamics_for(machine).full`` of several state sets in one CasADi call, split back."""
    sizes = [len(p) for p, _, _ in states]
    out = dynamics_for(machine).full(*(np.vstack([st[i] for st in states]) for i in range(3)))
    edges = np.concatenate([[0], np.cumsum(sizes)])
    return [{k: v[a:b] for k, v in out.items()} for a, b in zip(edges[:-1], edges[1:], strict=True)]


class _ScaledProfile:
    """The exact inverse dynamics of one profile under every time scaling lam, cheaply.

    Time scaling keeps the poses and multiplies pose rates by lam (velocities) and lam^2
    (accelerations).  The rigid-body forces and rail normal reactions are then exactly
    ``g + lam^2 (r1 - g)`` (g: at rest, r1: at lam = 1), drive velocity, acceleration and jerk
    scale by lam, lam^2, lam^3, and the friction model (:mod:`speedopt.dynamics.friction`) is
    applied to the scaled velocity and normal reaction.  Three evaluations of the inverse
    dynamics (lam^2 = 0, 1/2, 1) serve every candidate of the bisection.
    """

    def __init__(self, machine: Machine, t: np.ndarray, moving: dict, rest: dict, half: dict):
        self.fr = machine.friction
        self.rigid1, self.rigid0 = moving["f_rigid"], rest["f_rigid"]
        # |N|^2 is exactly quadratic in mu = lam^2 (N is affine in mu): fit it through mu = 0, 1/2, 1.
        # (The magnitudes are fitted, not the vectors: the friction model needs only |N|.)
        y0, yh, y1 = rest["normal"] ** 2, half["normal"] ** 2, moving["normal"] ** 2
        self.n2 = (y0, (y1 - y0) - 2 * (y1 - 2 * yh + y0), 2 * (y1 - 2 * yh + y0))
        self.qd1, self.qdd1 = moving["qd"], moving["qdd"]
        jerk = jerk_by_differences(t, self.qdd1)
        self.jerk1 = float(np.abs(jerk).max()) if len(jerk) else 0.0
        # max |lam x| = lam max |x| exactly for lam >= 0 (rounding is monotone): the velocity and
        # acceleration checks of every candidate are scalar comparisons
        self.qd_peak = float(np.abs(self.qd1).max()) if self.qd1.size else 0.0
        self.qdd_peak = float(np.abs(self.qdd1).max()) if self.qdd1.size else 0.0

    def ok(self, lam: float, limits: Limits) -> bool:
        """:meth:`failing` is None, with the scalar checks first (most candidates fail one of them)."""
        l2 = lam * lam
        if limits.velocity is not None and lam * self.qd_peak > limits.velocity:
            return False
        if limits.acceleration is not None and l2 * self.qdd_peak > limits.acceleration:
            return False
        if limits.jerk is not None and self.jerk1 * lam**3 > limits.jerk:
            return False
        return self.failing(lam, limits) is None

    def failing(self, lam: float, limits: Limits) -> tuple[str, int | None] | None:
        """(limit, 1-based drive) of the first limit exceeded at scale ``lam``, or None."""
        l2 = lam * lam
        rigid = self.rigid0 + l2 * (self.rigid1 - self.rigid0)
        a, b, c = self.n2
        normal2 = np.maximum(a + l2 * (b + l2 * c), 0.0)
        qd = lam * self.qd1
        fr = self.fr
        mag = fr.coulomb + fr.normal_coefficient * np.sqrt(normal2 + NORMAL_EPS**2)
        f = rigid + mag * np.tanh(qd / fr.sign_velocity_scale) + fr.viscous * qd
        checks = (("force", f, limits.force), ("power", f * qd, limits.power), ("velocity", qd, limits.velocity),
                  ("acceleration", l2 * self.qdd1, limits.acceleration))
        for name, v, bound in checks:
            if bound is not None and np.abs(v).max() > bound:
                return name, int(np.argmax(np.abs(v).max(axis=0))) + 1
        if limits.jerk is not None and self.jerk1 * lam**3 > limits.jerk:
            return "jerk", None
        return None

    def largest_scale(self, limits: Limits, place: str) -> float:
        """The largest lam in (0, 1] passing :meth:`ok`, by bisection (feasibility is monotone in
        practice: every term grows with speed)."""
        if self.ok(1.0, limits):
            return 1.0
        lo, hi = 0.0, 1.0
        while not self.ok(hi, limits):
            lo, hi = 0.0, hi * 0.5
            if hi < MIN_SCALE:
                limit, drive = self.failing(hi, limits) or (None, None)
                which = f"the {limit} limit" + (f" of drive {drive}" if drive else "") if limit else "the limits"
                raise InfeasibleError(f"travel: {which} cannot be met at any speed at {place} (even {MIN_SCALE:g} of "
                                      "the drive-limit profile fails)", limit, drive, place)
        lo, hi = hi, min(1.0, 2 * hi)
        while hi - lo > BISECTION_TOL * hi:
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if self.ok(mid, limits) else (lo, mid)
        return lo


def _states_many(machine: Machine, paths: list[ToolPath], laws: list[TimeLaw], times: list[np.ndarray]) -> list:
    """(s, sd, sdd, tip, p, pd, pdd) of each law at its times, with one pose conversion for all:
    :func:`~speedopt.timing.trajectory.path_states` for many short lines at once."""
    laws_states = [tuple(np.asarray(x, dtype=float) for x in law.state(t)) for law, t in zip(laws, times, strict=True)]
    tips = [path.evaluate_orders(st[0], (0, 1, 2)) for path, st in zip(paths, laws_states, strict=True)]
    tip, p, pd, pdd = states_from_tip(machine, [np.vstack([t[k] for t in tips]) for k in range(3)],
                                      np.concatenate([st[1] for st in laws_states]),
                                      np.concatenate([st[2] for st in laws_states]))
    edges = np.concatenate([[0], np.cumsum([len(t) for t in times])])
    return [(*st, tip[a:b], p[a:b], pd[a:b], pdd[a:b])
            for st, a, b in zip(laws_states, edges[:-1], edges[1:], strict=True)]


def _samples(t: np.ndarray, states: tuple, out: dict) -> Samples:
    s, sd, sdd, tip, p, pd, pdd = states
    return Samples(t=t, s=s, sd=sd, sdd=sdd, tip=tip, pose=p, pd=pd, pdd=pdd, q=out["q"], qd=out["qd"],
                   qdd=out["qdd"], f=out["f"], f_rigid=out.get("f_rigid"), normal=out.get("normal"))


# --- Many travels at once -------------------------------------------------------------------
# The functions below do for every travel of a batch, in flat arrays (the travels' samples one
# after another, ``edges`` their boundaries), what the per-travel code above does for one, with
# the same floating-point operations element by element, so that their results are identical
# (tests/timing/test_travel_batch.py compares them).


def linspaces(stop: np.ndarray, n: int) -> np.ndarray:
    """``np.linspace(0, stop[i], n)`` for every i, as rows (n, the same arithmetic)."""
    stop = np.asarray(stop, dtype=float)
    step = stop / (n - 1)
    y = np.arange(n, dtype=float)[None, :] * step[:, None]
    zero = step == 0  # linspace's denormal guard: (k / div) * delta
    if zero.any():
        y[zero] = (np.arange(n, dtype=float) / (n - 1))[None, :] * stop[zero, None]
    y[:, -1] = stop
    return y


def linspaces_ragged(stop: np.ndarray, counts: Sequence[int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``np.linspace(0, stop[i], counts[i])`` for every i (each count at least 2), one after
    another (numpy's arithmetic), with the line of every sample and the edges between the lines."""
    stop = np.asarray(stop, dtype=float)
    counts = np.asarray(counts, dtype=int)
    edges = np.concatenate([[0], counts.cumsum()])
    g = np.arange(len(counts)).repeat(counts)
    k = (np.arange(edges[-1]) - edges[:-1].repeat(counts)).astype(float)  # the sample's place in its line
    div = (counts - 1).astype(float)
    step = stop / div
    y = k * step.take(g)
    zero = step == 0  # linspace's denormal guard: (k / div) * delta
    if zero.any():
        at = zero[g]
        y[at] = k[at] / div[g[at]] * stop[g[at]]
    y += 0.0
    y[edges[1:] - 1] = stop
    return y, g, edges


def _segment_line(path: ToolPath) -> SegmentPath | None:
    """The one-segment :class:`SegmentPath` that evaluates ``path`` (the path itself, or the one
    a wrapper such as the re-timing's per-move path delegates to), else None."""
    inner = path if isinstance(path, SegmentPath) else getattr(path, "inner", None)
    return inner if isinstance(inner, SegmentPath) and len(inner.kind) == 1 else None


class LineTable:
    """Many straight lines evaluated at once: ``evaluate(g, s, order)`` is ``paths[g].evaluate(s,
    order)`` for every sample, one numpy pass for all lines (None from :meth:`of` unless every
    path is a one-segment straight :class:`SegmentPath`, or a row of a table, ``line_row``)."""

    def __init__(self, c: np.ndarray, v: np.ndarray, s0: np.ndarray, seg_length: np.ndarray, length: np.ndarray):
        self.c, self.v, self.s0, self.seg_length, self.length = c, v, s0, seg_length, length
        self._terms: tuple | None = None  # (machine, line_tips, offset, lines) of _line_terms

    @classmethod
    def between(cls, q0: np.ndarray, q1: np.ndarray) -> LineTable:
        """The lines from rows ``q0`` to rows ``q1`` ((n, 4): x, y, z in m and ROTATION_RADIUS
        times A), with :func:`~speedopt.paths.blend.line_path`'s arithmetic: the same lengths,
        directions and starts as its SegmentPath of each line, without making one per line."""
        d = q1 - q0
        # np.linalg.norm of a vector is sqrt(x.dot(x)): the same dot, line by line
        length = np.array([math.sqrt(row.dot(row)) for row in d])
        v = np.zeros_like(d)
        np.divide(d, length[:, None], out=v, where=length[:, None] > 0)  # a line of length 0 has v = 0
        return cls(np.array(q0, dtype=float), v, np.zeros(len(d)), length, length.copy())

    @classmethod
    def of(cls, paths: Sequence[ToolPath]) -> LineTable | None:
        rows = [getattr(p, "line_row", None) for p in paths]
        if rows and rows[0] is not None and all(r is not None and r[0] is rows[0][0] for r in rows):
            table, index = rows[0][0], [r[1] for r in rows]
            return table if index == list(range(len(table.length))) else table.take(index)
        segs = [_segment_line(p) for p in paths]
        if not segs or any(sg is None for sg in segs):
            return None

        def column(name: str) -> np.ndarray:
            return np.concatenate([getattr(sg, name) for sg in segs])

        # only lines: their arc terms are exact zeros
        if (column("kind") != LINE).any() or any(column(k).any() for k in ("_e1", "_e2", "_r", "_rr", "_phi0",
                                                                             "_omega")):
            return None
        return cls(column("_c"), column("_v"), column("s0"), column("seg_length"),
                   np.array([sg.length for sg in segs]))  # type: ignore[union-attr]

    def poses(self, machine: Machine, g: np.ndarray, s: np.ndarray, tip: np.ndarray | None = None,
              orders: int = 3) -> list[np.ndarray]:
        """``pose_from_tip(machine, [self.evaluate(g, s, k) for k in range(orders)])``, the same
        values (``tip``: the tips at s, if known): on a line whose A does not change, the nozzle's
        offset and the tip's derivatives are one per line, so their rotations are computed once
        per line, not per sample (pose_from_tip works sample by sample; the samples whose A is not
        bit for bit their line's, e.g. on a tilt, go through it)."""
        tip = self.evaluate(g, s, 0) if tip is None else tip
        line_tips = self._line_terms(machine)[0][:orders]  # each line's rows at s = 0
        first = line_tips[0][:, 3]
        flat = self.v[:, 3] == 0.0
        # On a line of constant A, evaluate's A, ((c + 0.0) + v sl) / R with v = +-0, is its value at
        # s = 0 wherever sl is finite (s not NaN); otherwise each sample's A is compared bit for bit.
        if flat.all() and not np.isnan(s).any():
            same = None
        else:
            same = flat.take(g) & (tip[:, 3].view(np.int64) == first.take(g).view(np.int64))
        if same is not None and not same.all():
            out = [np.empty((len(g), 4)) for _ in range(orders)]
            others = (~same).nonzero()[0]
            go, so = g.take(others), s.take(others)
            tips = [tip.take(others, axis=0), *(self.evaluate(go, so, k) for k in range(1, orders))]
            for o, pose in zip(out, pose_from_tip(machine, tips), strict=True):
                o[others] = pose
            rows = same.nonzero()[0]
            if len(rows):
                for o, pose in zip(out, self.poses(machine, g.take(rows), s.take(rows),
                                                   tip.take(rows, axis=0), orders), strict=True):
                    o[rows] = pose
            return out
        # pose_from_tip's operations, each line's terms gathered to its samples
        _, offset, lines = self._line_terms(machine)
        lines = lines[:orders - 1]
        pose = tip.copy()
        pose[:, :3] -= offset.take(g, axis=0)
        return [pose, *(line.take(g, axis=0) for line in lines)]

    def _line_terms(self, machine: Machine) -> tuple[list[np.ndarray], np.ndarray, list[np.ndarray]]:
        """Each line's tip rows at s = 0 (orders 0-2) and :meth:`_pose_terms` of them (orders 1
        and 2), computed once per table and machine (the reachability check, the starting
        triples and both samplings of a batch read the same ones)."""
        got = self._terms
        if got is None or got[0] is not machine:
            n = len(self.length)
            index, at = np.arange(n), np.zeros(n)
            line_tips = [self.evaluate(index, at, k) for k in range(3)]
            got = self._terms = (machine, line_tips, *self._pose_terms(machine, line_tips))
        return got[1], got[2], got[3]

    def _pose_terms(self, machine: Machine, line_tips: list[np.ndarray]) -> tuple[np.ndarray, list[np.ndarray]]:
        """The per-line terms of :meth:`poses` on lines of constant A, from each line's tip rows
        at s = 0 (orders 0..): the nozzle's offset Rx(A) nozzle (n, 3) and the pose's
        derivatives in s of orders 1.. (n, 4 each)."""
        first = line_tips[0][:, 3]
        nozzle = np.array(machine.nozzle)
        r = [_rot_yz(first, nozzle, k) for k in range(len(line_tips))]  # d^k/dtheta^k Rx(theta) nozzle
        out = []
        for order in range(1, len(line_tips)):
            line = line_tips[order].copy()
            if order == 1:
                off = r[1] * line_tips[1][:, 3:4]
            else:
                t1, t2 = line_tips[1][:, 3:4], line_tips[2][:, 3:4]
                off = r[2] * t1**2 + r[1] * t2
            line[:, :3] -= off
            out.append(line)
        return r[0], out

    def states(self, machine: Machine, g: np.ndarray, s: np.ndarray, sd: np.ndarray,
               sdd: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """:func:`~speedopt.timing.trajectory.states_from_tip` of the samples ``s`` (m) on lines
        ``g`` at path speeds sd and accelerations sdd: (tip, pose, pose rate, pose acceleration),
        its arithmetic with the poses of :meth:`poses`."""
        tip = self.evaluate(g, s, 0)
        p, dp, ddp = self.poses(machine, g, s, tip)
        sd, sdd = sd[:, None], sdd[:, None]
        return tip, p, dp * sd, dp * sdd + ddp * sd**2

    def take(self, rows: Sequence[int]) -> LineTable:
        """The lines ``rows`` (indices)."""
        if isinstance(rows, range) and rows == range(len(self.length)):
            return self
        rows = np.asarray(rows, dtype=int)
        return LineTable(self.c[rows], self.v[rows], self.s0[rows], self.seg_length[rows], self.length[rows])

    def evaluate(self, g: np.ndarray, s: np.ndarray, order: int = 0) -> np.ndarray:
        s = np.clip(s, 0.0, self.length[g])
        sl = np.minimum(s - self.s0[g], self.seg_length[g])
        # SegmentPath.evaluate_segments of a line, whose arc terms are exact zeros (phi = 0:
        # cos 1, sin 0; r, rr, omega, e1, e2 zero): only the signs of zeros need their "+ 0.0".
        # (rows gathered with np.take: numpy indexes rows of an (n, 4) array several times slower)
        if order == 0:
            out = (self.c.take(g, axis=0) + 0.0) + self.v.take(g, axis=0) * sl[:, None]
        elif order == 1:
            out = self.v.take(g, axis=0) + 0.0
        else:
            out = np.zeros((len(g), 4))
        out[:, 3] /= ROTATION_RADIUS
        return out


class StackedLaws:
    """Many :class:`RuckigLaw` s stacked: their check times and states in one numpy pass each
    (None from :meth:`of` unless every law has the vectorised seven-phase form)."""

    def __init__(self, laws: list[RuckigLaw], flat: list[float] | None = None):
        self.size = len(laws)
        # every law's phases (7 durations, 8 p, v, a, 7 j) and its duration and length as one row
        # (one flat list read by np.fromiter: the same floats, without numpy's discovery of nested
        # lists; ``flat``: that list, where the laws' maker wrote it)
        if flat is None:
            flat = []
            extend, append = flat.extend, flat.append
            for law in laws:
                t, p, v, a, j = law.phases
                if len(t) != 7 or len(p) != 8 or len(v) != 8 or len(a) != 8 or len(j) != 7:
                    raise ValueError("StackedLaws needs seven-phase ruckig laws")
                extend(t), extend(p), extend(v), extend(a), extend(j), append(law.duration), append(law.length)
        if len(flat) != 40 * len(laws):
            raise ValueError("StackedLaws needs seven-phase ruckig laws")
        rows = np.fromiter(flat, float, len(flat)).reshape(len(laws), 40)
        dt, self.p, self.v, self.a, self.j = rows[:, :7], rows[:, 7:15], rows[:, 15:23], rows[:, 23:31], rows[:, 31:38]
        self.t0 = np.concatenate([np.zeros((len(laws), 1)), dt.cumsum(axis=1)], axis=1)  # RuckigLaw._t
        self.duration, self.length = rows[:, 38].copy(), rows[:, 39].copy()
        self.p, self.v, self.a, self.j = (np.ascontiguousarray(x) for x in (self.p, self.v, self.a, self.j))
        for i, law in enumerate(laws):  # (the table holds no law: no reference cycle)
            law._stacked = (self, i)

    @classmethod
    def of(cls, laws: list[TimeLaw]) -> StackedLaws | None:
        """The laws stacked (the table they were last stacked in, if it is exactly these laws)."""
        if not laws:
            return None
        last = getattr(laws[0], "_stacked", None)
        if last is not None and last[0].size == len(laws):
            table = last[0]
            if all((st := getattr(law, "_stacked", None)) is not None and st[0] is table and st[1] == i
                   for i, law in enumerate(laws)):
                return table
        ok = all(isinstance(law, RuckigLaw) and law._vectorised and len(law.phases[0]) == 7 for law in laws)
        return cls(laws) if ok else None  # type: ignore[arg-type]

    def check_times(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """Every law's :meth:`RuckigLaw.check_times` one after another, and the edges (n + 1,)
        between them."""
        rows = np.concatenate([linspaces(self.duration, n), np.clip(self.t0, 0.0, self.duration[:, None])], axis=1)
        rows.sort(axis=1)
        keep = np.ones(rows.shape, dtype=bool)
        keep[:, 1:] = rows[:, 1:] != rows[:, :-1]
        return rows[keep], np.concatenate([[0], keep.sum(axis=1).cumsum()])

    def state(self, g: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(s, sd, sdd) of law ``g[i]`` at time ``t[i]``, for every i (in ``travel_kernel.c``
        where it is loaded: the same arithmetic)."""
        lib = travel_kernel()
        if lib is not None:
            got = self._compiled_state(lib, g, t)
            if got is not None:
                return got
        t = np.clip(t, 0.0, self.duration.take(g))
        # the phase of each time: searchsorted(side="right") - 1 in its law's start times, counted
        # phase by phase (one pass per phase start, not per (sample, phase) pair)
        k = np.full(len(t), -1)
        for col in self.t0.T:
            k += col.take(g) <= t
        np.clip(k, 0, 6, out=k)
        flat = g * self.t0.shape[1] + k  # the phase's index in each flattened (laws, m) table
        d = t - self.t0.take(flat)
        a, v, p = (x.take(g * x.shape[1] + k) for x in (self.a, self.v, self.p))
        j = self.j.take(g * self.j.shape[1] + k)
        s = p + d * (v + d * (a / 2 + d * j / 6))
        return np.clip(s, 0.0, self.length.take(g)), v + d * (a + d * j / 2), a + d * j

    def _compiled_state(self, lib: ctypes.CDLL, g: np.ndarray, t: np.ndarray
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """:meth:`state` by ``travel_law_state``, or None where the arguments are not flat arrays of
        one length or some law index is out of range (then numpy's code runs, and raises)."""
        g, t = np.asarray(g), np.asarray(t)
        if g.ndim != 1 or t.ndim != 1 or len(g) != len(t) or g.dtype.kind not in "iu" or t.dtype != np.float64:
            return None
        out = np.empty((3, len(t)))
        if lib.travel_law_state(len(t), self.size, np.ascontiguousarray(g, dtype=np.int64), np.ascontiguousarray(t),
                                self._law_table, out) < 0:
            return None
        return out[0], out[1], out[2]

    @cached_property
    def _law_table(self) -> np.ndarray:
        """t0, p, v, a (8 columns each), j (7), duration, length of every law, one row each (41)."""
        return np.ascontiguousarray(np.concatenate([self.t0, self.p, self.v, self.a, self.j, self.duration[:, None],
                                                    self.length[:, None]], axis=1))


def _groups(edges: np.ndarray) -> np.ndarray:
    """The group of every element of a flat array cut at ``edges``."""
    return np.arange(len(edges) - 1).repeat(np.diff(edges))


def _peaks(values: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """max over each group's rows of ``values`` (N, 4) -> (groups, 4); no group is empty."""
    return np.maximum.reduceat(values, edges[:-1], axis=0)


def _group_jerk(t: np.ndarray, qdd: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """|:func:`~speedopt.timing.check.jerk_by_differences`| of every group, flat (N, 4): row i
    from sample i to i + 1, 0 at each group's last sample (so a group of one sample has jerk 0)."""
    j = np.zeros_like(qdd)
    j[:-1] = np.abs(jerk_by_differences(t, qdd))
    j[edges[1:] - 1] = 0.0
    return j


# numpy's tanh is exactly +-1 from |x| = 20 on (in doubles 1 - tanh|x| < 2^-54 beyond 19.06); checked
# here for the numpy in use, the rest of the range is left to np.tanh.
TANH_ONE = 20.0
_TANH_SATURATES = bool((np.tanh(np.array([TANH_ONE, 25.0, 1e3, 1e300, np.inf])) == 1.0).all()
                       and (np.tanh(-np.array([TANH_ONE, 25.0, 1e3, 1e300, np.inf])) == -1.0).all())


def _tanh(x: np.ndarray) -> np.ndarray:
    """``np.tanh(x)``, the same values, evaluated only where it is not +-1 (most samples of a
    travel move much faster than the friction model's sign-velocity scale)."""
    if not _TANH_SATURATES:
        return np.tanh(x)
    out = np.copysign(1.0, x)
    near = ~(np.abs(x) >= TANH_ONE)  # NaN too
    out[near] = np.tanh(x[near])
    return out


def _powers3(x: np.ndarray) -> np.ndarray:
    """x**3 per element with Python's float power, as the one-travel code computes lam**3."""
    return np.array([v**3 for v in x.tolist()])


class _KeptSamples:
    """The samples of a :class:`_ScaledProfiles` that :meth:`_ScaledProfiles.ok` evaluates: their
    rows of its arrays, the travel of each (``g``), the travels that have any (``groups``) and
    where each one's rows start (``edges``, with the end).  ``limits`` None keeps every sample."""

    def __init__(self, prof: _ScaledProfiles | _KeptSamples, limits: Limits | None, scale: np.ndarray | None = None):
        a, b, c = prof.n2
        self.fr = fr = prof.fr
        if limits is None or (limits.force is None and limits.power is None):
            rows = np.arange(len(prof.g))
        elif scale is None:
            r0, step = prof.rigid0, prof.rigid_step
            size = np.abs(r0) + np.abs(step)
            rigid = np.maximum(np.abs(r0), np.abs(r0 + step)) + 1e-12 * size
            n2 = a + np.maximum(b, 0.0) + np.maximum(c, 0.0) + 1e-12 * (np.abs(a) + np.abs(b) + np.abs(c))
            mag = abs(fr.coulomb) + abs(fr.normal_coefficient) * np.sqrt(np.maximum(n2, 0.0) + NORMAL_EPS**2)
            qd = np.abs(prof.qd1)
            f = (rigid + mag + abs(fr.viscous) * qd) * (1.0 + 1e-9)
            safe = np.isfinite(f)  # NaN never counts as safe
            if limits.force is not None:
                safe &= f < limits.force
            if limits.power is not None:
                safe &= f * qd < limits.power
            rows = (~row_all(safe)).nonzero()[0]
        else:
            # the same bounds for lam in [0, h] (h = scale of the sample's travel, at most 1): the
            # rigid force lies between its values at lam^2 = 0 and h^2, |N|^2 is at most
            # a + max(b, 0) h^2 + max(c, 0) h^4 (h^2 <= 1), |qd| at most h |qd1|; a travel of
            # scale 0 keeps no samples
            h = scale.take(prof.g)[:, None]
            h2 = h * h
            r0, step = prof.rigid0, prof.rigid_step
            size = np.abs(r0) + np.abs(step)
            rigid = np.maximum(np.abs(r0), np.abs(r0 + h2 * step)) + 1e-12 * size
            n2 = (a + np.maximum(b, 0.0) * h2 + np.maximum(c, 0.0) * (h2 * h2)
                  + 1e-12 * (np.abs(a) + np.abs(b) + np.abs(c)))
            mag = abs(fr.coulomb) + abs(fr.normal_coefficient) * np.sqrt(np.maximum(n2, 0.0) + NORMAL_EPS**2)
            qd = np.abs(prof.qd1) * h
            f = (rigid + mag + abs(fr.viscous) * qd) * (1.0 + 1e-9)
            safe = np.isfinite(f)
            if limits.force is not None:
                safe &= f < limits.force
            if limits.power is not None:
                safe &= f * qd < limits.power
            rows = (~row_all(safe) & (h[:, 0] > 0)).nonzero()[0]
        self.g = prof.g.take(rows)
        self.rigid0, self.rigid_step, self.qd1 = (x.take(rows, axis=0) for x in (prof.rigid0, prof.rigid_step,
                                                                                      prof.qd1))
        self.n2 = tuple(x.take(rows, axis=0) for x in (a, b, c))
        first = np.ones(len(rows), dtype=bool)
        first[1:] = self.g[1:] != self.g[:-1]
        starts = first.nonzero()[0]
        self.groups = self.g[starts]
        self.edges = np.append(starts, len(rows))


class _ScaledProfiles:
    """:class:`_ScaledProfile` of many travels at once (flat arrays cut at ``edges``): the
    bisection runs for all of them together, one numpy pass per step over the samples that may
    bind (:meth:`kept`), with exactly the one-travel arithmetic (the same lam results)."""

    def __init__(self, machine: Machine, t: np.ndarray, edges: np.ndarray, moving: dict, rest: dict, half: dict,
                 prune: bool = True):
        self.machine, self.t, self.edges, self.g = machine, t, edges, _groups(edges)
        self.moving, self.rest, self.half = moving, rest, half
        self.fr = machine.friction
        self.rigid0 = rest["f_rigid"]
        self.qd1 = moving["qd"]
        lib = travel_kernel()
        terms = (self.rigid0, moving["f_rigid"], rest["normal"], half["normal"], moving["normal"])
        if lib is not None and all(x.shape == self.rigid0.shape for x in terms):  # in one pass (travel_coefficients)
            step, a, b, c = (np.empty(self.rigid0.shape) for _ in range(4))
            lib.travel_coefficients(self.rigid0.size, *(np.ascontiguousarray(x, dtype=float) for x in terms),
                                    step, a, b, c)
            self.rigid_step, self.n2 = step, (a, b, c)
        else:
            self.rigid_step = moving["f_rigid"] - rest["f_rigid"]
            y0, yh, y1 = rest["normal"] ** 2, half["normal"] ** 2, moving["normal"] ** 2
            curvature = 2 * (y1 - 2 * yh + y0)
            self.n2 = (y0, (y1 - y0) - curvature, curvature)
        if lib is not None:  # the same peaks in one pass (travel_group_peaks)
            groups = len(edges) - 1
            velocity, acceleration, jerk = (np.empty((groups, 4)) for _ in range(3))
            lib.travel_group_peaks(groups, np.ascontiguousarray(edges, dtype=np.int64),
                                   *(np.ascontiguousarray(x, dtype=float) for x in (t, self.qd1, moving["qdd"])),
                                   velocity, acceleration, jerk)
            self.jerk1, self.qd_peak, self.qdd_peak = row_max(jerk), row_max(velocity), row_max(acceleration)
        else:
            self.jerk1 = row_max(_peaks(_group_jerk(t, moving["qdd"], edges), edges))
            self.qd_peak = row_max(_peaks(np.abs(self.qd1), edges))
            self.qdd_peak = row_max(_peaks(np.abs(moving["qdd"]), edges))
        self.prune = prune
        self._kept: dict[tuple, _KeptSamples] = {}

    def kept(self, limits: Limits) -> _KeptSamples:
        """The samples whose force or power may reach ``limits`` at some lam in [0, 1] (all of
        them unless ``prune``), cached per limit pair.

        The others cannot decide a candidate: for lam in [0, 1] (so lam^2 in [0, 1]) the rigid
        force lies between its values at lam^2 = 0 and 1, |N|^2 = a + lam^2 b + lam^4 c is at most
        a + max(b, 0) + max(c, 0), |tanh| <= 1 and |qd| <= |qd1|, which bounds |f| and |f qd| of
        every candidate; with a margin far above the few roundings of :meth:`ok` (relative 1e-9,
        plus 1e-12 of the magnitudes summed), a sample whose bounds stay below both limits on every
        drive has |f| <= force and |f qd| <= power exactly as :meth:`ok` computes them, whatever
        lam: dropping it changes no group's verdict (a peak above a limit is elsewhere, or none)."""
        key = (limits.force, limits.power)
        got = self._kept.get(key)
        if got is None:
            got = self._kept[key] = _KeptSamples(self, limits) if self.prune else _KeptSamples(self, None)
        return got

    def one(self, i: int) -> _ScaledProfile:
        """The one-travel profile of travel i."""
        a, b = self.edges[i], self.edges[i + 1]
        part = [{k: v[a:b] for k, v in d.items()} for d in (self.moving, self.rest, self.half)]
        return _ScaledProfile(self.machine, self.t[a:b], *part)

    def ok(self, lam: np.ndarray, limits: Limits, kept: _KeptSamples | None = None) -> np.ndarray:
        """:meth:`_ScaledProfile.ok` of every travel at its own ``lam`` (``kept``: the samples that
        may bind at these lams, if narrower than :meth:`kept`'s)."""
        l2 = lam * lam
        bad = np.zeros(len(lam), dtype=bool)
        if limits.velocity is not None:
            bad |= lam * self.qd_peak > limits.velocity
        if limits.acceleration is not None:
            bad |= l2 * self.qdd_peak > limits.acceleration
        if limits.jerk is not None:
            bad |= self.jerk1 * _powers3(lam) > limits.jerk
        if limits.force is None and limits.power is None:
            return ~bad
        # The force and power terms of every sample that may bind (see kept; velocity and
        # acceleration are the scalar checks above exactly: max |lam x| = lam max |x|).
        # (In place, in the one-travel order of operations: the same values.)
        k = self.kept(limits) if kept is None else kept
        if not len(k.g):
            return ~bad
        lr, l2r = lam[k.g][:, None], l2[k.g][:, None]
        f = l2r * k.rigid_step
        f += k.rigid0  # the rigid forces
        a, b, c = k.n2
        mag = l2r * c
        mag += b
        mag *= l2r
        mag += a
        np.maximum(mag, 0.0, out=mag)  # |N|^2
        mag += NORMAL_EPS**2
        np.sqrt(mag, out=mag)
        fr = self.fr
        mag *= fr.normal_coefficient
        mag += fr.coulomb
        qd = lr * k.qd1
        sign = _tanh(qd / fr.sign_velocity_scale)
        sign *= mag
        f += sign
        f += fr.viscous * qd
        if limits.force is not None:
            bad[k.groups] |= row_max(_peaks(np.abs(f), k.edges)) > limits.force
        if limits.power is not None:
            bad[k.groups] |= row_max(_peaks(np.abs(f * qd), k.edges)) > limits.power
        return ~bad

    def largest_scales(self, limits: Limits, places: Sequence[str]) -> np.ndarray:
        """:meth:`_ScaledProfile.largest_scale` of every travel, the bisections stepped together
        (a travel done early keeps its result; the error is the first infeasible travel's): in
        the compiled kernel if there is one (:meth:`_compiled_scales`), else in numpy."""
        lib = travel_kernel()
        if lib is not None:
            lo, failed = self._compiled_scales(lib, limits)
        else:
            lo, failed = self._numpy_scales(limits)
        if failed:
            i = min(failed)
            limit, drive = self.one(i).failing(failed[i], limits) or (None, None)
            which = f"the {limit} limit" + (f" of drive {drive}" if drive else "") if limit else "the limits"
            raise InfeasibleError(f"travel: {which} cannot be met at any speed at {places[i]} (even {MIN_SCALE:g} of "
                                  "the drive-limit profile fails)", limit, drive, places[i])
        return lo

    def _compiled_scales(self, lib: ctypes.CDLL, limits: Limits) -> tuple[np.ndarray, dict[int, float]]:
        """:meth:`_numpy_scales` in ``travel_kernel.c``: every travel's candidates in turn, each
        judged on the samples that may bind at it (``kept``'s bound, narrowed after a travel's
        third and sixth candidates as NARROW_AT), with ok's operations; numpy computes the tanh
        of the arguments that are not saturated, one call per step of all the bisections."""
        n = len(self.edges) - 1
        fr = self.fr
        which = sum(bit for bit, bound in zip((1, 2, 4, 8, 16), (limits.force, limits.power, limits.velocity,
                                                                   limits.acceleration, limits.jerk), strict=True)
                    if bound is not None)
        bounds = [float(b) if b is not None else 0.0 for b in (limits.force, limits.power, limits.velocity,
                                                               limits.acceleration, limits.jerk)]
        a, b, c = self.n2
        samples = [np.ascontiguousarray(x, dtype=float) for x in (self.rigid0, self.rigid_step, a, b, c, self.qd1)]
        edges = np.ascontiguousarray(self.edges, dtype=np.int64)
        size = int(edges[-1])
        rows, kept, finite = np.empty(size, dtype=np.int64), np.empty(n, dtype=np.int64), np.empty(n, dtype=np.uint8)
        friction = (float(fr.coulomb), float(fr.normal_coefficient), float(fr.viscous))
        if which & 3:
            lib.travel_prune(n, *samples, edges, *friction, NORMAL_EPS**2, bounds[0], bounds[1], which, rows, kept,
                             finite)
        else:
            kept[:] = 0
        peaks = [np.ascontiguousarray(x, dtype=float) for x in (self.qd_peak, self.qdd_peak, self.jerk1)]
        stage, pending, tstart, steps = (np.zeros(n, dtype=np.int64) for _ in range(4))
        lo, hi, lam, failed_hi = np.zeros(n), np.ones(n), np.zeros(n), np.zeros(n)
        args = 4 * int(kept.sum()) if which & 3 else 0  # (the tanh arguments of a step: of kept rows only)
        xbuf, tbuf = np.empty(max(args, 1)), np.empty(max(args, 1))
        out = np.zeros(1, dtype=np.int64)
        constants = np.array([*friction, float(fr.sign_velocity_scale), NORMAL_EPS**2, TANH_ONE, BISECTION_TOL,
                              MIN_SCALE, *bounds])
        arrays = (*samples, edges, *peaks, rows, kept, finite, stage, lo, hi, lam, pending, tstart, steps, failed_hi,
                  xbuf, tbuf, out)  # (alive until the loop ends: the kernel holds their addresses)
        addresses = np.array([data_address(x) for x in arrays], dtype=np.int64)
        while True:
            count = lib.travel_advance(n, addresses, constants, which)
            if not out[0]:
                break
            if count:
                np.tanh(xbuf[:count], out=tbuf[:count])
        return lo, {int(i): float(failed_hi[i]) for i in (stage == 4).nonzero()[0]}

    def _numpy_scales(self, limits: Limits) -> tuple[np.ndarray, dict[int, float]]:
        """The bisections stepped together in numpy: every travel's result (lo) and the scale
        (hi) at which each infeasible travel gave up."""
        n = len(self.edges) - 1
        lo, hi = np.zeros(n), np.ones(n)
        stage = np.where(self.ok(np.ones(n), limits), 3, 1)  # 1: halving hi, 2: bisecting, 3: done
        lo[stage == 3] = 1.0
        failed: dict[int, float] = {}
        kept, steps = None, 0
        while (stage < 3).any():
            halving = stage == 1
            hi[halving] *= 0.5
            small = halving & (hi < MIN_SCALE)
            for i in small.nonzero()[0]:
                failed[int(i)] = float(hi[i])
            stage[small] = 4  # infeasible
            bisect = stage == 2
            converged = bisect & ~(hi - lo > BISECTION_TOL * hi)
            stage[converged] = 3
            bisect &= ~converged
            halving &= ~small
            lam = np.where(bisect, 0.5 * (lo + hi), hi)
            todo = halving | bisect
            if not todo.any():
                break
            steps += 1
            if steps in NARROW_AT and (limits.force is not None or limits.power is not None):
                # every later candidate of a travel is at most its hi now if it bisects, at most
                # min(1, 2 hi) if it is halving (its bracket may become [hi, 2 hi]), none if it is
                # done: fewer samples may bind
                top = np.where(bisect, hi, np.where(halving, np.minimum(1.0, 2 * hi), 0.0))
                kept = _KeptSamples(self.kept(limits) if kept is None else kept, limits, top)
            good = self.ok(np.where(todo, lam, 0.0), limits, kept)
            found = halving & good  # the halving found a feasible hi: bracket [hi, 2 hi]
            lo[found], hi[found] = hi[found], np.minimum(1.0, 2 * hi[found])
            stage[found] = 2
            up, down = bisect & good, bisect & ~good
            lo[up], hi[down] = lam[up], lam[down]
        return lo, failed


def _law_states(machine: Machine, paths: list[ToolPath], laws: list[TimeLaw], n: int,
                lines: LineTable | None = None) -> tuple[np.ndarray, np.ndarray, tuple]:
    """Check times (``law.check_times(n)`` of every law, flat), their edges and the states
    (s, sd, sdd, tip, p, pd, pdd) of every travel there (flat): :func:`_states_many`, in one
    numpy pass for straight lines under seven-phase ruckig laws (``lines``: the paths' table if
    known)."""
    lines, table = lines or LineTable.of(paths), StackedLaws.of(laws)
    if lines is None or table is None:
        times = [law.check_times(n) for law in laws]
        edges = np.concatenate([[0], np.cumsum([len(t) for t in times])])
        states = _states_many(machine, paths, laws, times)
        return np.concatenate(times), edges, tuple(np.concatenate([st[k] for st in states]) for k in range(7))
    lib = travel_kernel()
    if lib is not None and n >= 2 and (lines.v[:, 3] == 0.0).all():
        got = _compiled_states(lib, machine, lines, table, n)
        if got is not None:
            return got
    t, edges = table.check_times(n)
    g = _groups(edges)
    s, sd, sdd = table.state(g, t)
    tip, p, pd, pdd = lines.states(machine, g, s, sd, sdd)
    return t, edges, (s, sd, sdd, tip, p, pd, pdd)


def _compiled_states(lib: ctypes.CDLL, machine: Machine, lines: LineTable, table: StackedLaws, n: int
                     ) -> tuple[np.ndarray, np.ndarray, tuple] | None:
    """:func:`_law_states` of lines of constant A in ``travel_kernel.c`` (check times, law
    states, tips and poses in one pass, the poses' per-line terms from numpy), or None where some
    s is NaN (then :meth:`LineTable.poses` compares A sample by sample)."""
    count = len(lines.length)
    _, offset, (dp, ddp) = lines._line_terms(machine)
    size = count * (n + 8)  # at most n times and 8 phase starts per law
    edges = np.empty(count + 1, dtype=np.int64)
    t, s, sd, sdd = (np.empty(size) for _ in range(4))
    tip, p, pd, pdd = (np.empty((size, 4)) for _ in range(4))
    laws = (table.t0, table.p, table.v, table.a, table.j, table.duration, table.length)
    line = (lines.c, lines.v, lines.s0, lines.seg_length, lines.length)
    m = lib.travel_states(count, n, *(np.ascontiguousarray(x, dtype=float) for x in (*laws, *line)),
                          ROTATION_RADIUS, *(np.ascontiguousarray(x, dtype=float) for x in (offset, dp, ddp)),
                          edges, t, s, sd, sdd, tip, p, pd, pdd)
    if m < 0:
        return None
    return t[:m], edges, (s[:m], sd[:m], sdd[:m], tip[:m], p[:m], pd[:m], pdd[:m])


def _checks(trajs: list[Trajectory], t: np.ndarray, edges: np.ndarray, states: tuple, out: dict,
            limits: Limits) -> list[LimitCheck]:
    """:func:`~speedopt.timing.check.check_samples` of every travel (its samples the rows
    ``edges[i]:edges[i + 1]`` of the flat ``states`` and ``out``, jerk from the same samples),
    the peaks of all of them in one pass; a travel with a violation (or a single sample) is
    checked alone."""
    f, qd, qdd = out["f"], out["qd"], out["qdd"]
    lib = travel_kernel()
    if lib is not None:  # the peaks, energies and works of every travel in one pass (travel_group_checks)
        groups = len(edges) - 1
        tables = [np.empty((groups, 4)) for _ in range(5)]
        energy, work = np.empty(groups), np.empty(groups)
        lib.travel_group_checks(groups, np.ascontiguousarray(edges, dtype=np.int64),
                                *(np.ascontiguousarray(x, dtype=float) for x in (t, f, qd, qdd)), *tables, energy, work,
                                np.empty(len(t)))
        peaks = dict(zip(("force", "power", "velocity", "acceleration", "jerk"), tables, strict=True))
        sums: tuple[list, list] | None = (energy.tolist(), work.tolist())
    else:
        power = f * qd
        values = limit_magnitudes(f, power, qd, qdd)
        peaks = {k: _peaks(v, edges) for k, v in values.items()}
        peaks["jerk"] = _peaks(_group_jerk(t, qdd, edges), edges)
        dt = np.diff(t)
        positive, net = row_sums(np.clip(power, 0, None)), row_sums(power)
        energy = dt * (positive[1:] + positive[:-1]) / 2.0
        work = dt * (net[1:] + net[:-1]) / 2.0
        sums = None
    bounds = {name: getattr(limits, name) for name in peaks if getattr(limits, name) is not None}
    over = np.diff(edges) < 2  # check_samples has no jerk for one sample: let it check those alone
    # each travel's largest peak over its drives, per limit, as a share of the limit
    shares = {name: (row_max(peaks[name]) / bound).tolist() for name, bound in bounds.items()}
    for name, bound in bounds.items():
        over |= row_any(beyond(peaks[name], bound))
    checks = []
    # each travel's peaks (rows of the per-limit tables) and shares, zipped at C speed
    names, share_names = list(peaks), list(shares)
    peak_rows = zip(*(list(v) for v in peaks.values()), strict=True)
    share_rows = zip(*shares.values(), strict=True) if shares else iter(lambda: (), None)
    if sums is not None and not over.any():  # (every travel within its limits: no one checked alone)
        return [LimitCheck(dict(zip(names, pks, strict=True)), dict(zip(share_names, sh, strict=True)), [], e, w)
                for pks, sh, e, w in zip(peak_rows, share_rows, *sums)]
    edge = edges.tolist()
    add = np.add.reduce
    for i, (traj, is_over, pks, sh) in enumerate(zip(trajs, over.tolist(), peak_rows, share_rows)):
        a, b = edge[i], edge[i + 1]
        if is_over:
            st = tuple(x[a:b] for x in states)
            samples = _samples(t[a:b], st, {k: v[a:b] for k, v in out.items()})
            checks.append(check_samples(traj, samples, limits, jerk_samples=samples))
            continue
        pk = dict(zip(names, pks, strict=True))
        util = dict(zip(share_names, sh, strict=True))
        if sums is not None:
            checks.append(LimitCheck(pk, util, [], sums[0][i], sums[1][i]))
            continue
        # (np.add.reduce: what ndarray.sum calls, without its Python wrapper)
        checks.append(LimitCheck(pk, util, [], float(add(energy[a:b - 1])), float(add(work[a:b - 1]))))
    return checks


class _Places(Sequence[str]):
    """Where each path starts, as text (``str(path.source(0.0))``), made only when an error needs it."""

    def __init__(self, paths: Sequence[ToolPath]):
        self.paths = paths

    def __len__(self) -> int:
        return len(self.paths)

    def __getitem__(self, i):  # type: ignore[override]
        if isinstance(i, slice):
            return [str(p.source(0.0)) for p in self.paths[i]]
        return str(self.paths[i].source(0.0))


def _ruckig_law(length: float, v: float, a: float, j: float, places: Sequence[str], i: int) -> RuckigLaw:
    """:func:`ruckig_law` naming ``places[i]`` if it fails (ruckig is deterministic: the same failure)."""
    try:
        return ruckig_law(length, v, a, j)
    except TimingError:
        return ruckig_law(length, v, a, j, places[i])


_ZEROS: list[np.ndarray] = []  # [read-only zeros (rows, 4)], grown as needed


def _zero_rows(n: int) -> np.ndarray:
    """Zeros (n, 4), read-only: a view of one array kept per process (the rest rates of the
    profiles, not a fresh array of fresh pages per batch)."""
    if not _ZEROS or len(_ZEROS[0]) < n:
        zeros = np.zeros((max(n, 2 * len(_ZEROS[0]) if _ZEROS else n), 4))
        zeros.flags.writeable = False
        _ZEROS[:] = [zeros]
    return _ZEROS[0][:n]


def _ruckig_laws(plans: Sequence[tuple[int, float, float, float, float]], places: Sequence[str]) -> list[RuckigLaw]:
    """:func:`_ruckig_law` of every (i, length, v, a, j) of ``plans``, in one loop: a law ruckig
    plans at the first try is made here (the same input and call as ruckig_law's first, so the
    same trajectory), any other goes through _ruckig_law (its nudges, its error)."""
    otg, inp = _rest_to_rest()
    calculate, trajectory, error = otg.calculate, ruckig.Trajectory, ruckig.RuckigError
    working, finished = ruckig.Result.Working, ruckig.Result.Finished
    laws: list[RuckigLaw] = []
    # the laws' rows of their StackedLaws, written as each law is made (None once one is not vectorised)
    flat: list[float] | None = []
    for i, length, v, a, j in plans:
        inp.target_position = [float(length)]
        inp.max_velocity, inp.max_acceleration = [float(v)], [float(a)]
        inp.max_jerk = [float(j) * (1.0 - RUCKIG_NUDGES[0])]
        traj = trajectory(1)
        try:
            result = calculate(inp, traj)
        except error:
            result = None
        law = RuckigLaw(traj, length) if result == working or result == finished else _ruckig_law(
            length, v, a, j, places, i)
        laws.append(law)
        if flat is not None:
            if law._vectorised and len(law.phases[0]) == 7:
                for x in law.phases:
                    flat.extend(x)
                flat.append(law.duration), flat.append(law.length)
            else:
                flat = None
    if flat is not None and laws and len(flat) == 40 * len(laws):
        StackedLaws(laws, flat)  # (each law keeps its row: StackedLaws.of finds them)
    return laws


def plan_travels(paths: list[ToolPath], machine: Machine, limits: Limits,
                 n_check: int = N_CHECK,
                 max_speed: float | Sequence[float | None] | None = None) -> list[TravelResult]:
    """:func:`plan_travel` for several lines, all at once: the inverse dynamics of all of them in
    a few large CasADi calls, the bisections on lam stepped together and the re-checks in one
    pass (the same results as one line at a time).  ``max_speed`` (m/s) caps the path speed on
    top of the drive limits: one cap for every line, or one per line (None: no cap)."""
    if not paths:
        return []
    limits = travel_limits(machine, limits)
    check_limits = limits if limits.jerk is not None else replace(limits, jerk=None)
    caps = list(max_speed) if isinstance(max_speed, Sequence) else [max_speed] * len(paths)
    places = _Places(paths)
    lines = LineTable.of(paths)
    lengths = [path.length for path in paths]
    triples = _base_triples(paths, machine, limits, caps, lines, lengths)
    base_laws = _ruckig_laws([(i, length, v0, a0, j0) for i, (length, (v0, a0, j0)) in enumerate(zip(
        lengths, triples, strict=True))], places)
    t, edges, (*_, p, pd, pdd) = _law_states(machine, paths, base_laws, N_SAMPLES, lines)
    # Each profile at lam^2 = 1, 0 and 1/2 (see _ScaledProfile), in one evaluation (the poses'
    # terms once for all three; only the outputs the bisection reads).
    zero = _zero_rows(len(pd))
    moving, rest, half = dynamics_for(machine).at_three_rates(p, [(pd, pdd), (zero, zero),
                                                                   (pd * math.sqrt(0.5), pdd * 0.5)])
    lams = _ScaledProfiles(machine, t, edges, moving, rest, half).largest_scales(limits, places).tolist()
    # Re-check every chosen law with the exact inverse dynamics (one sampling serves every limit,
    # jerk included); a line whose samples between the bisection's find an overshoot backs off.
    results: list[TravelResult | None] = [None] * len(paths)
    todo: Sequence[int] = range(len(paths))  # (a range: lines.take gives the table itself)
    for attempt in range(BACKOFFS):
        plans = []
        for i in todo:
            lam = lams[i] * BACKOFF**attempt
            v0, a0, j0 = triples[i]
            plans.append((i, lengths[i], v0 * lam, a0 * lam**2, j0 * lam**3))
        trajs = [Trajectory(paths[i], machine, law, method="travel")
                 for i, law in zip(todo, _ruckig_laws(plans, places), strict=True)]
        t, edges, states = _law_states(machine, [paths[i] for i in todo], [tr.law for tr in trajs], n_check,
                                       lines.take(todo) if lines is not None else None)
        out = dynamics_for(machine).drives(*states[4:])
        failed = []
        for i, traj, check in zip(todo, trajs, _checks(trajs, t, edges, states, out, check_limits), strict=True):
            if check.ok:
                lam = lams[i] * BACKOFF**attempt
                v0, a0, j0 = triples[i]
                results[i] = TravelResult(traj, check, v0 * lam, a0 * lam**2, j0 * lam**3, lam, {"backoffs": attempt})
            else:
                failed.append((i, check))
        if not failed:
            return results  # type: ignore[return-value]
        todo = [i for i, _ in failed]
    raise failed[0][1].error("travel")


def plan_travel(path: ToolPath, machine: Machine, limits: Limits, n_check: int = N_CHECK) -> TravelResult:
    """The fastest straight rest-to-rest ruckig travel along ``path`` within ``limits``.

    ``limits.jerk`` None means the machine's jerk limit.  Raises InfeasibleError if even a very
    slow travel violates a limit (e.g. gravity alone needs more than the force limit).
    """
    return plan_travels([path], machine, limits, n_check)[0]


def extrude_only_time(e_delta: float, speed: float, extruder: Extruder | None) -> float:
    """Time (s) of an E-only move (retraction/unretraction) of ``e_delta`` m of filament at the
    commanded speed ``speed`` (m/s), SI throughout.

    With an ``extruder`` (the machine's ``[extruder]``) the move is what Klipper plans for it: a
    symmetric trapezoid from rest to rest, cruising at ``min(speed, extruder.max_velocity)`` and
    accelerating at ``extruder.max_accel`` (a triangle when it is too short to reach the cruise).
    Without one it is ``|E| / speed``, the time the slicer's F implies.
    """
    d = abs(e_delta)
    if not math.isfinite(d) or d == 0.0:
        return 0.0
    if extruder is None:
        return d / speed
    v, a = min(speed, extruder.max_velocity), extruder.max_accel
    if d * a >= v * v:  # reaches the cruise: accelerating and decelerating take v / a each, cover v^2 / a
        return d / v + v / a
    return 2.0 * math.sqrt(d / a)


def rest_time(e_delta_mm: float, feed_mm_min: float | None, extruder: Extruder | None = None,
              default_feed_mm_min: float = 2400.0) -> float:
    """Time (s) of an E-only move (retraction/unretraction) as read from G-code: E in mm of
    filament, F in mm/min (with no F yet, ``default_feed_mm_min``); :func:`extrude_only_time`'s rule.
    """
    feed = feed_mm_min if feed_mm_min and feed_mm_min > 0 else default_feed_mm_min
    if not math.isfinite(e_delta_mm):
        return 0.0
    return extrude_only_time(e_delta_mm * 1e-3, feed / 60.0 * 1e-3, extruder)
