"""What every timing method returns: the trajectory, its re-check and a summary."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..errors import InfeasibleError
from ..machine import Limits
from .check import LIMIT_TOLERANCE, LimitCheck, check_trajectory
from .trajectory import Trajectory


@dataclass
class TimingResult:
    """A time-parameterised trajectory found by ``method``, re-checked against ``limits``."""

    method: str
    trajectory: Trajectory
    limits: Limits
    check: LimitCheck
    solve_time_s: float
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def duration(self) -> float:
        return self.trajectory.duration

    def summary(self) -> dict[str, Any]:
        """The JSON summary: duration, law, peak |f| and |f qd| per drive, binding limit."""
        return {
            "duration_s": self.duration,
            "law": self.trajectory.law.name,
            "peak_force_N": self.check.peaks["force"].tolist(),
            "peak_power_W": self.check.peaks["power"].tolist(),
            "peak_velocity_m_s": self.check.peaks["velocity"].tolist(),
            "peak_acceleration_m_s2": self.check.peaks["acceleration"].tolist(),
            "binding": self.check.binding,
            "utilisation": self.check.utilisation,
            "energy_J": self.check.energy_j,
            "solve_time_s": self.solve_time_s,
            **self.info,
        }


def rechecked(method: str, traj: Trajectory, limits: Limits, solve_time: float, tolerance: float = LIMIT_TOLERANCE,
              check_jerk: bool = False, n_samples: int = 4000, **info: Any) -> TimingResult:
    """Re-check ``traj`` with the exact inverse dynamics; raise if any limit is exceeded."""
    check = check_trajectory(traj, limits, n_samples=n_samples, tolerance=tolerance, check_jerk=check_jerk)
    if not check.ok:
        v = check.violations[0]
        raise InfeasibleError(f"{method}: result fails its re-check: {v}", v.limit, v.drive, v.place)
    return TimingResult(method, traj, limits, check, solve_time, dict(info))


def worst_quasi_static(forces: np.ndarray, limit: float | None) -> tuple[int, int, float] | None:
    """(grid index, drive, |f|) of the largest quasi-static force beyond ``limit``, or None."""
    if limit is None:
        return None
    over = np.abs(forces) - limit
    i, j = np.unravel_index(np.argmax(over), over.shape)
    return (int(i), int(j), float(abs(forces[i, j]))) if over[i, j] > 0 else None
