"""Re-checking a trajectory against the exact limits, with the exact inverse dynamics.

Every timing method's result goes through :func:`check_trajectory` before it is returned: a
method never marks its own homework.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from ..errors import InfeasibleError
from ..machine import Limits
from .grid import join_points, refine_by_turning
from .trajectory import Samples, Trajectory

CHECK_TURN = np.radians(3.0)  # the re-check samples a turn at least this finely
# "Within the limits" means within (1 + LIMIT_TOLERANCE) times each limit, for every verdict: the
# re-check of every timing method, the sweeps' within_limits column and the reports (a timing's
# allowance between its solved points).
LIMIT_TOLERANCE = 0.005
CHECK_SAMPLES = 4000  # samples spread over time by the law in a re-check (breakpoints and turns come on top)
UNITS = {"force": "N", "power": "W", "velocity": "m/s", "acceleration": "m/s^2", "jerk": "m/s^3"}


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


def check_samples(traj: Trajectory, samples: Samples, limits: Limits, tolerance: float = LIMIT_TOLERANCE,
                  jerk_samples: Samples | None = None) -> LimitCheck:
    """Compare the samples with the limits; a violation is beyond ``(1 + tolerance) * limit``."""
    values = limit_magnitudes(samples.f, samples.power, samples.qd, samples.qdd)
    times, positions = {k: samples.t for k in values}, {k: samples.s for k in values}
    js = jerk_samples if jerk_samples is not None else samples
    if len(js.t) > 1:
        values["jerk"] = np.abs(jerk_of(js))
        times["jerk"], positions["jerk"] = js.t[1:], js.s[1:]
    peaks = {k: v.max(axis=0) for k, v in values.items()}
    util, violations = {}, []
    for name, v in values.items():
        bound = getattr(limits, name)
        if bound is None:
            continue
        util[name] = float(peaks[name].max() / bound)
        over = beyond(v, bound, tolerance)
        for drive in np.flatnonzero(over.any(axis=0)):
            i = int(np.argmax(v[:, drive]))
            s = float(positions[name][i])
            violations.append(Violation(name, int(drive) + 1, float(v[i, drive]), bound,
                                        float(times[name][i]), s, str(traj.path.source(s))))
    p = samples.power.sum(axis=1)
    energy = float(np.trapezoid(np.clip(samples.power, 0, None).sum(axis=1), samples.t))
    return LimitCheck(peaks, util, violations, energy, float(np.trapezoid(p, samples.t)))


def check_trajectory(traj: Trajectory, limits: Limits, n_samples: int = CHECK_SAMPLES,
                     tolerance: float = LIMIT_TOLERANCE, check_jerk: bool = False) -> LimitCheck:
    """Sample ``traj`` densely and check every limit (jerk only if ``check_jerk``).

    Samples: ``n_samples`` spread over time by the law, plus both sides of every geometric
    breakpoint, the middle of every element between breakpoints and a point every 3 degrees of
    turning, so that no corner blend, however short, is stepped over.
    """
    b = join_points(traj.path)
    at_s = np.union1d(b, 0.5 * (b[1:] + b[:-1])) if len(b) > 2 else b
    at_s = refine_by_turning(traj.path, at_s, CHECK_TURN)
    times = np.union1d(traj.law.check_times(n_samples), traj.law.times_at(at_s))
    samples = traj.sample_drives(times)
    jerk_samples = traj.sample_drives(traj.law.jerk_times(n_samples)) if check_jerk else None
    if not check_jerk:
        limits = replace(limits, jerk=None)
    return check_samples(traj, samples, limits, tolerance, jerk_samples)
