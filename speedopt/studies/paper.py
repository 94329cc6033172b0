"""The paper's print-speed study: Table 1's cylinder printed in 5, 10, 20 and 40 s (its Figs. 12-18).

Pakzad & Imani (2021) traverse the cylinder of their Table 1 (``paper_helix()``: 20 turns, radius
50 mm, 10 mm high) in 5, 10, 20 and 40 s, observe that drive forces are nearly equal at 10, 20
and 40 s and grow strongly at 5 s, and recommend 10 s.  The paper does not say which time law it
used, so every function here takes ``law`` ("constant": constant nozzle speed with smooth 5 %
start and stop ramps; "quintic": rest-to-rest quintic) and every output names it.

Per duration T the study reports, per drive (SI units: s, N, W, J):

- peak |f| (drive force, friction included) and peak |f qd| (mechanical power), from
  :func:`speedopt.timing.check.check_trajectory` on 4000 samples, and the energy the drives
  deliver (positive power only, ``LimitCheck.energy_j``); whether T respects the machine's limits;
- a decomposition of the force at the instant of each drive's peak,
  ``f - f_qs = viscous + inertia_tangential + inertia_velocity + dry_friction`` where
  ``f_qs`` is the quasi-static force at the same path position (creep speed, no acceleration:
  gravity and dry friction), ``viscous = machine.friction.viscous * qd``, ``inertia = f_rigid(s, sd,
  sdd) - f_rigid(s, 0, 0)`` (rigid-body force minus its static, gravity-only value) split into a
  tangential part (the path acceleration sdd, i.e. the ramps) and a velocity-product part
  (terms in sd^2: centripetal and Coriolis), and ``dry_friction`` the rest: mostly the change of
  the normal-force-dependent Coulomb term 0.05 |N| (inertia loads the rails too), plus the smoothed
  sign near rest and slider reversals and the creep speed's own tiny viscous term.  The sup over
  the whole trajectory of each term is reported too: by the triangle inequality
  ``|peak|f| - peak|f_qs|| <= sum of the sups`` when both are taken on the same samples.

Over the whole study: the quasi-static force (``quasi_static_forces``, peak per drive); the
shortest duration of this law under ``default_limits(machine)`` (``shortest_uniform_duration``,
the paper's method by bisection); and the knee of the curve max-over-drives peak |f| against T.

Knee criterion (Kneedle, :func:`speedopt.studies.knee.knee_of`): the curve is sampled at
``knee_points`` durations log-spaced over ``knee_range`` (default 60 durations from 3 s to 60 s,
the same grid for both laws so their knees compare); both axes are normalised to [0, 1] and the knee
is the duration where the normalised curve lies furthest below the chord joining its ends (convex,
decreasing), i.e. where a longer print stops buying a meaningful force reduction.  The knee depends
on the range (Kneedle is scale-free but not range-free), so the range is part of every output;
``knee_feasible_s`` repeats the computation on the feasible part [min duration, 60 s].  Because the
peak force is close to ``a + b / T^2`` (rates scale as 1/T, inertial forces as 1/T^2) and Kneedle
normalises away a and b, the knee is essentially fixed by the range: ``knee_inverse_square_s`` is
the knee of the pure ``1 / T^2`` curve on the same grid, for comparison.  A range-free measure is
``near_quasi_static_s``: the shortest grid duration from which the peak force stays within
(1 + x) times the quasi-static peak, for x = 100 %, 50 %, 10 %.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..dynamics import dynamics_for
from ..errors import InfeasibleError
from ..machine import Limits, Machine, reference_machine
from ..paths import paper_helix
from ..paths.base import ToolPath
from ..report import rounded
from ..timing import default_limits
from ..timing.check import LimitCheck, check_trajectory
from ..timing.laws import LAWS, make_law
from ..timing.statics import creep_speed, quasi_static_forces
from ..timing.trajectory import Samples, Trajectory, path_states
from ..timing.uniform import shortest_uniform_duration
from .knee import knee_of

PAPER_DURATIONS_S = (5.0, 10.0, 20.0, 40.0)
KNEE_RANGE_S = (3.0, 60.0)
KNEE_POINTS = 60
CHECK_SAMPLES = 4000
EXCESS_FRACTIONS = (1.0, 0.5, 0.1)  # peak force at most (1 + x) times the quasi-static peak
DECOMPOSITION_TERMS = ("viscous", "inertia_tangential", "inertia_velocity", "dry_friction")

__all__ = ["Decomposition", "DurationResult", "PaperStudy", "decompose", "paper_study", "peak_force_curve"]


@dataclass
class Decomposition:
    """Why the drive force differs from its quasi-static value, per drive (arrays of 4, N).

    ``at_peak`` terms are signed values at the instant of each drive's peak |f| and sum exactly
    to ``f_at_peak - f_qs_at_peak``; ``sup`` terms are the maxima of |term| over the trajectory.
    ``inertia = inertia_tangential + inertia_velocity``.
    """

    t_peak_s: np.ndarray
    f_at_peak: np.ndarray
    f_qs_at_peak: np.ndarray
    at_peak: dict[str, np.ndarray]
    sup: dict[str, np.ndarray]
    peak_minus_quasi_static: np.ndarray  # peak |f| - peak |f_qs| on the same samples

    def as_dict(self) -> dict[str, Any]:
        inertia = self.at_peak["inertia_tangential"] + self.at_peak["inertia_velocity"]
        return {"t_peak_s": self.t_peak_s, "f_at_peak_N": self.f_at_peak, "f_qs_at_peak_N": self.f_qs_at_peak,
                "at_peak_N": {**self.at_peak, "inertia": inertia}, "sup_N": self.sup,
                "peak_minus_quasi_static_N": self.peak_minus_quasi_static}


@dataclass
class DurationResult:
    """One duration of the study: samples evenly in time, the limit check and the numbers (SI)."""

    duration_s: float
    samples: Samples
    check: LimitCheck
    decomposition: Decomposition

    @property
    def peak_force_N(self) -> np.ndarray:
        return self.check.peaks["force"]

    @property
    def peak_power_W(self) -> np.ndarray:
        return self.check.peaks["power"]

    @property
    def energy_J(self) -> float:
        return self.check.energy_j

    @property
    def feasible(self) -> bool:
        return self.check.ok


@dataclass
class PaperStudy:
    """The whole study for one time law on one machine (SI units)."""

    law: str
    machine_name: str
    limits: Limits
    results: dict[float, DurationResult]
    quasi_static_s: np.ndarray
    quasi_static_f: np.ndarray  # (n, 4) drive forces when creeping along the path
    curve_durations_s: np.ndarray
    curve_peak_force_N: np.ndarray  # (n, 4) peak |f| per drive at each curve duration
    knee_s: float | None
    knee_range_s: tuple[float, float]
    knee_feasible_s: float | None
    min_duration_s: float | None
    min_duration_binding: str | None
    knee_inverse_square_s: float | None = None  # knee of a + b / T^2 on the same grid: range-only
    near_quasi_static_s: dict[float, float | None] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    @property
    def durations_s(self) -> list[float]:
        return list(self.results)

    @property
    def quasi_static_peak_N(self) -> np.ndarray:
        return np.abs(self.quasi_static_f).max(axis=0)

    def as_json(self) -> dict[str, Any]:
        """The numbers as JSON-friendly types; keys per duration are its value in s ("5", "10", ...)."""
        key = {T: f"{T:g}" for T in self.results}
        return rounded({
            "law": self.law,
            "machine": self.machine_name,
            "limits": self.limits.as_dict(),
            "durations_s": self.durations_s,
            "peak_force_N": {key[T]: r.peak_force_N for T, r in self.results.items()},
            "peak_power_W": {key[T]: r.peak_power_W for T, r in self.results.items()},
            "energy_J": {key[T]: r.energy_J for T, r in self.results.items()},
            "within_limits": {key[T]: r.feasible for T, r in self.results.items()},
            "binding_limit": {key[T]: r.check.binding for T, r in self.results.items()},
            "quasi_static_force_N": self.quasi_static_peak_N,
            "knee_duration_s": self.knee_s,
            "knee_range_s": list(self.knee_range_s),
            "knee_feasible_duration_s": self.knee_feasible_s,
            "knee_of_a_plus_b_over_T2_s": self.knee_inverse_square_s,
            "shortest_duration_within_quasi_static_s": {f"{x:g}": v for x, v in self.near_quasi_static_s.items()},
            "min_duration_s": self.min_duration_s,
            "min_duration_binding": self.min_duration_binding,
            "decomposition": {key[T]: r.decomposition.as_dict() for T, r in self.results.items()},
            "notes": self.notes,
        })


def _static_states(machine: Machine, path: ToolPath, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Quasi-static drive force (creep speed: gravity + friction) and rigid force at rest (gravity)."""
    dyn = dynamics_for(machine)
    zero = np.zeros_like(s)
    _, p, pd, pdd = path_states(machine, path, s, np.full_like(s, creep_speed(machine)), zero)
    f_qs = dyn.forces(p, pd, pdd)
    _, p, pd, pdd = path_states(machine, path, s, zero, zero)
    return f_qs, dyn.full(p, pd, pdd)["f_rigid"]


def decompose(traj: Trajectory, samples: Samples) -> Decomposition:
    """Split ``samples.f`` minus its quasi-static value into viscous, inertial and dry-friction parts (N)."""
    machine, path = traj.machine, traj.path
    f_qs, f_static = _static_states(machine, path, samples.s)
    # The rigid force without path acceleration: only the sd^2 (centripetal/Coriolis) terms remain.
    _, p, pd, pdd = path_states(machine, path, samples.s, samples.sd, np.zeros_like(samples.s))
    f_no_sdd = dynamics_for(machine).full(p, pd, pdd)["f_rigid"]
    terms = {"viscous": machine.friction.viscous * samples.qd,
             "inertia_tangential": samples.f_rigid - f_no_sdd,
             "inertia_velocity": f_no_sdd - f_static}
    terms["dry_friction"] = samples.f - f_qs - sum(terms.values())
    i = np.argmax(np.abs(samples.f), axis=0)
    cols = np.arange(4)
    return Decomposition(
        t_peak_s=samples.t[i], f_at_peak=samples.f[i, cols], f_qs_at_peak=f_qs[i, cols],
        at_peak={k: v[i, cols] for k, v in terms.items()},
        sup={k: np.abs(v).max(axis=0) for k, v in terms.items()},
        peak_minus_quasi_static=np.abs(samples.f).max(axis=0) - np.abs(f_qs).max(axis=0))


def peak_force_curve(path: ToolPath, machine: Machine, law: str, durations: Sequence[float],
                     n_check: int = CHECK_SAMPLES, progress: Callable[[], None] | None = None) -> np.ndarray:
    """Peak |f| per drive (len(durations), 4), N, for ``law`` over ``path`` in each duration (s)."""
    out = np.empty((len(durations), 4))
    for k, T in enumerate(durations):
        traj = Trajectory(path, machine, make_law(law, path.length, float(T)), method=law)
        out[k] = check_trajectory(traj, Limits(None, None, None, None, None), n_check).peaks["force"]
        if progress:
            progress()
    return out


def paper_study(machine: Machine | None = None, law: str = "constant",
                durations: Sequence[float] = PAPER_DURATIONS_S, samples: int = 2001,
                path: ToolPath | None = None, knee_range: tuple[float, float] = KNEE_RANGE_S,
                knee_points: int = KNEE_POINTS, progress: Callable[[str], None] | None = None) -> PaperStudy:
    """Run the paper's study for ``law`` on ``machine`` (default: the reference machine).

    ``durations`` in s; ``samples`` evenly spaced in time per duration (for the figures);
    ``path`` defaults to ``paper_helix()``; ``progress(label)`` is called after each step
    (``len(durations) + knee_points + 2`` steps) for a progress bar.
    """
    if law not in LAWS:
        raise ValueError(f"unknown time law {law!r}; choose from {', '.join(LAWS)}")
    if samples < 2:
        raise ValueError("samples must be at least 2")
    machine = machine or reference_machine()
    path = path or paper_helix()
    limits = default_limits(machine)
    tick = progress or (lambda label: None)
    notes: list[str] = []

    results: dict[float, DurationResult] = {}
    for T in durations:
        T = float(T)
        traj = Trajectory(path, machine, make_law(law, path.length, T), method=law)
        smp = traj.sample_uniform(samples)
        check = check_trajectory(traj, limits, CHECK_SAMPLES)
        # Decompose on the check's own samples, so that the peak instant is that of the reported peak.
        results[T] = DurationResult(T, smp, check, decompose(traj, traj.sample(traj.law.check_times(CHECK_SAMPLES))))
        tick(f"{T:g} s")

    qs_s, qs_f = quasi_static_forces(path, machine)
    tick("quasi-static")
    try:
        best = shortest_uniform_duration(path, machine, limits, law)
        min_duration, binding = best.duration, best.check.binding
    except InfeasibleError as exc:
        min_duration, binding = None, None
        notes.append(f"no duration satisfies the limits: {exc}")
    tick("min duration")

    lo, hi = knee_range
    grid = np.geomspace(lo, hi, knee_points)
    curve = peak_force_curve(path, machine, law, grid, progress=lambda: tick("knee curve"))
    worst = curve.max(axis=1)
    knee = knee_of(grid, worst)
    knee_feasible = None
    if min_duration is not None:
        keep = grid >= min_duration
        knee_feasible = knee_of(grid[keep], worst[keep])
    # Shortest grid duration from which the max peak stays within (1 + x) of the quasi-static peak.
    floor = float(np.abs(qs_f).max())
    near: dict[float, float | None] = {}
    for x in EXCESS_FRACTIONS:
        above = np.flatnonzero(worst > (1 + x) * floor)
        k = 0 if len(above) == 0 else above[-1] + 1
        near[x] = float(grid[k]) if k < len(grid) else None
    if knee is None:
        notes.append(f"the peak-force curve has no knee on {lo:g}-{hi:g} s")
    return PaperStudy(law=law, machine_name=machine.name, limits=limits, results=results, quasi_static_s=qs_s,
                      quasi_static_f=qs_f, curve_durations_s=grid, curve_peak_force_N=curve, knee_s=knee,
                      knee_range_s=(float(lo), float(hi)), knee_feasible_s=knee_feasible,
                      min_duration_s=min_duration, min_duration_binding=binding,
                      knee_inverse_square_s=knee_of(grid, grid**-2.0), near_quasi_static_s=near, notes=notes)
