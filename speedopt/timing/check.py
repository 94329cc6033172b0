"""Re-checking a trajectory against the exact limits, with the exact inverse dynamics.

Every timing method's result goes through :func:`check_trajectory` before it is returned: a
method never marks its own homework.

Between samples.  A grid law (TOPP, the windows) holds sdd constant on each grid interval, so
there every limited quantity (drive force, power, velocity, acceleration) is a smooth function of
s wherever the path is smooth and no drive is near rest (where the friction's smoothed sign
turns).  The windows' re-check samples each interval at 0, 1/3 and 2/3 of its length (and at
every breakpoint and every 3 degrees of turn).  On such an interval it also takes the peak over
the whole interval, its end included, of models through three of its samples
(:func:`interval_peaks`): the path speed is exact (sd^2 is linear in s), and the smooth factors
(drive rate per path speed, drive acceleration, force less its viscous part) are quadratics in s.
That is the interval's peak up to the models' interpolation remainder, third order in the
interval's length h: at most h^3 max|g3| / 27 for the third s-derivative g3 of a factor (largest
at the interval's end).  The samples alone would leave a first-order gap: the last third of each
interval runs to the next interval's first sample, which has the next sdd.
``LimitCheck.between`` gives how much this raised each limit's peak, as a share of the limit.
Intervals with a breakpoint inside or a drive near rest are judged by their samples alone.

Compiled.  Around the inverse dynamics, a re-check's arithmetic runs in C (``check_kernel.c``):
a grid law's sample times and states, the peaks between samples, the sampled peaks, the verdicts
and the energy; the numpy code here is its reference (the same operations in the same order, so
the same values to the bit) and runs instead without a compiler or with SPEEDOPT_CHECK_KERNEL=0.
A window's re-check (a grid law, no jerk: :func:`_check_grid_window`) makes five kernel calls
around its two path evaluations, one pose and one dynamics evaluation: the join points and
midpoints; the turns' directions (numpy's arccos between); the turns' points, the sample times
and states with the grid's rows split off; the states gathered with their pose rates; then the
peaks between samples, the sampled peaks and the verdicts in one call.  That last call takes
the four drives as the lanes of vector instructions where the processor has AVX2 (the same
operations lane by lane: the same values; ``check_lanes(0)`` in the library runs the scalar code).

One call.  Where the window's path is a SubPath of a path the path kernel evaluates and the
drive Function runs as its compiled pairs code, the whole re-check is one kernel call
(:func:`_check_window_at_once`, ``window_check``): the five calls above, and between them the
path kernel's ``path_evaluate`` and ``pose_from_tip`` and the pairs code, called by address (the
same compiled code, so the same values), and numpy's own arccos loop (``numpy_loops.c``; libm's acos
where it cannot be read off the ufunc), used only after a once-per-process check that it agrees to
the bit with np.arccos on this machine (:func:`_acos_exact`).  A
window whose re-check finds a limit exceeded is re-checked by the five calls, which also give the
violations' values and places.  The same library cuts a window's solved stretch for
:mod:`speedopt.timing.windows` (``window_points``) and makes a GridLaw's tables (``grid_law``).
"""

from __future__ import annotations

import ctypes
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from ..arrays import clip, column_max, data_address, union
from ..dynamics import dynamics_for
from ..errors import InfeasibleError
from ..kinematics import pose_from_tip
from ..machine import Limits
from ..numeric import NUMPY_LOOPS, CKernel, array_pointer
from ..paths.base import ToolPath
from ..paths.subpath import END_SIDE, SubPath
from .grid import CHECK_OFFSET, PathGrid, join_points, refine_by_turning
from .laws import GridLaw
from .trajectory import Samples, Trajectory

CHECK_TURN = np.radians(3.0)  # the re-check samples a turn at least this finely
# "Within the limits" means within (1 + LIMIT_TOLERANCE) times each limit, for every verdict: the
# re-check of every timing method, the sweeps' within_limits column and the reports (a timing's
# allowance between its solved points).
LIMIT_TOLERANCE = 0.005
CHECK_SAMPLES = 4000  # samples spread over time by the law in a re-check (breakpoints and turns come on top)
NEAR_REST = 3.0  # drive speeds within this many friction sign scales of 0: the sign is turning (tanh 3 = 0.995)
UNITS = {"force": "N", "power": "W", "velocity": "m/s", "acceleration": "m/s^2", "jerk": "m/s^3"}
LIMITS = ("force", "power", "velocity", "acceleration")  # the limits on samples, in the kernel's order


def _declare(lib: ctypes.CDLL) -> None:
    dp, lp, i64, f64 = array_pointer(np.float64), array_pointer(np.int64), ctypes.c_int64, ctypes.c_double
    lib.interval_peaks.restype = ctypes.c_int64
    lib.interval_peaks.argtypes = [i64, i64, lp, dp, dp, dp, dp, dp, dp, dp, i64, dp, f64, f64, dp, dp, dp]
    lib.grid_sample_times.restype = ctypes.c_int64
    lib.grid_sample_times.argtypes = [i64, i64, dp, dp, dp, dp, f64, i64, dp, dp, dp, dp, lp, dp, dp, dp]
    lib.check_peaks.restype = None
    lib.check_peaks.argtypes = [i64, dp, dp, dp, dp, i64, i64, dp, dp, i64, dp, dp, f64, dp, dp, dp, dp, dp, dp]
    lib.turn_dots.restype = None
    lib.turn_dots.argtypes = [i64, dp, dp, dp, dp]
    lib.window_samples.restype = ctypes.c_int64
    lib.window_samples.argtypes = [i64, dp, dp, dp, f64, i64, dp, i64, i64, dp, dp, dp, dp, f64, dp, dp, dp, lp, dp,
                                   dp, dp, i64, dp, lp, lp, lp, dp, lp]
    lib.window_states.restype = None
    lib.window_states.argtypes = [i64, i64, lp, dp, dp, dp, dp, dp, dp, dp, dp, dp, dp, dp, dp, dp, dp]
    lib.check_points.restype = ctypes.c_int64
    lib.check_points.argtypes = [i64, dp, f64, f64, dp, dp]
    lib.window_verdicts.restype = ctypes.c_int64
    lib.window_verdicts.argtypes = [i64, i64, i64, lp, dp, dp, dp, dp, dp, dp, dp, dp, i64, dp, dp]
    lib.check_lanes.restype = ctypes.c_int64
    lib.check_lanes.argtypes = [i64]
    void = ctypes.c_void_p
    lib.grid_law.restype = ctypes.c_int64
    lib.grid_law.argtypes = [i64, void, void, void, void, void]
    lib.window_points.restype = ctypes.c_int64
    lib.window_points.argtypes = [i64, void, f64, f64, f64, i64, void, i64, i64, void, f64, i64, void, void, void,
                                  void]
    lib.acos_probe.restype = None
    lib.acos_probe.argtypes = [i64, void, void]
    lib.window_check.restype = ctypes.c_int64
    lib.window_check.argtypes = [i64, i64, void, f64, f64, f64, f64, void, void, void, void, i64, i64, void, void,
                                 void, void, f64, i64, void, void, void, void, void, void, i64, void, void, void]
    # A window re-check's calls again, every array passed as its address (c_void_p): a numpy array
    # argument costs about 2 us of conversion, and a window's five calls take some 70 of them;
    # _check_grid_window passes addresses into its own workspaces and of arrays it has checked.
    void, arrays = ctypes.c_void_p, (dp, lp)
    lib.by_address = {}
    for name in ("check_points", "turn_dots", "window_samples", "window_states", "window_verdicts"):
        fn, ref = lib[name], getattr(lib, name)
        fn.restype, fn.argtypes = ref.restype, [void if t in arrays else t for t in ref.argtypes]
        lib.by_address[name] = fn


# The peaks' arithmetic in C (check_kernel.c): the same operations in the same order as the numpy
# reference here (_interval_peaks_reference, _verdicts_reference), so the same values to the
# bit; SPEEDOPT_CHECK_KERNEL=0 (or no compiler) uses the reference.
KERNEL = CKernel(Path(__file__).with_name("check_kernel.c"), "check_kernel", "SPEEDOPT_CHECK_KERNEL", _declare,
                 "the re-check's peaks are taken in numpy", prelude=(NUMPY_LOOPS,))


def _f64(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64)


@dataclass
class Violation:
    limit: str
    drive: int  # 1-based
    value: float
    bound: float
    t: float
    s: float
    place: str

    def __str__(self) -> str:
        u = UNITS[self.limit]
        return (f"drive {self.drive} {self.limit} {self.value:.4g} {u} exceeds the limit {self.bound:.4g} {u} "
                f"at {self.place} (t = {self.t:.4g} s)")


@dataclass
class LimitCheck:
    """Peaks per drive (absolute values) and the utilisation of each limit (peak / limit)."""

    peaks: dict[str, np.ndarray]
    utilisation: dict[str, float]
    violations: list[Violation] = field(default_factory=list)
    energy_j: float = 0.0  # work delivered by the drives (positive power only)
    net_work_j: float = 0.0  # integral of sum f qd over time
    # per limit: how far the peaks between samples (interval_peaks) raised the sampled peak, as a
    # share of the limit (absent where the check had none)
    between: dict[str, float] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return not self.violations

    @property
    def binding(self) -> str:
        """The limit closest to (or furthest beyond) its bound."""
        if not self.utilisation:
            return "none"
        return max(self.utilisation, key=self.utilisation.get)

    def error(self, source: str, subject: str = "result") -> InfeasibleError:
        """The error for a failed re-check: ``"<source>: <subject> fails its re-check: <first violation>"``,
        naming the limit, drive and place of the first violation."""
        v = self.violations[0]
        return InfeasibleError(f"{source}: {subject} fails its re-check: {v}", v.limit, v.drive, v.place)


def tightened(limits: Limits, check: LimitCheck, factor: float) -> Limits:
    """``limits`` with each limit that ``check`` found exceeded (utilisation u > 1) divided by u and
    multiplied by ``factor`` (< 1): the limits for a re-solve after an overshoot between grid
    points.  ``check.utilisation`` is measured against the true limits, ``limits`` may be the
    (already tightened) ones solved with."""
    return replace(limits, **{name: getattr(limits, name) / u * factor
                              for name, u in check.utilisation.items() if u > 1.0})


def jerk_by_differences(t: np.ndarray, qdd: np.ndarray) -> np.ndarray:
    """Drive jerk between consecutive samples (N-1, 4): differences of qdd (N, 4) over those of t
    (s); 0 where two samples share a time."""
    dt = np.diff(t)
    with np.errstate(divide="ignore", invalid="ignore"):
        j = np.diff(qdd, axis=0) / dt[:, None]
    return np.where(dt[:, None] > 0, j, 0.0)


def jerk_of(samples: Samples) -> np.ndarray:
    """Drive jerk between consecutive samples (N-1, 4), by differences of qdd over time."""
    return jerk_by_differences(samples.t, samples.qdd)


def limit_magnitudes(f: np.ndarray, power: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> dict[str, np.ndarray]:
    """What each limit bounds, per sample and drive: |f| (N), |f qd| (W), |qd| (m/s), |qdd| (m/s^2)."""
    return {"force": np.abs(f), "power": np.abs(power), "velocity": np.abs(qd), "acceleration": np.abs(qdd)}


def beyond(values: np.ndarray, bound: float, tolerance: float = LIMIT_TOLERANCE) -> np.ndarray:
    """Where ``values`` violate ``bound``: beyond ``(1 + tolerance) * bound``."""
    return values > bound * (1 + tolerance)


def _newton(y: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Coefficients (y0, d01, c2) of the quadratics y0 + (d01 + c2 (u - x1)) u through
    (x_i, y[:, i]), for y (m, 3, k) and nodes x = (0, x1, x2)."""
    y0, y1, y2 = y[:, 0], y[:, 1], y[:, 2]
    d01 = (y1 - y0) / x[1]
    return y0, d01, ((y2 - y1) / (x[2] - x[1]) - d01) / x[2]


def _at(coef: tuple[np.ndarray, np.ndarray, np.ndarray], x1: float, u: np.ndarray | float) -> np.ndarray:
    y0, d01, c2 = coef
    return y0 + (d01 + c2 * (u - x1)) * u


def _vertex(coef: tuple[np.ndarray, np.ndarray, np.ndarray], x1: float) -> np.ndarray:
    """Where each quadratic turns, clipped to [0, 1] (1 for a straight line)."""
    _, d01, c2 = coef
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.where(c2 != 0.0, 0.5 * x1 - d01 / (2.0 * c2), 1.0)
    return clip(u, 0.0, 1.0)


@dataclass
class IntervalPeaks:
    """Per limit, the largest magnitude between samples on each grid interval and drive (m, 4),
    0 where the interval is judged by its samples alone, and where it lies (``fraction`` of the
    interval, (m, 4))."""

    law: GridLaw
    values: dict[str, np.ndarray]
    fraction: dict[str, np.ndarray]
    # per limit, the largest value over the intervals per drive (column_max of ``values``), where known
    maxima: dict[str, np.ndarray] | None = None

    def place(self, name: str, interval: int, drive: int) -> tuple[float, float]:
        """Path position (m) and time (s) of a limit's peak on one interval and drive."""
        law = self.law
        s = float(law.s[interval] + (law.s[interval + 1] - law.s[interval]) * self.fraction[name][interval, drive])
        return s, float(law.times_at(np.array([s]))[0])


def interval_peaks(traj: Trajectory, samples: Samples, regular: np.ndarray,
                   fractions: np.ndarray, breakpoints: np.ndarray | None = None) -> IntervalPeaks | None:
    """The peak of each limited quantity on each grid interval of ``traj``'s :class:`GridLaw`
    between its samples, from models through three of them (fractions 0, about 1/2 and the last
    of ``fractions``).  The samples are taken at the interval's own sdd, so the interval's end is
    included (the next interval's first sample has the next sdd).

    The path speed is exact everywhere (sd^2 is linear in s on an interval), so only smooth
    factors are modelled by quadratics in s: the drive rate per path speed k = qd / sd, the drive
    acceleration, and the force less its viscous part (which is viscous * k sd); power is force
    times drive speed.  Each model is taken at the interval's end and where the quadratic through
    the quantity's own samples turns (its peak inside the interval).

    ``regular``: the indices in ``samples`` of the law's check times (``len(fractions)`` per
    interval, in order, then the end).  Only where the quantities are smooth: no breakpoint of
    the path strictly inside the interval, and every drive moving one way on it at more than
    NEAR_REST friction sign scales (where there is dry friction); 0 elsewhere.  None for fewer
    than 3 samples per interval.  ``breakpoints``: ``traj.path.breakpoints()``, where the caller
    has them.
    """
    if len(fractions) < 3:
        return None
    b = traj.path.breakpoints() if breakpoints is None else breakpoints
    lib = KERNEL.load()
    if lib is None:
        return _interval_peaks_reference(traj, samples, regular, fractions, b)
    law, per = traj.law, len(fractions)
    m = len(law.dt)
    fr = traj.machine.friction
    rest = NEAR_REST * fr.sign_velocity_scale if fr.coulomb or fr.normal_coefficient else 0.0
    x, b = _f64(fractions[[0, per // 2, per - 1]]), _f64(b)
    peak, frac, maxima = np.empty((m, 4, 4)), np.empty((m, 4, 4)), np.empty((4, 4))
    if lib.interval_peaks(m, per, np.ascontiguousarray(regular, dtype=np.int64), _f64(samples.f), _f64(samples.qd),
                          _f64(samples.qdd), _f64(samples.sd), _f64(law.s), _f64(law.sd), b, len(b), x,
                          float(rest), float(fr.viscous), peak, frac, maxima) < 0:
        return _interval_peaks_reference(traj, samples, regular, fractions, b)  # (breakpoints out of order)
    return IntervalPeaks(law, {name: peak[:, i] for i, name in enumerate(LIMITS)},
                         {name: frac[:, i] for i, name in enumerate(LIMITS)},
                         {name: maxima[i] for i, name in enumerate(LIMITS)})


def _interval_peaks_reference(traj: Trajectory, samples: Samples, regular: np.ndarray,
                              fractions: np.ndarray, breakpoints: np.ndarray) -> IntervalPeaks:
    """:func:`interval_peaks` in numpy (the reference of the C kernel; at least 3 fractions)."""
    law, per = traj.law, len(fractions)
    m = len(law.dt)
    rows = regular[:-1].reshape(m, per)
    ends = np.append(rows[1:, 0], regular[-1])  # the drive speed at an interval's end (qd = k sd: no sdd in it)
    fr = traj.machine.friction
    rest = NEAR_REST * fr.sign_velocity_scale if fr.coulomb or fr.normal_coefficient else 0.0
    qd, take = samples.qd, np.take  # (np.take: the rows indexing gives, several times faster on (n, 4))
    way = np.sign(take(qd, rows[:, 0], axis=0))
    slowest = way * take(qd, ends, axis=0)  # each drive's speed the way it moves at the interval's start
    for j in range(per):
        slowest = np.minimum(slowest, way * take(qd, rows[:, j], axis=0))
    smooth = slowest > rest
    b = np.asarray(breakpoints, dtype=float)
    s0, s1 = law.s[:-1] - law.s[0], law.s[1:] - law.s[0]
    eps = 1e-12 + 1e-9 * (s1 - s0)
    smooth &= (b.searchsorted(s1 - eps, "left") <= b.searchsorted(s0 + eps, "right"))[:, None]
    pick = [0, per // 2, per - 1]
    x, x1 = fractions[pick], float(fractions[pick[1]])
    visc = fr.viscous
    cols = rows[:, pick]
    f3, qd3 = take(samples.f, cols, axis=0), take(qd, cols, axis=0)  # (m, 3, 4)
    sd3 = take(samples.sd, cols)[:, :, None]
    with np.errstate(divide="ignore", invalid="ignore"):  # (sd = 0 only where qd = 0: not smooth)
        rate = np.where(sd3 > 0, qd3 / sd3, 0.0)
    stacked = np.concatenate([rate, f3 - visc * qd3, take(samples.qdd, cols, axis=0), f3, f3 * qd3, qd3],
                             axis=2)  # (m, 3, 24)
    coef = _newton(stacked, x)  # blocks of 4 columns: rate, force less viscous, acceleration, force, power, speed
    rate_c, rest_c, acc_c = (tuple(c[:, None, i:i + 4] for c in coef) for i in (0, 4, 8))  # (m, 1, 4)
    # The models where force, power and speed turn, and at the end: (m, 4, 4), [place, drive].
    u = np.ones((m, 4, 4))
    u[:, :3] = _vertex(tuple(c[:, 12:24].reshape(m, 3, 4) for c in coef), x1)
    x2 = law.sd**2
    speed = _at(rate_c, x1, u) * np.sqrt(np.maximum(x2[:-1, None, None] + (x2[1:] - x2[:-1])[:, None, None] * u, 0.0))
    force = _at(rest_c, x1, u) + visc * speed
    u_acc = _vertex(acc_c, x1)  # (m, 1, 4)
    inside = np.abs(np.concatenate([force[:, :1], force[:, 1:2] * speed[:, 1:2], speed[:, 2:3],
                                    _at(acc_c, x1, u_acc)], axis=1))
    at_end = np.abs(np.concatenate([force[:, 3:], force[:, 3:] * speed[:, 3:], speed[:, 3:],
                                    _at(acc_c, x1, 1.0)], axis=1))
    peak = np.where(smooth[:, None], np.maximum(inside, at_end), 0.0)  # (m, 4 limits, 4 drives)
    frac = np.where(inside > at_end, np.concatenate([u[:, :3], u_acc], axis=1), 1.0)
    values = {name: peak[:, i] for i, name in enumerate(LIMITS)}
    where = {name: frac[:, i] for i, name in enumerate(LIMITS)}
    return IntervalPeaks(law, values, where)


def _sample_peaks_reference(samples: Samples, jerk_samples: Samples) -> dict[str, np.ndarray]:
    """Per limit, the largest magnitude over the samples per drive (4,): force, power, velocity,
    acceleration, then jerk (from ``jerk_samples``, if it has two samples or more), in numpy."""
    values = limit_magnitudes(samples.f, samples.power, samples.qd, samples.qdd)
    if len(jerk_samples.t) > 1:
        values["jerk"] = np.abs(jerk_of(jerk_samples))
    return {k: column_max(v) for k, v in values.items()}


def _verdicts_reference(samples: Samples, jerk_samples: Samples, limits: Limits, tolerance: float,
                        between: IntervalPeaks | None) -> tuple:
    """(peaks, utilisation, added, {limit: drives beyond it}, energy, net work) of
    :func:`check_samples`, in numpy (the reference of the C kernel)."""
    peaks = _sample_peaks_reference(samples, jerk_samples)
    model = between.values if between is not None else {}
    util, added, over = {}, {}, {}
    for name in list(peaks):
        bound = getattr(limits, name)
        if name in model and len(model[name]):
            sampled = peaks[name]
            peaks[name] = np.maximum(sampled, column_max(model[name]))
            if bound is not None:
                added[name] = float((peaks[name] - sampled).max() / bound)
        if bound is None:
            continue
        util[name] = float(peaks[name].max() / bound)
        over[name] = beyond(peaks[name], bound, tolerance).nonzero()[0].tolist()
    power = samples.power
    p = power.sum(axis=1)
    energy = float(np.trapezoid(np.maximum(power, 0).sum(axis=1), samples.t))
    return peaks, util, added, over, energy, float(np.trapezoid(p, samples.t))


def _verdicts(samples: Samples, jerk_samples: Samples, limits: Limits, tolerance: float,
              between: IntervalPeaks | None) -> tuple:
    """:func:`_verdicts_reference` by the C kernel where it is available: the same values."""
    lib = KERNEL.load()
    n, nj = len(samples.t), len(jerk_samples.t)
    bounds = [getattr(limits, name) for name in (*LIMITS, "jerk")]
    model = between.values if between is not None else {}
    if lib is None or n == 0 or nj == 0 or 0.0 in bounds or any(len(v) == 0 for v in model.values()):
        return _verdicts_reference(samples, jerk_samples, limits, tolerance, between)
    has_model = between is not None
    if has_model and between.maxima is None:
        between.maxima = {name: column_max(v) for name, v in model.items()}
    model_max = np.array([between.maxima[name] for name in LIMITS]) if has_model else np.zeros((4, 4))
    own = jerk_samples is samples
    peaks, added, util, over, energy = np.empty((5, 4)), np.empty(5), np.empty(5), np.empty((5, 4)), np.empty(2)
    lib.check_peaks(n, _f64(samples.t), _f64(samples.f), _f64(samples.qd), _f64(samples.qdd), int(own), nj,
                    _f64(jerk_samples.t), _f64(jerk_samples.qdd), int(has_model), _f64(model_max),
                    np.array([np.nan if b is None else float(b) for b in bounds]), 1 + tolerance, peaks, added,
                    util, over, energy, np.empty(max(2 * (n - 1), 1)))
    names = (*LIMITS, "jerk") if nj > 1 else LIMITS
    added_l, util_l = added.tolist(), util.tolist()
    util_d = {name: util_l[i] for i, name in enumerate(names) if bounds[i] is not None}
    added_d = {name: added_l[i] for i, name in enumerate(LIMITS) if has_model and bounds[i] is not None}
    over_d = {name: over[i].nonzero()[0].tolist() for i, name in enumerate(names) if bounds[i] is not None}
    e = energy.tolist()
    return {name: peaks[i] for i, name in enumerate(names)}, util_d, added_d, over_d, e[0], e[1]


def check_samples(traj: Trajectory, samples: Samples, limits: Limits, tolerance: float = LIMIT_TOLERANCE,
                  jerk_samples: Samples | None = None, between: IntervalPeaks | None = None) -> LimitCheck:
    """Compare the samples, and the peaks ``between`` them where given, with the limits; a
    violation is beyond ``(1 + tolerance) * limit``."""
    js = jerk_samples if jerk_samples is not None else samples
    peaks, util, added, over, energy, net = _verdicts(samples, js, limits, tolerance, between)
    violations = []
    if any(over.values()):
        model = between.values if between is not None else {}
        values = limit_magnitudes(samples.f, samples.power, samples.qd, samples.qdd)
        times, positions = {k: samples.t for k in values}, {k: samples.s for k in values}
        if len(js.t) > 1:
            values["jerk"] = np.abs(jerk_of(js))
            times["jerk"], positions["jerk"] = js.t[1:], js.s[1:]
        for name, drives in over.items():
            bound, v = getattr(limits, name), values[name]
            for drive in drives:
                i = int(np.argmax(v[:, drive]))
                value, t, s = float(v[i, drive]), float(times[name][i]), float(positions[name][i])
                if name in model and len(model[name]):
                    j = int(np.argmax(model[name][:, drive]))
                    if model[name][j, drive] > value:
                        value = float(model[name][j, drive])
                        s, t = between.place(name, j, int(drive))
                violations.append(Violation(name, int(drive) + 1, value, bound, t, s, str(traj.path.source(s))))
    return LimitCheck(peaks, util, violations, energy, net, added)


def grid_sample_times(law: GridLaw, n_samples: int, at_s: np.ndarray) -> tuple | None:
    """(times, regular, (s, sd, sdd)) of a re-check by the C kernel: ``times`` =
    ``np.union1d(law.check_times(n_samples), law.times_at(at_s))``, ``regular`` the index in
    ``times`` of each check time and ``law.state(times)``, the same values; None where the kernel
    is not available or the union is not a plain merge of the two (numpy's way is then taken)."""
    lib = KERNEL.load()
    if lib is None:
        return None
    m, per = len(law.dt), len(law.check_fractions(n_samples))
    at_s = _f64(at_s)
    na, nc = len(at_s), m * per + 1
    times, regular = np.empty(nc + na), np.empty(nc, dtype=np.int64)
    s, sd, sdd = np.empty(nc + na), np.empty(nc + na), np.empty(nc + na)
    n = lib.grid_sample_times(m, per, _f64(law.s), _f64(law.sd), _f64(law.t), _f64(law.sdd), float(law.duration),
                              na, at_s, np.empty(nc), np.empty(max(na, 1)), times, regular, s, sd, sdd)
    if n < 0:
        return None
    return times[:n], regular, (s[:n], sd[:n], sdd[:n])


def _grid_states(grid: PathGrid, law: GridLaw, times: np.ndarray, regular: np.ndarray,
                 fractions: np.ndarray, at: np.ndarray | None = None) -> tuple | None:
    """(sample indices, tip, pose, dpose/ds, d2pose/ds2) of the samples at the law's grid points
    that ``grid`` has evaluated (each interval's first: the law is at exactly its grid s there);
    None if ``grid`` is not this law's grid.  ``at``: ``times.searchsorted(regular)``, where
    the caller has it."""
    m, per = len(law.dt), len(fractions)
    if grid.tip is None or grid.n < m or not np.array_equal(grid.s[:m], law.s[:m]):
        return None
    rows = times.searchsorted(regular[:m * per:per]) if at is None else at[:m * per:per]
    return rows, grid.tip[:m], grid.p[:m], grid.dp[:m], grid.ddp[:m]


def check_trajectory(traj: Trajectory, limits: Limits, n_samples: int = CHECK_SAMPLES,
                     tolerance: float = LIMIT_TOLERANCE, check_jerk: bool = False,
                     grid: PathGrid | None = None) -> LimitCheck:
    """Sample ``traj`` densely and check every limit (jerk only if ``check_jerk``).

    Samples: ``n_samples`` spread over time by the law, plus both sides of every geometric
    breakpoint, the middle of every element between breakpoints and a point every 3 degrees of
    turning, so that no corner blend, however short, is stepped over.  On a grid law, also the
    peaks between samples (:func:`interval_peaks`; see the module docstring).  ``grid``: the
    path and poses already evaluated at a grid law's points (the solve's own grid, e.g. a
    window's, from its first point on): the samples there take them instead of evaluating the
    path again.
    """
    law = traj.law
    on_grid = isinstance(law, GridLaw)
    if on_grid and not check_jerk:
        lib = KERNEL.load()
        if lib is not None:
            done = _check_window_at_once(lib, traj, limits, n_samples, tolerance, grid)
            if done is None:
                done = _check_grid_window(lib, traj, limits, n_samples, tolerance, grid)
            if done is not None:
                return done
    breakpoints = traj.path.breakpoints()
    b = join_points(traj.path, breakpoints)
    at_s = union(b, 0.5 * (b[1:] + b[:-1])) if len(b) > 2 else b
    at_s = refine_by_turning(traj.path, at_s, CHECK_TURN)
    merged = grid_sample_times(law, n_samples, at_s) if on_grid else None
    if merged is None:
        regular = law.check_times(n_samples)
        times = union(regular, law.times_at(at_s))
        at, states = times.searchsorted(regular), None
    else:
        (times, at, states), regular = merged, None
    known = None
    if grid is not None and on_grid:
        known = _grid_states(grid, law, times, regular, law.check_fractions(n_samples), at)
    samples = traj.sample_drives(times, known, states)
    jerk_samples = traj.sample_drives(law.jerk_times(n_samples)) if check_jerk else None
    if not check_jerk:
        limits = replace(limits, jerk=None)
    between = None
    if on_grid:
        between = interval_peaks(traj, samples, at, law.check_fractions(n_samples), breakpoints)
    return check_samples(traj, samples, limits, tolerance, jerk_samples, between)


def _acos_probe_values() -> np.ndarray:
    """Cosines on which the kernel's acos must equal numpy's arccos: dense over [-1, 1], near +-1
    (the small turns of most samples), near 0, and the ends themselves."""
    near = np.geomspace(1e-17, 1.0, 3000)
    return np.concatenate([np.linspace(-1.0, 1.0, 20001), 1.0 - near, near - 1.0, near, -near,
                           np.cos(np.linspace(0.0, np.pi, 4001)), [0.0, -0.0, 1.0, -1.0, np.nextafter(1.0, 0.0),
                                                                     np.nextafter(-1.0, 0.0)]])


_acos_checked: list = []  # [whether the kernel's acos is numpy's arccos] once compared


def _acos_exact(lib: ctypes.CDLL) -> bool:
    """Whether the kernel's acos gives numpy's arccos to the bit on :func:`_acos_probe_values`
    (numpy may use SIMD code of its own on some processors: then the window's turns stay with
    numpy); compared once per process (about 1 ms)."""
    if not _acos_checked:
        x = _acos_probe_values()
        out = np.empty_like(x)
        lib.acos_probe(len(x), data_address(x), data_address(out))
        _acos_checked.append(bool((out.view(np.int64) == np.arccos(x).view(np.int64)).all()))
    return _acos_checked[0]


# per drive evaluator: (address of its pairs code, its output widths and the indices of f, qd, qdd)
_DRIVE_CODE: dict = {}
# per path kernel library: the addresses of its path_evaluate and pose_from_tip
_PATH_CODE: dict = {}
_AT_ONCE_TYPES: dict = {}  # per path type: whether it evaluates as a plain SubPath view


def drive_states_code(evaluator) -> tuple[int, int, np.ndarray] | None:
    """(entry, outputs, io) of the drive states' pairs code, for the kernels that call it by
    address (:func:`_check_window_at_once`, the realised replay's ``replay_fused``), or None where
    it is not (yet) the evaluator's way or its outputs are not dense 4-vectors."""
    known = _DRIVE_CODE.get(evaluator)
    if known is not None:
        return known
    entry = evaluator.pairs_entry()
    if entry is None:
        return None
    layout = evaluator.layout
    names = list(layout.names_out)
    if list(layout.nnz_in) != [4, 4, 4] or any(p is not None for p in layout.places_out) \
            or any(shape != (4, 1) for shape in layout.shapes_out) or not {"f", "qd", "qdd"} <= set(names) \
            or len(names) > 16:
        return None
    io = np.array([*layout.nnz_out, *(names.index(k) for k in ("f", "qd", "qdd"))], dtype=np.int64)
    known = _DRIVE_CODE[evaluator] = (entry, len(names), io)
    return known


def _path_code(path: ToolPath) -> tuple | None:
    """(path kernel library, its table of ``path``'s parent, the addresses of its path_evaluate
    and pose_from_tip) where ``path`` is a SubPath view evaluated by the path kernel as a plain
    view (no override of its evaluation), else None."""
    plain = _AT_ONCE_TYPES.get(path.__class__)
    if plain is None:
        plain = _AT_ONCE_TYPES[path.__class__] = isinstance(path, SubPath) \
            and path.__class__.evaluate_orders is SubPath.evaluate_orders
    if not plain:
        return None
    kernel = path.parent._kernel()
    if kernel is None:
        return None
    plib, table = kernel
    code = _PATH_CODE.get(plib)
    if code is None:
        code = _PATH_CODE[plib] = tuple(ctypes.cast(fn, ctypes.c_void_p).value
                                        for fn in (plib.path_evaluate, plib.pose_from_tip))
    return plib, table, *code


def _check_window_at_once(lib: ctypes.CDLL, traj: Trajectory, limits: Limits, n_samples: int, tolerance: float,
                          grid: PathGrid | None) -> LimitCheck | None:
    """:func:`_check_grid_window` in one kernel call (``window_check``) that also evaluates the
    path, the poses and the drive states, through the same compiled code the separate calls use
    (the path kernel on the view's parent, the drive Function's pairs code) and numpy's arccos
    loop where it gives np.arccos' values: the same LimitCheck.  None where that is not possible (a path
    without a kernel table, the dynamics not compiled yet) or a limit is exceeded (the separate
    calls then find the violations' values and places)."""
    path = traj.path
    found = _path_code(path)
    if found is None:
        return None
    _, table, *code = found
    machine = traj.machine
    evaluator = dynamics_for(machine).evaluator("drive_states")
    drives = drive_states_code(evaluator)
    if drives is None or not _acos_exact(lib):
        return None
    entry, nout, io = drives
    bounds = [limits.force, limits.power, limits.velocity, limits.acceleration, None]
    if 0.0 in bounds:
        return None
    parent_bp = getattr(path, "_parent_bp", None)
    if parent_bp is not None and path._points is None:  # (windows._KeptPath: cut from the parent's in C)
        cut, bp = 1, _f64(parent_bp)
    else:
        cut, bp = 0, _f64(path.breakpoints())
    law = traj.law
    m = len(law.dt)
    per = max(1, int(np.ceil(n_samples / m)))  # (law.check_fractions(n_samples))
    has_grid = grid is not None and grid.tip is not None
    address = data_address
    if has_grid:
        g = [_f64(grid.s), *(_f64(x[:m]) for x in (grid.tip, grid.p, grid.dp, grid.ddp))]
        gn, g_addr = len(g[0]), [address(x) for x in g]
    else:
        gn, g_addr = -1, [address(_NO_ROWS)] * 5
    law_arrays = [_f64(x) for x in (law.s, law.sd, law.t, law.sdd)]
    fr = machine.friction
    rest = NEAR_REST * fr.sign_velocity_scale if fr.coulomb or fr.normal_coefficient else 0.0
    x = [0.0, (per // 2) / per, (per - 1) / per] if per >= 3 else [0.0, 0.0, 0.0]
    work = np.array([CHECK_OFFSET, float(CHECK_TURN), *x, float(rest), float(fr.viscous),
                     *(np.nan if v is None else float(v) for v in bounds), 1 + tolerance, *EXTRA_ROOM,
                     *[0.0] * 54])
    nozzle = np.array(machine.nozzle, dtype=float)
    length = path.length
    a_work = address(work)
    status = lib.window_check(cut, len(bp), address(bp), path.s0, path.s1, length,
                              path.s1 - min(END_SIDE, 0.5 * length), ctypes.addressof(table), *code,
                              address(nozzle), m, per, *(address(a) for a in law_arrays), float(law.duration), gn,
                              *g_addr, entry, nout, address(io), a_work, a_work + 8 * 15)
    if status != 0:
        return None
    res = work[15:]
    values = res.tolist()
    n = int(values[52])
    evaluator.states += n
    names = (*LIMITS, "jerk") if n > 1 else LIMITS
    has_model = per >= 3
    peaks = res[:20].copy().reshape(5, 4)
    util = {name: values[25 + i] for i, name in enumerate(names) if bounds[i] is not None}
    added = {name: values[20 + i] for i, name in enumerate(LIMITS) if has_model and bounds[i] is not None}
    return LimitCheck({name: peaks[i] for i, name in enumerate(names)}, util, [], values[50], values[51], added)


_NO_ROWS = np.zeros((1, 4))  # (the grid's tables where a window has none: never read)
# room for the turns' extra points of a window re-check, a * (points before the turns) + b, before
# the kernel is asked again with the exact count (most windows need far less)
EXTRA_ROOM = (8, 64)


def _check_grid_window(lib: ctypes.CDLL, traj: Trajectory, limits: Limits, n_samples: int, tolerance: float,
                       grid: PathGrid | None) -> LimitCheck | None:
    """:func:`check_trajectory` of a grid law without jerk, its arithmetic in five kernel calls
    around the path, pose and dynamics evaluations (the same operations in the same order as the
    numpy steps it replaces, so the same LimitCheck); None where a kernel declines (numpy's way
    is taken then)."""
    bounds = [limits.force, limits.power, limits.velocity, limits.acceleration, None]
    if 0.0 in bounds:
        return None
    fast = lib.by_address
    address = data_address
    path, law, machine = traj.path, traj.law, traj.machine
    breakpoints = bp = _f64(path.breakpoints())
    nb = len(bp)
    a_bp = address(bp)
    # join_points and the midpoints between them, as check_trajectory's (then scratch)
    room = np.empty(8 * nb)
    a_room = address(room)
    na = fast["check_points"](nb, a_bp, float(path.length), CHECK_OFFSET, a_room, a_room + 32 * nb)
    if na < 0:
        b = join_points(path, breakpoints)
        at_s = _f64(union(b, 0.5 * (b[1:] + b[:-1])) if len(b) > 2 else b)
    else:
        at_s = room[:na]
    na = len(at_s)
    a_at_s = address(at_s)
    # refine_by_turning(path, at_s, CHECK_TURN): the directions' arithmetic in C, numpy's arccos
    if na > 1:
        directions = _f64(path.evaluate(at_s, 1))
        dots, unit_flat = np.empty(na - 1), np.empty(5 * na - 1)
        a_uf = address(unit_flat)
        fast["turn_dots"](na, address(directions), a_uf, address(dots), a_uf + 32 * na)
        flat = unit_flat[4 * na:]
    else:
        dots, flat = np.zeros(1), np.ones(1)
    turn = np.arccos(dots)
    n_intervals = len(law.dt)
    m = n_intervals
    # law.check_fractions(n_samples): per = ceil(n_samples / m) at least 1, fractions j / per
    per = max(1, int(np.ceil(n_samples / m)))
    nc = m * per + 1
    has_grid = grid is not None and grid.tip is not None
    grid_s = _f64(grid.s) if has_grid else _NO_ROWS[0]
    gn = len(grid_s) if has_grid else -1
    law_s, law_sd, law_t, law_sdd = _f64(law.s), _f64(law.sd), _f64(law.t), _f64(law.sdd)
    a_law = [address(x) for x in (law_s, law_sd, law_t, law_sdd)]
    a_turn, a_flat, a_grid_s = address(turn), address(flat), address(grid_s)
    cap = EXTRA_ROOM[0] * na + EXTRA_ROOM[1]
    for _ in range(2):
        size = nc + na + cap
        # float workspace: refined, at_t (na + cap each), check (nc), times, s, sd, sdd, s_others
        # (size each), then the verdicts' params (11) and results (52); int: others (size), rows
        # (m), regular (nc), known (1), counts (2)
        work = np.empty(2 * (na + cap) + nc + 5 * size + 63)
        ints = np.empty(size + m + nc + 3, dtype=np.int64)
        a_w, a_i = address(work), address(ints)
        o_check = 2 * (na + cap)
        o_times = o_check + nc
        o_i_rows, o_i_regular = size, size + m
        o_i_known = o_i_regular + nc
        n = fast["window_samples"](na, a_at_s, a_turn, a_flat, float(CHECK_TURN), cap, a_w, m, per, *a_law,
                                   float(law.duration), a_w + 8 * o_check, a_w + 8 * (na + cap),
                                   a_w + 8 * o_times, a_i + 8 * o_i_regular, a_w + 8 * (o_times + size),
                                   a_w + 8 * (o_times + 2 * size), a_w + 8 * (o_times + 3 * size), gn, a_grid_s,
                                   a_i + 8 * o_i_rows, a_i + 8 * o_i_known, a_i, a_w + 8 * (o_times + 4 * size),
                                   a_i + 8 * (o_i_known + 1))
        if n != -2:
            break
        cap = int(ints[o_i_known + 1])  # (the number of extra points, where the first guess was too small)
    if n < 0:
        return None
    known, n_others = int(ints[o_i_known]), int(ints[o_i_known + 2])
    times, s, sd, sdd, s_others = (work[o_times + k * size:o_times + k * size + n] for k in range(5))
    regular = ints[o_i_regular:o_i_regular + nc]
    evaluated = path.evaluate_orders(work[o_times + 4 * size:o_times + 4 * size + n_others], (0, 1, 2))
    pose = pose_from_tip(machine, evaluated)
    # (the arrays whose addresses are passed are held here until the call returns)
    inputs = [_f64(x) for x in (evaluated[0], *pose)]
    if known:
        inputs += [_f64(x[:m]) for x in (grid.tip, grid.p, grid.dp, grid.ddp)]
        nr = m
    else:
        inputs += [_NO_ROWS] * 4
        nr = 0
    states = np.empty((4, n, 4))  # tip, pose, pose rate, pose acceleration
    a_states = address(states)
    fast["window_states"](n, nr, a_i + 8 * o_i_rows, *(address(x) for x in inputs), address(sd), address(sdd),
                          *(a_states + 32 * n * k for k in range(4)))
    tip, p, pd, pdd = states
    out = dynamics_for(machine).drives(p, pd, pdd)
    f, qd, qdd = _f64(out["f"]), _f64(out["qd"]), _f64(out["qdd"])
    fr = machine.friction
    rest = NEAR_REST * fr.sign_velocity_scale if fr.coulomb or fr.normal_coefficient else 0.0
    x = [0.0, (per // 2) / per, (per - 1) / per] if per >= 3 else [0.0, 0.0, 0.0]  # (fractions[[0, per // 2, per - 1]])
    o_params = o_times + 5 * size
    work[o_params:o_params + 11] = [*x, float(rest), float(fr.viscous),
                                    *(np.nan if v is None else float(v) for v in bounds), 1 + tolerance]
    if fast["window_verdicts"](n, m, per, a_i + 8 * o_i_regular, address(times), address(f), address(qd),
                               address(qdd), address(sd), a_law[0], a_law[1], a_bp, nb, a_w + 8 * o_params,
                               a_w + 8 * (o_params + 11)) < 0:
        return None
    res = work[o_params + 11:o_params + 63]
    names = (*LIMITS, "jerk") if n > 1 else LIMITS
    values = res.tolist()
    has_model = per >= 3
    over = {name: (res[30 + 4 * i:34 + 4 * i]).nonzero()[0].tolist()
            for i, name in enumerate(names) if bounds[i] is not None}
    if any(over.values()):  # the violations' values and places: the separate steps
        samples = Samples(t=times, s=s, sd=sd, sdd=sdd, tip=tip, pose=p, pd=pd, pdd=pdd, q=out["q"], qd=out["qd"],
                          qdd=out["qdd"], f=out["f"])
        between = interval_peaks(traj, samples, regular, law.check_fractions(n_samples), breakpoints)
        return check_samples(traj, samples, replace(limits, jerk=None), tolerance, None, between)
    peaks = res[:20].copy().reshape(5, 4)
    util = {name: values[25 + i] for i, name in enumerate(names) if bounds[i] is not None}
    added = {name: values[20 + i] for i, name in enumerate(LIMITS) if has_model and bounds[i] is not None}
    return LimitCheck({name: peaks[i] for i, name in enumerate(names)}, util, [], values[50], values[51], added)
