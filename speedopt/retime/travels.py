"""Travels: jerk-limited rest-to-rest motions (ruckig), checked for reachability and planned in batches.

Travels are independent of each other, so they wait in :class:`TravelQueue` and are planned
together (one set of CasADi calls per batch, :func:`~speedopt.timing.travel.plan_travels`),
unless the time line must be known at once.  Before planning, every travel's line is checked
against the printable region and the kinematics, all at once; the first bad one is reported
with its line.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from functools import cached_property

import numpy as np

from ..errors import InfeasibleError
from ..firmware.encode import travel_entries
from ..gcode.reader import Move
from ..paths.base import ROTATION_RADIUS, PathSource, ToolPath
from ..paths.blend import line_path
from ..timing.statics import _first_fault, assert_reachable
from ..timing.travel import LineTable, linspaces_ragged, plan_travels
from .feeds import shifted
from .options import RetimeOptions
from .safe import failure_reason, is_timing_failure, time_safely
from .timeline import Timeline


class MovePath(ToolPath):
    """A path of one G-code move whose source is the move's file and line."""

    def __init__(self, inner: ToolPath, file: str, line: int):
        self.inner, self.file, self.line = inner, file, line
        self.name = f"{file}, line {line}"

    @property
    def length(self) -> float:
        return self.inner.length

    def evaluate(self, s: np.ndarray, order: int = 0) -> np.ndarray:
        return self.inner.evaluate(s, order)

    def evaluate_orders(self, s: np.ndarray, orders: Sequence[int] = (0, 1, 2)) -> list[np.ndarray]:
        return self.inner.evaluate_orders(s, orders)

    def breakpoints(self) -> np.ndarray:
        return self.inner.breakpoints()

    def source(self, s: float) -> PathSource:
        return PathSource(self.file, self.line)


class TravelPath(MovePath):
    """The :class:`MovePath` of a straight travel from ``start`` to ``end`` (m, machine
    coordinates), A from ``theta0`` to ``theta1`` (rad), whose SegmentPath (``line_path``) is made
    only when something evaluates the travel on its own: the queue evaluates and plans its
    travels from one :class:`~speedopt.timing.travel.LineTable` of all of them (``line_row``,
    set by :meth:`TravelQueue.lines`, with the same values)."""

    def __init__(self, start: Sequence[float], end: Sequence[float], theta0: float, theta1: float, file: str,
                 line: int):
        self.start, self.end, self.theta0, self.theta1 = start, end, theta0, theta1
        self.file, self.line = file, line
        self.name = f"{file}, line {line}"
        self.line_row: tuple[LineTable, int] | None = None
        self._length: float | None = None

    @cached_property
    def inner(self) -> ToolPath:  # type: ignore[override]
        return line_path(self.start, self.end, self.theta0, self.theta1)

    @property
    def length(self) -> float:
        return self._length if self._length is not None else self.inner.length


def _machine_ends(m: Move, path: ToolPath, offset: tuple[float, float, float]) -> tuple[tuple, tuple]:
    """(x, y, z, A) of a travel's start and end in machine coordinates (m, rad): its path's, which
    holds them already, else the shifted move's."""
    if isinstance(path, TravelPath):
        return (*path.start, path.theta0), (*path.end, path.theta1)
    sm = shifted(m, offset)
    return (*sm.start, sm.theta_start), (*sm.end, sm.theta_end)


class TravelQueue:
    """Straight travels waiting to be planned, in file order."""

    def __init__(self, options: RetimeOptions, timeline: Timeline):
        self.options, self.timeline = options, timeline
        self.pending: list[tuple[Move, ToolPath]] = []
        self._ends: tuple[list, np.ndarray, np.ndarray] | None = None  # (paths, starts, ends) of lines()

    @property
    def first_line(self) -> float:
        return self.pending[0][0].line if self.pending else math.inf

    def add(self, m: Move) -> bool:
        """Queue a straight travel; True when the queue should be planned now."""
        opts = self.options
        sm = shifted(m, opts.offset)
        self.pending.append((m, TravelPath(sm.start, sm.end, sm.theta_start, sm.theta_end, opts.source_name, m.line)))
        return len(self.pending) >= opts.stream.travel_batch or self.timeline.in_order

    def drop_from(self, line: int) -> None:
        """Forget the travels at or after ``line`` (an earlier error ends the segment there)."""
        self.pending = [tr for tr in self.pending if tr[0].line < line]

    def lines(self) -> LineTable:
        """One table of the pending travels' lines; each travel's path gets its row and length."""
        paths = [p for _, p in self.pending]
        q0 = np.array([(*p.start, p.theta0) for p in paths], dtype=float).reshape(-1, 4)
        q1 = np.array([(*p.end, p.theta1) for p in paths], dtype=float).reshape(-1, 4)
        self._ends = (paths, q0.copy(), q1.copy())  # the machine ends (m, rad) of these paths, for _entries
        q0[:, 3] *= ROTATION_RADIUS  # as line_path's q rows
        q1[:, 3] *= ROTATION_RADIUS
        table = LineTable.between(q0, q1)
        for i, (p, length) in enumerate(zip(paths, table.length.tolist(), strict=True)):
            p.line_row, p._length = (table, i), length
        return table

    def check(self) -> tuple[int | None, list[np.ndarray]]:
        """The index of the first pending travel that is not reachable (None: all fine) and the
        samples the travels were checked at (a sample every ``travel_check_spacing`` along each
        line, both ends included; the list only when one is bad): what
        :func:`~speedopt.timing.statics.first_unreachable` finds on the travels' paths, in one
        evaluation of all their lines."""
        table = self.lines()
        spacing = self.options.stream.travel_check_spacing
        counts = [max(2, int(math.ceil(length / spacing)) + 1) for length in table.length.tolist()]
        s, g, edges = linspaces_ragged(table.length, counts)
        tips = table.evaluate(g, s)
        fault = _first_fault(self.options.machine, tips, table.poses(self.options.machine, g, s, tips, orders=1)[0])
        if fault is None:
            return None, []
        return int(g[fault[0]]), np.split(s, edges[1:-1])

    def take(self) -> list[tuple[Move, ToolPath]]:
        """The pending travels; the queue is emptied."""
        batch, self.pending = self.pending, []
        return batch

    def plan(self, batch: list[tuple[Move, ToolPath]]) -> None:
        """Plan ``batch`` and put it on the time line, in order."""
        if not batch:
            return
        try:
            planned = self._planned(batch)
        except Exception as exc:
            if not is_timing_failure(exc):
                raise
            planned = None  # one travel's failure: plan them one by one
        if planned is None:
            for one in batch:
                self._plan_alone(one)
        else:
            entries = self._entries(batch, planned)
            for (m, path), res, entry in zip(batch, planned, entries, strict=True):
                self._put(m, path, res, entry)
        self.timeline.bar.update(len(batch))

    def _entries(self, batch: list[tuple[Move, ToolPath]], planned: list) -> list:
        """For Klipper, each travel's line (its peak speed, its drive cap), all at once; else None."""
        if self.options.firmware != "klipper":
            return [None] * len(batch)
        use = [i for i, (m, _) in enumerate(batch) if not m.inches and m.arc is None]
        known = self._ends
        if (known is not None and len(known[0]) == len(batch) and len(use) == len(batch)
                and all(p is q for p, (_, q) in zip(known[0], batch, strict=True))):
            start, end = known[1], known[2]  # lines() made them from these paths: the same rows
        else:
            ends = [_machine_ends(*batch[i], self.options.offset) for i in use]
            start, end = (np.array([e[k] for e in ends]).reshape(-1, 4) for k in (0, 1))
        made = travel_entries(self.options.machine, self.options.limits, start, end, [planned[i].law for i in use],
                              self.options.offset)
        out = [None] * len(batch)
        for i, e in zip(use, made, strict=True):
            out[i] = e
        return out

    def _speed_cap(self, m: Move) -> float | None:
        """The path-speed cap of a travel (m/s): the caps' top speed, and for a travel that moves
        the filament too (a wipe while retracting) its own F, so that the extruder's rate stays
        at most what the slicer asked for (|E| over the time at F)."""
        cap = self.options.caps.max_speed
        if m.e_delta != 0 and m.feed is not None and m.feed > 0:
            cap = min(cap if cap is not None else math.inf, m.feed / 60_000.0)  # mm/min -> m/s
        return cap

    def _planned(self, batch: list[tuple[Move, ToolPath]]) -> list:
        return plan_travels([p for _, p in batch], self.options.machine, self.options.limits,
                            max_speed=[self._speed_cap(m) for m, _ in batch])

    def _plan_alone(self, travel: tuple[Move, ToolPath]) -> None:
        """One travel; if ruckig cannot plan it, the safe profile (see :mod:`speedopt.retime.safe`)."""
        m, path = travel
        try:
            (res,) = self._planned([travel])
        except Exception as exc:
            if not is_timing_failure(exc):
                raise
            try:
                time_safely([m], self.options, self.timeline, "travel")
            except InfeasibleError as safe:  # no motion at all meets the limits: say it is the travel
                raise InfeasibleError(f"travel: {safe}", safe.limit, safe.drive, safe.place) from None
            self.timeline.report.safe_fallbacks += 1
            self.timeline.report.warn(f"line {m.line}: travel timed with the safe profile because its jerk-limited "
                                      f"plan failed: {failure_reason(exc)}")
            return
        self._put(m, path, res, self._entries([travel], [res])[0])

    def _put(self, m: Move, path: ToolPath, res, entry=None) -> None:
        """A planned travel on the time line; ``entry``: its line for Klipper (None: F pieces)."""
        self.timeline.travel(m, path.length, res, entry)

    def fail(self, batch: list[tuple[Move, ToolPath]], bad: int, samples: list[np.ndarray]) -> None:
        """Plan the travels before the unreachable one, then raise its error (naming its line)."""
        self.plan(batch[:bad])
        assert_reachable(batch[bad][1], self.options.machine, samples[bad])
