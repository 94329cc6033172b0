"""One pass over a stretch of G-code: each chain, travel and retraction to its timing stage,
and the items released to the writer, in order, as soon as their timing is final.

:class:`TimingRouter` owns the stages of one segment (the chain being timed, the queue of short
chains, the queue of travels) and keeps their results and errors in file order: whatever is
queued before a failing item is timed first, so the error reported is that of the earliest bad
line, as in a plain sequential pass.  :class:`Stream` feeds it and releases items in order.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable, Iterable, Iterator

from ..errors import SpeedoptError
from ..gcode.chains import chain_parts
from ..gcode.reader import Item, Move, Passthrough
from .batch import ShortChainBatch
from .chain import ChainTimer
from .feeds import FeedPieces
from .options import RetimeOptions
from .timeline import Timeline
from .travels import TravelQueue


class TimingRouter:
    """Sends each chain, travel and retraction of a segment to its stage, errors in file order."""

    def __init__(self, options: RetimeOptions, timeline: Timeline):
        self.options, self.timeline = options, timeline
        self.chain_timer: ChainTimer | None = None  # a chain fed in parts
        self.batch = ShortChainBatch(options, timeline)
        self.travels = TravelQueue(options, timeline)

    @property
    def open_line(self) -> float:
        """The first line whose timing is not final yet (a chain, batch or travel pending; inf: none)."""
        line = self.chain_timer.open_line if self.chain_timer is not None else math.inf
        return min(line, self.batch.first_line, self.travels.first_line)

    def chain(self, moves: list[Move], more: bool = False) -> None:
        """Time a print chain, or the next part of one (``more``: further parts follow)."""
        if self.chain_timer is None and not more and self.batch.offer(moves, self.time_batch):
            return
        self.time_batch()  # earlier short chains come first on the time line
        if self.chain_timer is None:
            self.chain_timer = ChainTimer(self.options, self.timeline, None)
            self.timeline.report.chains += 1
        try:
            self.chain_timer.add(moves, more)
        except SpeedoptError:
            self.plan_travels()  # an earlier travel of the batch may fail too: report the first bad line
            raise
        if not more:
            self.chain_timer = None

    def time_batch(self) -> None:
        self.batch.time(before_error=self._travels_before)

    def _travels_before(self, line: int) -> None:
        """Travels read before ``line`` come first: an error of theirs wins."""
        self.travels.drop_from(line)
        self.plan_travels()

    def travel(self, m: Move) -> None:
        tl = self.timeline
        tl.report.travels += 1
        if m.is_zero_length and m.arc is None:
            tl.bar.update(1)
            return  # F-only: no motion, no time
        if m.arc is not None:  # an arc travel: time it like a print chain of one move
            ChainTimer(self.options, tl, "travel").add([m], more=False)
            return
        if self.travels.add(m):
            self.plan_travels()

    def retract(self, m: Move) -> None:
        self.timeline.retraction(m, self.options.source_name, self.options.machine.extruder)

    def plan_travels(self) -> None:
        """Plan the pending travels (first checked for reachability, in order)."""
        if not self.travels.pending:
            return
        bad, samples = self.travels.check()
        if bad is not None and self.batch.queue:
            self.time_batch()  # a queued chain before the bad travel fails first (with its own line)
        batch = self.travels.take()
        try:
            if bad is not None:
                self.travels.fail(batch, bad, samples)  # an earlier travel's error names the earlier line
            self.travels.plan(batch)
        except SpeedoptError:
            self.time_batch()
            raise

    def settle(self) -> None:
        """Time everything queued: short chains, then travels."""
        self.time_batch()
        self.plan_travels()


Sink = Callable[[Item, FeedPieces | None], None]


class Stream:
    """One pass over (part of) the G-code: chains are timed one by one and handed on when done.

    Items read from the parser wait in ``buf`` until every move before them has its final timing
    (its chain was timed, its travel batch planned); then they go to ``sink(item, pieces)`` in
    order (the writer; without a sink, their pieces are kept in ``timing``) and are dropped, with
    their timing entries.
    Memory is bounded by one chain (plus at most a batch of pending travels), not by the file;
    the report's ``stats`` record the most items and feed entries that waited at once.
    """

    def __init__(self, options: RetimeOptions, timeline: Timeline, sink: Sink | None = None):
        self.options, self.timeline, self.sink = options, timeline, sink
        self.timing: dict[int, FeedPieces] = {}  # without a sink: the pieces of each move that has them, by line
        self.router = TimingRouter(options, timeline)
        self.buf: deque[Item] = deque()
        self.done_line = 0  # every move up to this line has been given to the router

    def run(self, items: Iterable[Item]) -> None:
        try:
            self._run(items)
        except SpeedoptError:
            # Short chains queued for timing together and pending travels come before whatever
            # failed: their own error (the earlier line) wins.
            self.router.settle()
            raise

    def _record(self, items: Iterable[Item]) -> Iterator[Item]:
        buf, sink = self.buf, self.sink
        for item in items:
            if not buf and isinstance(item, Passthrough):
                if sink is not None:
                    sink(item, None)  # nothing before it is waiting
            else:
                buf.append(item)
            yield item

    def _release(self) -> None:
        """Hand on every item before the first one whose timing is still open."""
        buf, entries, stats = self.buf, self.timeline.entries, self.timeline.report.stats
        stats.peak_buffered = max(stats.peak_buffered, len(buf))
        stats.peak_entries = max(stats.peak_entries, len(entries))
        blocked, done_line, sink, timing = self.router.open_line, self.done_line, self.sink, self.timing
        while buf:
            item = buf[0]
            pieces = None
            if isinstance(item, Move):
                if item.line > done_line or item.line >= blocked:
                    break
                pieces = entries.pop(item.line, None)
            buf.popleft()
            if sink is not None:
                sink(item, pieces)
            elif pieces is not None:
                timing[item.line] = pieces

    def _run(self, items: Iterable[Item]) -> None:
        router, report, bounds = self.router, self.timeline.report, self.options.stream
        for kind, obj, more in chain_parts(self._record(items), bounds.chain_part_moves):
            if kind == "print":
                report.moves += len(obj)
                router.chain(obj, more)
                if obj:
                    self.done_line = obj[-1].line
            else:
                report.moves += 1
                router.travel(obj) if kind == "travel" else router.retract(obj)
                self.done_line = obj.line
            if len(self.buf) > bounds.max_buffered:
                router.settle()  # queued chains and pending travels hold back the output: time them now
            self._release()
        router.settle()
        self.done_line = math.inf
        self._release()
