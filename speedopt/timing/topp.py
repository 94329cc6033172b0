"""Time-optimal path parameterisation with toppra, constrained by the CasADi inverse dynamics.

toppra solves for x = sd^2 and u = sdd on a grid, under constraints linear in (u, x).  The rigid
-body drive forces are exactly linear, f = a u + b x + c, with a, b, c from the symbolic dynamics
(:mod:`speedopt.timing.grid`, one mapped CasADi call for the whole grid).  The friction and power
terms are not linear in (u, x); each is handled so that the constraint handed to toppra is never
looser than the true one (a solution of the linear problem is a feasible timing):

========================  =======================================================================
term                      treatment
========================  =======================================================================
rigid-body forces         exact
Coulomb friction          exact in sign (sd > 0, so sign(qd) = sign(k)); bounded by its full value
                          where it opposes the limit, dropped where it helps (conservative)
mu * |N|                  |N| <= sec(pi/M) max_m d_m . N over M directions in the plane normal to
                          the rail: M linear rows, exact up to sec(pi/8) - 1 = 8 % of this 5 % term
viscous c_v k sd          sd = sqrt(x) <= tangent of sqrt at x0 (conservative, exact at x0)
power |f k sd| <= P       divide by sd: |f k| <= P / sqrt(x) >= its tangent at x0 (conservative,
                          exact at x0)
drive velocity            exact (bound on x)
drive acceleration        exact (k u + k2 x)
jerk                      not expressible: use the ``nlp`` method
========================  =======================================================================

The tangent points x0 start at the solution without power and viscous terms (or, with
``estimate_start``, at a closed-form estimate: the speed cap at zero path acceleration and
forward/backward passes at the acceleration allowed at rest, which saves that solve) and are
moved to each new solution; every solution is feasible, whatever the tangent points, and a few
rounds converge.  toppra's interpolation discretisation is used, and the result is re-checked with the
full inverse dynamics between grid points like every other method's.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, fields, replace
from functools import lru_cache

import numpy as np
import toppra
import toppra.algorithm
import toppra.constraint

from ..errors import InfeasibleError
from ..machine import Limits, Machine
from ..paths.base import ToolPath
from .check import CHECK_SAMPLES, check_trajectory, tightened
from .grid import SPEED_CAP, PathGrid, make_grid, path_grid_pair, velocity_bound_x
from .laws import GridLaw
from .result import TimingResult, rechecked
from .statics import assert_quasi_static_feasible
from .trajectory import Trajectory

logging.getLogger("toppra").setLevel(logging.ERROR)

NORMAL_DIRECTIONS = 8  # polygon approximating |N| from above
X_FLOOR = 1e-6  # (m/s)^2: tangent points never sit below this
TINY_RATE = 1e-9  # |dq/ds| below this: the drive is at a reversal, friction sign unknown
CHECK_PER_INTERVAL = 10  # re-check samples per grid interval at least, for a whole-path timing
ACCEPT_TOLERANCE = 0.004  # a whole-path timing is accepted within this (the public check allows 0.005)
REPAIR_ATTEMPTS = 2  # re-solves after a failed re-check: a refined grid, then tightened limits
TIGHTENING = 0.999  # an exceeded limit is re-solved at 0.1 % below limit / overshoot: the overshoot
# measured between grid points is not quite the largest one, and an exact division lands on it again


@dataclass
class RowSet:
    """Linear rows ``a u + b x + c <= 0`` per grid point, with what each row stands for."""

    a: np.ndarray  # (n, r)
    b: np.ndarray
    c: np.ndarray
    drive: np.ndarray  # (r,) 1-based
    limit: list[str]  # (r,)


@lru_cache(maxsize=32)
def _rail_basis(machine: Machine) -> np.ndarray:
    """Two unit vectors spanning the plane normal to each rail, (4, 2, 3)."""
    out = []
    for pod in machine.pods:
        k = np.array(pod.rail_direction)
        e1 = np.cross(k, [1.0, 0, 0] if abs(k[0]) < 0.9 else [0, 1.0, 0])
        e1 /= np.linalg.norm(e1)
        out.append([e1, np.cross(k, e1)])
    return np.array(out)


def constraint_rows(grid: PathGrid, machine: Machine, limits: Limits, x0: np.ndarray | None,
                    xbound_x: np.ndarray, reversals: np.ndarray | None = None) -> RowSet:
    """All rows for force, power and acceleration limits; ``x0`` None means rigid-body + Coulomb only.

    Built as whole (n, rows) blocks per drive and side, stacked once.  ``reversals`` (n, 4), bool:
    where a drive may reverse (default :func:`reversal_flags` of the grid's own neighbours).
    """
    fr = machine.friction
    n = grid.n
    blocks_a, blocks_b, blocks_c, drives, names = [], [], [], [], []

    def add(a, b, c, drive, name):
        blocks_a.append(a)
        blocks_b.append(b)
        blocks_c.append(c)
        drives.extend([drive] * a.shape[1])
        names.extend([name] * a.shape[1])

    m_dirs = NORMAL_DIRECTIONS if fr.normal_coefficient > 0 else 1
    n_rows = max(m_dirs, 4 if x0 is not None else 2)  # per drive and side; cycles shorter lists
    cyc = np.arange(n_rows) % m_dirs
    basis = _rail_basis(machine)
    if reversals is None:
        reversals = reversal_flags(grid.k).astype(bool)
    power = x0 is not None and limits.power is not None
    if power:
        # The tangent of P/sqrt(x) at x0 bounds it from below everywhere but is poor far below x0;
        # never place it above the speed at which creeping forces alone reach the power limit, so
        # that standing still always stays admissible.
        r0 = np.sqrt(np.clip(x0, X_FLOOR, power_speed_bound(grid, machine, limits.power) ** 2))
        g0, g1 = (1.5 * limits.power / r0)[:, None], (-0.5 * limits.power / r0**3)[:, None]  # P/sqrt(x) >= g0 + g1 x
    for i in range(4):
        k = grid.k[:, i]
        ak = np.abs(k)[:, None]
        a, b, c = grid.a[:, i:i + 1], grid.b[:, i:i + 1], grid.c[:, i:i + 1]
        up_a, up_b, up_c = (r[:, cyc] for r in _opposing_friction(grid, i, basis[i], fr, m_dirs, x0))
        lo_a, lo_b, lo_c = _helping_friction(k, fr, x0, xbound_x, n_rows)
        for side in (+1.0, -1.0):
            # Friction counts against this side of the limit where it pushes the force that way
            # (an upper bound on it is added); elsewhere it helps (a lower bound is subtracted).
            w = (((np.sign(k) * side) > 0) | reversals[:, i])[:, None].astype(float)
            fa = side * a + w * up_a - (1 - w) * lo_a
            fb = side * b + w * up_b - (1 - w) * lo_b
            fc = side * c + w * up_c - (1 - w) * lo_c
            if limits.force is not None:
                add(fa, fb, fc - limits.force, i + 1, "force")
            if power:
                # (side f) |k| <= P / sqrt(x) >= g0 + g1 x; one side is motoring, the other braking.
                add(ak * fa, ak * fb - g1, ak * fc - g0, i + 1, "power")
        if limits.acceleration is not None:
            kk, k2 = grid.k[:, i:i + 1], grid.k2[:, i:i + 1]
            add(np.hstack([kk, -kk]), np.hstack([k2, -k2]), np.full((n, 2), -limits.acceleration), i + 1,
                "acceleration")
    if not blocks_a:
        zeros = np.zeros((n, 1))
        return RowSet(zeros, zeros, zeros - 1.0, np.array([0]), ["none"])  # 0 <= 1: no limit at all
    return RowSet(np.hstack(blocks_a), np.hstack(blocks_b), np.hstack(blocks_c), np.array(drives), names)


def power_speed_bound(grid: PathGrid, machine: Machine, power: float) -> np.ndarray:
    """Path speed (m/s) at which the creeping force of some drive reaches ``power``, per point."""
    fr = machine.friction
    creep = np.abs(grid.c) + fr.coulomb + fr.normal_coefficient * np.linalg.norm(grid.normal_c, axis=2)
    with np.errstate(divide="ignore"):
        return power / (np.abs(grid.k) * creep).max(axis=1)


def _opposing_friction(grid: PathGrid, i: int, basis: np.ndarray, fr, m_dirs: int, x0):
    """Upper bounds on drive i's friction as rows (n, m_dirs) of (a, b, c): Coulomb, mu |N| by a
    polygon of m_dirs directions, viscous by the tangent of sqrt at x0 (omitted when x0 is None)."""
    angles = 2 * math.pi * np.arange(m_dirs) / m_dirs
    sec = 1.0 / math.cos(math.pi / m_dirs) if m_dirs > 2 else 1.0
    d = np.cos(angles)[:, None] * basis[0] + np.sin(angles)[:, None] * basis[1]  # (m, 3)
    mu = fr.normal_coefficient * sec
    ra, rb, rc = (mu * (coef[:, i] @ d.T) for coef in (grid.normal_a, grid.normal_b, grid.normal_c))
    rc = rc + fr.coulomb
    if x0 is not None:
        r0 = np.sqrt(np.maximum(x0, X_FLOOR))[:, None]
        ak = np.abs(grid.k[:, i])[:, None]
        rb = rb + fr.viscous * ak * 0.5 / r0
        rc = rc + fr.viscous * ak * 0.5 * r0
    return ra, rb, rc


def _helping_friction(k: np.ndarray, fr, x0, xmax: np.ndarray, n_rows: int):
    """Lower bounds on friction where it helps, as rows (n, n_rows) whose maximum is taken.

    Once sliding at |qd| >= 3 * sign scale the smooth Coulomb term is >= 0.995 of its value:
    Coulomb >= 0.995 Fc min(x / x1, 1).  Viscous: sqrt(x) >= the chords through (0, x0, xmax).
    Each combination of the two minimums is a row.  Without x0 (the first solve) only the
    Coulomb bound is used, so that the first solve is no stricter than the later rounds there.
    """
    n = len(k)
    zeros = np.zeros((n, n_rows))
    ak = np.maximum(np.abs(k), TINY_RATE)
    x1 = (3 * fr.sign_velocity_scale / ak) ** 2
    sat = math.tanh(3.0)
    coulomb = [(sat * fr.coulomb / x1, 0.0 * x1), (0.0 * x1, sat * fr.coulomb + 0.0 * x1)]  # (b, c) pairs
    if x0 is None:
        chords = [(0.0 * ak, 0.0 * ak)]
    else:
        r0 = np.sqrt(np.maximum(x0, X_FLOOR))
        top = np.maximum(xmax, 1.01 * np.maximum(x0, X_FLOOR))
        slope = (np.sqrt(top) - r0) / (top - np.maximum(x0, X_FLOOR))
        chords = [(1.0 / r0, 0.0 * r0), (slope, r0 - slope * np.maximum(x0, X_FLOOR))]
    a_out, b_out, c_out = zeros.copy(), zeros.copy(), zeros.copy()
    combos = [(cb, vb) for cb in coulomb for vb in chords]
    for r in range(n_rows):
        (cb, cc), (vb, vc) = combos[r % len(combos)]
        b_out[:, r] = cb + fr.viscous * ak * vb
        c_out[:, r] = cc + fr.viscous * ak * vc
    return a_out, b_out, c_out


def reversal_flags(k: np.ndarray) -> np.ndarray:
    """1.0 where a drive reverses within an adjacent grid interval (friction may point either way)."""
    sigma = np.sign(k)
    flips = sigma[1:] * sigma[:-1] <= 0
    out = np.abs(k) < TINY_RATE
    out[1:] |= flips
    out[:-1] |= flips
    return out.astype(float)


ROW_BLOCK = 8  # rows per toppra constraint (see _row_constraints)


def _row_constraints(rows: RowSet, left: RowSet, xbound: np.ndarray, s: np.ndarray) -> list[_RowBlock]:
    """The rows as toppra canonical linear constraints F (a u + b x + c) <= g, F = I, g = 0.

    Interpolation discretisation, written out here because each interval's end must use the
    path data just before the grid point (``left``), not the data of the next element: interval
    i's (u_i, x_i) satisfies ``rows`` at s_i and ``left`` at s_{i+1}, where x = x_i + 2 ds_i u_i.

    Handed over in blocks of ROW_BLOCK rows: toppra's seidel wrapper multiplies every
    constraint's coefficients by its F once per grid point, which for one constraint of all r rows
    is an (n, r) x (r, r) product (most of its set-up time); blocks make it (n, r) x (r, 8).
    """
    ds = np.diff(s)[:, None]
    a = np.hstack([rows.a, np.vstack([left.a[1:] + 2 * ds * left.b[1:], rows.a[-1:]])])
    b = np.hstack([rows.b, np.vstack([left.b[1:], rows.b[-1:]])])
    c = np.hstack([rows.c, np.vstack([left.c[1:], rows.c[-1:]])])
    xb = np.column_stack([np.zeros_like(xbound), xbound])
    m = a.shape[1]
    return [_RowBlock(a[:, k:k + ROW_BLOCK], b[:, k:k + ROW_BLOCK], c[:, k:k + ROW_BLOCK], xb if k == 0 else None)
            for k in range(0, m, ROW_BLOCK)]


class _RowBlock(toppra.constraint.LinearConstraint):
    """A block of rows a u + b x + c <= 0 on toppra's grid (and the bound on x, for one block)."""

    def __init__(self, a: np.ndarray, b: np.ndarray, c: np.ndarray, xbound: np.ndarray | None):
        super().__init__()
        self.identical = True
        self._params = (a, b, c)  # column views: toppra only multiplies them by F
        self._xbound = xbound
        w = a.shape[1]
        self._F, self._g = np.eye(w), np.zeros(w)

    def compute_constraint_params(self, path, gridpoints, *args, **kwargs):
        return (*self._params, self._F, self._g, None, self._xbound)


class _PathAdapter:
    """The minimal geometric-path interface toppra asks of a path (it never evaluates it here)."""

    def __init__(self, length: float):
        self.path_interval = np.array([0.0, length])
        self.dof = 4

    def __call__(self, s, order=0):  # pragma: no cover - toppra does not call it for our constraint
        raise NotImplementedError


def _solve(grid: PathGrid, rows: RowSet, left: RowSet, xbound: np.ndarray, sd_start: float, sd_end: float,
           path: ToolPath) -> np.ndarray:
    """One toppra run; returns x = sd^2 on the grid or raises InfeasibleError saying where."""
    algo = toppra.algorithm.TOPPRA(_row_constraints(rows, left, xbound, grid.s), _PathAdapter(float(grid.s[-1])),
                                   gridpoints=grid.s, solver_wrapper="seidel")
    with np.errstate(invalid="ignore"):  # toppra's sqrt of a rounding below 0 at a forced stop
        _, sd, _, K = algo.compute_parameterization(sd_start, sd_end, return_data=True)
    if sd is not None:
        return np.asarray(sd) ** 2
    raise _diagnose(grid, rows, xbound, K, path, sd_start, sd_end)


def _diagnose(grid, rows, xbound, K, path, sd_start, sd_end) -> InfeasibleError:
    """Name the drive, the limit and the path position where no timing is feasible."""
    bad = np.flatnonzero(~np.isfinite(K).all(axis=1) | (K[:, 1] < K[:, 0] - 1e-9)) if K is not None else []
    i = int(bad[-1]) if len(bad) else 0  # the backward pass fails first near the end
    # A row with c > 0 and a = 0 fails at rest whatever the acceleration: name the first such place.
    stuck = np.flatnonzero(((rows.c > 0) & (np.abs(rows.a) < 1e-12)).any(axis=1))
    if len(stuck):
        i = int(stuck[0])
    slack = np.where(np.abs(rows.a[i]) < 1e-12, rows.c[i], -np.inf)
    j = int(np.argmax(slack))
    place = str(path.source(float(grid.s[i])))
    if slack[j] > 0:
        return InfeasibleError(f"topp: the {rows.limit[j]} limit of drive {rows.drive[j]} cannot be met even at rest "
                               f"at {place}", rows.limit[j], int(rows.drive[j]), place)
    if len(bad) == 0 or i == 0:
        return InfeasibleError(f"topp: start or end speeds ({sd_start:g}, {sd_end:g} m/s) are not reachable "
                               f"within the limits at {place}", None, None, place)
    ratio = rows.c[i] / np.maximum(np.abs(rows.a[i]), 1e-12)
    j = int(np.argmax(ratio))
    return InfeasibleError(f"topp: no speed profile passes {place}: the {rows.limit[j]} limit of drive "
                           f"{rows.drive[j]} leaves no admissible path acceleration there",
                           rows.limit[j], int(rows.drive[j]), place)


def _estimate(s: np.ndarray, rows: RowSet, xbound: np.ndarray, sd_start: float, sd_end: float) -> np.ndarray:
    """A quick x = sd^2 profile for placing the first tangent points: the speed cap where the rows
    hold at zero path acceleration, and forward/backward passes at the path acceleration the rows
    allow at rest, each pass in closed form (x_i = min_j (cap_j + sum_{k=j}^{i-1} 2 ds_k u_k))."""
    a, b, c = rows.a, rows.b, rows.c
    with np.errstate(divide="ignore", invalid="ignore"):
        cap = np.where(b > 0, -c / b, np.inf).min(axis=1)
        cap = np.minimum(np.maximum(cap, 0.0), xbound)
        u_up = np.where(a > 0, -c / a, np.inf).min(axis=1)
        u_dn = np.where(a < 0, c / a, np.inf).min(axis=1)
    u_up, u_dn = np.clip(u_up, 0.0, 1e4), np.clip(u_dn, 0.0, 1e4)
    ds = np.diff(s)
    gain = np.concatenate([[0.0], np.cumsum(2 * ds * u_up[:-1])])
    start = cap.copy()
    start[0] = min(cap[0], sd_start**2)
    fwd = gain + np.minimum.accumulate(start - gain)
    loss = np.concatenate([np.cumsum((2 * ds * u_dn[1:])[::-1])[::-1], [0.0]])
    end = cap.copy()
    end[-1] = min(cap[-1], sd_end**2)
    bwd = loss + np.minimum.accumulate((end - loss)[::-1])[::-1]
    return np.minimum(fwd, bwd)


def topp_profile(path: ToolPath, machine: Machine, limits: Limits, grid_points: int = 2000,
                 sd_start: float = 0.0, sd_end: float = 0.0, max_rounds: int = 8,
                 rel_tol: float = 1e-4, stops: np.ndarray | None = None,
                 estimate_start: bool = False, xcap: np.ndarray | None = None) -> tuple[PathGrid, np.ndarray, dict]:
    """Grid and optimal x = sd^2 on it, with the round count; see the module docstring.

    ``estimate_start``: place the first tangent points at :func:`_estimate`'s profile instead of
    solving without power and viscous terms first (one toppra run fewer).

    ``stops``: path positions (m, breakpoints of ``path``, hence grid points) where the speed
    must be zero, so that one solve times several rest-to-rest stretches.  ``xcap``: a further
    upper bound on x = sd^2 at each point of ``make_grid(path, grid_points)`` (a path-speed cap).
    """
    s = make_grid(path, grid_points)
    grid, left, jumps = path_grid_pair(path, machine, s)
    xbound = np.minimum(velocity_bound_x(grid, limits.velocity, SPEED_CAP**2),
                        velocity_bound_x(left, limits.velocity, SPEED_CAP**2))
    if xcap is not None:
        xbound = np.minimum(xbound, xcap)
    at = np.array([], dtype=int)
    if stops is not None and len(stops):
        at = np.clip(np.searchsorted(s, np.asarray(stops) - 1e-12), 0, len(s) - 1)
        if np.any(np.abs(s[at] - stops) > 1e-9):
            raise AssertionError("a forced stop is not a grid point")
        xbound[at] = 0.0
    # The left rows equal the right ones except at joins and where the reversal flags differ.
    rev_right, rev_left = (reversal_flags(g.k).astype(bool) for g in (grid, left))
    redo = np.union1d(jumps, np.flatnonzero((rev_right != rev_left).any(axis=1)))
    left_sub = PathGrid(*(getattr(left, f.name)[redo] for f in fields(PathGrid)))

    def solve(x0):
        rows = constraint_rows(grid, machine, limits, x0, xbound, rev_right)
        lrows = RowSet(rows.a.copy(), rows.b.copy(), rows.c.copy(), rows.drive, rows.limit)
        if len(redo):
            sub = constraint_rows(left_sub, machine, limits, None if x0 is None else x0[redo], xbound[redo],
                                  rev_left[redo])
            lrows.a[redo], lrows.b[redo], lrows.c[redo] = sub.a, sub.b, sub.c
        x = _solve(grid, rows, lrows, xbound, sd_start, sd_end, path)
        if len(at):  # toppra takes sqrt of x at the stops, which can come out a rounding below 0 (NaN)
            x = np.clip(np.nan_to_num(np.asarray(x, float), nan=0.0), 0.0, None)
            x[at] = 0.0
        return x

    needs_rounds = limits.power is not None or not machine.friction.is_zero
    if estimate_start and needs_rounds and max_rounds > 0:
        rows = constraint_rows(grid, machine, limits, None, xbound, rev_right)
        x = _estimate(grid.s, rows, xbound, sd_start, sd_end)
    else:
        x = solve(None)
    durations, rounds = [], 0
    while needs_rounds and rounds < max_rounds:
        rounds += 1
        x = solve(x)
        durations.append(GridLaw(grid.s, np.sqrt(x), "topp").duration)
        if len(durations) > 1 and abs(durations[-2] - durations[-1]) <= rel_tol * durations[-1]:
            break
    return grid, x, {"grid_points": grid.n, "rounds": rounds}


def optimise_topp(path: ToolPath, machine: Machine, limits: Limits, grid_points: int = 2000,
                  sd_start: float = 0.0, sd_end: float = 0.0) -> TimingResult:
    """Time-optimal timing of ``path`` under force, power, velocity and acceleration limits."""
    start = time.perf_counter()
    limits = replace(limits, jerk=None)  # not expressible here; see the nlp method
    assert_quasi_static_feasible(path, machine, limits)
    # Limits hold at grid points; between them a coarse grid can overshoot slightly.  If the
    # re-check finds that, refine the grid, then tighten the overshooting limits by the overshoot.
    solve_limits, n = limits, grid_points
    for attempt in range(REPAIR_ATTEMPTS + 1):
        grid, x, info = topp_profile(path, machine, solve_limits, n, sd_start, sd_end)
        law = GridLaw(grid.s, np.sqrt(np.maximum(x, 0.0)), "topp")
        traj = Trajectory(path, machine, law, method="topp")
        # The re-check samples every grid interval several times (a fixed count thins out on a
        # refined grid, and a limit can peak inside an interval) and accepts a little inside the
        # public tolerance: a peak between its samples then stays within a denser check's.
        n_check = max(CHECK_SAMPLES, CHECK_PER_INTERVAL * (grid.n - 1))
        try:
            return rechecked("topp", traj, limits, time.perf_counter() - start, tolerance=ACCEPT_TOLERANCE,
                             n_samples=n_check, repairs=attempt, **info)
        except InfeasibleError:
            if attempt == REPAIR_ATTEMPTS:
                raise
        check = check_trajectory(traj, limits, n_samples=n_check)
        if attempt == 0:
            n *= 2
        else:
            solve_limits = tightened(solve_limits, check, TIGHTENING)
    raise AssertionError("unreachable")
