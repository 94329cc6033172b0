"""A firmware's kinematic planner (Klipper's) as a time law on a speedopt path.

What a 3D-printer firmware does with a list of straight moves: the trapezoids of Klipper's
look-ahead, computed by speedopt's own reimplementation of it
(:func:`speedopt.firmware.klipper.plan`, checked against Klipper's code); this module only adapts
a speedopt path to it and back:

* every move gets a trapezoidal speed profile with one Cartesian acceleration limit ``accel``
  (accelerate, cruise, decelerate; a triangle when the move is too short to reach cruise);
* the cruise speed is capped by the move's G-code F (and a global ``max_velocity``);
* the speed at a junction is limited by Klipper's junction-deviation rule
  (``junction_deviation = scv^2 (sqrt(2) - 1) / accel``, ``R = jd sin(theta/2) / (1 - sin(theta/2))``,
  ``v^2 <= accel R``, theta the angle between the reversed incoming and the outgoing direction:
  a 90-degree corner gives exactly v = scv, straight on is not limited, a reversal stops) and by
  its "approximated centripetal velocity" ``v^2 <= 0.5 move_length accel tan(theta/2)`` of both
  moves (on a finely segmented arc of radius r, v^2 -> accel r);
* the look-ahead: rest at both ends, every junction speed reachable from the previous one and
  able to slow down to the next.

Klipper's ``minimum_cruise_ratio`` (formerly ``max_accel_to_decel``, default 0.5) slows
short zig-zag moves further; it is *off* here (ratio 0, pure trapezoids), which is the
fastest setting Klipper allows, so the baseline gets its best case.

The plan is mapped onto the path parameter ``s`` of the speedopt path that the moves came from
(a corner-blended :class:`~speedopt.paths.blend.BlendedPath`, whose ``intervals`` give each
move's span of ``s``, or any smooth path cut into short moves): each move's trapezoid is laid over
its interval, so the machine follows the blended geometry with the firmware's speed profile
and the exact drive forces can be evaluated with ``Trajectory(...).sample``.  Planning on the
interval lengths (not the unblended move lengths, which differ by at most a few tolerance
widths per corner) keeps the path speed continuous at the junctions.

Units: SI (m, s, m/s, m/s^2) everywhere here; the firmware planner works in mm (converted where
it is called), G-code F (mm/min) is converted where it is read.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from speedopt.firmware.klipper import (
    MIN_MOVE_MM,
    NO_JUNCTION_LIMIT,
    SQRT2_MINUS_1,
    KlipperSettings,
    MoveTable,
    junction_limits,
)
from speedopt.firmware.klipper import plan as klipper_plan
from speedopt.paths.base import ToolPath
from speedopt.paths.blend import BlendedPath
from speedopt.timing.laws import TimeLaw

KLIPPER_SCV = 5e-3  # m/s, Klipper's default square_corner_velocity
KLIPPER_ACCEL = 3.0  # m/s^2, the 3000 mm/s^2 common default
MM_PER_MIN = 1e-3 / 60.0  # m/s per mm/min
UNCAPPED = 1e9  # m/s: max_velocity for junction_v2, so that no cruise cap binds there


@dataclass(frozen=True)
class FirmwareSettings:
    """Planner settings: Cartesian ``accel`` (m/s^2), square-corner velocity ``scv`` (m/s),
    global ``max_velocity`` cap (m/s, None = none) and whether the G-code F caps each move."""

    accel: float = KLIPPER_ACCEL
    scv: float = KLIPPER_SCV
    max_velocity: float | None = None
    use_feed: bool = True

    def __post_init__(self) -> None:
        if not self.accel > 0 or self.scv < 0:
            raise ValueError("accel must be > 0 and scv >= 0")

    @property
    def junction_deviation(self) -> float:
        """Klipper's junction deviation (m): scv^2 (sqrt(2) - 1) / accel."""
        return self.scv**2 * SQRT2_MINUS_1 / self.accel


@dataclass
class MoveList:
    """Moves as the planner sees them: lengths (m), unit directions at their start and end
    (XYZ, (n, 3)), cruise caps (m/s, inf = none) and where each starts on the path (m)."""

    length: np.ndarray
    dir_in: np.ndarray
    dir_out: np.ndarray
    cap: np.ndarray
    s_start: np.ndarray

    def __len__(self) -> int:
        return len(self.length)


def _settings_mm(settings: FirmwareSettings, max_velocity: float) -> KlipperSettings:
    """The planner's settings in printer.cfg units (mm/s, mm/s^2), minimum cruise ratio 0."""
    return KlipperSettings(max_velocity=max_velocity * 1e3, max_accel=settings.accel * 1e3,
                           square_corner_velocity=settings.scv * 1e3, minimum_cruise_ratio=0.0)


def _table(length: np.ndarray, direction: np.ndarray, cap: np.ndarray, ks: KlipperSettings,
           stop_before: np.ndarray) -> MoveTable:
    """Straight moves (lengths m, unit directions (n, 3), cruise caps m/s) as the firmware's moves
    (mm; each from the origin: the planner uses only their displacement)."""
    n = len(length)
    end = np.zeros((n, 4))
    end[:, :3] = direction * (length * 1e3)[:, None]
    accel = np.full(n, ks.max_accel)
    jd = ks.square_corner_velocity**2 * SQRT2_MINUS_1 / ks.max_accel
    return MoveTable(np.zeros((n, 4)), end, np.zeros((n, 2)), cap * 1e3, np.full(n, ks.max_velocity), accel,
                     np.full(n, jd), accel.copy(), stop_before, np.arange(n), ks)


def junction_v2(d_prev: np.ndarray, d_next: np.ndarray, len_prev: np.ndarray, len_next: np.ndarray,
                settings: FirmwareSettings) -> np.ndarray:
    """Largest squared junction speed (m^2/s^2) by Klipper's junction-deviation and centripetal rules
    (:func:`speedopt.firmware.klipper.junction_limits` on each pair of moves).

    ``d_prev``: unit direction at the end of the incoming moves, ``d_next`` at the start of the
    outgoing ones, both (n, 3); lengths (n,) in m.  Straight joins are unlimited (inf).
    """
    n = len(d_prev)
    ks = _settings_mm(settings, UNCAPPED)
    length = np.ravel(np.column_stack([len_prev, len_next]))
    direction = np.stack([d_prev, d_next], axis=1).reshape(-1, 3)
    t = _table(length, direction, np.full(2 * n, np.inf), ks, np.arange(2 * n) % 2 == 0)
    v2 = junction_limits(t)[1::2]
    return np.where(v2 >= NO_JUNCTION_LIMIT, np.inf, v2 * 1e-6)


@dataclass
class FirmwarePlan:
    """The planned profile: per-move entry, cruise and exit speeds (m/s), phase durations (s)."""

    moves: MoveList
    settings: FirmwareSettings
    v_entry: np.ndarray
    v_cruise: np.ndarray
    v_exit: np.ndarray
    junction_limit_v2: np.ndarray  # (n + 1,) the junction rules' bound (and cruise caps), before look-ahead
    t_accel: np.ndarray
    t_cruise: np.ndarray
    t_decel: np.ndarray

    @property
    def move_durations(self) -> np.ndarray:
        return self.t_accel + self.t_cruise + self.t_decel

    @property
    def duration(self) -> float:
        """Total time (s) the planner claims for the moves."""
        return float(self.move_durations.sum())


def plan(moves: MoveList, settings: FirmwareSettings) -> FirmwarePlan:
    """Klipper's look-ahead plan of ``moves``, rest to rest (:func:`speedopt.firmware.klipper.plan`).

    The moves are straight lines (``dir_in`` = ``dir_out``, as :func:`moves_of_blended` and
    :func:`moves_of_smooth` make them).
    """
    n = len(moves)
    if not np.array_equal(moves.dir_in, moves.dir_out):
        raise ValueError("the firmware plans straight moves: dir_in and dir_out must be equal")
    cap = np.minimum(moves.cap, settings.max_velocity if settings.max_velocity is not None else np.inf)
    if not np.all(np.isfinite(cap)):
        raise ValueError("every move needs a finite cruise cap (F or max_velocity)")
    if np.any(moves.length * 1e3 < MIN_MOVE_MM):
        raise ValueError(f"every move must be at least {MIN_MOVE_MM:g} mm long (shorter ones carry no motion "
                         "for the firmware)")
    ks = _settings_mm(settings, float(cap.max()))
    t = _table(moves.length, moves.dir_in, cap, ks, np.arange(n) == 0)
    p = klipper_plan(t)
    jl = np.zeros(n + 1)  # junction k sits before move k; 0 and n are the rest ends
    jl[1:n] = np.where(junction_limits(t)[1:] >= NO_JUNCTION_LIMIT, np.inf, junction_limits(t)[1:] * 1e-6)
    return FirmwarePlan(moves, settings, p.start_v * 1e-3, p.cruise_v * 1e-3, p.end_v * 1e-3, jl, p.accel_t,
                        np.maximum(p.cruise_t, 0.0), p.decel_t)


class FirmwareLaw(TimeLaw):
    """A :class:`FirmwarePlan` as a time law s(t) on the path it was planned for.

    Piecewise constant sdd (+a, 0, -a per move); ``check_times`` puts samples at every phase
    boundary, inside every phase and at every geometric breakpoint of ``path`` (blend arcs are
    short and a uniform grid in t would step over them).
    """

    def __init__(self, plan_: FirmwarePlan, path: ToolPath | None = None, name: str = "firmware"):
        self.plan, self.path, self.name = plan_, path, name
        m, a = plan_.moves, plan_.settings.accel
        n = len(m)
        v0 = np.stack([plan_.v_entry, plan_.v_cruise, plan_.v_cruise], axis=1).ravel()
        acc = np.tile([a, 0.0, -a], n)
        dt = np.stack([plan_.t_accel, plan_.t_cruise, plan_.t_decel], axis=1).ravel()
        ds = v0 * dt + 0.5 * acc * dt**2
        keep = dt > 0
        self.v0, self.acc, self.dt = v0[keep], acc[keep], dt[keep]
        # Phase start positions accumulate from each move's own start, so round-off does not drift.
        move_of = np.repeat(np.arange(n), 3)[keep]
        within = np.concatenate([[0.0], np.cumsum(ds[keep])[:-1]])
        first = np.concatenate([[True], move_of[1:] != move_of[:-1]])
        offset = within - np.maximum.accumulate(np.where(first, within, -np.inf))
        self.s0 = m.s_start[move_of] + offset
        self.t0 = np.concatenate([[0.0], np.cumsum(self.dt)[:-1]])
        self.duration = float(self.t0[-1] + self.dt[-1])
        self.length = float(m.s_start[-1] + m.length[-1])

    def state(self, t):
        t = np.clip(np.asarray(t, dtype=float), 0.0, self.duration)
        k = np.clip(np.searchsorted(self.t0, t, side="right") - 1, 0, len(self.t0) - 1)
        tau = np.minimum(t - self.t0[k], self.dt[k])
        s = self.s0[k] + self.v0[k] * tau + 0.5 * self.acc[k] * tau**2
        return np.minimum(s, self.length), self.v0[k] + self.acc[k] * tau, self.acc[k] + 0.0 * tau

    def time_at(self, s: np.ndarray) -> np.ndarray:
        """Times (s) at which the law reaches path positions s (m)."""
        s = np.clip(np.asarray(s, dtype=float), 0.0, self.length)
        k = np.clip(np.searchsorted(self.s0, s, side="right") - 1, 0, len(self.s0) - 1)
        d = s - self.s0[k]
        v0, a = self.v0[k], self.acc[k]
        disc = np.sqrt(np.maximum(v0**2 + 2 * a * d, 0.0))
        with np.errstate(divide="ignore", invalid="ignore"):
            tau = np.where(v0 + disc > 0, 2 * d / (v0 + disc), 0.0)
        return self.t0[k] + np.minimum(tau, self.dt[k])

    def check_times(self, n: int, per_phase: int = 3, per_element: int = 3) -> np.ndarray:
        """Phase boundaries, ``per_phase`` points inside each phase, ``per_element`` points in each
        geometric element of the path, and n evenly spaced times; sorted, unique."""
        frac = np.arange(per_phase + 1) / (per_phase + 1)
        parts = [(self.t0[:, None] + self.dt[:, None] * frac).ravel(), [self.duration],
                 np.linspace(0.0, self.duration, n)]
        if self.path is not None:
            bp = np.asarray(self.path.breakpoints(), dtype=float)
            f = np.arange(per_element + 1) / (per_element + 1)
            parts.append(self.time_at((bp[:-1, None] + np.diff(bp)[:, None] * f).ravel()))
        return np.unique(np.concatenate(parts))


def _unit(v: np.ndarray) -> np.ndarray:
    norm = np.linalg.norm(v, axis=-1, keepdims=True)
    return np.divide(v, norm, out=np.zeros_like(v), where=norm > 0)


def moves_of_blended(path: BlendedPath, default_feed_mm_min: float | None = None) -> MoveList:
    """The non-empty moves of a blended G-code chain: interval lengths, original directions, F caps.

    ``feed`` is mm/min in the G-code (converted to m/s); a move without F gets
    ``default_feed_mm_min`` or no cap.  Arc moves (G2/G3) are not supported (Klipper would cut
    them into lines first); the fixtures have none.
    """
    keep = [k for k, (a, b) in enumerate(path.intervals) if b > a]
    ms = [path.moves[k] for k in keep]
    if any(m.arc is not None for m in ms):
        raise ValueError("arc moves are not supported by this planner; split them into lines")
    d = _unit(np.array([np.subtract(m.end, m.start) for m in ms], dtype=float))
    feeds = [m.feed if m.feed is not None else default_feed_mm_min for m in ms]
    cap = np.array([f * MM_PER_MIN if f is not None else np.inf for f in feeds])
    iv = path.intervals[keep]
    return MoveList(iv[:, 1] - iv[:, 0], d, d.copy(), cap, iv[:, 0].copy())


def moves_of_smooth(path: ToolPath, move_length: float = 1e-3) -> MoveList:
    """A smooth path (e.g. the paper helix) cut into equal moves of about ``move_length`` m,
    as a slicer or Klipper's arc support (1 mm resolution) would: chord directions, no F cap."""
    n = max(1, int(round(path.length / move_length)))
    s = np.linspace(0.0, path.length, n + 1)
    pts = path.evaluate(s, 0)[:, :3]
    d = _unit(np.diff(pts, axis=0))
    return MoveList(np.diff(s), d, d.copy(), np.full(n, np.inf), s[:-1].copy())


def firmware_law(path: ToolPath, settings: FirmwareSettings, moves: MoveList | None = None) -> FirmwareLaw:
    """Plan ``path`` (its G-code moves if it is a BlendedPath, else 1 mm moves) as firmware would."""
    if moves is None:
        moves = moves_of_blended(path) if isinstance(path, BlendedPath) else moves_of_smooth(path)
    return FirmwareLaw(plan(moves, settings), path)

