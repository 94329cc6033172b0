"""Timing of one print chain: a corner-blended path, windowed topp, and its moves made final.

A chain arrives whole or, when long (a spiral vase is one chain), in parts of a bounded number
of moves.  Each part's path is blended from the first move the previous part did not finish
with, so every corner is blended exactly as in the whole chain; a part's geometry is the
chain's only up to its last move's start, so its timing stops there and hands its speed and
last kept window on (:class:`~speedopt.timing.windows.Carry`): the speed is carried across the
cut, not a stop.  Moves are made final as soon as their interval is timed and the profile is
kept only from the first unfinished move on, so memory is bounded by a part plus a window.
"""

from __future__ import annotations

import math
from bisect import bisect_left
from collections.abc import Iterable
from operator import attrgetter

import numpy as np

from ..firmware.encode import ChainEncoder
from ..gcode.reader import Move
from ..paths.blend import blend_corners
from ..timing.windows import Carry, Window, WindowedTiming
from .caps import ARRAY_MIN_MOVES, CAP_NAMES, FLOW, SpeedCaps, bound_arrays
from .feeds import has_arcs, line_length_sum, shifted_all, tip_length_m
from .options import RetimeOptions
from .safe import failure_reason, is_timing_failure, time_safely
from .timeline import Timeline

JOIN_TOL = 1e-12  # m: two windows' end and start this close are the same point
_LINE = attrgetter("line")


def encoder_speed_cap(caps: SpeedCaps, m: Move) -> tuple[float, float]:
    """What the encoder needs of a move's cap (:class:`~speedopt.firmware.encode.ChainEncoder`'s
    ``speed_cap``): the cap (m/s) and, for a flow cap, the move's tip length (m; else 0)."""
    length = tip_length_m(m)
    cap, which = caps.binding(m, length)
    return cap, (length if which == FLOW else 0.0)


def encoder_speed_caps(bound: tuple[np.ndarray, np.ndarray, np.ndarray]) -> tuple[list[float], list[float]]:
    """:func:`encoder_speed_cap` of many moves from their :meth:`SpeedCaps.bindings`, the same values."""
    lengths, cap, which = bound
    return cap.tolist(), np.where(which == CAP_NAMES.index(FLOW), lengths, 0.0).tolist()


class EncoderCaps:
    """The encoder's speed cap (:func:`encoder_speed_cap`) of the moves a chain may still hand
    it, in lists in the moves' order: a run of them (:meth:`run_of`) is sliced out, without a
    dictionary by line but where the encoder asks move by move (:meth:`get`, made on first use)."""

    def __init__(self) -> None:
        self.lines: list[int] = []
        self.caps: list[float] = []
        self.lengths: list[float] = []  # m: the move's tip length where its cap is the flow's, else 0
        self._by_line: dict[int, tuple[float, float]] | None = None

    def set(self, moves: list[Move], caps: list[float], lengths: list[float]) -> None:
        """These moves' caps (m/s) and lengths, instead of the ones before."""
        self.lines, self.caps, self.lengths, self._by_line = list(map(_LINE, moves)), caps, lengths, None

    def clear(self) -> None:
        self.set([], [], [])

    def __len__(self) -> int:
        return len(self.lines)

    def get(self, line: int) -> tuple[float, float] | None:
        """The (cap, length) of the move at ``line`` (None: not known)."""
        if self._by_line is None:
            self._by_line = dict(zip(self.lines, zip(self.caps, self.lengths, strict=True), strict=True))
        return self._by_line.get(line)

    def run_of(self, moves: list[Move]) -> tuple[list[float], list[float]] | None:
        """The caps and lengths of ``moves`` where they are a run of the moves held, in order (None: not)."""
        lines = self.lines
        if not moves or not lines:
            return None
        first = bisect_left(lines, moves[0].line)  # (lines rise along a chain; checked below all the same)
        end = first + len(moves)
        if lines[first:end] != list(map(_LINE, moves)):
            return None
        return self.caps[first:end], self.lengths[first:end]


def encoder_for(options: RetimeOptions, caps_by_line: dict[int, tuple[float, float]] | EncoderCaps | None = None
                ) -> ChainEncoder | None:
    """The firmware encoder of a chain's moves (None: F pieces).  ``caps_by_line``: the
    :func:`encoder_speed_cap` of moves, by line, where the caller has them (those of the others
    are worked out when the encoder asks)."""
    if options.firmware != "klipper":
        return None
    caps = options.caps
    if not caps.active:
        speed_cap = None
    elif caps_by_line is None:
        def speed_cap(m: Move) -> tuple[float, float]:
            return encoder_speed_cap(caps, m)
    else:
        def speed_cap(m: Move) -> tuple[float, float]:
            return caps_by_line.get(m.line) or encoder_speed_cap(caps, m)
    return ChainEncoder(options.machine, options.limits, options.tolerance, math.radians(options.chord_angle_deg),
                        options.offset, options.printer, speed_cap)


class ChainTimer:
    """Times one chain (or, with ``intervals``, the moves of a path timed elsewhere) window by window.

    Fed by :meth:`add` (a chain whole or in parts) or, for moves whose path and intervals (m)
    along it are already known (a batch of short chains), by :meth:`take` with that path's windows.
    """

    def __init__(self, options: RetimeOptions, timeline: Timeline, feature: str | None,
                 moves: list[Move] | None = None, intervals: np.ndarray | None = None):
        self.options, self.timeline, self.feature = options, timeline, feature
        self.moves: list[Move] = list(moves or [])  # unfinished moves, and those the next part starts with
        self.iv = np.zeros((0, 2)) if intervals is None else intervals  # their intervals (m); NaN while unknown
        self.j = 0  # index in moves of the next move to finish
        self.p0 = 0  # index in moves where the next part's path starts
        self.carry: Carry | None = None
        self.anchor = 0.0  # chain position of the end of moves[p0]'s interval
        self.S, self.T, self.V = np.zeros(0), np.zeros(0), np.zeros(0)  # profile: chain s, time, speed
        self.span, self.span_t0, self.end_t = -1, timeline.t, timeline.t
        # The encoder's speed cap of each unfinished move (see speed_caps), worked out per part or batch.
        self.encoder_caps = EncoderCaps()
        self.encoder = encoder_for(options, self.encoder_caps)

    @property
    def open_line(self) -> float:
        """The line of the first move whose timing is not final yet (inf: none)."""
        line = self.moves[self.j].line if self.j < len(self.moves) else math.inf
        return min(line, self.encoder.first_pending_line) if self.encoder is not None else line

    def add(self, moves: list[Move], more: bool) -> None:
        """Moves of the chain, in order; ``more``: further parts of the same chain follow."""
        self.moves.extend(moves)
        self.iv = np.vstack([self.iv, np.full((len(moves), 2), np.nan)])
        self.timeline.bar.update(len(moves))
        if more:
            st = self.options.window
            waiting = self.moves[self.p0:]
            if len(waiting) < self.options.stream.chain_part_moves or \
                    line_length_sum(waiting) < 2 * (st.window + st.lookahead):
                return  # too little new geometry for a part yet
        if more or self.carry is not None:
            self._time_part(more)  # a chain in parts: its parts carry speed, no fallback per part
            return
        saved = self.timeline.snapshot()
        try:
            self._time_part(more)
        except Exception as exc:
            if not is_timing_failure(exc):
                raise
            self._fall_back(saved, exc)

    def _fall_back(self, saved: tuple, exc: BaseException) -> None:
        """The whole chain with the safe profile instead, and a warning naming its lines."""
        tl = self.timeline
        tl.restore(saved)
        if self.encoder is not None:
            self.encoder.reset()
        for m in self.moves:
            tl.entries.pop(m.line, None)
        moves, self.moves, self.iv, self.j = self.moves, [], np.zeros((0, 2)), 0
        time_safely(moves, self.options, tl, self.feature)
        tl.report.safe_fallbacks += 1
        tl.report.warn(f"lines {moves[0].line}-{moves[-1].line}: timed with the safe profile (a stop at every "
                       f"vertex) because the time-optimal timing failed: {failure_reason(exc)}")

    def speed_caps(self, moves: list[Move], intervals: np.ndarray, start: int = 0) -> np.ndarray | None:
        """The caps of the timing of ``moves[start:]`` along ``intervals`` (theirs: see
        :meth:`SpeedCaps.for_moves`), and the encoder's cap of every one of ``moves``, which are
        all the moves it may still be handed (their bindings found at once: for the encoder
        too, which would otherwise work out each one's again when it asks)."""
        caps = self.options.caps
        if not caps.active:
            return None
        if len(moves) < ARRAY_MIN_MOVES:  # (a few moves: move by move, in lists, numpy's set-up costs more)
            if self.encoder is None:
                return caps.for_moves(moves[start:], intervals)
            lengths, pairs = caps.bindings_one_by_one(moves)
            self.encoder_caps.set(moves, [cap for cap, _ in pairs],
                                  [length if which == FLOW else 0.0 for (_, which), length in zip(pairs, lengths)])
            return caps.for_moves(moves[start:], intervals, bound_arrays(lengths[start:], pairs[start:]))
        bound = caps.bindings(moves)
        if self.encoder is not None:
            self.encoder_caps.set(moves, *encoder_speed_caps(bound))
        return caps.for_moves(moves[start:], intervals, tuple(x[start:] for x in bound))

    def take(self, windows: Iterable[tuple[int, Window]], end: float) -> None:
        """Make the moves final from the kept windows of a timing of their whole path (length ``end``, m)."""
        for index, win in windows:
            self._window(index, win, last=win.s1 + win.offset >= end - JOIN_TOL)
        self.timeline.t = self.end_t

    def _time_part(self, more: bool) -> None:
        opts, tl = self.options, self.timeline
        moves = self.moves[self.p0:]
        stats = tl.report.stats
        stats.peak_chain_moves = max(stats.peak_chain_moves, len(self.moves))  # held to time this path
        path = blend_corners(shifted_all(moves, opts.offset), opts.tolerance, file=opts.source_name)
        rep = tl.report
        if path.may_deviate_beyond(rep.max_blend_deviation_mm * 1e-3):  # (else it cannot raise the maximum)
            rep.max_blend_deviation_mm = max(rep.max_blend_deviation_mm, path.max_deviation_m * 1e3)
        ivl = path.intervals
        if self.carry is None:
            offset, start, first = 0.0, 0.0, 0
        else:  # the first move keeps the previous part's interval (that path saw its start corner)
            offset = self.anchor - float(ivl[0, 1])
            start, first = min(max(self.carry.s - offset, 0.0), path.length), 1
        self.iv[self.p0 + first:] = ivl[first:] + offset
        lo = min(self.j, self.p0)  # (the unfinished moves before this part's are still the encoder's)
        wt = WindowedTiming(path, opts.machine, opts.limits, opts.window, move_intervals=ivl,
                            move_speed_caps=self.speed_caps(self.moves[lo:], ivl, self.p0 - lo), offset=offset)
        valid_end = float(ivl[-1, 0]) if more else None
        if self.encoder is not None:
            self.encoder.set_path(path, offset, has_arcs(moves),
                                  math.inf if valid_end is None else valid_end + offset)
        if self.carry is not None:
            self.span = 0  # this part's first span continues the previous part's last one
        end = offset + path.length
        for index, win in wt.spans(path.cusps, start, self.carry, valid_end):
            self._window(index, win, last=not more and win.s1 + win.offset >= end - JOIN_TOL)
        rep.add_solver_counts(wt.windows_solved, wt.fallbacks, wt.grid_points)
        tl.t = self.end_t
        if more:
            self._hand_on(wt.carry)

    def _hand_on(self, carry: Carry) -> None:
        """Keep what the next part needs: it starts at the last move with length before the one
        holding the carry point, so that the corners from that point on are blended as here."""
        self.carry = carry
        c = carry.s
        iv = self.iv[self.p0:]
        with np.errstate(invalid="ignore"):
            moving = iv[:, 1] > iv[:, 0]
            holding = (moving & (iv[:, 0] <= c) & (iv[:, 1] > c)).nonzero()[0]
            before = moving.nonzero()[0]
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
        tl = self.timeline
        if index != self.span:  # a new rest-to-rest span starts where the last one ended
            self.span, self.span_t0 = index, self.end_t
        t_abs = self.span_t0 + win.t
        self.end_t = float(t_abs[-1])
        s = win.s + win.offset
        S = self.S
        skip = 1 if len(S) and abs(S[-1] - s[0]) <= JOIN_TOL else 0  # the join point is in both windows
        self.S, self.T, self.V = (np.concatenate([old, new[skip:]])
                                  for old, new in ((S, s), (self.T, t_abs), (self.V, win.sd)))
        tl.trajectory("print", float(self.span_t0 + win.t_start), win.trajectory, win.check)
        s1 = win.s1 + win.offset
        moves, iv = self.moves, self.iv
        beyond = (~(iv[self.j:, 1] <= s1 + JOIN_TOL)).nonzero()[0]  # the first move ending past the kept part
        done = len(moves) if last or not len(beyond) else self.j + int(beyond[0])
        if done > self.j:
            tl.finish_moves(moves[self.j:done], iv[self.j:done, 0], iv[self.j:done, 1], self.S, self.T, self.V,
                            self.feature, self.encoder, self.encoder_caps)
            self.j = done
        tl.release(self.encoder, last)
        if self.j < len(moves) and math.isfinite(iv[self.j, 0]):  # keep the profile from the next unfinished move
            cut = max(0, int(self.S.searchsorted(iv[self.j, 0], "right")) - 1)
            self.S, self.T, self.V = self.S[cut:], self.T[cut:], self.V[cut:]
