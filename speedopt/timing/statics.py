"""Quasi-static drive forces along a path: the floor no timing can go below."""

from __future__ import annotations

import numpy as np

from ..dynamics import dynamics_for
from ..errors import InfeasibleError
from ..machine import Limits, Machine
from ..paths.base import ToolPath
from .trajectory import path_states


def creep_speed(machine: Machine) -> float:
    """A path speed slow enough for inertia to vanish, fast enough for full Coulomb friction (m/s)."""
    return 20.0 * machine.friction.sign_velocity_scale


def quasi_static_forces(path: ToolPath, machine: Machine, n: int = 2000) -> tuple[np.ndarray, np.ndarray]:
    """Path positions s (n,) and drive forces (n, 4) when creeping along the path.

    Exact inverse dynamics at the creep speed with no path acceleration: gravity plus friction.
    """
    s = np.union1d(np.linspace(0.0, path.length, n), path.breakpoints())
    v = np.full_like(s, creep_speed(machine))
    _, p, pd, pdd = path_states(machine, path, s, v, np.zeros_like(s))
    return s, dynamics_for(machine).forces(p, pd, pdd)


def assert_quasi_static_feasible(path: ToolPath, machine: Machine, limits: Limits, n: int = 2000) -> None:
    """Raise :class:`InfeasibleError` if creeping along the path already exceeds the force limit."""
    if limits.force is None:
        return
    s, f = quasi_static_forces(path, machine, n)
    over = np.abs(f) - limits.force
    i, j = np.unravel_index(np.argmax(over), over.shape)
    if over[i, j] > 0:
        place = str(path.source(float(s[i])))
        raise InfeasibleError(
            f"force limit {limits.force:g} N is infeasible: drive {j + 1} needs {abs(f[i, j]):.3f} N "
            f"even when creeping (gravity and friction alone) at {place}",
            limit="force", drive=int(j) + 1, place=place)
