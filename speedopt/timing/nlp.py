"""Time-optimal timing by direct transcription in CasADi, solved with IPOPT.

Variables on the grid s_0..s_N: x_k = sd^2 and u_k = sdd (constant on interval k), linked by
x_{k+1} = x_k + 2 ds_k u_k.  Objective: T = sum 2 ds_k / (sqrt(x_k) + sqrt(x_{k+1})).

Unlike the linear constraints of ``topp``, the force model here is the exact inverse dynamics
(the rigid-body forces and rail normal reactions, affine in (sdd, sd^2) along the path with the
symbolic coefficients of :mod:`speedopt.timing.grid`, plus the friction model of
:mod:`speedopt.dynamics.friction` as it is: Coulomb with the smooth sign, the part proportional
to the rail normal reaction, viscous), the power limit |f_i qd_i| <= P is imposed
as it is (nonconvex), and an optional jerk limit bounds the change of drive acceleration between
grid points over the interval's duration.  Like toppra's interpolation scheme, each interval's
(x, u) must satisfy the limits at both of its ends, and here also at its midpoint, which keeps
the overshoot between grid points small.  Warm-started from ``topp``.

The solver is built once per (machine, grid size, jerk on/off) and cached; path data and limits
are parameters and bounds, so repeated solves (sweeps, G-code windows) reuse it.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import replace
from functools import lru_cache

import casadi as ca
import numpy as np

from ..dynamics.friction import dry_friction_magnitude, friction_force
from ..errors import InfeasibleError
from ..machine import Limits, Machine
from ..paths.base import ToolPath
from .check import check_trajectory, tightened
from .grid import SPEED_CAP, PathGrid, make_grid, path_grid, path_grid_pair, velocity_bound_x
from .laws import GridLaw
from .result import TimingResult, rechecked
from .statics import assert_quasi_static_feasible
from .topp import TIGHTENING, optimise_topp, reversal_flags
from .trajectory import Trajectory

POINT_DATA = 60  # a, b, c (4 each), normal a, b, c (12 each), k, k2, reversal flags (4 each)
SQRT_EPS = 1e-10  # (m/s)^2 added under square roots so their derivatives stay finite at rest
REPAIR_ATTEMPTS = 3  # re-solves with tightened limits (topp's TIGHTENING) after a failed re-check
IPOPT_OPTIONS = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes", "ipopt.max_iter": 1000,
                 "ipopt.tol": 1e-8, "ipopt.acceptable_tol": 1e-6, "ipopt.mu_strategy": "adaptive"}


class NlpSolver:
    """The transcribed problem for one machine and grid size; call :meth:`solve` with path data."""

    def __init__(self, machine: Machine, n_intervals: int, with_jerk: bool):
        self.n = n = n_intervals
        self.with_jerk = with_jerk
        fr = machine.friction
        # One grid point.  Along the path the rigid-body forces and rail normal reactions are
        # exactly affine in (u, x) (coefficients from the symbolic dynamics, see timing.grid), so
        # the exact force model is those plus friction at qd = k sqrt(x): a small expression
        # whose derivatives are cheap, instead of the whole Newton-Euler graph per point.
        pt = ca.SX.sym("point", POINT_DATA)
        xs, us = ca.SX.sym("x"), ca.SX.sym("u")
        a, b, c, na, nb, nc, k, k2, reversing = ca.vertsplit(pt, [0, 4, 8, 12, 24, 36, 48, 52, 56, 60])
        qd = k * ca.sqrt(xs + SQRT_EPS)
        qdd = k * us + k2 * xs
        f_rigid = a * us + b * xs + c
        normal = na * us + nb * xs + nc  # 12: slider 1 (x, y, z), slider 2, ...
        f, f_hi, f_lo = [], [], []
        for i in range(4):
            n_i = normal[3 * i:3 * i + 3]
            fi = f_rigid[i] + friction_force(fr, qd[i], n_i)
            # Where a drive reverses within an adjacent interval, its dry friction may point either
            # way between the grid points: bound the force with friction both ways there.
            dry, visc = dry_friction_magnitude(fr, n_i), fr.viscous * qd[i]
            f.append(fi)
            f_hi.append((1 - reversing[i]) * fi + reversing[i] * (f_rigid[i] + dry + visc))
            f_lo.append((1 - reversing[i]) * fi + reversing[i] * (f_rigid[i] - dry + visc))
        f = ca.vertcat(*f)
        point = ca.Function("grid_point", [pt, xs, us], [ca.vertcat(*f_hi, *f_lo, f * qd, qdd)])
        mapped = point.map(n, "serial")

        X, U = ca.MX.sym("X", n + 1), ca.MX.sym("U", n)
        left, mid, right = (ca.MX.sym(name, POINT_DATA, n) for name in ("left", "mid", "right"))
        ds = ca.MX.sym("ds", n)
        at_left = mapped(left, X[:-1].T, U.T)  # (12, n): interval k at its start
        at_right = mapped(right, X[1:].T, U.T)  # interval k at its end
        at_mid = mapped(mid, 0.5 * (X[:-1] + X[1:]).T, U.T)  # and halfway: x is linear in s there
        root = ca.sqrt(X + SQRT_EPS)
        objective = ca.sum1(2 * ds / (root[:-1] + root[1:]))
        g = [X[1:] - X[:-1] - 2 * ds * U, ca.vec(at_left), ca.vec(at_mid), ca.vec(at_right)]
        if with_jerk:
            qdd_grid = ca.horzcat(at_left[12:16, :], at_right[12:16, -1])  # qdd at s_0..s_N
            g.append(ca.vec((qdd_grid[:, 1:] - qdd_grid[:, :-1]) * ca.repmat(((root[:-1] + root[1:]) / (2 * ds)).T,
                                                                               4, 1)))
        nlp = {"x": ca.vertcat(X, U), "p": ca.vertcat(ca.vec(left), ca.vec(mid), ca.vec(right), ds), "f": objective,
               "g": ca.vertcat(*g)}
        self.solver = ca.nlpsol("speedopt_nlp", "ipopt", nlp, IPOPT_OPTIONS)

    def bounds(self, limits: Limits) -> tuple[np.ndarray, np.ndarray]:
        n, inf = self.n, np.inf
        force, power, accel = (np.full(4, v if v is not None else inf)
                               for v in (limits.force, limits.power, limits.acceleration))
        # Rows per point: f_hi <= F, f_lo >= -F, |f qd| <= P, |qdd| <= A.
        ub_pt = np.concatenate([force, np.full(4, inf), power, accel])
        lb_pt = np.concatenate([np.full(4, -inf), -force, -power, -accel])
        ub = [np.zeros(n)] + [np.tile(ub_pt, n)] * 3
        lb = [np.zeros(n)] + [np.tile(lb_pt, n)] * 3
        if self.with_jerk:
            ub.append(np.full(4 * n, limits.jerk))
            lb.append(np.full(4 * n, -limits.jerk))
        return np.concatenate(lb), np.concatenate(ub)

    def solve(self, grid: PathGrid, mid: PathGrid, left: PathGrid, limits: Limits, x_start: np.ndarray,
              xmax: np.ndarray, sd_start: float, sd_end: float) -> tuple[np.ndarray, dict]:
        """Solve on ``grid``; ``mid`` holds the interval midpoints and ``left`` the data just before
        each grid point (an interval's end belongs to the element ending there).  Returns x on the
        grid and solver info."""
        n = self.n
        flags = reversal_flags(grid.k)
        data = point_data(grid, flags).T  # (POINT_DATA, n + 1)
        ends = point_data(left, flags).T
        # A midpoint is flagged when its interval holds a reversal (both its ends are then flagged).
        mid_data = point_data(mid, flags[:-1] * flags[1:]).T
        ds = np.diff(grid.s)
        params = np.concatenate([data[:, :-1].ravel(order="F"), mid_data.ravel(order="F"),
                                 ends[:, 1:].ravel(order="F"), ds])
        lbx = np.concatenate([np.zeros(n + 1), np.full(n, -np.inf)])
        ubx = np.concatenate([xmax, np.full(n, np.inf)])
        lbx[0] = ubx[0] = sd_start**2
        lbx[n] = ubx[n] = sd_end**2
        x0 = np.clip(x_start, lbx[: n + 1], ubx[: n + 1])
        u0 = np.diff(x0) / (2 * ds)
        lbg, ubg = self.bounds(limits)
        sol = self.solver(x0=np.concatenate([x0, u0]), p=params, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
        stats = self.solver.stats()
        x = np.clip(np.asarray(sol["x"]).ravel()[: n + 1], 0.0, None)
        return x, {"ipopt_status": stats["return_status"], "ipopt_iterations": stats["iter_count"],
                   "ipopt_success": bool(stats["success"])}


def point_data(grid: PathGrid, reversing: np.ndarray) -> np.ndarray:
    """Per grid point, the coefficients the NLP reads, (n, POINT_DATA)."""
    n = grid.n
    return np.column_stack([grid.a, grid.b, grid.c, grid.normal_a.reshape(n, 12), grid.normal_b.reshape(n, 12),
                            grid.normal_c.reshape(n, 12), grid.k, grid.k2, reversing])


@lru_cache(maxsize=8)
def nlp_solver(machine: Machine, n_intervals: int, with_jerk: bool) -> NlpSolver:
    """The cached :class:`NlpSolver` for a machine, grid size and jerk flag."""
    return NlpSolver(machine, n_intervals, with_jerk)


def optimise_nlp(path: ToolPath, machine: Machine, limits: Limits, grid_points: int = 1000,
                 sd_start: float = 0.0, sd_end: float = 0.0, warm_start: TimingResult | None = None) -> TimingResult:
    """Shortest timing under the exact force model, power and (optional) jerk limits.

    Warm-started from ``topp`` (computed here unless given).  If IPOPT fails, warns and
    returns the ``topp`` result, marked ``fallback``; the answer is never silently wrong.
    """
    start = time.perf_counter()
    assert_quasi_static_feasible(path, machine, limits)
    if warm_start is None:
        warm_start = optimise_topp(path, machine, limits, grid_points, sd_start, sd_end)
    s = make_grid(path, grid_points)
    grid, left, _ = path_grid_pair(path, machine, s)
    mid = path_grid(path, machine, 0.5 * (s[:-1] + s[1:]))
    topp_law = warm_start.trajectory.law
    x_warm = np.interp(grid.s, topp_law.s, topp_law.sd**2)
    xmax = velocity_bound_x(grid, limits.velocity, SPEED_CAP**2)
    solver = nlp_solver(machine, grid.n - 1, limits.jerk is not None)
    check_jerk = limits.jerk is not None

    def fallback(reason: str) -> TimingResult:
        if check_jerk:  # topp cannot honour a jerk limit: nothing correct to fall back on
            raise InfeasibleError(f"nlp: {reason}; no fallback honours the jerk limit", "jerk")
        warnings.warn(f"nlp: {reason}; returning the topp result instead", RuntimeWarning, stacklevel=3)
        return replace(warm_start, method="nlp", info={**warm_start.info, **info, "fallback": "topp",
                                                           "fallback_reason": reason})

    # Limits hold at grid points; if the re-check finds an overshoot between them, solve again
    # with the overshooting limits tightened by the overshoot, warm-started from the last answer.
    solve_limits, x = limits, x_warm
    for attempt in range(REPAIR_ATTEMPTS + 1):
        x, info = solver.solve(grid, mid, left, solve_limits, x, xmax, sd_start, sd_end)
        info.update(grid_points=grid.n, repairs=attempt)
        if not info["ipopt_success"]:
            return fallback(f"IPOPT did not converge ({info['ipopt_status']})")
        traj = Trajectory(path, machine, GridLaw(grid.s, np.sqrt(x), "nlp"), method="nlp")
        check = check_trajectory(traj, limits, check_jerk=check_jerk)
        if check.ok:
            return rechecked("nlp", traj, limits, time.perf_counter() - start, check_jerk=check_jerk, **info)
        solve_limits = tightened(solve_limits, check, TIGHTENING)
    return fallback(f"result fails its re-check: {check.violations[0]}")
