"""The paper's method, generalised: the shortest duration of a fixed time law within the limits.

Bisection on the duration T; each candidate is checked with the exact inverse dynamics on a fine
grid.  Feasibility is monotone in T for these laws in practice (all rates scale as 1/T or 1/T^2);
the final result is re-checked like every other method's.
"""

from __future__ import annotations

import time

from ..errors import InfeasibleError
from ..machine import Limits, Machine
from ..paths.base import ToolPath
from .check import check_trajectory
from .laws import make_law
from .result import TimingResult, rechecked
from .statics import assert_quasi_static_feasible
from .trajectory import Trajectory

MAX_DURATION_S = 1e6


def shortest_uniform_duration(path: ToolPath, machine: Machine, limits: Limits, law: str = "constant",
                              n_check: int = 4000, rel_tol: float = 1e-4) -> TimingResult:
    """Shortest T such that ``law`` over ``path`` in T seconds respects ``limits`` (jerk included if set)."""
    start = time.perf_counter()
    assert_quasi_static_feasible(path, machine, limits)
    check_jerk = limits.jerk is not None

    def feasible(T: float) -> bool:
        traj = Trajectory(path, machine, make_law(law, path.length, T), method="uniform")
        return check_trajectory(traj, limits, n_check, tolerance=0.0, check_jerk=check_jerk).ok

    # Bracket: from a speed of 1 m/s, halve or double until the answer changes.
    hi = max(path.length, 1e-3)
    if feasible(hi):
        lo = hi / 2
        while feasible(lo) and lo > 1e-6:
            hi, lo = lo, lo / 2
    else:
        lo = hi
        while not feasible(hi):
            lo, hi = hi, hi * 2
            if hi > MAX_DURATION_S:
                raise InfeasibleError(f"uniform: no duration up to {MAX_DURATION_S:g} s satisfies the limits "
                                      f"with the {law} law")
    while hi - lo > rel_tol * hi:
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if feasible(mid) else (mid, hi)
    traj = Trajectory(path, machine, make_law(law, path.length, hi), method="uniform")
    return rechecked("uniform", traj, limits, time.perf_counter() - start, tolerance=0.0, check_jerk=check_jerk,
                     n_samples=n_check)
