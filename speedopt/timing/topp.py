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

Why one file of this length: the constraint rows, their conservative bounds and the rounds that
move the tangent points are one algorithm; the passes themselves are in ``kernel.py``.  With the
compiled kernel the rows are built in C from the same coefficients (:class:`RowSource`), bit-identical
to :func:`constraint_rows`, which builds them for toppra and for the messages on infeasibility.
"""

from __future__ import annotations

import ctypes
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from functools import lru_cache

import numpy as np

from ..arrays import clip, row_any, union
from ..blas import blas_identity
from ..errors import InfeasibleError, TimingError
from ..machine import Limits, Machine, machine_memo
from ..numeric import checked_once, data_address
from ..paths.base import ToolPath
from . import kernel
from .check import CHECK_SAMPLES, LIMIT_TOLERANCE, check_trajectory, tightened
from .grid import (
    GRID_RESOLUTION,
    SPEED_CAP,
    PathGrid,
    grid_sides,
    left_rows,
    make_grid,
    rest_midpoints,
    velocity_bound_rows,
)
from .kernel import DONE, load_kernel, topp_passes
from .laws import GridLaw
from .result import TimingResult, rechecked
from .statics import assert_quasi_static_feasible
from .trajectory import Trajectory

logging.getLogger("toppra").setLevel(logging.ERROR)

NORMAL_DIRECTIONS = 8  # polygon approximating |N| from above
X_FLOOR = 1e-6  # (m/s)^2: tangent points never sit below this
X_STOP = 1e-12  # (m/s)^2: bound on x at a forced stop handed to toppra (set to 0 after the solve)
TINY_RATE = 1e-9  # |dq/ds| below this: the drive is at a reversal, friction sign unknown
CHECK_PER_INTERVAL = 10  # re-check samples per grid interval at least, for a whole-path timing
ACCEPT_TOLERANCE = 0.8 * LIMIT_TOLERANCE  # a whole-path timing is accepted within this (inside the shared one)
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


@lru_cache(maxsize=32)
def _polygon(machine: Machine, m_dirs: int) -> tuple[float, list[np.ndarray]]:
    """mu sec(pi/M) and, per drive, the M directions d_m (M, 3) in the plane normal to its rail:
    what :func:`_normal_rows` multiplies the normal reaction coefficients by (worked out once)."""
    angles = 2 * math.pi * np.arange(m_dirs) / m_dirs
    sec = 1.0 / math.cos(math.pi / m_dirs) if m_dirs > 2 else 1.0
    dirs = [np.cos(angles)[:, None] * basis[0] + np.sin(angles)[:, None] * basis[1] for basis in _rail_basis(machine)]
    return machine.friction.normal_coefficient * sec, dirs


def constraint_rows(grid: PathGrid, machine: Machine, limits: Limits, x0: np.ndarray | None,
                    xbound_x: np.ndarray, reversals: np.ndarray | None = None,
                    power_rows: bool | None = None) -> RowSet:
    """All rows for force, power and acceleration limits; ``x0`` None means rigid-body + Coulomb only.

    Built as whole (n, rows) blocks per drive and side, stacked once.  ``reversals`` (n, 4), bool:
    where a drive may reverse (default :func:`reversal_flags` of the grid's own neighbours).
    ``power_rows``: whether the power rows are there at all (default: where the power limit can
    bind, :func:`power_can_bind`; give it to get the same rows for parts of one grid).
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
    polygon = _polygon(machine, m_dirs)
    if reversals is None:
        reversals = reversal_flags(grid.k).astype(bool)
    power = x0 is not None and limits.power is not None
    live = power_can_bind(grid, limits, xbound_x)
    if power:
        power = bool(live.any()) if power_rows is None else power_rows
    if power:
        g0, g1 = (g[:, None] for g in _power_tangent(grid, machine, limits.power, x0))
    for i in range(4):
        k = grid.k[:, i]
        ak = np.abs(k)[:, None]
        a, b, c = grid.a[:, i:i + 1], grid.b[:, i:i + 1], grid.c[:, i:i + 1]
        up_a, up_b, up_c = (r[:, cyc] for r in _opposing_friction(grid, i, polygon, fr, x0))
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
                on = live[:, i:i + 1]
                add(np.where(on, ak * fa, 0.0), np.where(on, ak * fb - g1, 0.0), np.where(on, ak * fc - g0, -1.0),
                    i + 1, "power")
        if limits.acceleration is not None:
            kk, k2 = grid.k[:, i:i + 1], grid.k2[:, i:i + 1]
            add(np.hstack([kk, -kk]), np.hstack([k2, -k2]), np.full((n, 2), -limits.acceleration), i + 1,
                "acceleration")
    if not blocks_a:
        zeros = np.zeros((n, 1))
        return RowSet(zeros, zeros, zeros - 1.0, np.array([0]), ["none"])  # 0 <= 1: no limit at all
    return RowSet(np.hstack(blocks_a), np.hstack(blocks_b), np.hstack(blocks_c), np.array(drives), names)


_PARAMS_MEMO: dict = {}  # (with_x0, power, force, acceleration, power limit) -> (machine, kernel.RowParams)


def _row_params(machine: Machine, limits: Limits, with_x0: bool, power: bool) -> kernel.RowParams:
    """The kernel's row parameters, with tangent points or without, with power rows or without
    (the last ones made for this machine, by identity, and limits equal to these are kept: every
    chain's windows share them; the kernel only reads them; they depend on the limits only through
    ``x or 0.0`` and ``x is None``, which equal limits give alike, -0.0 and 0.0 included)."""
    key = (with_x0, power, limits.force, limits.acceleration, limits.power)
    hit = _PARAMS_MEMO.get(key)
    if hit is not None and hit[0] is machine:
        return hit[1]
    params = _make_row_params(machine, limits, with_x0, power)
    if len(_PARAMS_MEMO) >= 64:  # tightened limits of many repairs: keep the memo small
        _PARAMS_MEMO.clear()
    _PARAMS_MEMO[key] = (machine, params)
    return params


def _make_row_params(machine: Machine, limits: Limits, with_x0: bool, power: bool) -> kernel.RowParams:
    fr = machine.friction
    m_dirs = NORMAL_DIRECTIONS if fr.normal_coefficient > 0 else 1
    n_rows = max(m_dirs, 4 if with_x0 else 2)
    per_side = n_rows * ((limits.force is not None) + power)
    r = 4 * (2 * per_side + 2 * (limits.acceleration is not None))
    polygon_mu, dirs = _polygon_array(machine, m_dirs)
    params = kernel.RowParams(
        force=limits.force or 0.0, acceleration=limits.acceleration or 0.0, coulomb=fr.coulomb,
        viscous=fr.viscous, sat_coulomb=math.tanh(3.0) * fr.coulomb, sign_rate3=3 * fr.sign_velocity_scale,
        has_force=limits.force is not None, has_power=power, has_acceleration=limits.acceleration is not None,
        has_x0=with_x0, m_dirs=m_dirs, n_rows=n_rows, r=max(r, 1), polygon_mu=polygon_mu,
        normal_mu=fr.normal_coefficient, power=limits.power or 0.0, dirs=data_address(dirs))
    params.dirs_array = dirs  # what dirs points into lives as long as the parameters
    return params


class RowSource:
    """What the constraint rows of a set of grid points are built from (:func:`constraint_rows`'s
    arguments but ``x0``), with what does not depend on ``x0`` worked out once: the rows in numpy
    (:meth:`rows`) or in the compiled kernel (:meth:`kernel_args`), bit-identical either way."""

    def __init__(self, grid: PathGrid, machine: Machine, limits: Limits, xbound_x: np.ndarray,
                 reversals: np.ndarray, power_rows: bool | None = None, live: np.ndarray | None = None):
        self.grid, self.machine, self.limits = grid, machine, limits
        self.xbound_x, self.reversals, self.power_rows = xbound_x, np.asarray(reversals, dtype=bool), power_rows
        self._normals = None
        self._live = live  # power_can_bind(grid, limits, xbound_x), where the caller has it
        self._x_creep = None
        self._known_points: dict = {}  # kernel.row_points' converted arrays, shared by every call

    def rows(self, x0: np.ndarray | None) -> RowSet:
        return constraint_rows(self.grid, self.machine, self.limits, x0, self.xbound_x, self.reversals,
                               self.power_rows)

    def _power(self, with_x0: bool) -> bool:
        if not with_x0 or self.limits.power is None:
            return False
        if self._live is None:
            self._live = power_can_bind(self.grid, self.limits, self.xbound_x)
        return bool(self._live.any()) if self.power_rows is None else bool(self.power_rows)

    def _creep(self) -> np.ndarray:
        """x at which the creeping forces alone reach the power limit (:func:`power_speed_bound` ** 2,
        in the kernel where there is one: the same values)."""
        if self._x_creep is None:
            lib, grid, fr = load_kernel(), self.grid, self.machine.friction
            if lib is not None:
                self._x_creep = kernel.creep_bound(lib, grid.c, grid.k, grid.normal_c, fr.coulomb,
                                                   fr.normal_coefficient, self.limits.power)
            else:
                self._x_creep = power_speed_bound(grid, self.machine, self.limits.power) ** 2
        return self._x_creep

    def _kernel_params(self, with_x0: bool) -> kernel.RowParams:
        """The kernel's row parameters, with tangent points or without (:func:`_row_params`)."""
        return _row_params(self.machine, self.limits, with_x0, self._power(with_x0))

    def _normals_in_kernel(self) -> bool:
        """Whether the kernel (loaded) can make this grid's polygon rows itself (:func:`compiled_normals_exact`)."""
        m_dirs = NORMAL_DIRECTIONS if self.machine.friction.normal_coefficient > 0 else 1
        return self.grid.n >= 2 and compiled_normals_exact(self.machine, m_dirs)

    def _kernel_points(self, power: bool, x0, g0, g1, raw_normals: bool = False) -> kernel.RowPoints:
        """The kernel's points; ``raw_normals``: the normal coefficients instead of the polygon rows
        (for :func:`kernel.topp_estimate_passes`, where :meth:`_normals_in_kernel`)."""
        grid = self.grid
        if raw_normals:
            return kernel.raw_points(grid.n, grid.a, grid.b, grid.c, grid.k, grid.k2, self.reversals,
                                     self._live if power else None, self.xbound_x, grid.normal_a, grid.normal_b,
                                     grid.normal_c)
        if self._normals is None:  # (n, 4, m_dirs) each, computed as constraint_rows does
            m_dirs = NORMAL_DIRECTIONS if self.machine.friction.normal_coefficient > 0 else 1
            lib = load_kernel()
            if lib is not None and grid.n >= 2 and compiled_normals_exact(self.machine, m_dirs):
                mu, dirs = _polygon_array(self.machine, m_dirs)
                self._normals = [kernel.normal_rows(lib, coef, dirs, mu)
                                 for coef in (grid.normal_a, grid.normal_b, grid.normal_c)]
            else:
                polygon = _polygon(self.machine, m_dirs)
                self._normals = [np.empty((grid.n, 4, m_dirs)) for _ in range(3)]
                for i in range(4):
                    _normal_rows(grid, i, polygon, tuple(x[:, i] for x in self._normals))
        na, nb, nc = self._normals
        return kernel.row_points(grid.n, {
            "a": grid.a, "b": grid.b, "c": grid.c, "k": grid.k, "k2": grid.k2, "na": na, "nb": nb, "nc": nc,
            "reversal": self.reversals, "live": self._live if power else None, "x0": x0, "xmax": self.xbound_x,
            "g0": g0, "g1": g1}, self._known_points)

    def kernel_args(self, x0: np.ndarray | None) -> tuple[kernel.RowParams, kernel.RowPoints]:
        """The kernel's row parameters and points for tangent points ``x0``."""
        params = self._kernel_params(x0 is not None)
        power = bool(params.has_power)
        g0 = g1 = None
        if power:
            g0, g1 = _power_tangent(self.grid, self.machine, self.limits.power, x0, self._creep())
        return params, self._kernel_points(power, x0, g0, g1)

    def kernel_estimate_args(self, params: bool = True) -> tuple[kernel.RowParams | None, kernel.RowParams | None,
                                                                 kernel.RowPoints, np.ndarray | None]:
        """For :func:`kernel.topp_estimate_passes` (with the kernel loaded): the row parameters
        without and with tangent points (None, None unless ``params``), the points (the kernel
        fills in the tangent points and power tangents, and the polygon rows where
        :meth:`_normals_in_kernel`) and the creep bound of the power tangents (None: the kernel
        works it out, the same values as :meth:`_creep`)."""
        p0, p1 = (self._kernel_params(False), self._kernel_params(True)) if params else (None, None)
        power = self._power(True)
        in_kernel = self._normals_in_kernel()
        points = self._kernel_points(power, None, None, None, raw_normals=in_kernel)
        return p0, p1, points, None if in_kernel or not power else self._creep()


def power_can_bind(grid: PathGrid, limits: Limits, xbound_x: np.ndarray) -> np.ndarray:
    """(n, 4) bool: where drive i's power row can bind.  With the force rows holding |f| <= F and
    sd <= sqrt(xbound), |f qd| <= F |k| sqrt(xbound): where that is within P the power row is
    implied and is left out (a huge P would put coefficients ~ P / x0^1.5 into the LP and break its
    conditioning: a limit of 1e9 W made paths falsely infeasible that 1e6 W and no limit time fine),
    so that a limit too large to bind gives exactly the timing without it."""
    if limits.power is None:
        return np.zeros((grid.n, 4), dtype=bool)
    if limits.force is None:
        return np.ones((grid.n, 4), dtype=bool)
    return limits.force * np.abs(grid.k) * np.sqrt(np.maximum(xbound_x, 0.0))[:, None] > limits.power


def power_speed_bound(grid: PathGrid, machine: Machine, power: float) -> np.ndarray:
    """Path speed (m/s) at which the creeping force of some drive reaches ``power``, per point."""
    fr = machine.friction
    creep = np.abs(grid.c) + fr.coulomb + fr.normal_coefficient * np.linalg.norm(grid.normal_c, axis=2)
    with np.errstate(divide="ignore"):
        return power / (np.abs(grid.k) * creep).max(axis=1)


def _opposing_friction(grid: PathGrid, i: int, polygon: tuple[float, list[np.ndarray]], fr, x0):
    """Upper bounds on drive i's friction as rows (n, m_dirs) of (a, b, c): Coulomb, mu |N| by a
    polygon (:func:`_polygon`), viscous by the tangent of sqrt at x0 (omitted when x0 is None)."""
    ra, rb, rc = _normal_rows(grid, i, polygon)
    rc = rc + fr.coulomb
    if x0 is not None:
        r0 = np.sqrt(np.maximum(x0, X_FLOOR))[:, None]
        ak = np.abs(grid.k[:, i])[:, None]
        rb = rb + fr.viscous * ak * 0.5 / r0
        rc = rc + fr.viscous * ak * 0.5 * r0
    return ra, rb, rc


def _normal_rows(grid: PathGrid, i: int, polygon: tuple[float, list[np.ndarray]],
                 out: tuple[np.ndarray, ...] | None = None) -> tuple[np.ndarray, ...]:
    """mu sec(pi/M) d_m . (normal_a, normal_b, normal_c) of drive i, each (n, m_dirs): the polygon's rows
    of mu |N| before Coulomb and viscous friction are added (``polygon``: :func:`_polygon`).
    ``out``: three (n, m_dirs) arrays (e.g. views of one drive in (n, 4, m_dirs)) to write them to."""
    mu, dirs = polygon
    d = dirs[i]
    coefs = (grid.normal_a, grid.normal_b, grid.normal_c)
    if out is None:
        return tuple(mu * (coef[:, i] @ d.T) for coef in coefs)
    for coef, o in zip(coefs, out, strict=True):
        np.multiply(mu, coef[:, i] @ d.T, out=o)
    return out


@machine_memo
@lru_cache(maxsize=32)
def _polygon_array(machine: Machine, m_dirs: int) -> tuple[float, np.ndarray]:
    """:func:`_polygon` with the directions of the four drives stacked, (4, M, 3)."""
    mu, dirs = _polygon(machine, m_dirs)
    return mu, np.ascontiguousarray(np.stack(dirs))


@machine_memo
@lru_cache(maxsize=32)
def compiled_normals_exact(machine: Machine, m_dirs: int) -> bool:
    """Whether the kernel's polygon rows (:func:`kernel.normal_rows`) are :func:`_normal_rows`'
    bit for bit on this machine's BLAS, checked on random coefficients of several grid sizes
    (numpy's matrix product of at least two points: fused multiply-adds in the order of the
    terms); where not, :class:`RowSource` uses numpy's.  Checked once per machine and BLAS build
    (:func:`speedopt.numeric.checked_once`; about 10 ms)."""
    lib = load_kernel()
    if lib is None:
        return False
    key = f"{machine!r}\n{m_dirs}\n{blas_identity()}\n".encode() + kernel.kernel_code()
    return checked_once("topp_normal_rows", lambda: _normals_agree(lib, machine, m_dirs), key)


def _normals_agree(lib, machine: Machine, m_dirs: int) -> bool:
    rng = np.random.default_rng(0)
    mu, dirs = _polygon_array(machine, m_dirs)
    polygon = _polygon(machine, m_dirs)
    for n in (2, 3, 5, 8, 17, 64, 301, 2000):
        coefs = [rng.normal(size=(n, 4, 3)) * 10.0 ** rng.uniform(-4, 4, size=(n, 4, 3)) for _ in range(3)]
        grid = PathGrid(*([None] * 7), *coefs, None, None)
        for i in range(4):
            ours = [kernel.normal_rows(lib, coef, dirs, mu)[:, i] for coef in coefs]
            if any(not np.array_equal(a, b) for a, b in zip(ours, _normal_rows(grid, i, polygon), strict=True)):
                return False
    return True


def _power_tangent(grid: PathGrid, machine: Machine, power: float, x0: np.ndarray,
                   x_creep: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(g0, g1), each (n,): P / sqrt(x) >= g0 + g1 x, the tangent at x0.

    The tangent bounds it from below everywhere but is poor far below x0; it is never placed above
    the speed at which creeping forces alone reach the power limit, so that standing still always
    stays admissible (``x_creep``: that speed squared, :func:`power_speed_bound` ** 2, where the
    caller has it)."""
    if x_creep is None:
        x_creep = power_speed_bound(grid, machine, power) ** 2
    r0 = np.sqrt(clip(x0, X_FLOOR, x_creep))
    return 1.5 * power / r0, -0.5 * power / r0**3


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
    return _reversals(k).astype(float)


def _reversals(k: np.ndarray) -> np.ndarray:
    """:func:`reversal_flags` as bools, of the grid points along the second last axis of ``k``
    (..., n, 4): several grids' rates stacked are flagged each on its own."""
    sigma = np.sign(k)
    flips = sigma[..., 1:, :] * sigma[..., :-1, :] <= 0
    out = np.abs(k) < TINY_RATE
    out[..., 1:, :] |= flips
    out[..., :-1, :] |= flips
    return out


ROW_BLOCK = 8  # rows per toppra constraint (see _row_constraints)


def _row_constraints(rows: RowSet, left: RowSet, xbound: np.ndarray, s: np.ndarray) -> list:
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
    row_block = _toppra_types()[1]
    return [row_block(a[:, k:k + ROW_BLOCK], b[:, k:k + ROW_BLOCK], c[:, k:k + ROW_BLOCK], xb if k == 0 else None)
            for k in range(0, m, ROW_BLOCK)]


@lru_cache(maxsize=1)
def _toppra_types():
    """toppra's algorithm module and our two adapter classes, imported and defined on first use:
    ``import toppra`` pulls in matplotlib and scipy, which only this fallback needs."""
    import toppra.algorithm
    import toppra.constraint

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

    return toppra.algorithm, _RowBlock, _PathAdapter


def passes(s: np.ndarray, rows: RowSet, redo: np.ndarray, left_sub: RowSet, xbound: np.ndarray, sd_start: float,
           sd_end: float) -> tuple[np.ndarray | None, np.ndarray | None]:
    """TOPP-RA's backward and forward passes on the rows: sd on the grid ``s`` (None where no
    profile exists) and the controllable sets K (n, 2).  ``left_sub``: the rows just before the
    grid points ``redo`` (elsewhere the left rows are ``rows``).  Two implementations with the same
    result bit for bit: the compiled kernel (:mod:`speedopt.timing.kernel`), and toppra where no C
    compiler is found."""
    lib = load_kernel()
    if lib is not None:
        status, x, K = topp_passes(lib, s, rows.a, rows.b, rows.c, redo, left_sub.a, left_sub.b, left_sub.c,
                                   xbound, sd_start**2, sd_end**2)
        with np.errstate(invalid="ignore"):  # sqrt of a rounding below 0 at a forced stop, as toppra's
            return (np.sqrt(x) if status == DONE else None), K
    left = RowSet(rows.a.copy(), rows.b.copy(), rows.c.copy(), rows.drive, rows.limit)
    if len(redo):
        left.a[redo], left.b[redo], left.c[redo] = left_sub.a, left_sub.b, left_sub.c
    algorithm, _, path_adapter = _toppra_types()
    algo = algorithm.TOPPRA(_row_constraints(rows, left, xbound, s), path_adapter(float(s[-1])), gridpoints=s,
                            solver_wrapper="seidel")
    with np.errstate(invalid="ignore"):  # toppra's sqrt of a rounding below 0 at a forced stop
        _, sd, _, K = algo.compute_parameterization(sd_start, sd_end, return_data=True)
    return (None if sd is None else np.asarray(sd)), K


def source_passes(s: np.ndarray, right: RowSource, left: RowSource, redo: np.ndarray, x0: np.ndarray | None,
                  xbound: np.ndarray, sd_start: float, sd_end: float) -> tuple[np.ndarray | None, np.ndarray | None]:
    """:func:`passes` on the rows of ``right`` (the grid) and ``left`` (the left side at ``redo``)
    for tangent points ``x0``: the compiled kernel builds the rows itself; toppra gets them from
    :func:`constraint_rows`."""
    lib = load_kernel()
    if lib is None:
        rows = right.rows(x0)
        sub = left.rows(None if x0 is None else x0[redo]) if len(redo) else rows
        return passes(s, rows, redo, sub, xbound, sd_start, sd_end)
    params, points = right.kernel_args(x0)
    left_points = left.kernel_args(None if x0 is None else x0[redo])[1] if len(redo) else kernel.RowPoints(0)
    status, x, K = kernel.topp_rows_passes(lib, params, points, left_points, s, redo, xbound, sd_start**2, sd_end**2)
    with np.errstate(invalid="ignore"):  # sqrt of a rounding below 0 at a forced stop, as toppra's
        return (np.sqrt(x) if status == DONE else None), K


def estimated_passes(s: np.ndarray, right: RowSource, left: RowSource, redo: np.ndarray, xbound: np.ndarray,
                     sd_start: float, sd_end: float) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray]:
    """:func:`source_passes` at the tangent points of :func:`_source_estimate`: sd (or None), K and
    those tangent points.  The compiled kernel makes the estimate, the power tangents and the
    passes in one call, bit-identical to the steps one by one."""
    lib = load_kernel()
    if lib is None:
        x0 = _source_estimate(right, xbound, sd_start, sd_end)
        return (*source_passes(s, right, left, redo, x0, xbound, sd_start, sd_end), x0)
    p0, p1, points, creep = right.kernel_estimate_args()
    left_points, left_creep = left.kernel_estimate_args(params=False)[2:] if len(redo) else (kernel.RowPoints(0), None)
    status, x, K, x0 = kernel.topp_estimate_passes(lib, (p0, p1), points, left_points, s, redo, xbound, sd_start**2,
                                                   sd_end**2, (creep, left_creep))
    with np.errstate(invalid="ignore"):  # sqrt of a rounding below 0 at a forced stop, as toppra's
        return (np.sqrt(x) if status == DONE else None), K, x0


def _solve(grid: PathGrid, right: RowSource, left: RowSource, redo: np.ndarray, x0: np.ndarray | None,
           xbound: np.ndarray, sd_start: float, sd_end: float, path: ToolPath) -> np.ndarray:
    """One TOPP-RA run; returns x = sd^2 on the grid or raises InfeasibleError saying where."""
    sd, K = source_passes(grid.s, right, left, redo, x0, xbound, sd_start, sd_end)
    if sd is not None:
        return sd**2
    raise _diagnose(grid, right.rows(x0), xbound, K, path, sd_start, sd_end)


def _solve_estimated(grid: PathGrid, right: RowSource, left: RowSource, redo: np.ndarray, xbound: np.ndarray,
                     sd_start: float, sd_end: float, path: ToolPath) -> np.ndarray:
    """:func:`_solve` at the tangent points of :func:`_source_estimate` (:func:`estimated_passes`)."""
    sd, K, x0 = estimated_passes(grid.s, right, left, redo, xbound, sd_start, sd_end)
    if sd is not None:
        return sd**2
    raise _diagnose(grid, right.rows(x0), xbound, K, path, sd_start, sd_end)


def _diagnose(grid, rows, xbound, K, path, sd_start, sd_end) -> InfeasibleError:
    """Name the drive, the limit and the path position where no timing is feasible."""
    bad = (~np.isfinite(K).all(axis=1) | (K[:, 1] < K[:, 0] - 1e-9)).nonzero()[0] if K is not None else []
    i = int(bad[-1]) if len(bad) else 0  # the backward pass fails first near the end
    # A row with c > 0 and a = 0 fails at rest whatever the acceleration: name the first such place.
    stuck = ((rows.c > 0) & (np.abs(rows.a) < 1e-12)).any(axis=1).nonzero()[0]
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
    return _estimate_from(s, *_row_bounds(rows), xbound, sd_start, sd_end)


def _row_bounds(rows: RowSet) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per point, the smallest -c/b over b > 0 (the speed cap at zero path acceleration), -c/a over
    a > 0 and c/a over a < 0 (the path accelerations the rows allow at rest); inf where none."""
    a, b, c = rows.a, rows.b, rows.c
    with np.errstate(divide="ignore", invalid="ignore"):
        return (np.where(b > 0, -c / b, np.inf).min(axis=1), np.where(a > 0, -c / a, np.inf).min(axis=1),
                np.where(a < 0, c / a, np.inf).min(axis=1))


def _source_estimate(right: RowSource, xbound: np.ndarray, sd_start: float, sd_end: float) -> np.ndarray:
    """:func:`_estimate` on the rows of ``right`` without tangent points (built in the kernel when
    there is one)."""
    lib = load_kernel()
    if lib is None:
        bounds = _row_bounds(right.rows(None))
    else:
        bounds = kernel.row_bounds(lib, *right.kernel_args(None))
    return _estimate_from(right.grid.s, *bounds, xbound, sd_start, sd_end)


def _estimate_from(s: np.ndarray, cap: np.ndarray, u_up: np.ndarray, u_dn: np.ndarray, xbound: np.ndarray,
                   sd_start: float, sd_end: float) -> np.ndarray:
    """:func:`_estimate` from the rows' bounds per point (:func:`_row_bounds`)."""
    cap = np.minimum(np.maximum(cap, 0.0), xbound)
    u_up, u_dn = clip(u_up, 0.0, 1e4), clip(u_dn, 0.0, 1e4)
    ds = np.diff(s)
    gain = np.concatenate([[0.0], (2 * ds * u_up[:-1]).cumsum()])
    start = cap.copy()
    start[0] = min(cap[0], sd_start**2)
    fwd = gain + np.minimum.accumulate(start - gain)
    loss = np.concatenate([(2 * ds * u_dn[1:])[::-1].cumsum()[::-1], [0.0]])
    end = cap.copy()
    end[-1] = min(cap[-1], sd_end**2)
    bwd = loss + np.minimum.accumulate((end - loss)[::-1])[::-1]
    return np.minimum(fwd, bwd)


def _stop_indices(s: np.ndarray, stops: np.ndarray | None) -> np.ndarray:
    """Grid indices of the forced stops: each is a breakpoint, hence a grid point, or within the
    grid resolution of one (the grid merges points closer than that, and may keep the other)."""
    if stops is None or not len(stops):
        return np.array([], dtype=int)
    stops = np.asarray(stops, dtype=float)
    hi = clip(s.searchsorted(stops), 0, len(s) - 1)
    lo = clip(hi - 1, 0, len(s) - 1)
    at = np.where(np.abs(s[lo] - stops) <= np.abs(s[hi] - stops), lo, hi)
    off = np.abs(s[at] - stops)
    if np.any(off > 2 * GRID_RESOLUTION):
        i = int(np.argmax(off))
        raise TimingError(f"topp: a forced stop at s = {stops[i]:.6g} m is {off[i]:.2g} m from every grid point",
                          None, None, None)
    return at


def _check_moves(s: np.ndarray, x: np.ndarray, path: ToolPath) -> None:
    """Raise TimingError where a grid interval has zero speed at both ends (it would take forever)."""
    still = x <= 0.0
    still = still[:-1] & still[1:]
    if not still.any():  # no two still ends in a row (the usual case)
        return
    still = (still & (np.diff(s) > 0)).nonzero()[0]
    if len(still):
        raise _still_error(s, int(still[0]), path)


def _still_error(s: np.ndarray, i: int, path: ToolPath) -> TimingError:
    """:func:`_check_moves`' error for the grid interval starting at point i."""
    place = str(path.source(float(s[i])))
    return TimingError(f"topp: the speed profile is zero on both ends of a grid interval at {place} "
                       "(a numerical failure, not a limit)", None, None, place)


def _no_speed_error(s: np.ndarray, i: int, path: ToolPath) -> TimingError:
    """The error where the passes' x is not a number from grid point i on."""
    place = str(path.source(float(s[i])))
    return TimingError(f"topp: the TOPP-RA passes returned no speed (NaN) from {place} on (a numerical "
                       "failure, not a limit)", None, None, place)


def _estimated_profile(lib, grid: PathGrid, right: RowSource, left: RowSource, redo: np.ndarray,
                       xbound: np.ndarray, sd_start: float, sd_end: float, rest: np.ndarray,
                       path: ToolPath) -> np.ndarray | None:
    """topp_profile's x at the estimate's tangent points (:func:`_solve_estimated`, then 0 at the
    points ``rest``, the checks for NaN and for still intervals) in one kernel call
    (:func:`kernel.topp_estimate_profile`: the same values); None where the passes fail (the
    caller's way then names the limit, drive and place)."""
    p0, p1, points, creep = right.kernel_estimate_args()
    left_points, left_creep = left.kernel_estimate_args(params=False)[2:] if len(redo) else (kernel.RowPoints(0), None)
    status, x, bad, still = kernel.topp_estimate_profile(lib, (p0, p1), points, left_points, grid.s, redo, xbound,
                                                         sd_start**2, sd_end**2, (creep, left_creep), rest)
    if status != DONE:
        return None
    if bad >= 0:
        raise _no_speed_error(grid.s, bad, path)
    if still >= 0:
        raise _still_error(grid.s, still, path)
    return x


def topp_profile(path: ToolPath, machine: Machine, limits: Limits, grid_points: int = 2000,
                 sd_start: float = 0.0, sd_end: float = 0.0, max_rounds: int = 8,
                 rel_tol: float = 1e-4, stops: np.ndarray | None = None,
                 estimate_start: bool = False, xcap: np.ndarray | None = None,
                 s: np.ndarray | None = None,
                 on_grid: Callable[[PathGrid], None] | None = None) -> tuple[PathGrid, np.ndarray, dict]:
    """Grid and optimal x = sd^2 on it, with the round count; see the module docstring.

    ``estimate_start``: place the first tangent points at :func:`_estimate`'s profile instead of
    solving without power and viscous terms first (one toppra run fewer).

    ``stops``: path positions (m, breakpoints of ``path``, hence grid points) where the speed
    must be zero, so that one solve times several rest-to-rest stretches.  ``xcap``: a further
    upper bound on x = sd^2 at each point of ``make_grid(path, grid_points)`` (a path-speed cap).
    ``s``: that grid, when the caller has made it already (it is not made twice).  ``on_grid``:
    called with the evaluated grid before any solve (the windows check reachability on it: the
    path is evaluated once for both).
    """
    s = make_grid(path, grid_points) if s is None else s
    lib = load_kernel()  # (once: every step below is given it)
    rests = _compiled_rests(lib, s, stops, sd_start, sd_end)
    if rests is not None:  # no midpoints to add (the usual case): the stops and rest points in one call
        at, rest = rests
        return _solve_grid(lib, path, machine, limits, s, at, rest, xcap, on_grid, sd_start, sd_end, max_rounds,
                           rel_tol, estimate_start)
    at = _stop_indices(s, stops)
    ends = [i for i, sd in ((0, sd_start), (len(s) - 1, sd_end)) if sd == 0.0]
    s2 = rest_midpoints(s, np.concatenate([at, ends]).astype(int))
    if len(s2) > len(s):  # two rest points next to each other: the speed must rise between them
        if xcap is not None:  # a midpoint's cap: the lower of its neighbours'
            new = np.setdiff1d(s2, s)
            j = s.searchsorted(new)
            cap2 = np.empty(len(s2))
            cap2[s2.searchsorted(s)] = xcap
            cap2[s2.searchsorted(new)] = np.minimum(xcap[j - 1], xcap[j])
            xcap = cap2
        s = s2
        at = _stop_indices(s, stops)
        ends = [i for i, sd in ((0, sd_start), (len(s) - 1, sd_end)) if sd == 0.0]
    rest = np.concatenate((at, np.array(ends, dtype=int)))  # x is set to 0 there (each index once or more)
    return _solve_grid(lib, path, machine, limits, s, at, rest, xcap, on_grid, sd_start, sd_end, max_rounds,
                       rel_tol, estimate_start)


def _compiled_rests(lib, s: np.ndarray, stops: np.ndarray | None, sd_start: float, sd_end: float
                    ) -> tuple[np.ndarray, np.ndarray] | None:
    """topp_profile's stop indices and rest points where no midpoints are to be added, in one
    kernel call (``grid_rests``: the same values); None where numpy's way must be taken (no
    kernel, midpoints to add, a stop off the grid: numpy raises).  ``lib``: load_kernel()'s."""
    if lib is None or s.__class__ is not np.ndarray or s.dtype != np.float64 or not s.flags.c_contiguous \
            or s.ndim != 1:
        return None
    if stops is None:
        stops = _NO_STOPS
    elif stops.__class__ is not np.ndarray or stops.dtype != np.float64 or not stops.flags.c_contiguous:
        stops = np.ascontiguousarray(stops, dtype=np.float64).reshape(-1)
    m = len(stops)
    ints = np.empty(2 * m + 2, dtype=np.int64)  # at (m), then the rest points (m + 2)
    address = data_address(ints)
    count = lib.grid_rests(len(s), data_address(s), m, data_address(stops) if m else None, 2 * GRID_RESOLUTION,
                           sd_start == 0.0, sd_end == 0.0, address, address + 8 * m)
    if count < 0:
        return None
    return ints[:m], ints[m:m + count]


_NO_STOPS = np.zeros(0)


def _solve_grid(lib, path: ToolPath, machine: Machine, limits: Limits, s: np.ndarray, at: np.ndarray,
                rest: np.ndarray, xcap: np.ndarray | None, on_grid, sd_start: float, sd_end: float, max_rounds: int,
                rel_tol: float, estimate_start: bool) -> tuple[PathGrid, np.ndarray, dict]:
    """topp_profile on its final grid ``s``, with the stops' indices ``at`` and the rest points
    (``lib``: load_kernel()'s)."""
    grid, both, jumps = grid_sides(lib, path, machine, s)
    if on_grid is not None:
        on_grid(grid)
    if lib is not None and FUSED_WINDOW and estimate_start and max_rounds == 1 \
            and (limits.power is not None or not machine.friction.is_zero):
        x = _window_profile(lib, grid, both, jumps, machine, limits, xcap, at, rest, sd_start, sd_end, path)
        if x is not None:  # (else the steps below, which name what failed)
            return grid, x, {"grid_points": grid.n, "rounds": 1}
    # The left grid (path_grid_pair's) is the right one but at the joins ``jumps``; what is row by
    # row is worked out on those rows only: the same values as on the whole left grid.
    setup = _compiled_setup(lib, grid, both, jumps, limits, xcap, at)
    if setup is not None:  # what follows, in one kernel call
        xbound, rev_right, rev_left, redo, rows, live_right, live_left = setup
        left_sub = left_rows(grid, both, jumps, redo, rows, coefficients_only=True)  # (the rows read no pose)
        power_rows = bool(live_right.any() or live_left.any())
        right = RowSource(grid, machine, limits, xbound, rev_right, power_rows, live_right)
        left_source = RowSource(left_sub, machine, limits, xbound[redo], rev_left, power_rows, live_left)
    else:
        xbound, right, left_source, redo = _setup(grid, both, jumps, machine, limits, xcap, at)
    return _rounds(lib, path, machine, limits, grid, right, left_source, redo, xbound, rest, sd_start, sd_end,
                   max_rounds, rel_tol, estimate_start)


FUSED_WINDOW = True  # _solve_grid's one kernel call for a window (False: the steps one by one; the tests)
_F64 = np.dtype(np.float64)
_I64 = np.dtype(np.int64)


def _flat(x: np.ndarray | None, dtype: np.dtype) -> int | None:
    """The address of ``x`` if it is a C-contiguous array of ``dtype``, else None."""
    if x.__class__ is not np.ndarray or x.dtype != dtype or not x.flags.c_contiguous:
        return None
    return data_address(x)


def _window_profile(lib, grid: PathGrid, both: PathGrid, jumps: np.ndarray, machine: Machine, limits: Limits,
                    xcap: np.ndarray | None, at: np.ndarray, rest: np.ndarray, sd_start: float, sd_end: float,
                    path: ToolPath) -> np.ndarray | None:
    """What the rest of :func:`_solve_grid` gives for one round from the estimate's tangent points
    (its set-up, row sources and :func:`_estimated_profile`: the same profile bit for bit, and the
    same errors) in one kernel call (``topp_window``); None where that call cannot be made or its
    passes fail (the caller then takes the steps one by one)."""
    n = grid.n
    m_dirs = NORMAL_DIRECTIONS if machine.friction.normal_coefficient > 0 else 1
    if n < 2 or not compiled_normals_exact(machine, m_dirs):  # (the right points' polygon rows in the kernel)
        return None
    call = kernel.WindowCall()
    addresses = [_flat(x, _F64) for x in (grid.s, both.a, both.b, both.c, both.k, both.k2, both.normal_a,
                                           both.normal_b, both.normal_c)]
    nj = len(jumps)
    if None in addresses or both.k.shape != (n + nj, 4) or both.normal_a.shape != (n + nj, 4, 3) \
            or both.normal_b.shape != (n + nj, 4, 3) or both.normal_c.shape != (n + nj, 4, 3) \
            or both.a.shape != (n + nj, 4) or both.b.shape != (n + nj, 4) or both.c.shape != (n + nj, 4) \
            or both.k2.shape != (n + nj, 4):
        return None
    call.s, call.a, call.b, call.c, call.k, call.k2, call.normal_a, call.normal_b, call.normal_c = addresses
    keep = []  # what the call points into, converted here
    for name, ints in (("jumps", jumps), ("at", at), ("rest", rest)):
        if len(ints):
            if _flat(ints, _I64) is None:
                ints = np.ascontiguousarray(ints, dtype=np.int64)
                keep.append(ints)
            setattr(call, name, data_address(ints))
    if xcap is not None:
        xcap = np.ascontiguousarray(xcap, dtype=np.float64)
        if xcap.shape != (n,):
            return None
        call.xcap = data_address(xcap)
    velocity, power, force = limits.velocity, limits.power, limits.force
    call.n, call.nj, call.nat, call.nrest = n, nj, len(at), len(rest)
    call.has_velocity, call.velocity, call.cap = velocity is not None, float(velocity or 0.0), SPEED_CAP**2
    call.x_stop, call.has_power, call.has_force = float(X_STOP), power is not None, force is not None
    call.force, call.power = float(force or 0.0), float(power or 0.0)
    p0, p1 = _row_params(machine, limits, False, False), _row_params(machine, limits, True, False)
    p1_power = _row_params(machine, limits, True, True) if power is not None else p1
    call.P0, call.P1, call.P1_power = (ctypes.addressof(p) for p in (p0, p1, p1_power))
    call.x_start, call.x_end = sd_start**2, sd_end**2
    xbound, x, info = np.empty(n), np.empty(n), np.empty(2, dtype=np.int64)
    flags, ints = np.empty(16 * n + 1, dtype=np.uint8), np.empty(2 * n + 1, dtype=np.int64)
    outputs = (xbound, flags, ints, x, info)
    call.xbound, call.flags, call.ints, call.x_out, call.info = (data_address(v) for v in outputs)
    if kernel.topp_window(lib, call) != DONE:
        return None
    if info[0] >= 0:
        raise _no_speed_error(grid.s, int(info[0]), path)
    if info[1] >= 0:
        raise _still_error(grid.s, int(info[1]), path)
    return x


def _compiled_setup(lib, grid: PathGrid, both: PathGrid, jumps: np.ndarray, limits: Limits, xcap: np.ndarray | None,
                    at: np.ndarray) -> tuple | None:
    """:func:`_setup`'s bounds, reversal and power flags, redo and the left rows' rows of ``both``
    in one kernel call (``grid_setup``: the same values); None where numpy's way must be taken
    (``lib``: load_kernel()'s)."""
    if lib is None:
        return None
    n, k_both = grid.n, both.k
    if k_both.__class__ is not np.ndarray or k_both.dtype != np.float64 or not k_both.flags.c_contiguous \
            or k_both.shape != (n + len(jumps), 4):
        return None
    jumps = jumps if jumps.dtype == np.int64 and jumps.flags.c_contiguous else np.ascontiguousarray(jumps, np.int64)
    at = at if at.dtype == np.int64 and at.flags.c_contiguous else np.ascontiguousarray(at, np.int64)
    if xcap is not None:
        xcap = np.ascontiguousarray(xcap, dtype=np.float64)
        if xcap.shape != (n,):
            return None
    xbound = np.empty(n)
    ints = np.empty(2 * n + 1, dtype=np.int64)  # redo, rows
    flags = np.empty(16 * n + 1, dtype=np.uint8)  # rev, rev_left, live, live_left (n x 4 each)
    a_ints, a_flags = data_address(ints), data_address(flags)
    velocity, power, force = limits.velocity, limits.power, limits.force
    nredo = lib.grid_setup(n, len(jumps), data_address(k_both), data_address(jumps) if len(jumps) else None,
                           velocity is not None, float(velocity or 0.0), SPEED_CAP**2,
                           None if xcap is None else data_address(xcap), len(at), data_address(at) if len(at) else None,
                           float(X_STOP), power is not None, force is not None, float(force or 0.0),
                           float(power or 0.0),
                           data_address(xbound), a_flags, a_flags + 4 * n, a_ints, a_ints + 8 * n,
                           a_flags + 8 * n, a_flags + 12 * n)
    if nredo < 0:
        return None
    flags = flags.view(bool)
    return (xbound, flags[:4 * n].reshape(n, 4), flags[4 * n:4 * (n + nredo)].reshape(nredo, 4), ints[:nredo],
            ints[n:n + nredo], flags[8 * n:12 * n].reshape(n, 4), flags[12 * n:4 * (3 * n + nredo)].reshape(nredo, 4))


def _setup(grid: PathGrid, both: PathGrid, jumps: np.ndarray, machine: Machine, limits: Limits,
           xcap: np.ndarray | None, at: np.ndarray) -> tuple[np.ndarray, RowSource, RowSource, np.ndarray]:
    """topp_profile's bounds on x, its two row sources (the grid's and its left side's at ``redo``)
    and redo, in numpy."""
    n = grid.n
    left_jump_k = both.k[n:]  # the left grid's rates at the joins
    bound = velocity_bound_rows(both.k, limits.velocity, SPEED_CAP**2)  # both sides' at once (row by row)
    xbound = bound[:n]
    if len(jumps):
        xbound[jumps] = np.minimum(xbound[jumps], bound[n:])
    if xcap is not None:
        xbound = np.minimum(xbound, xcap)
    # A forced stop gets a bound a rounding above 0: with exactly 0, toppra's backward pass can
    # return the empty controllable set [2e-16, 0] there and its forward pass NaN from there on.
    xbound[at] = np.minimum(xbound[at], X_STOP)
    # The left rows equal the right ones except at joins and where the reversal flags differ.
    rates = np.empty((2, n, 4))  # the right grid's rates and the left one's, flagged in one go
    rates[0] = grid.k
    rates[1] = grid.k
    rates[1][jumps] = left_jump_k
    rev_right, rev_left = _reversals(rates)
    redo = union(jumps, row_any(rev_right != rev_left).nonzero()[0])
    left_sub = left_rows(grid, both, jumps, redo)

    live_right, live_left = power_can_bind(grid, limits, xbound), power_can_bind(left_sub, limits, xbound[redo])
    power_rows = bool(live_right.any() or live_left.any())  # the left grid's other rows are the right ones

    right = RowSource(grid, machine, limits, xbound, rev_right, power_rows, live_right)
    left_source = RowSource(left_sub, machine, limits, xbound[redo], rev_left[redo], power_rows,
                            live_left)  # power_can_bind is row by row
    return xbound, right, left_source, redo


def _rounds(lib, path: ToolPath, machine: Machine, limits: Limits, grid: PathGrid, right: RowSource,
            left_source: RowSource, redo: np.ndarray, xbound: np.ndarray, rest: np.ndarray, sd_start: float,
            sd_end: float, max_rounds: int, rel_tol: float, estimate_start: bool) -> tuple[PathGrid, np.ndarray, dict]:
    """topp_profile's solves, from the grid's row sources on (``lib``: load_kernel()'s)."""

    def solve(x0, estimated: bool = False):
        if estimated and lib is not None:  # the steps below in one kernel call
            x = _estimated_profile(lib, grid, right, left_source, redo, xbound, sd_start, sd_end, rest, path)
            if x is not None:
                return x
        if estimated:  # at the estimate's tangent points (a new array: sd**2)
            x = np.asarray(_solve_estimated(grid, right, left_source, redo, xbound, sd_start, sd_end, path),
                           dtype=float)
        else:
            x = np.array(_solve(grid, right, left_source, redo, x0, xbound, sd_start, sd_end, path), dtype=float)
        # toppra takes sqrt of x, which at a rest point can come out a rounding below 0 (NaN);
        # anywhere else NaN means its passes failed numerically: say so, never time it as a stop.
        x[rest] = 0.0
        if not np.isfinite(x).all():
            raise _no_speed_error(grid.s, int((~np.isfinite(x)).nonzero()[0][0]), path)
        x = np.maximum(x, 0.0)
        _check_moves(grid.s, x, path)
        return x

    needs_rounds = limits.power is not None or not machine.friction.is_zero
    # the first tangent points: the estimate's (its rows without tangent points: no power rows
    # whatever power_rows says), or the solution without power and viscous terms
    estimated = estimate_start and needs_rounds and max_rounds > 0
    x = None if estimated else solve(None)
    durations, rounds = [], 0
    while needs_rounds and rounds < max_rounds:
        rounds += 1
        x = solve(None, estimated=True) if estimated and rounds == 1 else solve(x)
        if rounds == max_rounds:
            break  # the last round: no convergence test to make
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
