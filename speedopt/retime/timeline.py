"""The time line of a segment: what the timing stages hand on, in one place.

Each stage (chains, short-chain batches, travels, retractions) adds to a :class:`Timeline`:
the feed pieces of each finished move (by line), the elapsed time, the report, and the timed
trajectories for the drive-trajectory CSV (:class:`CsvSink`) or the report.  The stream then
releases moves whose entries are known to the writer.
"""

from __future__ import annotations

import math
from operator import attrgetter
from typing import Any

import numpy as np

from ..gcode.reader import GcodeError, Move
from ..machine import Extruder
from ..timing.check import LimitCheck
from ..timing.laws import grid_times_at
from ..timing.trajectory import CSV_COLUMNS, Trajectory
from ..timing.travel import rest_time
from .feeds import FeedPieces, feed_pieces, feed_pieces_many, piece_cuts_many, travel_cuts
from .options import PieceRule
from .report import RetimeReport

MAX_RETRACTION_S = 86400.0  # an E-only move that its F makes last longer than a day is a broken F
_INCHES, _LINE = attrgetter("inches"), attrgetter("line")
ARRAY_MIN_MOVES = 16  # fewer moves than this are finished one by one (cheaper than the arrays' set-up)
CSV_DT0 = 1e-3  # s: initial CSV sample interval (doubled whenever the rows would exceed the bound)


class CsvSink:
    """Drive-trajectory rows on a global time grid k * dt, decimated to at most ``max_rows``."""

    def __init__(self, max_rows: int):
        self.max_rows, self.dt = max(2, max_rows), CSV_DT0
        self.k: list[np.ndarray] = []
        self.rows: list[np.ndarray] = []
        self.count = 0

    def add(self, traj: Trajectory, t_global0: float) -> None:
        g0, g1 = t_global0, t_global0 + traj.duration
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


class Timeline:
    """Feed pieces by line, the time ``t`` (s) since the segment's time origin, and the report.

    ``csv`` (a :class:`CsvSink`) and ``keep`` (keep trajectories in the report) want every
    trajectory at its place on the time line; ``bar`` counts timed moves.
    """

    def __init__(self, report: RetimeReport, rule: PieceRule, bar: Any, csv: CsvSink | None = None,
                 keep: bool = False, t0: float = 0.0):
        self.report, self.rule, self.bar, self.csv, self.keep = report, rule, bar, csv, keep
        self.entries: dict[int, FeedPieces] = {}
        self.t = t0

    @property
    def in_order(self) -> bool:
        """Trajectories must arrive in time order (CSV, kept trajectories): no batching ahead."""
        return self.csv is not None or self.keep

    def trajectory(self, kind: str, t0: float, traj: Trajectory, check: LimitCheck) -> None:
        """A re-checked trajectory starting at ``t0`` on the time line."""
        self.report.add_check(check)
        if self.csv is not None:
            self.csv.add(traj, t0)
        if self.keep:
            self.report.trajectories.append((kind, t0, traj))

    def finish_move(self, m: Move, a: float, b: float, S: np.ndarray, T: np.ndarray, V: np.ndarray,
                    feature: str | None) -> None:
        """The move occupying [a, b] (m) of a profile (positions S, times T, speeds V) is final:
        its F pieces (:meth:`finish_moves` hands moves to a firmware encoder instead)."""
        self._finish_feeds([m], np.array([a], dtype=float), np.array([b], dtype=float), S, T, V, feature)

    def finish_moves(self, moves: list[Move], a: np.ndarray, b: np.ndarray, S: np.ndarray, T: np.ndarray,
                     V: np.ndarray, feature: str | None, encoder: Any = None,
                     caps_by_line: Any = None) -> None:
        """Several moves of one profile are final (see :meth:`finish_move`).  ``encoder`` (a
        :class:`~speedopt.firmware.encode.ChainEncoder`) writes them for a firmware instead of as F
        pieces (moves in inches keep F pieces): it gets them here, with their times at both ends
        evaluated at once, and their entries come with :meth:`release`; ``caps_by_line``: the
        encoder's speed cap of moves (see :func:`~speedopt.retime.chain.encoder_for`), where known:
        a dictionary by line or an :class:`~speedopt.retime.chain.EncoderCaps`."""
        if encoder is None or len(S) < 2:
            self._finish_feeds(moves, a, b, S, T, V, feature)
            return
        ends = np.column_stack([a, b]).ravel()
        times = grid_times_at(S, T, V, ends).reshape(-1, 2)
        at = np.interp(ends, S, T).reshape(-1, 2)
        if len(moves) < ARRAY_MIN_MOVES or any(map(_INCHES, moves)):  # (few moves; inches keep F pieces)
            self._finish_encoded_one_by_one(moves, a, b, S, T, V, feature, encoder, times, at)
            return
        timed = ~(b <= a)  # zero-length moves (F-only) keep their line and take no time
        all_moves, keep = moves, None
        if not timed.all():
            keep = timed.nonzero()[0].tolist()
            moves, a, b, times, at = [moves[i] for i in keep], a[keep], b[keep], times[keep], at[keep]
        caps = None
        run_of = getattr(caps_by_line, "run_of", None)  # (an EncoderCaps: its lists sliced, before the
        if run_of is not None and moves:                  # zero-length moves are left out)
            caps = run_of(all_moves)
            if caps is not None and keep is not None:
                caps = tuple([values[i] for i in keep] for values in caps)
        elif caps_by_line and moves:
            pairs = list(map(caps_by_line.get, map(_LINE, moves)))
            if None not in pairs:
                caps = tuple(map(list, zip(*pairs, strict=True)))
        encoder.add_many(moves, a.tolist(), b.tolist(), S, V, (at[:, 1] - at[:, 0]).tolist(), caps)
        self.report.add_times(moves, (times[:, 1] - times[:, 0]).tolist(), feature)

    def _finish_encoded_one_by_one(self, moves: list[Move], a: np.ndarray, b: np.ndarray, S: np.ndarray,
                                   T: np.ndarray, V: np.ndarray, feature: str | None, encoder: Any,
                                   times: np.ndarray, at: np.ndarray) -> None:
        """:meth:`finish_moves` move by move (the reference of its arrays, and where moves are in
        inches); ``times`` and ``at``: each move's grid times and interpolated times at a and b."""
        for m, lo, hi, (t0, t1), (u0, u1) in zip(moves, a.tolist(), b.tolist(), times.tolist(), at.tolist(),
                                                 strict=True):
            if hi <= lo:
                continue  # zero-length moves (F-only) keep their line and take no time
            if m.inches:
                self.finish_move(m, lo, hi, S, T, V, feature)
                continue
            encoder.add(m, lo, hi, S, V, u1 - u0)
            self.report.add_time(feature or m.feature or "unknown", t1 - t0)

    def _finish_feeds(self, moves: list[Move], a: np.ndarray, b: np.ndarray, S: np.ndarray, T: np.ndarray,
                      V: np.ndarray, feature: str | None) -> None:
        """The F pieces of moves of one profile, the cuts, times and feeds of all at once; a
        zero-length move (F-only) keeps its line and takes no time, an arc keeps one piece (and
        stays a G2/G3: split, it would become chords off the arc)."""
        if len(S) < 2:
            return
        a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
        timed = (b > a).nonzero()[0]
        if not len(timed):
            return
        moves, a, b = [moves[i] for i in timed], a[timed], b[timed]
        arcs = np.array([m.arc is not None for m in moves])
        cuts, owner = piece_cuts_many(a, b, S, V, self.rule, whole=arcs)
        # each move's a, then its cuts (owner is sorted: a move's a goes before its first cut)
        at = np.concatenate([a, cuts])
        order = np.argsort(np.concatenate([np.arange(len(a)), owner]), kind="stable")
        times = grid_times_at(S, T, V, at[order])
        entries = feed_pieces_many(moves, a, b, cuts, owner, times)
        count = np.bincount(owner, minlength=len(a))
        ends = (count + 1).cumsum() - 1
        self.entries.update(zip(map(_LINE, moves), entries))
        self.report.add_times(moves, (times[ends] - times[ends - count]).tolist(), feature)

    def release(self, encoder: Any, final: bool) -> None:
        """The entries of the moves ``encoder`` has made final (all of them with ``final``)."""
        if encoder is not None:
            self.entries.update(encoder.release(final))

    def travel(self, m: Move, length: float, planned: Any, entry: Any = None) -> None:
        """A planned rest-to-rest travel of ``length`` (m) starts now (``planned``: its plan;
        ``entry``: its line as a firmware encoder wrote it, None: F pieces cut from the profile)."""
        if entry is None:
            law = planned.law
            cuts = travel_cuts(law, length, self.rule)
            times = np.array([0.0] + [law.time_at(c) for c in cuts[:-1]] + [law.duration])
            entry = feed_pieces(m, 0.0, length, cuts, times)
        self.entries[m.line] = entry
        self.trajectory("travel", self.t, planned.trajectory, planned.check)
        self.report.add_time("travel", planned.duration)
        self.t += planned.duration

    def retraction(self, m: Move, file: str, extruder: Extruder | None = None) -> None:
        """An E-only move: rest to rest within its F and the ``extruder``'s limits (without one,
        |E| / F; :func:`~speedopt.timing.travel.extrude_only_time`); its line stays as it is."""
        seconds = rest_time(m.e_delta, m.feed, extruder)
        if not seconds <= MAX_RETRACTION_S:  # a positive F so tiny that |E| / F is absurd (or overflows)
            raise GcodeError(f"F {m.feed:g} mm/min is too small: this E-only move would take {seconds:.3g} s",
                             m.line, file)
        self.report.retractions += 1
        self.report.add_time("retract", seconds)
        self.t += seconds
        self.bar.update(1)

    def snapshot(self) -> tuple[RetimeReport, float]:
        """What :meth:`restore` goes back to (the entries are the caller's to drop)."""
        return self.report.snapshot(), self.t

    def restore(self, saved: tuple[RetimeReport, float]) -> None:
        report, self.t = saved
        self.report.restore(report)
