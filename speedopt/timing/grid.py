"""The seam between a path and the timing methods: dynamics coefficients on a grid of s.

Along a path p(s), every rigid-body drive force is exactly f = a sdd + b sd^2 + c, the rail
normal reactions likewise, and the drive rates are qd = k sd, qdd = k sdd + k2 sd^2.  One mapped
CasADi call evaluates all of them for every grid point; both TOPP and the NLP read them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np

from ..arrays import clip, data_address, row_max, row_sums, union, unique
from ..dynamics import dynamics_for
from ..kinematics import pose_from_tip
from ..machine import Machine
from ..paths.base import ToolPath
from .kernel import load_kernel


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
    tip: np.ndarray | None = None  # (n, 4) the tip (x, y, z, theta) at s, for the reachability check

    @property
    def n(self) -> int:
        return len(self.s)


GRID_FIELDS = tuple(f.name for f in fields(PathGrid))  # PathGrid's fields in order (dataclasses.fields costs us)
SPEED_CAP = 5.0  # m/s along the path when no drive velocity limit applies (far above any print speed)
LEFT_EPS = 1e-10  # m: "just before" a grid point, for the data of the element that ends there
CHECK_OFFSET = 1e-9  # m: the re-check samples this far either side of every join


def join_points(path: ToolPath, breakpoints: np.ndarray | None = None) -> np.ndarray:
    """Every breakpoint and a point CHECK_OFFSET before each interior one (for the re-check).

    At a join the path gives the element that starts there; the point just before it shows the
    one that ends there, whose curvature (and so drive forces) can differ a lot.
    ``breakpoints``: ``path.breakpoints()``, where the caller has them.
    """
    b = unique(clip(path.breakpoints() if breakpoints is None else breakpoints, 0.0, path.length))
    inner = b[1:-1]
    return union(b, inner[np.diff(b)[:-1] > 2 * CHECK_OFFSET] - CHECK_OFFSET)


GRID_TURN = np.radians(10.0)  # largest change of tangent direction across one grid interval


def refine_by_turning(path: ToolPath, s: np.ndarray, max_turn: float) -> np.ndarray:
    """Add points so that the tip's direction turns by at most ``max_turn`` (rad) per interval.

    A tight corner blend turns the acceleration direction by up to 180 degrees within microns;
    the largest drive force can sit anywhere inside it, so it needs points inside.
    """
    d = path.evaluate(s, 1)[:, :3]
    norm = np.sqrt(row_sums(d * d))[:, None]  # np.linalg.norm(d, axis=1)'s sums, column by column
    moving = norm > 0
    if moving.all():  # the usual case: the same quotients without the masked division's cost
        u = d / norm
        turn = np.arccos(clip(row_sums(u[1:] * u[:-1]), -1.0, 1.0))
    else:
        u = np.divide(d, norm, out=np.zeros_like(d), where=moving)
        turn = np.arccos(clip(row_sums(u[1:] * u[:-1]), -1.0, 1.0))
        turn[(norm[1:, 0] == 0) | (norm[:-1, 0] == 0)] = 0.0  # an A-only stretch: the tip does not turn
    extra = np.maximum(np.ceil(turn / max_turn).astype(int) - 1, 0)
    if not extra.any():
        return s
    idx = (extra > 0).nonzero()[0]
    reps = extra[idx]
    base = idx.repeat(reps)
    step = np.arange(len(base)) - (np.cumsum(reps) - reps).repeat(reps) + 1  # 1 .. k in each interval
    frac = step / (reps + 1).repeat(reps)
    new = s[base] + frac * (s[base + 1] - s[base])
    return union(s, new)


# The grid resolution rule: grid points closer than GRID_RESOLUTION merge (geometry finer than that
# is not resolved by the constraints, only by the re-check); a grid always has both ends and at least
# one point between them (its midpoint, however short the path), so that a rest-to-rest stretch
# moves; rest-to-rest stretches shorter than GRID_RESOLUTION take no time
# (:data:`speedopt.timing.windows.MIN_LENGTH`), about 2 sqrt(1e-9 m / A) = 14 us at A = 20 m/s^2.
GRID_RESOLUTION = 1e-9  # m


def make_grid(path: ToolPath, n: int) -> np.ndarray:
    """About n points evenly over the path, plus every geometric breakpoint and points inside
    tight turns (:func:`refine_by_turning`), merged to GRID_RESOLUTION (see the rule above)."""
    length = path.length
    if not length > 0:
        return np.zeros(1)
    lib = load_kernel()
    if lib is not None:
        s = _compiled_grid(lib, path, max(2, n), float(length))
        if s is not None:
            return s
    s = np.linspace(0.0, length, max(2, n))
    s = refine_by_turning(path, union(s, clip(path.breakpoints(), 0.0, length)), GRID_TURN)
    keep = np.empty(len(s), dtype=bool)  # a point closer than that to the previous one goes
    keep[0] = True
    np.greater(s[1:] - s[:-1], GRID_RESOLUTION, out=keep[1:])
    keep &= s < length - GRID_RESOLUTION  # the end is the last point, whatever came close to it
    s = s[keep]
    s = np.concatenate((s, (length,))) if len(s) else np.array([0.0, length])
    if len(s) == 2:
        s = np.array([0.0, 0.5 * length, length])
    return s


def _compiled_grid(lib, path: ToolPath, m: int, length: float) -> np.ndarray | None:
    """:func:`make_grid` with its arithmetic in the TOPP kernel (``grid_start``, ``grid_turn_dots``,
    ``grid_finish``: the same values) around the path's evaluation and numpy's arccos; None where
    numpy's way must be taken (see the C source)."""
    bp = path.breakpoints()
    if bp.__class__ is not np.ndarray or bp.dtype != np.float64 or not bp.flags.c_contiguous:
        bp = np.ascontiguousarray(bp, dtype=np.float64)
    nbp = bp.size
    work = np.empty(2 * (m + nbp) + 1)  # linspace (m), the clipped breakpoints (nbp), their union
    address = data_address(work)
    n = lib.grid_start(m, length, data_address(bp) if nbp else None, nbp, address, address + 8 * m,
                       address + 8 * (m + nbp))
    if n < 2:
        return None
    s = work[m + nbp:m + nbp + n]
    d = path.evaluate(s, 1)
    if d.__class__ is not np.ndarray or d.dtype != np.float64 or not d.flags.c_contiguous or d.shape != (n, 4):
        d = np.ascontiguousarray(d, dtype=np.float64).reshape(n, 4)
    dots = np.empty(5 * n)  # unit directions (4 n), then the dot products (n - 1)
    flat = np.empty(n, dtype=np.uint8)
    a_dots = data_address(dots)
    if lib.grid_turn_dots(n, data_address(d), a_dots, a_dots + 32 * n, data_address(flat)) < 0:
        return None
    turn = np.arccos(dots[4 * n:5 * n - 1])
    for cap in (4 * n + 16, (n - 1) * max(int(math.ceil(math.pi / GRID_TURN)), 1)):
        out = np.empty(2 * cap + n + 3)  # the extra points (cap), then the grid (n + cap + 3)
        a_out = data_address(out)
        count = lib.grid_finish(n, data_address(s), data_address(turn), data_address(flat), GRID_TURN, length,
                                GRID_RESOLUTION, cap, a_out, a_out + 8 * cap)
        if count != -2:
            break
    if count < 0:
        return None
    return out[cap:cap + count]


def rest_midpoints(s: np.ndarray, rest: np.ndarray) -> np.ndarray:
    """``s`` with the midpoint of every interval whose two ends are both rest points (indices
    ``rest``, where sd = 0): the speed must be positive somewhere on each interval."""
    if len(rest) < 2:
        return s
    rest = unique(rest)
    both = rest[:-1][np.diff(rest) == 1]
    return union(s, 0.5 * (s[both] + s[both + 1])) if len(both) else s


def path_grid(path: ToolPath, machine: Machine, s: np.ndarray) -> PathGrid:
    """Evaluate the path and the dynamics coefficients at the grid ``s`` (the element starting
    at each point; :func:`path_grid_pair` adds the one ending there)."""
    tip = path.evaluate_orders(s, (0, 1, 2))
    p, dp, ddp = pose_from_tip(machine, tip)
    dyn = dynamics_for(machine)
    a, b, c, na, nb, nc, k, k2 = dyn.evaluate("path_coefficients", p, dp, ddp)
    n = len(s)
    return PathGrid(s, p, dp, ddp, a, b, c, na.reshape(n, 4, 3), nb.reshape(n, 4, 3), nc.reshape(n, 4, 3), k, k2,
                    tip[0])


def path_grid_pair(path: ToolPath, machine: Machine, s: np.ndarray) -> tuple[PathGrid, PathGrid, np.ndarray]:
    """The path data at each grid point from the element starting there (right) and from the one
    ending there (left, evaluated LEFT_EPS before the point; the first point has no left side),
    which is what the end of a grid interval must be constrained with.  The left side is
    evaluated only where it can differ: at interior grid points that are joins of the path
    (:meth:`ToolPath.joins`); elsewhere the path is smooth and the left data are the right data.
    Also returns those indices.  Both sides are evaluated in one pass over the path and one
    dynamics call (each point's data are the same as evaluated alone).
    """
    grid, both, jumps = path_grid_sides(path, machine, s)
    n = grid.n
    left = PathGrid(*(np.array(getattr(grid, name), copy=True) for name in GRID_FIELDS))
    if len(jumps):
        for name in GRID_FIELDS:
            if name != "s":
                getattr(left, name)[jumps] = getattr(both, name)[n:]
    return grid, left, jumps


def path_grid_sides(path: ToolPath, machine: Machine, s: np.ndarray) -> tuple[PathGrid, PathGrid, np.ndarray]:
    """:func:`path_grid_pair` without the left grid built: the right grid (the first ``len(s)``
    points of the evaluation), the whole evaluation ``both`` (its points after the first
    ``len(s)``: the left sides at the grid points ``jumps``) and ``jumps``; the left grid is the
    right one with those rows replaced (:func:`left_rows` takes rows of it)."""
    return grid_sides(load_kernel(), path, machine, s)


def grid_sides(lib, path: ToolPath, machine: Machine, s: np.ndarray) -> tuple[PathGrid, PathGrid, np.ndarray]:
    """:func:`path_grid_sides` with ``lib`` load_kernel()'s (the caller has looked it up)."""
    s = np.asarray(s, dtype=float)
    joins = np.asarray(path.joins(), dtype=float)  # never empty: 0 and the length at least
    if lib is not None and s.ndim == 1 and joins.ndim == 1:  # the joins and the left points in one call
        n = len(s)
        s_c = s if s.flags.c_contiguous else np.ascontiguousarray(s)
        joins = joins if joins.flags.c_contiguous else np.ascontiguousarray(joins)
        s_both, jumps = np.empty(2 * n + 1), np.empty(n + 1, dtype=np.int64)
        m = lib.grid_sides(n, data_address(s_c) if n else None, len(joins), data_address(joins) if len(joins) else None,
                           LEFT_EPS, data_address(jumps), data_address(s_both))
        if m >= 0:
            jumps = jumps[:m]
            both = path_grid(path, machine, s_both[:n + m])
            grid = PathGrid(*(getattr(both, name)[:n] for name in GRID_FIELDS))
            return grid, both, jumps
    k = joins.searchsorted(s[1:])
    gap = np.minimum(np.abs(joins[np.minimum(k, len(joins) - 1)] - s[1:]), np.abs(joins[np.maximum(k - 1, 0)] - s[1:]))
    jumps = 1 + (gap <= 1e-12).nonzero()[0]
    n = len(s)
    both = path_grid(path, machine, np.concatenate([s, np.maximum(s[jumps] - LEFT_EPS, s[jumps - 1])]))
    grid = PathGrid(*(getattr(both, name)[:n] for name in GRID_FIELDS))
    return grid, both, jumps


COEFFICIENT_FIELDS = frozenset(("s", "a", "b", "c", "normal_a", "normal_b", "normal_c", "k", "k2"))  # not the poses


def left_rows(grid: PathGrid, both: PathGrid, jumps: np.ndarray, at: np.ndarray,
              rows: np.ndarray | None = None, coefficients_only: bool = False) -> PathGrid:
    """The rows ``at`` (grid indices, increasing) of :func:`path_grid_pair`'s left grid, from
    :func:`path_grid_sides`' results (the same values, without building the whole left grid).
    ``rows``: the rows of ``both`` holding them, where the caller has them (``grid_setup``);
    ``coefficients_only``: the poses and tips left None (the constraint rows read none of them)."""
    at = np.asarray(at, dtype=np.int64)
    if rows is None:
        rows = at.copy()
        if len(jumps) and len(at):
            pos = jumps.searchsorted(at)
            hit = (pos < len(jumps)) & (jumps.take(np.minimum(pos, len(jumps) - 1)) == at)
            rows[hit] = grid.n + pos[hit]
    return PathGrid(*(grid.s.take(at) if name == "s" else None if getattr(both, name) is None
                      or (coefficients_only and name not in COEFFICIENT_FIELDS)
                      else getattr(both, name).take(rows, axis=0) for name in GRID_FIELDS))


def velocity_bound_x(grid: PathGrid, velocity_limit: float | None, cap: float) -> np.ndarray:
    """Upper bound on x = sd^2 from the drive velocity limit (and a global cap), per grid point."""
    return velocity_bound_rows(grid.k, velocity_limit, cap)


def velocity_bound_rows(k: np.ndarray, velocity_limit: float | None, cap: float) -> np.ndarray:
    """:func:`velocity_bound_x` from the drive rates ``k`` (n, 4) alone (row by row)."""
    if velocity_limit is None:
        return np.full(len(k), cap)
    with np.errstate(divide="ignore"):
        x = (velocity_limit / row_max(np.abs(k))) ** 2
    return np.minimum(x, cap)
