"""Replay a G-code file through a firmware's planner and load the machine with the motion it makes.

:func:`replay_items` plans the moves (:mod:`speedopt.firmware.klipper`), samples every
acceleration, cruise and deceleration phase densely (at both ends and at midpoints of sub-steps of
at most ``max_step`` s), maps the tip motion to the machine's poses
(:func:`speedopt.kinematics.pose_from_tip`) and evaluates the exact inverse dynamics
(:func:`speedopt.dynamics.dynamics_for`): drive forces, powers, rates and accelerations.  It
reports the time, the peak of each per drive, the share of the motion time during which any drive
is above each limit (each midpoint stands for its sub-step), and the velocity jumps at corners
(Klipper changes direction instantly at a junction; the jump is |v_out - v_in|, mm/s).

The samples and their tip states are computed by a small compiled loop (``replay_kernel.c``, the
same operations as :func:`_samples` and :func:`_tip_states`, which are the reference and the
fallback).  Once the drive Function is compiled to its pairs code, one kernel call per piece
(``replay_fused``) samples, maps to poses and evaluates the drive states a block at a time, by
address through the same compiled code :func:`~speedopt.kinematics.pose_from_tip` and
``Dynamics.drives`` run (the path kernel's ``pose_from_tip``, the pairs code), and takes the
loads: the same values without arrays of a piece's states (``FUSED`` False: the separate calls).

:func:`moves_from_file` reads a file's moves with the same kernel's ``scan_moves`` where its
lines are of the kinds speedopt writes, and with the reader elsewhere: the table of
``moves_from_items`` of the reader's items, bit for bit.

The firmware plans in mm; the machine is SI: positions are converted at the boundary here, and
``offset`` (m) is added to G-code coordinates to get machine coordinates.
"""

from __future__ import annotations

import ctypes
import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .. import path_kernel
from ..arrays import column_max, row_any
from ..dynamics import Dynamics, dynamics_for
from ..errors import SpeedoptError
from ..gcode.files import iter_lines
from ..gcode.reader import Item, parse_gcode
from ..kinematics import pose_from_tip
from ..machine import Limits, Machine, reference_machine
from ..numeric import NUMPY_SUM, CKernel, array_pointer
from ..timing.check import drive_states_code
from .klipper import KlipperSettings, MoveRows, MoveTable, Plan, moves_from_items, plan

MAX_STEP = 2e-3  # s: longest sub-step of a phase between force samples
MAX_SAMPLES_PER_PHASE = 64
# s: a phase shorter than this is not sampled.  Klipper's arithmetic leaves phases of a few
# 1e-16 s where a move accelerates over its whole length (its cruise speed, (start^2 + reach^2) / 2,
# exceeds its end speed by one rounding); shorter than one tick of the fastest MCU clock (a few
# ns), they are no motion a stepper makes, yet sampled at the move's acceleration they would
# count as a peak load.
MIN_PHASE_S = 1e-9
CHUNK = 20_000  # samples evaluated at once (about 25 MB: bounds memory)
LIMIT_NAMES = ("force", "power", "velocity", "acceleration")


@dataclass
class ReplayReport:
    """What the firmware makes of a file: times (s), peaks per drive (SI), time shares (0..1)."""

    file: str | None
    firmware: str
    settings: dict[str, Any]
    moves: int
    extrude_only_moves: int
    stops: int
    duration_s: float
    motion_time_s: float
    extrude_only_time_s: float
    peak_force_N: list[float]
    peak_power_W: list[float]
    peak_drive_velocity: list[float]
    peak_drive_acceleration: list[float]
    limits: dict[str, float | None]
    time_above: dict[str, float] = field(default_factory=dict)  # share of motion time, any drive
    peak_ratio: dict[str, float] = field(default_factory=dict)  # peak / limit
    max_corner_jump_mm_s: float = 0.0
    mean_corner_jump_mm_s: float = 0.0
    samples: int = 0

    def as_json(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


def _phases(p: Plan, max_step: float = MAX_STEP) -> dict[str, np.ndarray]:
    """Every kinematic phase (accelerating, cruising, decelerating) longer than MIN_PHASE_S: its
    move, duration (s), start speed (mm/s), acceleration (mm/s^2), start distance into the move
    (mm) and its number of midpoint samples."""
    k = p.kinematic.nonzero()[0]
    accel_d = (p.cruise_v[k] ** 2 - p.start_v[k] ** 2) * (0.5 / p.accel[k])
    cruise_d = p.cruise_v[k] * p.cruise_t[k]
    dt = np.stack([p.accel_t[k], p.cruise_t[k], p.decel_t[k]], axis=1).ravel()
    v0 = np.stack([p.start_v[k], p.cruise_v[k], p.cruise_v[k]], axis=1).ravel()
    acc = np.stack([p.accel[k], 0.0 * p.accel[k], -p.accel[k]], axis=1).ravel()
    d0 = np.stack([0.0 * accel_d, accel_d, accel_d + cruise_d], axis=1).ravel()
    mv = k.repeat(3)
    keep = dt > MIN_PHASE_S
    dt = dt[keep]
    n = np.clip(np.ceil(dt / max_step), 1, MAX_SAMPLES_PER_PHASE).astype(int)
    return dict(dt=dt, v0=v0[keep], acc=acc[keep], d0=d0[keep], move=mv[keep], n=n)


def _samples(ph: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The sample points of the phases ``ph`` (see :func:`phase_samples`)."""
    dt, v0, acc, d0, mv, n = (ph[key] for key in ("dt", "v0", "acc", "d0", "move", "n"))
    counts = n + 2  # both ends plus n midpoints
    at = np.arange(len(dt)).repeat(counts)
    j = np.arange(counts.sum()) - (counts.cumsum() - counts).repeat(counts)
    nn = n[at]
    frac = np.where(j == 0, 0.0, np.where(j == nn + 1, 1.0, (j - 0.5) / nn))
    weight = np.where((j == 0) | (j == nn + 1), 0.0, dt[at] / nn)
    tau = frac * dt[at]
    dist = d0[at] + v0[at] * tau + 0.5 * acc[at] * tau**2
    return dict(move=mv[at], dist=dist, speed=v0[at] + acc[at] * tau, accel=acc[at], weight=weight)


def phase_samples(p: Plan, max_step: float = MAX_STEP) -> dict[str, np.ndarray]:
    """Sample points of every kinematic phase: move index, distance into the move (mm), speed (mm/s),
    acceleration (mm/s^2) and the time each stands for (s; 0 at the phase ends)."""
    return _samples(_phases(p, max_step))


def _sample_chunks(p: Plan, max_step: float, chunk: int) -> Iterator[dict[str, np.ndarray]]:
    """:func:`phase_samples` in pieces of whole phases, about ``chunk`` samples each (the samples
    of a long print are never all in memory)."""
    ph = _phases(p, max_step)
    ends = (ph["n"] + 2).cumsum()
    lo = 0
    while lo < len(ends):
        before = ends[lo - 1] if lo else 0
        hi = max(lo + 1, int(ends.searchsorted(before + chunk, side="right")))
        yield _samples({key: v[lo:hi] for key, v in ph.items()})
        lo = hi


def _tip_states(p: Plan, smp: dict[str, np.ndarray], offset: tuple[float, float, float]) -> list[np.ndarray]:
    """Tip position, velocity, acceleration (x, y, z m, theta rad) and their rates, (N, 4) each."""
    t = p.moves
    k = smp["move"]
    # (whole rows gathered by take, then sliced: indexing [k, :3] gathers the same ~10x slower)
    r = p.axes_r.take(k, axis=0)[:, :3]
    theta = t.theta.take(k, axis=0)
    pos = (t.start.take(k, axis=0)[:, :3] + r * smp["dist"][:, None]) * 1e-3 + np.asarray(offset)
    dth = (theta[:, 1] - theta[:, 0]) / p.move_d[k]  # rad per mm
    th = theta[:, 0] + dth * smp["dist"]
    vel = r * smp["speed"][:, None] * 1e-3
    acc = r * smp["accel"][:, None] * 1e-3
    return [np.column_stack([pos, th]), np.column_stack([vel, dth * smp["speed"]]),
            np.column_stack([acc, dth * smp["accel"]])]


def _declare(lib: ctypes.CDLL) -> None:
    dp, lp = array_pointer(np.float64), array_pointer(np.int64)
    lib.replay_samples.restype = None
    lib.replay_samples.argtypes = [ctypes.c_long, *[dp] * 4, lp, lp, ctypes.c_long, dp, ctypes.c_long, *[dp] * 3,
                                   *[ctypes.c_double] * 3, *[dp] * 4]
    lib.replay_loads.restype = None
    lib.replay_loads.argtypes = [ctypes.c_long, *[dp] * 4, lp, dp, dp, dp, lp, dp]
    lib.replay_fused.restype = ctypes.c_int
    lib.replay_fused.argtypes = [ctypes.c_long, *[dp] * 4, lp, lp, ctypes.c_long, dp, ctypes.c_long, *[dp] * 3,
                                 *[ctypes.c_double] * 3, ctypes.c_void_p, dp, ctypes.c_void_p, ctypes.c_long, lp, lp,
                                 dp, ctypes.c_long, dp, dp, dp, lp, dp, dp]
    lib.scan_value_probe.restype = None
    lib.scan_value_probe.argtypes = [ctypes.c_char_p, ctypes.c_long, lp, lp, dp, lp]
    lib.scan_moves.restype = ctypes.c_long
    lib.scan_moves.argtypes = [ctypes.c_char_p, ctypes.c_long, ctypes.c_long, dp, lp, dp, lp, ctypes.c_long, lp]


KERNEL = CKernel(Path(__file__).with_name("replay_kernel.c"), "replay_kernel", "SPEEDOPT_REPLAY_KERNEL", _declare,
                 "numpy samples the replay", prelude=(NUMPY_SUM,))


def replay_kernel() -> ctypes.CDLL | None:
    """The compiled sampling (``replay_kernel.c``), or None: no C compiler or
    ``SPEEDOPT_REPLAY_KERNEL=0`` (then :func:`_samples` and :func:`_tip_states`)."""
    return KERNEL.load()


class _KernelPhases:
    """The phases of a plan as the replay kernel's arguments (``replay_samples``, ``replay_fused``)
    and their pieces of about ``chunk`` samples (:func:`_sample_chunks`' pieces)."""

    def __init__(self, p: Plan, max_step: float, offset: tuple[float, float, float]):
        ph = _phases(p, max_step)
        self.ends = (ph["n"] + 2).cumsum()
        t = p.moves
        self.tables = [np.ascontiguousarray(a, dtype=float) for a in (t.start, p.axes_r, t.theta, p.move_d)]
        self.columns = [np.ascontiguousarray(ph[key], dtype=float) for key in ("dt", "v0", "acc", "d0")]
        self.move, self.nmid = (np.ascontiguousarray(ph[key], dtype=np.int64) for key in ("move", "n"))
        self.offset = [float(v) for v in offset]

    def pieces(self, chunk: int) -> Iterator[tuple[int, int, int]]:
        """(first phase, end phase, samples) of each piece."""
        ends = self.ends
        lo = 0
        while lo < len(ends):
            before = int(ends[lo - 1]) if lo else 0
            hi = max(lo + 1, int(ends.searchsorted(before + chunk, side="right")))
            yield lo, hi, int(ends[hi - 1]) - before
            lo = hi

    def arguments(self, lo: int, hi: int) -> list:
        """The kernel's phase and table arguments for phases lo..hi-1."""
        start, axes_r, theta, move_d = self.tables
        return [hi - lo, *(c[lo:hi] for c in self.columns), self.move[lo:hi], self.nmid[lo:hi], start.shape[1], start,
                axes_r.shape[1], axes_r, theta, move_d, *self.offset]


def _state_chunks(p: Plan, max_step: float, chunk: int, offset: tuple[float, float, float]
                  ) -> Iterator[tuple[list[np.ndarray], np.ndarray]]:
    """The tip states (:func:`_tip_states`) and weights of :func:`_sample_chunks`' pieces."""
    lib = replay_kernel()
    if lib is None:
        for part in _sample_chunks(p, max_step, chunk):
            yield _tip_states(p, part, offset), part["weight"]
        return
    phases = _KernelPhases(p, max_step, offset)
    for lo, hi, n in phases.pieces(chunk):
        yield _piece_states(lib, phases, lo, hi, n)


def _piece_states(lib: ctypes.CDLL, phases: _KernelPhases, lo: int, hi: int, n: int
                  ) -> tuple[list[np.ndarray], np.ndarray]:
    """``replay_samples``' tip states and weights of phases lo..hi-1 (n samples)."""
    tips, weight = [np.empty((n, 4)) for _ in range(3)], np.empty(n)
    lib.replay_samples(*phases.arguments(lo, hi), *tips, weight)
    return tips, weight


def _fused_code(dyn: Dynamics) -> tuple[int, int, int, np.ndarray] | None:
    """(address of the path kernel's pose_from_tip, of the drive states' pairs code, its number of
    outputs and their widths and places of f, qd, qdd) for ``replay_fused``: the code
    :func:`~speedopt.kinematics.pose_from_tip` and ``dyn.drives`` run.  None where FUSED is off,
    the path kernel is not loaded or the drive Function is not (yet) its pairs code."""
    if not FUSED:
        return None
    plib = path_kernel.load()
    if plib is None:
        return None
    drives = drive_states_code(dyn.evaluator("drive_states"))
    if drives is None:
        return None
    pose = _POSE_ADDRESS.get(plib)
    if pose is None:
        pose = _POSE_ADDRESS[plib] = ctypes.cast(plib.pose_from_tip, ctypes.c_void_p).value
    return (pose, *drives)


FUSED = True  # replay_fused where it can be (False: the separate calls; for the tests)
FUSED_BLOCK = 256  # (replay_kernel.c's): samples per block of replay_fused
_POSE_ADDRESS: dict = {}  # per path kernel library: the address of its pose_from_tip


def moves_from_file(path: str | Path, settings: KlipperSettings | None = None, file: str | None = None) -> MoveTable:
    """``moves_from_items(read_gcode(path), settings)``: the same table (and the same errors), its
    lines of speedopt's own kinds read by the compiled scan (``scan_moves``, see
    :meth:`speedopt.firmware.klipper.MoveRows.add_file`), the others by the reader (all of them
    where the kernel is off or no compiler is found)."""
    file = str(path) if file is None else file
    lib = replay_kernel()
    if lib is None:
        return moves_from_items(parse_gcode(iter_lines(path), file), settings)
    rows = MoveRows(settings, 1500.0)
    rows.add_file(path, file, lib.scan_moves)
    return rows.table()


def corner_jumps(p: Plan) -> np.ndarray:
    """|v_in - v_out| (mm/s) at every junction of two kinematic moves that the firmware does not stop at."""
    kin = p.kinematic
    joined = kin[1:] & kin[:-1] & ~p.moves.stop_before[1:]
    v_out = p.axes_r[:-1, :3] * p.end_v[:-1, None]
    v_in = p.axes_r[1:, :3] * p.start_v[1:, None]
    return np.linalg.norm(v_in - v_out, axis=1)[joined]


def replay_plan(p: Plan, machine: Machine | None = None, limits: Limits | None = None,
                offset: tuple[float, float, float] = (0.0, 0.0, 0.0), max_step: float = MAX_STEP,
                file: str | None = None) -> ReplayReport:
    """Drive loads of a planned motion (see the module docstring)."""
    machine = machine or reference_machine()
    limits = limits or machine.limits
    dyn = dynamics_for(machine)
    n = 0
    peaks = {name: np.zeros(4) for name in LIMIT_NAMES}
    above = {name: 0.0 for name in LIMIT_NAMES}
    tol = 1e-9
    lib = replay_kernel()
    bounds = [getattr(limits, name) for name in LIMIT_NAMES]
    has_limit = np.array([b is not None for b in bounds], dtype=np.int64)
    over_at = np.array([b * (1 + tol) if b is not None else 0.0 for b in bounds])
    if lib is not None:  # the same maxima and sums, piece by piece in one pass (replay_loads, replay_fused)
        phases = _KernelPhases(p, max_step, offset)
        nozzle = np.array(machine.nozzle, dtype=float)
        work = np.empty((24 + 4 * 16) * FUSED_BLOCK)
        for lo, hi, m in phases.pieces(CHUNK):
            n += m
            table, sums, count = np.empty((4, 4)), np.zeros(4), np.zeros(4, dtype=np.int64)
            buffers = np.empty((5, m))  # the weights, and per limit those of the samples above it
            code = _fused_code(dyn)
            status = -1
            if code is not None:
                pose, entry, nout, io = code
                status = lib.replay_fused(*phases.arguments(lo, hi), pose, nozzle, entry, nout, io, has_limit,
                                          over_at, m, buffers[0], table, sums, count, buffers[1:], work)
            if status == 0:
                dyn.evaluator("drive_states").states += m
            else:  # (the separate calls, which set the loads afresh: where the fused one cannot run or failed)
                tips, weight = _piece_states(lib, phases, lo, hi, m)
                out = dyn.drives(*pose_from_tip(machine, tips))
                lib.replay_loads(m, *(np.ascontiguousarray(out[k], dtype=float) for k in ("f", "qd", "qdd")),
                                 weight, has_limit, over_at, table, sums, count, buffers[1:])
            if not np.isfinite(table).all():
                raise SpeedoptError(f"{file or '<gcode>'}: the replayed motion leaves the machine's reach "
                                    "(non-finite drive states; check --offset)")
            for k, name in enumerate(LIMIT_NAMES):
                peaks[name] = np.maximum(peaks[name], table[k])
                if count[k]:
                    above[name] += float(sums[k])
    for tips, weight in _state_chunks(p, max_step, CHUNK, offset) if lib is None else ():
        n += len(weight)
        out = dyn.drives(*pose_from_tip(machine, tips))
        force, velocity = np.abs(out["f"]), np.abs(out["qd"])
        vals = {"force": force, "power": force * velocity, "velocity": velocity,  # (|f qd| = |f| |qd| exactly)
                "acceleration": np.abs(out["qdd"])}
        # Per drive, column by column (numpy reduces an (n, 4) array over its four columns at once
        # some ten times slower).  A column's max is NaN or inf where any of its values is, so the
        # maxima say whether every state is finite.
        maxima = {name: column_max(v) for name, v in vals.items()}
        if not all(np.isfinite(m).all() for m in maxima.values()):
            raise SpeedoptError(f"{file or '<gcode>'}: the replayed motion leaves the machine's reach "
                                    "(non-finite drive states; check --offset)")
        for name, v in vals.items():
            peaks[name] = np.maximum(peaks[name], maxima[name])
            lim = getattr(limits, name)
            if lim is not None:
                over = row_any(v > lim * (1 + tol))
                if over.any():
                    above[name] += float(weight[over].sum())
    motion = p.motion_time
    jumps = corner_jumps(p)
    lim = {name: getattr(limits, name) for name in LIMIT_NAMES}
    t = p.moves
    s = t.settings
    return ReplayReport(
        file=file, firmware=f"klipper ({s.lookahead} look-ahead)",
        settings={"max_accel": s.max_accel, "max_velocity": s.max_velocity, "square_corner_velocity":
                  s.square_corner_velocity, "minimum_cruise_ratio": s.minimum_cruise_ratio,
                  "max_accel_to_decel": s.max_accel_to_decel, "instant_corner_velocity": s.instant_corner_velocity,
                  "max_extrude_only_velocity": s.extrude_only_velocity,
                  "max_extrude_only_accel": s.extrude_only_accel},
        moves=len(t), extrude_only_moves=int((~p.kinematic).sum()), stops=int(t.stop_before.sum()),
        duration_s=p.duration, motion_time_s=motion, extrude_only_time_s=p.duration - motion,
        peak_force_N=peaks["force"].tolist(), peak_power_W=peaks["power"].tolist(),
        peak_drive_velocity=peaks["velocity"].tolist(), peak_drive_acceleration=peaks["acceleration"].tolist(),
        limits=lim, time_above={k: (v / motion if motion > 0 else 0.0) for k, v in above.items()},
        peak_ratio={k: float(peaks[k].max() / lim[k]) for k in LIMIT_NAMES if lim[k]},
        max_corner_jump_mm_s=float(jumps.max()) if len(jumps) else 0.0,
        mean_corner_jump_mm_s=float(jumps.mean()) if len(jumps) else 0.0, samples=n)


def replay_items(items: Iterable[Item], settings: KlipperSettings | None = None, machine: Machine | None = None,
                 limits: Limits | None = None, offset: tuple[float, float, float] = (0.0, 0.0, 0.0),
                 file: str | None = None, ignore_feed: bool = False) -> ReplayReport:
    """Plan parsed G-code items with Klipper's rules and replay the motion on the machine.

    ``ignore_feed``: every move cruises up to ``settings.max_velocity`` (the file's F ignored).
    """
    table = moves_from_items(items, settings)
    if ignore_feed:
        table.speed[:] = math.inf
    return replay_plan(plan(table), machine, limits, offset, file=file)


def replay_lines(lines: Iterable[str], settings: KlipperSettings | None = None, machine: Machine | None = None,
                 file: str | None = None, **kw: Any) -> ReplayReport:
    """:func:`replay_items` on G-code lines."""
    return replay_items(parse_gcode(lines, file), settings, machine, file=file, **kw)
