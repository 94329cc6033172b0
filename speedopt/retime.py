"""Re-time a slicer's G-code so that the print is as fast as the drives allow.

``retime_gcode(lines)`` reads G-code (mm, mm/min; the bed origin is the machine origin, shifted
by ``offset`` in metres), turns every print chain into a corner-blended path within
``tolerance`` (m) and times it with windowed time-optimal topp (force, power, velocity and
acceleration limits; :mod:`speedopt.timing.windows`), plans every travel as a jerk-limited
ruckig motion (:mod:`speedopt.timing.travel`), and writes the G-code back with a feed rate per
piece of each move (:func:`speedopt.paths.gcode_writer.write_retimed`).  Every timing is
re-checked with the exact inverse dynamics.

Timing model of the output:

* print chains and travels start and end at rest (the slicer's own joins are kept: a chain
  ends where the slicer travels, retracts or issues a command that is not motion-neutral);
* a move is split into pieces where the optimal speed changes by more than ``split_fraction``;
  each piece gets ``F = piece length / piece time`` (mm/min) along the *original* G-code move,
  so the sum of the pieces' times is the optimised time of that move (blends included); G2/G3
  arcs keep one piece (split, they would become chords off the arc);
* retractions and other E-only moves take the time their own F implies, ``|E| / F``, and leave
  their line untouched; F-only moves take no time; dwell (G4) and heating waits are not counted.

The estimate in the header and the report is the sum of these times.  Everything inside is SI;
mm and mm/min appear only at the G-code boundary and in the report's ``_mm`` fields.
"""

from __future__ import annotations

import math
import shutil
import sys
import tempfile
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, TextIO

import numpy as np
from tqdm import tqdm

from . import __version__
from .blas import single_threaded_blas
from .errors import SpeedoptError
from .machine import Limits, Machine, reference_machine
from .paths.base import PathSource, ToolPath
from .paths.blend import CHAIN_SAFE_COMMANDS, DEFAULT_TOLERANCE, blend_corners, line_path
from .paths.gcode import GcodeError, Item, Move, Passthrough, arc_sweep, parse_gcode, slicer_estimate_s
from .paths.gcode_writer import OutputError, RetimedWriter, atomic_output
from .timing import default_limits
from .timing.check import LimitCheck
from .timing.trajectory import CSV_COLUMNS, Trajectory
from .timing.travel import plan_travels, rest_time
from .timing.windows import (
    Carry,
    UnreachableError,
    Window,
    WindowedTiming,
    WindowSettings,
    assert_reachable,
    time_at,
)

__all__ = ["RetimeReport", "UnreachableError", "retime_gcode", "retime_file"]

SPLIT_FRACTION = 0.2  # a move is split where the optimal speed changes by more than this
MIN_PIECE_MM = 0.5  # ... but no piece is shorter than this (mm)
MAX_PIECES = 16  # ... and no move has more pieces than this
CSV_ROWS = 20000  # the drive-trajectory CSV is decimated to at most this many rows
CSV_DT0 = 1e-3  # s: initial CSV sample interval (doubled whenever the rows would exceed CSV_ROWS)
TRAVEL_CHECK_SPACING = 2e-3  # m: travel lines are checked for reachability this often
TRAVEL_BATCH = 64  # travels planned together


@dataclass
class RetimeReport:
    """What a re-timing found.  ``as_json()`` is the JSON report (seconds, N, W, mm)."""

    file: str | None
    machine: str
    moves: int = 0
    duration_s: float = 0.0
    slicer_estimate_s: float | None = None
    peak_force_N: list[float] = field(default_factory=lambda: [0.0] * 4)
    peak_power_W: list[float] = field(default_factory=lambda: [0.0] * 4)
    max_blend_deviation_mm: float = 0.0
    by_feature: dict[str, float] = field(default_factory=dict)
    chains: int = 0
    travels: int = 0
    retractions: int = 0
    windows: int = 0
    fallbacks: int = 0  # windows whose entry speed had to be lowered (see timing.windows)
    grid_points: int = 0
    tolerance_mm: float = DEFAULT_TOLERANCE * 1e3
    limits: dict[str, float | None] = field(default_factory=dict)
    trajectories: list[tuple[str, float, Trajectory]] = field(default_factory=list, repr=False)

    def as_json(self) -> dict[str, Any]:
        """The report as JSON-ready data (``trajectories`` left out)."""
        out = {
            "file": self.file,
            "machine": self.machine,
            "moves": self.moves,
            "duration_s": self.duration_s,
            "peak_force_N": list(self.peak_force_N),
            "peak_power_W": list(self.peak_power_W),
            "max_blend_deviation_mm": self.max_blend_deviation_mm,
            "by_feature": dict(self.by_feature),
            "chains": self.chains,
            "travels": self.travels,
            "retractions": self.retractions,
            "windows": self.windows,
            "fallbacks": self.fallbacks,
            "grid_points": self.grid_points,
            "tolerance_mm": self.tolerance_mm,
            "limits": dict(self.limits),
        }
        if self.slicer_estimate_s is not None:
            out["slicer_estimate_s"] = self.slicer_estimate_s
        return out

    def _add_check(self, check: LimitCheck) -> None:
        self.peak_force_N = np.maximum(self.peak_force_N, check.peaks["force"]).tolist()
        self.peak_power_W = np.maximum(self.peak_power_W, check.peaks["power"]).tolist()

    def _add_time(self, feature: str, seconds: float) -> None:
        self.by_feature[feature] = self.by_feature.get(feature, 0.0) + seconds
        self.duration_s += seconds


class _MovePath(ToolPath):
    """A path of one G-code move whose source is the move's file and line."""

    def __init__(self, inner: ToolPath, file: str, line: int):
        self.inner, self.file, self.line = inner, file, line
        self.name = f"{file}, line {line}"

    @property
    def length(self) -> float:
        return self.inner.length

    def evaluate(self, s: np.ndarray, order: int = 0) -> np.ndarray:
        return self.inner.evaluate(s, order)

    def breakpoints(self) -> np.ndarray:
        return self.inner.breakpoints()

    def source(self, s: float) -> PathSource:
        return PathSource(self.file, self.line)


class _CsvSink:
    """Drive-trajectory rows on a global time grid k * dt, decimated to at most ``max_rows``."""

    def __init__(self, max_rows: int = CSV_ROWS):
        self.max_rows, self.dt = max(2, max_rows), CSV_DT0
        self.k: list[np.ndarray] = []
        self.rows: list[np.ndarray] = []
        self.count = 0

    def add(self, traj: Trajectory, t_global0: float, t_local0: float = 0.0, t_local1: float | None = None) -> None:
        t1 = traj.duration if t_local1 is None else t_local1
        g0, g1 = t_global0 + t_local0, t_global0 + t1
        k = np.arange(math.ceil(g0 / self.dt - 1e-9), math.floor(g1 / self.dt - 1e-9) + 1)
        if len(k) == 0:
            return
        table = traj.sample(k * self.dt - t_global0).table()
        table[:, 0] = k * self.dt
        self.k.append(k)
        self.rows.append(table)
        self.count += len(k)
        while self.count > self.max_rows:
            self.dt *= 2
            keep = [kk % 2 == 0 for kk in self.k]
            self.k = [kk[m] // 2 for kk, m in zip(self.k, keep, strict=True)]
            self.rows = [r[m] for r, m in zip(self.rows, keep, strict=True)]
            self.count = sum(len(kk) for kk in self.k)

    def table(self) -> np.ndarray:
        return np.vstack(self.rows) if self.rows else np.zeros((0, len(CSV_COLUMNS)))


def _move_length_mm(m: Move) -> float:
    """Length of the original move as the printer measures it for F: XYZ in mm (A in degrees if
    only A moves)."""
    if m.arc is None:
        d = math.dist(m.start, m.end)
    else:
        (cx, cy), cw = m.arc
        sweep = abs(arc_sweep(m.start, m.end, (cx, cy), cw))
        r0 = math.hypot(m.start[0] - cx, m.start[1] - cy)
        r1 = math.hypot(m.end[0] - cx, m.end[1] - cy)
        d = math.hypot(0.5 * (r0 + r1) * sweep, m.end[2] - m.start[2])
    if d > 0:
        return d * 1e3
    return abs(math.degrees(m.theta_end - m.theta_start))


def _pieces(a: float, b: float, s: np.ndarray, sd: np.ndarray, split_fraction: float, min_piece: float,
            max_pieces: int) -> list[float]:
    """Cut positions (m) of [a, b]: where sd changed by more than split_fraction since the last cut."""
    lo, hi = np.searchsorted(s, a, "right"), np.searchsorted(s, b, "left")
    cuts: list[float] = []
    if hi > lo and max_pieces > 1:
        ref = float(np.interp(a, s, sd))
        last = a
        for si, vi in zip(s[lo:hi].tolist(), sd[lo:hi].tolist(), strict=True):
            if si - last >= min_piece and b - si >= min_piece and abs(vi - ref) > split_fraction * max(ref, vi):
                cuts.append(si)
                last, ref = si, vi
                if len(cuts) == max_pieces - 1:
                    break
    cuts.append(b)
    return cuts


def _timing_entry(m: Move, a: float, b: float, cuts: list[float], times: np.ndarray) -> list[tuple[float, float]]:
    """[(fraction, F mm/min)] for a move occupying [a, b] (m) cut at ``cuts`` with times at a and cuts."""
    length_mm = _move_length_mm(m)
    out, prev_f = [], 0.0
    for n, c in enumerate(cuts):
        f = 1.0 if n == len(cuts) - 1 else (c - a) / (b - a)
        dt = float(times[n + 1] - times[n])
        piece_mm = (f - prev_f) * length_mm
        feed = piece_mm / dt * 60.0 if dt > 0 else 6e5
        out.append((f, max(feed, 1e-9)))
        prev_f = f
    return out


CHAIN_PART_MOVES = 2000  # a print chain is timed in parts of about this many moves (memory bound)


class _ChainTimer:
    """Times one print chain window by window, fed whole or in parts of CHAIN_PART_MOVES moves.

    A part's path is blended from the first move that the previous part did not finish with
    (so every corner is blended exactly as in the whole chain); its geometry is the chain's only
    up to its last move's start, so the previous part's timing stops there and hands its speed
    and last kept window on (:class:`~speedopt.timing.windows.Carry`): the speed is carried
    across the cut, not a stop.  Moves are finalised as soon as their interval is timed and the
    profile is kept only from the first unfinished move on, so memory is bounded by a part plus
    a window, not by the chain (a spiral vase is one chain).
    """

    def __init__(self, rt: _Retimer, feature: str | None):
        self.rt, self.feature = rt, feature
        self.moves: list[Move] = []  # unfinished moves and those the next part's path starts with
        self.iv = np.zeros((0, 2))  # their intervals along the chain (m); NaN while unknown
        self.j = 0  # index in moves of the next move to finalise
        self.p0 = 0  # index in moves where the next part's path starts
        self.carry: Carry | None = None
        self.anchor = 0.0  # chain position of the end of moves[p0]'s interval
        self.S, self.T, self.V = np.zeros(0), np.zeros(0), np.zeros(0)  # profile: chain s, time, speed
        self.piece, self.piece_t0, self.piece_end = -1, rt.t, rt.t

    @property
    def open_line(self) -> float:
        return self.moves[self.j].line if self.j < len(self.moves) else math.inf

    def add(self, moves: list[Move], more: bool) -> None:
        self.moves.extend(moves)
        self.iv = np.vstack([self.iv, np.full((len(moves), 2), np.nan)])
        self.rt.bar.update(len(moves))
        if more:
            st = self.rt.settings
            waiting = self.moves[self.p0:]
            if len(waiting) < CHAIN_PART_MOVES or \
                    sum(math.dist(m.start, m.end) for m in waiting) < 2 * (st.window + st.lookahead):
                return  # too little new geometry for a part yet
        self._time(more)

    def _time(self, more: bool) -> None:
        rt, rep = self.rt, self.rt.report
        moves = self.moves[self.p0:]
        path = blend_corners([rt._shift(m) for m in moves], rt.tolerance, file=rt.file)
        rep.max_blend_deviation_mm = max(rep.max_blend_deviation_mm, path.max_deviation_m * 1e3)
        ivl = path.intervals
        if self.carry is None:
            offset, start, first = 0.0, 0.0, 0
        else:  # the first move keeps the previous part's interval (that path saw its start corner)
            offset = self.anchor - float(ivl[0, 1])
            start, first = min(max(self.carry.s - offset, 0.0), path.length), 1
        self.iv[self.p0 + first:] = ivl[first:] + offset
        wt = WindowedTiming(path, rt.machine, rt.limits, rt.settings, move_intervals=ivl)
        wt.offset = offset
        valid_end = float(ivl[-1, 0]) if more else None
        if self.carry is not None:
            self.piece = 0  # this part's first piece continues the previous part's last one
        end = offset + path.length
        gen = wt.pieces(path.cusps, start, self.carry, valid_end)
        result = None
        while True:
            try:
                index, win = next(gen)
            except StopIteration as stop:
                result = stop.value
                break
            self._window(index, win, last=not more and win.s1 + win.offset >= end - 1e-12)
        rep.windows += wt.windows_solved
        rep.fallbacks += wt.fallbacks
        rep.grid_points += wt.grid_points
        rt.t = self.piece_end
        if not more:
            return
        self.carry = result
        # The next part's path starts at the last move with length before the one holding the
        # carry point, so that the corners from that point on are blended as in this part.
        c = result.s
        iv = self.iv[self.p0:]
        with np.errstate(invalid="ignore"):
            moving = iv[:, 1] > iv[:, 0]
            holding = np.flatnonzero(moving & (iv[:, 0] <= c) & (iv[:, 1] > c))
            before = np.flatnonzero(moving)
        p = self.p0
        if len(holding):
            i = self.p0 + int(holding[0])
            prior = self.p0 + before[self.p0 + before < i]
            if len(prior):
                p = int(prior[-1])
        self.p0 = p
        self.anchor = float(self.iv[p, 1])
        drop = min(self.j, self.p0)
        if drop:
            del self.moves[:drop]
            self.iv = self.iv[drop:]
            self.j -= drop
            self.p0 -= drop

    def _window(self, index: int, win: Window, last: bool) -> None:
        rt, rep = self.rt, self.rt.report
        if index != self.piece:
            self.piece, self.piece_t0 = index, self.piece_end
        t_abs = self.piece_t0 + win.t
        self.piece_end = float(t_abs[-1])
        s = win.s + win.offset
        S = self.S
        skip = 0
        if len(S) and abs(S[-1] - s[0]) <= 1e-12:  # the join point is in both windows
            skip = 1
        self.S, self.T, self.V = (np.concatenate([old, new[skip:]])
                                  for old, new in ((S, s), (self.T, t_abs), (self.V, win.sd)))
        rep._add_check(win.check)
        t0 = float(self.piece_t0 + win.t_start)
        if rt.csv is not None:
            rt.csv.add(win.trajectory, t0)
        if rt.keep:
            rep.trajectories.append(("print", t0, win.trajectory))
        s1 = win.s1 + win.offset
        moves, iv = self.moves, self.iv
        while self.j < len(moves) and (iv[self.j, 1] <= s1 + 1e-12 or last):
            rt._finalise(moves[self.j], float(iv[self.j, 0]), float(iv[self.j, 1]), self.S, self.T, self.V,
                         self.feature)
            self.j += 1
        if self.j < len(moves) and math.isfinite(iv[self.j, 0]):  # keep the profile from the next unfinished move
            cut = max(0, int(np.searchsorted(self.S, iv[self.j, 0], "right")) - 1)
            self.S, self.T, self.V = self.S[cut:], self.T[cut:], self.V[cut:]


class _Retimer:
    def __init__(self, machine: Machine, limits: Limits, tolerance: float, file: str,
                 offset: tuple[float, float, float], settings: WindowSettings, split_fraction: float,
                 min_piece: float, max_pieces: int, csv: _CsvSink | None, keep: bool, report: RetimeReport,
                 bar: tqdm):
        self.machine, self.limits, self.tolerance, self.file = machine, limits, tolerance, file
        self.offset = tuple(float(v) for v in offset)
        self.settings, self.split, self.min_piece, self.max_pieces = settings, split_fraction, min_piece, max_pieces
        self.csv, self.keep, self.report, self.bar = csv, keep, report, bar
        self.timing: dict[int, list[tuple[float, float]]] = {}
        self._travels: list[tuple[Move, ToolPath]] = []
        self._chain: _ChainTimer | None = None
        self.t = 0.0  # s: time since the start of the print

    def _shift(self, m: Move) -> Move:
        if not any(self.offset):
            return m
        ox, oy, oz = self.offset
        arc = None if m.arc is None else ((m.arc[0][0] + ox, m.arc[0][1] + oy), m.arc[1])
        return replace(m, start=(m.start[0] + ox, m.start[1] + oy, m.start[2] + oz),
                       end=(m.end[0] + ox, m.end[1] + oy, m.end[2] + oz), arc=arc)

    # --- print chains ----------------------------------------------------------------------

    def chain(self, moves: list[Move], more: bool = False) -> None:
        """Time a print chain, or the next part of one (``more``: further parts follow)."""
        if self._chain is None:
            self._chain = _ChainTimer(self, None)
            self.report.chains += 1
        try:
            self._chain.add(moves, more)
        except SpeedoptError:
            self.flush()  # an earlier travel of the batch may fail too: report the first bad line
            raise
        if not more:
            self._chain = None

    @property
    def open_line(self) -> float:
        """The first line of a chain in progress whose timing is not final yet (inf: none)."""
        return self._chain.open_line if self._chain is not None else math.inf

    def _finalise(self, m: Move, a: float, b: float, S: np.ndarray, T: np.ndarray, V: np.ndarray,
                  feature: str | None) -> None:
        if b <= a or len(S) < 2:
            return  # zero-length moves (F-only) keep their line and take no time
        # An arc keeps one piece (and stays a G2/G3): split, it would become chords off the arc.
        cuts = [b] if m.arc is not None else _pieces(a, b, S, V, self.split, self.min_piece, self.max_pieces)
        times = time_at(S, T, V, np.array([a, *cuts]))
        self.timing[m.line] = _timing_entry(m, a, b, cuts, times)
        self.report._add_time(feature or m.feature or "unknown", float(times[-1] - times[0]))

    # --- travels and retractions -----------------------------------------------------------

    def travel(self, m: Move) -> None:
        rep = self.report
        rep.travels += 1
        if m.is_zero_length and m.arc is None:
            self.bar.update(1)
            return  # F-only: no motion, no time
        sm = self._shift(m)
        if m.arc is not None:  # an arc travel: time it like a print chain of one move
            _ChainTimer(self, "travel").add([m], more=False)
            return
        path = _MovePath(line_path(sm.start, sm.end, sm.theta_start, sm.theta_end), self.file, m.line)
        n = max(2, int(math.ceil(path.length / TRAVEL_CHECK_SPACING)) + 1)
        assert_reachable(path, self.machine, np.linspace(0.0, path.length, n))
        self._travels.append((m, path))
        # Travels are independent rest-to-rest motions: plan them in batches (one set of CasADi
        # calls per batch), unless the time line must be known at once (CSV, kept trajectories).
        if len(self._travels) >= TRAVEL_BATCH or self.csv is not None or self.keep:
            self.flush()

    def flush(self) -> None:
        """Plan the pending travels."""
        batch, self._travels = self._travels, []
        if not batch:
            return
        rep = self.report
        for (m, path), res in zip(batch, plan_travels([p for _, p in batch], self.machine, self.limits),
                                  strict=True):
            law = res.law
            cuts = _travel_cuts(law, path.length, self.split, self.min_piece, self.max_pieces)
            times = np.array([0.0] + [law.time_at(c) for c in cuts[:-1]] + [law.duration])
            self.timing[m.line] = _timing_entry(m, 0.0, path.length, cuts, times)
            rep._add_check(res.check)
            if self.csv is not None:
                self.csv.add(res.trajectory, self.t)
            if self.keep:
                rep.trajectories.append(("travel", self.t, res.trajectory))
            rep._add_time("travel", res.duration)
            self.t += res.duration
        self.bar.update(len(batch))

    def retract(self, m: Move) -> None:
        seconds = rest_time(m.e_delta, m.feed)
        if not math.isfinite(seconds):  # a positive F so tiny that |E| / F overflows
            raise GcodeError(f"F {m.feed:g} mm/min is too small: this E-only move would take forever", m.line,
                             self.file)
        self.report.retractions += 1
        self.report._add_time("retract", seconds)
        self.t += seconds
        self.bar.update(1)


def _travel_cuts(law, length: float, split: float, min_piece: float, max_pieces: int) -> list[float]:
    """Cut positions of a travel: the ruckig profile sampled densely, split like a print move."""
    t = np.linspace(0.0, law.duration, 33)
    s, sd, _ = law.state(t)
    s = np.maximum.accumulate(np.clip(s, 0.0, length))
    return _pieces(0.0, length, s, sd, split, min_piece, max_pieces)


def _format_duration(seconds: float) -> str:
    if not math.isfinite(seconds):
        return str(seconds)
    s = int(round(seconds))
    d, s = divmod(s, 86400)
    h, s = divmod(s, 3600)
    m, s = divmod(s, 60)
    return (f"{d}d " if d else "") + (f"{h}h " if h or d else "") + f"{m}m {s}s"


def header_lines(report: RetimeReport) -> list[str]:
    """The comment lines speedopt puts at the top of a re-timed file."""
    est = report.slicer_estimate_s
    slicer = f"; slicer estimate {_format_duration(est)} ({est:.0f} s)" if est is not None else ""
    return [f"; re-timed by speedopt {__version__} for machine {report.machine!r} "
            f"(blend tolerance {report.tolerance_mm:g} mm, every limit re-checked with the exact inverse dynamics)",
            f"; speedopt estimated printing time = {_format_duration(report.duration_s)} "
            f"({report.duration_s:.1f} s){slicer}"]


def _count_moves(lines: list[str]) -> int:
    n = 0
    for line in lines:
        head = line.lstrip()[:3].upper()
        if head.startswith(("G0", "G1", "G2", "G3")) and (len(head) < 3 or not head[2].isdigit()):
            n += 1
    return n


class _EstimateLines:
    """Pass lines through, keeping the few comment lines where slicers state their time estimate."""

    def __init__(self, lines: Iterable[str], keep: int = 1000):
        self.source, self.keep, self.kept = lines, keep, []

    def __iter__(self) -> Iterator[str]:
        kept = self.kept
        for raw in self.source:
            if raw.startswith(";") and len(kept) < self.keep and "time" in raw.lower():
                kept.append(raw.rstrip("\r\n"))
            yield raw

    def estimate(self) -> float | None:
        return slicer_estimate_s(self.kept)


def _chain_parts(items: Iterable[Item], part: int) -> Iterator[tuple[str, Any, bool]]:
    """:func:`~speedopt.paths.blend.chains` with long print chains handed out in parts:
    ``(kind, moves or move, more)``; ``more`` is True while further parts of the same chain follow
    (the last part may then be empty)."""
    chain: list[Move] = []  # moves of the current chain not handed out yet
    last: Move | None = None  # the chain's last extrusion (None: no chain)
    pending: list[Move] = []  # zero-length travels that join the chain if it goes on

    def close() -> Iterator[tuple[str, Any, bool]]:
        nonlocal chain, last, pending
        if last is not None:
            yield "print", chain, False
        for m in pending:
            yield "travel", m, False
        chain, last, pending = [], None, []

    for item in items:
        if isinstance(item, Passthrough):
            if item.command is not None and item.command not in CHAIN_SAFE_COMMANDS:
                yield from close()
            continue
        if item.kind == "extrude":
            if last is not None and item.start == last.end and item.theta_start == last.theta_end:
                chain.extend(pending)
                pending = []
                chain.append(item)
            else:
                yield from close()
                chain = [item]
            last = item
            if len(chain) >= part:
                yield "print", chain, True
                chain = []
        elif item.kind == "travel" and item.is_zero_length and last is not None:
            pending.append(item)
        else:
            yield from close()
            yield item.kind, item, False
    yield from close()


class _Stream:
    """One pass over the G-code: chains are timed one by one and written as soon as they are.

    Items read from the parser wait in ``buf`` until every move before them has its final timing
    (its chain was timed, its travel batch planned); then they go through the writer and are
    dropped, together with their timing entries.  Memory is bounded by one chain (plus at most a
    batch of pending travels), not by the file.
    """

    def __init__(self, rt: _Retimer, emit: Callable[[str], None]):
        self.rt, self.emit = rt, emit
        self.buf: deque[Item] = deque()
        self.writer = RetimedWriter()
        self.done_line = 0  # every move up to this line has been given to the retimer

    def _record(self, items: Iterable[Item]) -> Iterator[Item]:
        for item in items:
            if not self.buf and isinstance(item, Passthrough):
                self._write(item, None)  # nothing before it is waiting
            else:
                self.buf.append(item)
            yield item

    def _write(self, item: Item, pieces: list[tuple[float, float]] | None) -> None:
        for line in self.writer.lines(item, pieces):
            self.emit(line)

    def _drain(self) -> None:
        rt, buf = self.rt, self.buf
        blocked = min(rt._travels[0][0].line if rt._travels else math.inf, rt.open_line)
        while buf:
            item = buf[0]
            pieces = None
            if isinstance(item, Move):
                if item.line > self.done_line or item.line >= blocked:
                    break
                pieces = rt.timing.pop(item.line, None)
            buf.popleft()
            self._write(item, pieces)

    def run(self, items: Iterable[Item]) -> None:
        rt, report = self.rt, self.rt.report
        for kind, obj, more in _chain_parts(self._record(items), CHAIN_PART_MOVES):
            if kind == "print":
                report.moves += len(obj)
                rt.chain(obj, more)
                if obj:
                    self.done_line = obj[-1].line
            else:
                report.moves += 1
                rt.travel(obj) if kind == "travel" else rt.retract(obj)
                self.done_line = obj.line
            if len(self.buf) > MAX_BUFFERED:
                rt.flush()  # pending travels hold back the output: plan them now
            self._drain()
        rt.flush()
        self.done_line = math.inf
        self._drain()


MAX_BUFFERED = 20000  # items waiting for pending travels before these are planned early


def _retime_stream(lines: Iterable[str], emit: Callable[[str], None], machine: Machine | None,
                   tolerance: float, file: str | None, *, limits: Limits | None,
                   offset: tuple[float, float, float], settings: WindowSettings | None, split_fraction: float,
                   min_piece_mm: float, max_pieces: int, csv: str | Path | TextIO | None, csv_rows: int,
                   progress: bool | None, keep_trajectories: bool, total: int | None) -> RetimeReport:
    """Re-time ``lines`` in one streaming pass, giving each output line (no header) to ``emit``."""
    machine = machine or reference_machine()
    base_limits = limits or default_limits(machine)
    name = file if file is not None else "<gcode>"
    report = RetimeReport(file=file, machine=machine.name, tolerance_mm=tolerance * 1e3,
                          limits=base_limits.as_dict())
    sink = _CsvSink(csv_rows) if csv is not None else None
    show = sys.stderr.isatty() if progress is None else progress
    source = _EstimateLines(lines)
    with single_threaded_blas(), tqdm(total=total, unit="move", desc="re-timing", file=sys.stderr,
                                       disable=not show) as bar:
        rt = _Retimer(machine, base_limits, tolerance, name, offset, settings or WindowSettings(), split_fraction,
                      min_piece_mm * 1e-3, max_pieces, sink, keep_trajectories, report, bar)
        _Stream(rt, emit).run(parse_gcode(source, name))
    report.slicer_estimate_s = source.estimate()
    if sink is not None:
        from .report import format_csv, write_csv

        if hasattr(csv, "write"):
            format_csv(CSV_COLUMNS, sink.table(), csv)
        else:
            write_csv(csv, CSV_COLUMNS, sink.table())
    return report


def retime_gcode(lines: Iterable[str], machine: Machine | None = None, tolerance: float = DEFAULT_TOLERANCE,
                 file: str | None = None, *, limits: Limits | None = None,
                 offset: tuple[float, float, float] = (0.0, 0.0, 0.0), settings: WindowSettings | None = None,
                 split_fraction: float = SPLIT_FRACTION, min_piece_mm: float = MIN_PIECE_MM,
                 max_pieces: int = MAX_PIECES, csv: str | Path | TextIO | None = None, csv_rows: int = CSV_ROWS,
                 progress: bool | None = None, keep_trajectories: bool = False) -> tuple[list[str], RetimeReport]:
    """Re-time G-code ``lines`` (str, with or without newlines) for ``machine`` (default: reference).

    ``tolerance`` (m) bounds the corner blends; ``offset`` (m) is added to G-code coordinates to
    get machine coordinates; ``limits`` default to the machine's (jerk: the machine's, for
    travels).  Returns the output lines (no newlines) and a :class:`RetimeReport`.
    ``csv`` (path or open text file) receives the drive trajectory (columns ``CSV_COLUMNS``, at
    most ``csv_rows`` rows, evenly decimated in time).  ``progress`` None shows a bar only on a TTY.
    ``keep_trajectories`` keeps every timed trajectory in ``report.trajectories`` (memory grows
    with the file; for tests and studies).  The output list is as long as the file; for files,
    :func:`retime_file` streams with bounded memory and writes the same lines.

    Raises :class:`speedopt.paths.gcode.GcodeError` / :class:`UnreachableError` /
    :class:`speedopt.errors.InfeasibleError` (all SpeedoptError) naming the file and line.
    """
    lines = [line.rstrip("\r\n") for line in lines]
    body: list[str] = []
    report = _retime_stream(lines, body.append, machine, tolerance, file, limits=limits, offset=offset,
                            settings=settings, split_fraction=split_fraction, min_piece_mm=min_piece_mm,
                            max_pieces=max_pieces, csv=csv, csv_rows=csv_rows, progress=progress,
                            keep_trajectories=keep_trajectories, total=_count_moves(lines))
    return list(_with_header(iter(body), header_lines(report))), report


def _with_header(lines: Iterator[str], header: list[str]) -> Iterator[str]:
    """Header after the slicer's "generated by" first line (tools look for it there), else first."""
    first = next(lines, None)
    if first is not None and _generated_by(first):
        yield first
        yield from header
    else:
        yield from header
        if first is not None:
            yield first
    yield from lines


def _generated_by(line: str) -> bool:
    return line.lstrip("; ").lower().startswith("generated by")


def iter_lines(path: str | Path) -> Iterator[str]:
    """The lines of a G-code file, read lazily (strict UTF-8; a bad byte raises GcodeError with its
    line), newlines removed."""
    with open(path, "rb") as f:
        for number, raw in enumerate(f, 1):
            try:
                yield raw.decode("utf-8", errors="strict").rstrip("\r\n")
            except UnicodeDecodeError as exc:
                raise GcodeError(f"not valid UTF-8 ({exc.reason} at byte {exc.start})", number, str(path)) from None


def read_lines(path: str | Path) -> list[str]:
    """The lines of a G-code file (strict UTF-8, numbered like :func:`read_gcode`), newlines removed."""
    return list(iter_lines(path))


def _copy_with_header(body: TextIO, out: TextIO, header: list[str]) -> None:
    """Copy the re-timed body to ``out`` with the header after a "generated by" first line."""
    body.seek(0)
    first = body.readline()
    if first and _generated_by(first):
        out.write(first)
        first = ""
    out.write("".join(h + "\n" for h in header) + first)
    shutil.copyfileobj(body, out, 1 << 20)


def retime_stream_to(path: str | Path, out: TextIO, **kwargs: Any) -> RetimeReport:
    """Re-time the G-code file ``path`` and write the result to the text stream ``out``.

    One streaming pass: each chain's lines go to an anonymous temporary body file (in the
    output's directory when known; the OS removes it even after a kill) as soon as the chain is
    timed; at the end the two header lines (the total time is known only then) and the body are
    copied to ``out``.  Memory stays bounded by one chain, not by the file.  ``kwargs`` are
    :func:`retime_gcode`'s.
    """
    name = kwargs.pop("file", str(path))
    where = kwargs.pop("_tmp_dir", None)
    machine = kwargs.pop("machine", None)
    tolerance = kwargs.pop("tolerance", DEFAULT_TOLERANCE)
    opts = _stream_options(kwargs)
    with open(path, "rb"):
        pass  # a missing or unreadable input fails here, before anything else
    try:
        body = tempfile.TemporaryFile("w+", encoding="utf-8", newline="\n", dir=where)
    except OSError as exc:
        raise OutputError(f"cannot create a temporary file in {where or tempfile.gettempdir()}: "
                          f"{exc.strerror or exc}") from None
    with body:
        def emit(line: str) -> None:
            try:
                body.write(line + "\n")
            except OSError as exc:
                raise OutputError(f"cannot write the temporary re-timed file for {name}: {exc.strerror or exc}; "
                                  "nothing changed") from None

        report = _retime_stream(iter_lines(path), emit, machine, tolerance, name, **opts)
        try:
            body.flush()
        except OSError as exc:
            raise OutputError(f"cannot write the temporary re-timed file for {name}: {exc.strerror or exc}; "
                              "nothing changed") from None
        _copy_with_header(body, out, header_lines(report))
    return report


def _stream_options(kwargs: dict[str, Any]) -> dict[str, Any]:
    opts = {"limits": None, "offset": (0.0, 0.0, 0.0), "settings": None, "split_fraction": SPLIT_FRACTION,
            "min_piece_mm": MIN_PIECE_MM, "max_pieces": MAX_PIECES, "csv": None, "csv_rows": CSV_ROWS,
            "progress": None, "keep_trajectories": False}
    unknown = set(kwargs) - set(opts)
    if unknown:
        raise TypeError(f"unexpected arguments: {', '.join(sorted(unknown))}")
    opts.update(kwargs)
    return {**opts, "total": None}


def retime_file(path: str | Path, output: str | Path | None = None, **kwargs: Any) -> RetimeReport:
    """Re-time the G-code file ``path`` into ``output`` (default: in place), atomically, streaming.

    The result is written to a temporary file beside the target (``.<name>.speedopt-<pid>-*.tmp``)
    and renamed over it only when it is complete: on any error, a full disk or a kill the target
    is untouched (a temporary file left by a kill is removed by the next run for that target).
    ``kwargs`` go to :func:`retime_gcode` (``machine``, ``tolerance``, ``limits``, ...).
    """
    path = Path(path)
    target = Path(output) if output is not None else path
    with open(path, "rb"):
        pass  # a missing input is reported as such, not as an unwritable output
    with atomic_output(target) as out:
        return retime_stream_to(path, out, _tmp_dir=target.parent, **kwargs)
