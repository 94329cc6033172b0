"""The seam between a path and the timing methods: dynamics coefficients on a grid of s.

Along a path p(s), every rigid-body drive force is exactly f = a sdd + b sd^2 + c, the rail
normal reactions likewise, and the drive rates are qd = k sd, qdd = k sdd + k2 sd^2.  One mapped
CasADi call evaluates all of them for every grid point; both TOPP and the NLP read them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..dynamics import dynamics_for
from ..kinematics import pose_from_tip
from ..machine import Machine
from ..paths.base import ToolPath


@dataclass
class PathGrid:
    """Grid s (n,), poses and their s-derivatives (n, 4), and force coefficients along the path."""

    s: np.ndarray
    p: np.ndarray
    dp: np.ndarray
    ddp: np.ndarray
    a: np.ndarray  # (n, 4) force per unit sdd
    b: np.ndarray  # (n, 4) force per unit sd^2
    c: np.ndarray  # (n, 4) force at rest (gravity)
    normal_a: np.ndarray  # (n, 4, 3) rail normal reaction coefficients, per slider
    normal_b: np.ndarray
    normal_c: np.ndarray
    k: np.ndarray  # (n, 4) dq/ds
    k2: np.ndarray  # (n, 4) d^2q/ds^2

    @property
    def n(self) -> int:
        return len(self.s)


def make_grid(path: ToolPath, n: int) -> np.ndarray:
    """About n points evenly over the path, plus every geometric breakpoint."""
    s = np.linspace(0.0, path.length, max(2, n))
    s = np.union1d(s, np.clip(path.breakpoints(), 0.0, path.length))
    keep = np.concatenate([[True], np.diff(s) > 1e-12 * max(1.0, path.length)])
    s = s[keep]
    s[-1] = path.length
    return s


def path_grid(path: ToolPath, machine: Machine, s: np.ndarray) -> PathGrid:
    """Evaluate the path and the dynamics coefficients at the grid ``s``."""
    p, dp, ddp = pose_from_tip(machine, [path.evaluate(s, k) for k in range(3)])
    dyn = dynamics_for(machine)
    a, b, c, na, nb, nc, k, k2 = dyn.evaluate(dyn.path_coefficients, p, dp, ddp)
    n = len(s)
    return PathGrid(s, p, dp, ddp, a, b, c, na.reshape(n, 4, 3), nb.reshape(n, 4, 3), nc.reshape(n, 4, 3), k, k2)


def velocity_bound_x(grid: PathGrid, velocity_limit: float | None, cap: float) -> np.ndarray:
    """Upper bound on x = sd^2 from the drive velocity limit (and a global cap), per grid point."""
    if velocity_limit is None:
        return np.full(grid.n, cap)
    with np.errstate(divide="ignore"):
        x = (velocity_limit / np.abs(grid.k).max(axis=1)) ** 2
    return np.minimum(x, cap)
