"""A firmware-style kinematic planner (Klipper's model) as a time law on a speedopt path.

What a 3D-printer firmware does with a list of straight moves, following Klipper's
``toolhead.py``:

* every move gets a trapezoidal speed profile with one Cartesian acceleration limit ``accel``
  (accelerate, cruise, decelerate; a triangle when the move is too short to reach cruise);
* the cruise speed is capped by the move's G-code F (and a global ``max_velocity``);
* the speed at the junction of two moves is limited by the junction-deviation model::

      junction_deviation = scv^2 (sqrt(2) - 1) / accel
      R = junction_deviation * sin(theta/2) / (1 - sin(theta/2)),    v^2 <= accel * R

  where ``scv`` is the square-corner velocity and ``theta`` is Klipper's junction angle, the
  angle between the *reversed* incoming direction and the outgoing direction
  (``cos theta = -d_in . d_out``: theta = pi for a straight join, which is not limited; theta =
  0 for a full reversal, which stops).  A 90-degree corner gives exactly v = scv.  Klipper
  also caps each junction by the "approximated centripetal velocity"
  ``v^2 <= 0.5 * move_length * accel * tan(theta/2)`` of both moves, so that the virtual arc
  touches the moves no further than mid-move; on a finely segmented arc of radius r this
  makes v^2 -> accel * r;
* look-ahead: a backward pass (every junction speed reachable by decelerating to the next one)
  and a forward pass (reachable by accelerating from the previous one); rest at both ends.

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

Units: SI (m, s, m/s, m/s^2) everywhere; G-code F (mm/min) is converted where it is read.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from speedopt.paths.base import ToolPath
from speedopt.paths.blend import BlendedPath
from speedopt.timing.laws import TimeLaw

SQRT2_MINUS_1 = math.sqrt(2.0) - 1.0
KLIPPER_SCV = 5e-3  # m/s, Klipper's default square_corner_velocity
KLIPPER_ACCEL = 3.0  # m/s^2, the 3000 mm/s^2 common default
MM_PER_MIN = 1e-3 / 60.0  # m/s per mm/min
_STRAIGHT = 1e-12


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


def junction_v2(d_prev: np.ndarray, d_next: np.ndarray, len_prev: np.ndarray, len_next: np.ndarray,
                settings: FirmwareSettings) -> np.ndarray:
    """Largest squared junction speed (m^2/s^2) by Klipper's junction-deviation and centripetal rules.

    ``d_prev``: unit direction at the end of the incoming moves, ``d_next`` at the start of the
    outgoing ones, both (n, 3); lengths (n,) in m.  Straight joins are unlimited (inf).
    """
    cos_theta = -np.sum(d_prev * d_next, axis=1)
    sin_half = np.sqrt(np.maximum(0.5 * (1.0 - cos_theta), 0.0))
    cos_half = np.sqrt(np.maximum(0.5 * (1.0 + cos_theta), 0.0))
    one_minus = 1.0 - sin_half
    limited = (one_minus > _STRAIGHT) & (cos_half > _STRAIGHT)
    out = np.full(len(cos_theta), np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        r_jd = sin_half / one_minus
        jd_v2 = r_jd * settings.junction_deviation * settings.accel
        tan_half = sin_half / cos_half
        centripetal = 0.5 * settings.accel * tan_half * np.minimum(len_prev, len_next)
    out[limited] = np.minimum(jd_v2, centripetal)[limited]
    return out


@dataclass
class FirmwarePlan:
    """The planned profile: per-move entry, cruise and exit speeds (m/s), phase durations (s)."""

    moves: MoveList
    settings: FirmwareSettings
    v_entry: np.ndarray
    v_cruise: np.ndarray
    v_exit: np.ndarray
    junction_limit_v2: np.ndarray  # (n + 1,) the junction rule's bound, before look-ahead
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
    """Klipper-style look-ahead plan of ``moves``, rest to rest."""
    n = len(moves)
    a = settings.accel
    length = moves.length
    cap = np.minimum(moves.cap, settings.max_velocity if settings.max_velocity is not None else np.inf)
    if not np.all(np.isfinite(cap)):
        raise ValueError("every move needs a finite cruise cap (F or max_velocity)")
    cap2 = cap**2
    jl = np.zeros(n + 1)  # junction k sits before move k; 0 and n are the rest ends
    jl[1:n] = junction_v2(moves.dir_out[:-1], moves.dir_in[1:], length[:-1], length[1:], settings)
    v2 = jl.copy()
    v2[1:n] = np.minimum(v2[1:n], np.minimum(cap2[:-1], cap2[1:]))
    reach = 2.0 * a * length
    for k in range(n - 1, -1, -1):  # backward: able to slow down to the next junction
        v2[k] = min(v2[k], v2[k + 1] + reach[k])
    for k in range(n):  # forward: able to speed up from the previous junction
        v2[k + 1] = min(v2[k + 1], v2[k] + reach[k])
    v0, v1 = v2[:-1], v2[1:]
    peak2 = np.minimum(cap2, 0.5 * (reach + v0 + v1))
    peak2 = np.maximum(peak2, np.maximum(v0, v1))  # guards round-off
    ve, vc, vx = np.sqrt(v0), np.sqrt(peak2), np.sqrt(v1)
    d_acc = (peak2 - v0) / (2 * a)
    d_dec = (peak2 - v1) / (2 * a)
    d_cruise = np.maximum(length - d_acc - d_dec, 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_cruise = np.where(vc > 0, d_cruise / vc, 0.0)
    return FirmwarePlan(moves, settings, ve, vc, vx, jl, (vc - ve) / a, t_cruise, (vc - vx) / a)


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

