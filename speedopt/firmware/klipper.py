"""Klipper's motion planner, reimplemented: the trapezoids its look-ahead makes of a list of moves.

This follows the semantics of Klipper's ``klippy/toolhead.py`` (``Move``, ``calc_junction``,
``set_junction`` and the look-ahead queue's ``flush``), written anew from its rules:

* a move gets the toolhead's acceleration ``accel`` and junction deviation
  ``scv^2 (sqrt 2 - 1) / accel`` at the time it is queued (``M204 S``, ``SET_VELOCITY_LIMIT``
  change them for the moves after), and a cruise cap ``min(F / 60, max_velocity)``;
* an extrude-only move has ``accel`` 99999999.9 and is not kinematic (it stops the toolhead on
  both sides); a move that retracts, or extrudes without XY motion, is limited by the extruder's
  ``max_extrude_only_velocity`` / ``max_extrude_only_accel`` (scaled by its E per length);
* a junction's squared speed is the least of: both moves' cruise caps, what the previous move
  can reach from its own start, the extruder's ``instant_corner_velocity`` over the change of
  E per length, the junction-deviation speed of both moves (``R = sin(theta/2) / (1 - sin(theta/2))``,
  ``v^2 = R jd accel``) and the "approximated centripetal" speed of both moves
  (``v^2 = move_d accel tan(theta/2) / 2``);
* the look-ahead walks backward from a stop after the last queued move: every move's start speed
  is what it can decelerate from, and a second, smoothed pass with the pseudo-acceleration
  ``accel (1 - minimum_cruise_ratio)`` (``max_accel_to_decel`` on old versions) caps the cruise
  speed so that short zig-zags keep a cruise share.

Two versions are implemented, since printers run both: ``lookahead="current"`` (Klipper 0.12.0-
and later: ``minimum_cruise_ratio``, the two-pass flush) and ``lookahead="legacy"`` (the releases
with ``max_accel_to_decel``: a ``ToolHead`` whose ``accel_to_decel`` is separate from ``accel``,
the delayed-move flush, and a near-reversal that stops).

Klipper's queue flushes lazily, a part at a time; every move it hands on is final (its speeds no
longer depend on moves queued later), so planning each stretch between forced stops at once gives
the same trapezoids.  A stop is forced where the toolhead waits for its queue (``G4``, ``M400``,
``G28``, heater commands, motor off) and at the end of the file.

Units: **mm, mm/s, mm/s^2** throughout, as in the firmware (so that every rounding matches it);
:mod:`speedopt.firmware.replay` converts to SI.  The junction-limit and phase computations are
numpy arrays; the two look-ahead passes are scalar loops, because each step depends on the last.

Why one file of this length: it mirrors one piece of firmware (Klipper's toolhead look-ahead, both
its current and its legacy variant), so that it can be read side by side with the original.
"""

from __future__ import annotations

import functools
import math
import re
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from ..fileio import decoded_line, whole_line_blocks
from ..gcode.reader import GcodeError, Item, Move, Passthrough, arc_sweep, parse_gcode, split_comment
from ..gcode.reader import _State as _ReaderState
from .kernel import load_kernel

SQRT2_MINUS_1 = math.sqrt(2.0) - 1.0
EXTRUDE_ONLY_ACCEL = 99999999.9  # Klipper's accel of an extrude-only move
NO_JUNCTION_LIMIT = 999999999.9  # Klipper's default next-junction cap (current version)
MIN_MOVE_MM = 1e-9  # shorter XYZ moves are extrude-only (Klipper's threshold)
ARC_SEGMENT_MM = 1.0  # Klipper's default [gcode_arcs] resolution
# Commands after which the toolhead waits for (flushes) its queue: motion stops there.
FLUSH_COMMANDS = frozenset({"G4", "M400", "G28", "M104", "M109", "M140", "M190", "M18", "M84", "M17",
                            "TEMPERATURE_WAIT", "SET_HEATER_TEMPERATURE"})


@dataclass(frozen=True)
class KlipperSettings:
    """A printer.cfg ``[printer]`` and ``[extruder]`` configuration (mm, mm/s, mm/s^2).

    ``minimum_cruise_ratio`` is used with ``lookahead="current"``; ``max_accel_to_decel``
    (default ``max_accel / 2`` as in Klipper) with ``lookahead="legacy"``.  The extruder defaults
    are Klipper's for a 0.4 mm nozzle and 1.75 mm filament (``max_velocity`` and ``max_accel``
    times 4 nozzle^2 / filament area).
    """

    max_velocity: float = 500.0
    max_accel: float = 3000.0
    minimum_cruise_ratio: float = 0.5
    max_accel_to_decel: float | None = None
    square_corner_velocity: float = 5.0
    instant_corner_velocity: float = 1.0
    max_extrude_only_velocity: float | None = None
    max_extrude_only_accel: float | None = None
    nozzle_diameter: float = 0.4
    filament_diameter: float = 1.75
    lookahead: str = "current"

    def __post_init__(self) -> None:
        if self.lookahead not in ("current", "legacy"):
            raise ValueError(f"lookahead must be 'current' or 'legacy', got {self.lookahead!r}")
        if not (self.max_velocity > 0 and self.max_accel > 0 and self.square_corner_velocity >= 0):
            raise ValueError("max_velocity and max_accel must be > 0, square_corner_velocity >= 0")
        if not 0 <= self.minimum_cruise_ratio < 1:
            raise ValueError(f"minimum_cruise_ratio must be in [0, 1), got {self.minimum_cruise_ratio!r}")

    @property
    def default_extrude_ratio(self) -> float:
        return 4.0 * self.nozzle_diameter**2 / (math.pi * (0.5 * self.filament_diameter) ** 2)

    @property
    def extrude_only_velocity(self) -> float:
        v = self.max_extrude_only_velocity
        return self.max_velocity * self.default_extrude_ratio if v is None else v

    @property
    def extrude_only_accel(self) -> float:
        a = self.max_extrude_only_accel
        return self.max_accel * self.default_extrude_ratio if a is None else a

    def updated(self, **changes: float | str | None) -> KlipperSettings:
        """These settings with ``changes``; themselves where every change is a value they hold
        already, of the same type (frozen: the same as a copy; the encoder asks for
        ``lookahead="current"`` once per chain, and a copy costs some 10 us)."""
        fields = self.__dataclass_fields__
        for name, value in changes.items():
            held = getattr(self, name) if name in fields else None
            if name not in fields or type(held) is not type(value) or held != value:
                return replace(self, **changes)
        return self


@dataclass
class _ToolheadState:
    """The toolhead's settings while the file runs (changed by M204 and SET_VELOCITY_LIMIT)."""

    max_velocity: float
    max_accel: float
    scv: float
    mcr: float
    requested_accel_to_decel: float

    def junction_deviation(self) -> float:
        return self.scv**2 * SQRT2_MINUS_1 / self.max_accel

    def smoothing_accel(self, legacy: bool) -> float:
        if legacy:
            return min(self.requested_accel_to_decel, self.max_accel)
        return self.max_accel * (1.0 - self.mcr)


@dataclass
class MoveTable:
    """Moves as the planner sees them, one row each (mm, mm/s, mm/s^2).

    ``start``/``end``: X Y Z E at both ends (n, 4); ``theta``: A (rad) at both ends (n, 2);
    ``speed``: F / 60; ``max_velocity``, ``accel``, ``junction_deviation``, ``smoothing_accel``:
    the toolhead's values when the move was queued; ``stop_before``: the queue was flushed
    before this move (it starts from rest); ``line``: the G-code line.
    """

    start: np.ndarray
    end: np.ndarray
    theta: np.ndarray
    speed: np.ndarray
    max_velocity: np.ndarray
    accel: np.ndarray
    junction_deviation: np.ndarray
    smoothing_accel: np.ndarray
    stop_before: np.ndarray
    line: np.ndarray
    settings: KlipperSettings = field(default_factory=KlipperSettings)

    def __len__(self) -> int:
        return len(self.speed)


_PARAM = re.compile(r"([A-Za-z_]+)\s*=\s*(\S+)")
_WORD = re.compile(r"([A-Za-z])\s*([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)")


def _extended_params(code: str) -> dict[str, float]:
    out = {}
    for key, value in _PARAM.findall(code):
        try:
            out[key.upper()] = float(value)
        except ValueError:
            continue
    return out


@functools.lru_cache(maxsize=1024)
def _m204_words(code: str) -> dict[str, float]:
    """The words of an M204 line's code (a file has few distinct ones, written thousands of times;
    the dictionary is shared: read it, never change it)."""
    return {k.upper(): float(v) for k, v in _WORD.findall(code.split(None, 1)[1] if " " in code.strip() else "")}


@functools.lru_cache(maxsize=1024)
def _m204_accel(text: str) -> float | None:
    """The acceleration (mm/s^2) an M204 line sets (``S``, else the least of ``P`` and ``T``), or
    None if it sets none: per distinct line text, as the written files repeat a few of them."""
    words = _m204_words(split_comment(text)[0])
    if words.get("S", 0) > 0:
        return words["S"]
    if words.get("P", 0) > 0 and words.get("T", 0) > 0:
        return min(words["P"], words["T"])
    return None


def apply_command(state: _ToolheadState, item: Passthrough) -> bool:
    """Apply a pass-through command to the toolhead state; True if it flushes the queue."""
    name = (item.command or "").upper()
    if name == "M204":
        accel = _m204_accel(item.text)
        if accel is not None:
            state.max_accel = accel
        return False
    code, _ = split_comment(item.text)
    if name == "SET_VELOCITY_LIMIT":
        p = _extended_params(code)
        if p.get("VELOCITY", 0) > 0:
            state.max_velocity = p["VELOCITY"]
        if p.get("ACCEL", 0) > 0:
            state.max_accel = p["ACCEL"]
        if "SQUARE_CORNER_VELOCITY" in p and p["SQUARE_CORNER_VELOCITY"] >= 0:
            state.scv = p["SQUARE_CORNER_VELOCITY"]
        if "MINIMUM_CRUISE_RATIO" in p and 0 <= p["MINIMUM_CRUISE_RATIO"] < 1:
            state.mcr = p["MINIMUM_CRUISE_RATIO"]
        if p.get("ACCEL_TO_DECEL", 0) > 0:
            state.requested_accel_to_decel = p["ACCEL_TO_DECEL"]
        return False
    return name in FLUSH_COMMANDS


def _arc_points(m: Move) -> list[tuple[float, float, float, float, float]]:
    """Klipper's [gcode_arcs] split: chord end points (x, y, z mm, E fraction, A rad)."""
    (cx, cy), cw = m.arc
    sweep = arc_sweep(m.start, m.end, (cx, cy), cw)
    r0 = math.hypot(m.start[0] - cx, m.start[1] - cy)
    r1 = math.hypot(m.end[0] - cx, m.end[1] - cy)
    flat_mm = abs(sweep) * 0.5 * (r0 + r1) * 1e3
    n = max(1, math.floor(flat_mm / ARC_SEGMENT_MM))
    phi0 = math.atan2(m.start[1] - cy, m.start[0] - cx)
    pts = []
    for k in range(1, n + 1):
        f = k / n
        if k == n:
            x, y = m.end[0], m.end[1]
        else:
            r = r0 + f * (r1 - r0)
            x, y = cx + r * math.cos(phi0 + f * sweep), cy + r * math.sin(phi0 + f * sweep)
        z = m.start[2] + f * (m.end[2] - m.start[2])
        pts.append((x * 1e3, y * 1e3, z * 1e3, f, m.theta_start + f * (m.theta_end - m.theta_start)))
    return pts


ROW_BLOCK = 4096  # planner rows gathered as Python floats before they become arrays (bounds that memory)
ROW_WIDTH = 17  # numbers per planner row (see moves_from_items)


def moves_from_items(items: Iterable[Item], settings: KlipperSettings | None = None,
                     default_feed: float = 1500.0) -> MoveTable:
    """The planner's moves of a parsed G-code stream (``speedopt.gcode.parse_gcode`` items).

    Positions come from the reader (m) and are converted back to mm; E accumulates from 0.
    A move before any F uses ``default_feed`` (mm/min).  Moves that change only A are dropped
    (Klipper has no A axis of its own: this machine's kinematics would carry it).
    """
    rows = MoveRows(settings, default_feed)
    rows.add_items(items)
    return rows.table()


class MoveRows:
    """The rows of :func:`moves_from_items` as they are gathered: the toolhead's state and where it is."""

    def __init__(self, settings: KlipperSettings | None, default_feed: float):
        self.settings = settings = settings or KlipperSettings()
        self.default_feed = default_feed
        self.st = _ToolheadState(settings.max_velocity, settings.max_accel, settings.square_corner_velocity,
                                 settings.minimum_cruise_ratio,
                                 settings.max_accel_to_decel if settings.max_accel_to_decel is not None
                                 else 0.5 * settings.max_accel)
        self.legacy = settings.lookahead == "legacy"
        # Per row, one after another in one flat list: X Y Z E at both ends, A at both ends and F / 60,
        # the toolhead's values when it was queued (max velocity, accel, junction deviation,
        # smoothing accel), stop (0 / 1) and G-code line: ROW_WIDTH numbers (a flat list of floats
        # becomes an array several times faster than rows of tuples, and holds ~3x less meanwhile).
        self.flat: list = []
        self.blocks: list[np.ndarray] = []  # rows as arrays, ROW_BLOCK at a time
        self.e = 0.0
        self.px = self.py = self.pz = 0.0
        self.known = False  # where the toolhead is (px, py, pz mm): not before the first move
        self.last_end = None  # the last move's end, which the reader hands on as the next move's start
        self.stop = True
        self.now = None  # the toolhead's values for the next move; None after a command that may change them
        self.by_accel: dict[float, tuple] = {}  # the toolhead's values per accel while only M204 changes it

    def _close_block(self) -> None:
        self.blocks.append(np.array(self.flat, dtype=float).reshape(-1, ROW_WIDTH))
        self.flat.clear()

    def add_items(self, items: Iterable[Item]) -> None:
        """Add the rows of parsed items (the general step, for any item)."""
        st, legacy, flat, default_feed = self.st, self.legacy, self.flat, self.default_feed
        extend = flat.extend
        block_size = ROW_BLOCK * ROW_WIDTH
        e, px, py, pz, known, last_end = self.e, self.px, self.py, self.pz, self.known, self.last_end
        stop, now, by_accel = self.stop, self.now, self.by_accel
        for item in items:
            if isinstance(item, Passthrough):
                command = item.command
                if command:
                    if command == "M204":  # (the commonest command of a written file, thousands of times)
                        accel = _m204_accel(item.text)
                        if accel is not None:
                            st.max_accel = accel
                        now = by_accel.get(st.max_accel)
                    else:
                        stop = apply_command(st, item) or stop
                        now = None
                        by_accel.clear()
                continue
            start = item.start
            if start is not last_end or not known:  # (the last move's own end: the toolhead is there, to rounding)
                sx, sy, sz = start[0] * 1e3, start[1] * 1e3, start[2] * 1e3
                if not known or abs(px - sx) > 1e-9 or abs(py - sy) > 1e-9 or abs(pz - sz) > 1e-9:
                    px, py, pz = sx, sy, sz  # a G92 or the first move: the reader's start is where the toolhead is
                    known = True
            end = last_end = item.end
            if now is None:
                now = by_accel[st.max_accel] = (st.max_velocity, st.max_accel, st.junction_deviation(),
                                                st.smoothing_accel(legacy))
            feed = item.feed
            speed = (feed if feed is not None else default_feed) / 60.0
            if item.arc is not None:
                e0, th0 = e, item.theta_start
                for x, y, z, f, th in _arc_points(item):
                    e1 = e0 + f * item.e_delta
                    extend((px, py, pz, e, x, y, z, e1, th0, th, speed))
                    extend(now)
                    extend((stop, item.line))
                    px, py, pz, e, th0, stop = x, y, z, e1, th, False
                if len(flat) >= block_size:
                    self._close_block()
                continue
            ex, ey, ez = end[0] * 1e3, end[1] * 1e3, end[2] * 1e3
            e1 = e + item.e_delta
            if ex == px and ey == py and ez == pz and e1 == e:
                continue  # F-only or A-only: no motion Klipper would queue
            extend((px, py, pz, e, ex, ey, ez, e1, item.theta_start, item.theta_end, speed))
            extend(now)
            extend((stop, item.line))
            px, py, pz, e, stop = ex, ey, ez, e1, False
            if len(flat) >= block_size:
                self._close_block()
        self.e, self.px, self.py, self.pz, self.known, self.last_end = e, px, py, pz, known, last_end
        self.stop, self.now = stop, now

    def _reader_line(self, state: _ReaderState, text: str, number: int, file: str | None) -> None:
        """Add the rows of one line that the reader itself reads (on ``state``)."""
        items = list(parse_gcode((text,), file, state=state, first_line=number))
        self.add_items(items)
        if self.flat:
            self._close_block()

    def add_file(self, path: str | Path, file: str | None, scan: Callable) -> None:
        """The rows of the file ``path``'s lines (``iter_lines``: strict UTF-8), the table of
        :meth:`add_items` of the reader's items bit for bit: read by the compiled ``scan``
        (``scan_moves`` of ``speedopt/firmware/replay_kernel.c``) where they are of its kinds, and
        by the reader (:meth:`_reader_line`) where not."""
        state = _ReaderState()
        st = self.st
        values, flags = np.zeros(19), np.zeros(9, dtype=np.int64)
        count, reason = np.zeros(1, dtype=np.int64), np.zeros(1, dtype=np.int64)
        rows = np.empty((ROW_BLOCK, ROW_WIDTH))
        taken = 0  # rows[:taken] are in self.blocks
        number = 1

        def scanned(chunk: bytes, number: int) -> int:
            """Scan the whole lines of ``chunk``, the first numbered ``number``; the next line's number."""
            nonlocal rows, taken
            pos, end = 0, len(chunk)
            while pos < end:
                pos_m = state.pos_m
                linked = pos_m is not None and pos_m is self.last_end
                values[:] = [*state.pos, state.e, state.feed or 0.0, *state.origin,
                             math.radians(state.a + state.a_origin), *(pos_m or (0.0, 0.0, 0.0)), self.e, self.px,
                             self.py, self.pz, st.max_accel, st.max_velocity, self.default_feed]
                flags[:] = [state.feed is not None, pos_m is not None, linked, self.known, self.stop,
                            state.e_mode == "rel", not state.inches and not state.relative, 0, number]
                pos = scan(chunk, pos, end, values, flags, rows, count, ROW_BLOCK, reason)
                k = int(count[0])
                if k > taken:  # the rows the scan made, with the toolhead's values of their accel
                    made = rows[taken:k]
                    made[:, 13] = (st.scv**2 * SQRT2_MINUS_1) / made[:, 12]
                    made[:, 14] = (np.minimum(st.requested_accel_to_decel, made[:, 12]) if self.legacy
                                   else made[:, 12] * (1.0 - st.mcr))
                    self.blocks.append(made)
                    taken = k
                v, f = values.tolist(), flags.tolist()
                state.pos = v[0:3]
                state.e = v[3]
                if f[0]:
                    state.feed = v[4]
                if f[7]:  # moves read: the planner's last end, the reader's too unless a G92 came after it
                    self.last_end = (v[9], v[10], v[11])
                    state.pos_m = self.last_end if f[1] else None
                elif not f[1]:  # a G92
                    state.pos_m = None
                self.e, self.px, self.py, self.pz = v[12], v[13], v[14], v[15]
                self.known, self.stop = bool(f[3]), bool(f[4])
                if st.max_accel != v[16]:
                    st.max_accel = v[16]
                    self.now = None  # (the toolhead's values of the new accel: found again when needed)
                number = f[8]
                if reason[0] == 2:  # the rows are full
                    rows, taken = np.empty((ROW_BLOCK, ROW_WIDTH)), 0
                    count[0] = 0
                elif reason[0] == 1:  # a line for the reader
                    nl = chunk.find(b"\n", pos)
                    nl = end if nl < 0 else nl
                    self._reader_line(state, chunk[pos:nl].decode("utf-8").rstrip("\r\n"), number, file)
                    pos, number = nl + 1, number + 1
            return number

        for chunk in whole_line_blocks(path):
            if not chunk.endswith(b"\n"):  # the end of a file without a last newline
                decoded_line(chunk, number, path, GcodeError)  # (raises, naming the line, if not UTF-8)
                scanned(chunk + b"\n", number)
                break
            try:
                chunk.decode("utf-8", errors="strict")
            except UnicodeDecodeError:  # (the reader's error, at its line, after the lines before it)
                for raw in chunk[:-1].split(b"\n"):
                    text = decoded_line(raw + b"\n", number, path, GcodeError).rstrip("\r\n")
                    self._reader_line(state, text, number, file)
                    number += 1
                continue
            number = scanned(chunk, number)

    def table(self) -> MoveTable:
        """The rows gathered, as the planner's table."""
        if self.flat:
            self._close_block()
        blocks, settings = self.blocks, self.settings
        if not blocks:
            z = np.zeros((0, 4))
            return MoveTable(z, z.copy(), np.zeros((0, 2)), *(np.zeros(0) for _ in range(5)),
                             np.zeros(0, bool), np.zeros(0, int), settings)
        a = blocks[0] if len(blocks) == 1 else np.concatenate(blocks)
        return MoveTable(a[:, 0:4], a[:, 4:8], a[:, 8:10], a[:, 10], a[:, 11], a[:, 12], a[:, 13], a[:, 14],
                         a[:, 15] != 0.0, a[:, 16].astype(int), settings)


@dataclass
class Plan:
    """The trapezoids of every move (mm, mm/s, s): start, cruise, end speeds and phase times.

    ``axes_r``: X Y Z E per mm of the move (n, 4); ``move_d``: the move's length (XYZ, or |E| for an
    extrude-only move); ``kinematic``: False for extrude-only moves.
    """

    moves: MoveTable
    move_d: np.ndarray
    axes_r: np.ndarray
    accel: np.ndarray
    kinematic: np.ndarray
    max_cruise_v2: np.ndarray
    max_start_v2: np.ndarray
    start_v: np.ndarray
    cruise_v: np.ndarray
    end_v: np.ndarray
    accel_t: np.ndarray
    cruise_t: np.ndarray
    decel_t: np.ndarray

    @property
    def move_time(self) -> np.ndarray:
        return self.accel_t + self.cruise_t + self.decel_t

    @property
    def duration(self) -> float:
        """Total time of the moves (s), extrude-only moves included."""
        return float(self.move_time.sum())

    @property
    def motion_time(self) -> float:
        """Time of the kinematic (XYZ) moves (s)."""
        return float(self.move_time[self.kinematic].sum())


def _move_setup(t: MoveTable) -> dict[str, np.ndarray]:
    """Klipper's ``Move.__init__`` plus the extruder's ``check_move``, for every row."""
    s = t.settings
    axes_d = t.end - t.start
    move_d = np.sqrt(axes_d[:, 0] * axes_d[:, 0] + axes_d[:, 1] * axes_d[:, 1] + axes_d[:, 2] * axes_d[:, 2])
    kinematic = move_d >= MIN_MOVE_MM
    axes_d[~kinematic, :3] = 0.0
    move_d = np.where(kinematic, move_d, np.abs(axes_d[:, 3]))
    accel = np.where(kinematic, t.accel, EXTRUDE_ONLY_ACCEL)
    velocity = np.where(kinematic, np.minimum(t.speed, t.max_velocity), t.speed)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = np.where(move_d > 0, 1.0 / move_d, 0.0)
    axes_r = axes_d * inv[:, None]
    max_cruise_v2 = velocity**2
    smooth_delta = 2.0 * move_d * t.smoothing_accel
    # The extruder's check_move: extrude-only moves and retracting moves get its own limits.
    limited = (axes_d[:, 3] != 0) & (((axes_d[:, 0] == 0) & (axes_d[:, 1] == 0)) | (axes_r[:, 3] < 0))
    if limited.any():
        with np.errstate(divide="ignore"):
            inv_r = 1.0 / np.abs(axes_r[:, 3])
        v_lim = s.extrude_only_velocity * inv_r
        a_lim = s.extrude_only_accel * inv_r
        slower = limited & (v_lim**2 < max_cruise_v2)
        max_cruise_v2 = np.where(slower, v_lim**2, max_cruise_v2)
        accel = np.where(limited, np.minimum(accel, a_lim), accel)
    delta_v2 = 2.0 * move_d * accel
    smooth_delta = np.where(limited, np.minimum(smooth_delta, delta_v2), smooth_delta)
    return dict(move_d=move_d, axes_r=axes_r, accel=accel, kinematic=kinematic, max_cruise_v2=max_cruise_v2,
                delta_v2=delta_v2, smooth_delta=smooth_delta)


def _junction_caps(t: MoveTable, m: dict[str, np.ndarray]) -> np.ndarray:
    """The junction caps of Klipper's ``calc_junction`` that do not depend on the look-ahead
    (move k's start, after move k-1): every term but ``prev.max_start_v2 + prev.delta_v2``.
    NaN marks a junction with an extrude-only move (the start speed stays 0)."""
    n = len(t)
    legacy = t.settings.lookahead == "legacy"
    cap = np.full(n, np.nan)
    if n < 2:
        return cap
    r, pr = m["axes_r"][1:], m["axes_r"][:-1]
    acc, pacc = m["accel"][1:], m["accel"][:-1]
    jd, pjd = t.junction_deviation[1:], t.junction_deviation[:-1]
    mc, pmc = m["max_cruise_v2"][1:], m["max_cruise_v2"][:-1]
    diff_r = r[:, 3] - pr[:, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        extruder_v2 = np.where(diff_r != 0, (t.settings.instant_corner_velocity / np.abs(diff_r)) ** 2, mc)
    cos_t = -(r[:, 0] * pr[:, 0] + r[:, 1] * pr[:, 1] + r[:, 2] * pr[:, 2])
    base = np.minimum(np.minimum(mc, pmc), extruder_v2)
    with np.errstate(divide="ignore", invalid="ignore"):
        if legacy:
            c = np.maximum(cos_t, -0.999999)
            sin_d2 = np.sqrt(0.5 * (1.0 - c))
            r_jd = sin_d2 / (1.0 - sin_d2)
            tan_d2 = sin_d2 / np.sqrt(0.5 * (1.0 + c))
            cent = 0.5 * m["move_d"][1:] * tan_d2 * acc
            pcent = 0.5 * m["move_d"][:-1] * tan_d2 * pacc
            v2 = np.minimum.reduce([r_jd * jd * acc, r_jd * pjd * pacc, cent, pcent, base])
            v2 = np.where(cos_t > 0.999999, 0.0, v2)
        else:
            base = np.minimum(base, NO_JUNCTION_LIMIT)
            sin_d2 = np.sqrt(np.maximum(0.5 * (1.0 - cos_t), 0.0))
            cos_d2 = np.sqrt(np.maximum(0.5 * (1.0 + cos_t), 0.0))
            oms = 1.0 - sin_d2
            bends = (oms > 0) & (cos_d2 > 0)
            r_jd = sin_d2 / oms
            q = 0.25 * sin_d2 / cos_d2
            lim = np.minimum.reduce([r_jd * jd * acc, r_jd * pjd * pacc, m["delta_v2"][1:] * q,
                                     m["delta_v2"][:-1] * q])
            v2 = np.where(bends, np.minimum(base, lim), base)
    both = m["kinematic"][1:] & m["kinematic"][:-1]
    cap[1:] = np.where(both, v2, np.nan)
    return cap


def junction_limits(t: MoveTable) -> np.ndarray:
    """Each move's largest squared start speed (mm^2/s^2) by the junction rules alone, before the
    look-ahead (both moves' cruise caps included; NaN at the first move and where a junction
    involves an extrude-only move)."""
    return _junction_caps(t, _move_setup(t))

def plan(t: MoveTable) -> Plan:
    """Klipper's look-ahead over ``t``: rest at the start, at every forced stop and at the end."""
    n = len(t)
    m = _move_setup(t)
    legacy = t.settings.lookahead == "legacy"
    cap = _junction_caps(t, m)
    stops = t.stop_before.nonzero()[0].tolist()
    if not stops or stops[0] != 0:
        stops = [0, *stops]
    bounds = stops + [n]
    kern = load_kernel()
    lib = None if legacy else kern
    if kern is not None:  # (arrays only: a long file's lists of floats would take ~5x their memory)
        delta, smooth, max_cruise = (np.ascontiguousarray(m[k], dtype=float)
                                     for k in ("delta_v2", "smooth_delta", "max_cruise_v2"))
        max_start, max_smooth = np.zeros(n), np.zeros(n)
        kern.junction_forward(n, np.ascontiguousarray(cap, dtype=float), delta, smooth,
                              np.ascontiguousarray(t.stop_before, dtype=np.uint8), max_start, max_smooth)
    else:
        delta, smooth, max_cruise = (m[k].tolist() for k in ("delta_v2", "smooth_delta", "max_cruise_v2"))
        max_start, max_smooth = _junction_forward(cap.tolist(), delta, smooth, t.stop_before)
    if lib is not None:  # the compiled flush (the same operations as _flush_current)
        rows = [np.ascontiguousarray(x, dtype=float) for x in (delta, smooth, max_start, max_smooth, max_cruise)]
        s2, c2, e2, decided = np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n, np.uint8)
        for a, b in zip(bounds[:-1], bounds[1:]):
            if b > a:
                lib.flush_current(b - a, *(x[a:b] for x in rows), s2[a:b], c2[a:b], e2[a:b], decided[a:b])
    else:
        delta, smooth, max_cruise, max_start, max_smooth = (
            x.tolist() if isinstance(x, np.ndarray) else x for x in (delta, smooth, max_cruise, max_start, max_smooth))
        start2, cruise2, end2 = [0.0] * n, [0.0] * n, [0.0] * n
        flush = _flush_legacy if legacy else _flush_current
        for a, b in zip(bounds[:-1], bounds[1:]):
            if b > a:
                flush(range(a, b), delta, smooth, max_start, max_smooth, max_cruise, start2, cruise2, end2)
        s2, c2, e2 = np.array(start2), np.array(cruise2), np.array(end2)
    accel = m["accel"]
    half_inv = 0.5 / accel
    accel_d = (c2 - s2) * half_inv
    decel_d = (c2 - e2) * half_inv
    cruise_d = m["move_d"] - accel_d - decel_d
    sv, cv, ev = np.sqrt(s2), np.sqrt(c2), np.sqrt(e2)
    with np.errstate(divide="ignore", invalid="ignore"):
        accel_t = accel_d / ((sv + cv) * 0.5)
        cruise_t = cruise_d / cv
        decel_t = decel_d / ((ev + cv) * 0.5)
    return Plan(t, m["move_d"], m["axes_r"], accel, m["kinematic"], m["max_cruise_v2"], np.array(max_start),
                sv, cv, ev, accel_t, cruise_t, decel_t)


def _junction_forward(cap: list, delta: list, smooth: list, stop_before) -> tuple[list, list]:
    """calc_junction's forward recurrence: each move's max_start_v2 and smoothed (mcr) start."""
    n = len(cap)
    max_start = [0.0] * n
    max_smooth = [0.0] * n
    for k in range(n):
        if stop_before[k] or k == 0 or cap[k] != cap[k]:  # NaN: junction with an extrude-only move
            continue
        v2 = min(cap[k], max_start[k - 1] + delta[k - 1])
        max_start[k] = v2
        max_smooth[k] = min(v2, max_smooth[k - 1] + smooth[k - 1])
    return max_start, max_smooth


def _flush_current(idx: range, delta, smooth, max_start, max_smooth, max_cruise, start2, cruise2, end2) -> None:
    """The current look-ahead flush of one stretch (rest after its last move)."""
    info = []
    next_start = next_smooth = peak = 0.0
    pending = 0
    for i in reversed(idx):
        reachable = next_start + delta[i]
        s_v2 = min(max_start[i], reachable)
        c_v2 = None
        pending += 1
        reach_smooth = next_smooth + smooth[i]
        sm_v2 = min(max_smooth[i], reach_smooth)
        if sm_v2 < reach_smooth:
            if sm_v2 + smooth[i] > next_smooth or pending > 1:
                peak = (sm_v2 + reach_smooth) * 0.5
            c_v2 = min((s_v2 + reachable) * 0.5, max_cruise[i], peak)
            pending = 0
        info.append((i, s_v2, c_v2, next_start))
        next_start, next_smooth = s_v2, sm_v2
    prev_cruise = 0.0
    for i, s_v2, c_v2, e_v2 in reversed(info):
        if c_v2 is None:
            c_v2 = min(prev_cruise, s_v2)
        start2[i], cruise2[i], end2[i] = min(s_v2, c_v2), c_v2, min(e_v2, c_v2)
        prev_cruise = c_v2


def _flush_legacy(idx: range, delta, smooth, max_start, max_smooth, max_cruise, start2, cruise2, end2) -> None:
    """The legacy (max_accel_to_decel) look-ahead flush of one stretch."""
    delayed: list[tuple[int, float, float]] = []
    next_end = next_smooth = peak = 0.0
    for i in reversed(idx):
        reachable = next_end + delta[i]
        s_v2 = min(max_start[i], reachable)
        reach_smooth = next_smooth + smooth[i]
        sm_v2 = min(max_smooth[i], reach_smooth)
        if sm_v2 < reach_smooth:
            if sm_v2 + smooth[i] > next_smooth or delayed:
                peak = min(max_cruise[i], (sm_v2 + reach_smooth) * 0.5)
                if delayed:
                    mc = peak
                    for j, ms, me in reversed(delayed):
                        mc = min(mc, ms)
                        start2[j], cruise2[j], end2[j] = min(ms, mc), mc, min(me, mc)
                    delayed.clear()
            c_v2 = min((s_v2 + reachable) * 0.5, max_cruise[i], peak)
            start2[i], cruise2[i], end2[i] = min(s_v2, c_v2), c_v2, min(next_end, c_v2)
        else:
            delayed.append((i, s_v2, next_end))
        next_end, next_smooth = s_v2, sm_v2
