"""What every timing method returns: the trajectory, its re-check and a summary."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from ..machine import Limits
from .check import CHECK_SAMPLES, TOLERANCE, LimitCheck, check_trajectory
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


def rechecked(method: str, traj: Trajectory, limits: Limits, solve_time: float, tolerance: float = TOLERANCE,
              check_jerk: bool = False, n_samples: int = CHECK_SAMPLES, **info: Any) -> TimingResult:
    """Re-check ``traj`` with the exact inverse dynamics; raise if any limit is exceeded."""
    check = check_trajectory(traj, limits, n_samples=n_samples, tolerance=tolerance, check_jerk=check_jerk)
    if not check.ok:
        raise check.error(method)
    return TimingResult(method, traj, limits, check, solve_time, dict(info))
