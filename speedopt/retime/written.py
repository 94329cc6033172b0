"""The re-timed file as the printer will run it: the time at each output line, from the written feeds.

:class:`WrittenTimes` watches every item as the writer emits it, in file order, with the feed
pieces it is written with.  From them it keeps

* the elapsed time (s) of the written moves: each piece takes its length over its F, an E-only
  move what the machine's ``[extruder]`` makes of it (``rest_time``; ``|E| / F`` without one),
  exactly the times the pieces were made from, so the sum is the report's estimate;
* the output lines that state times (M73, the slicer's estimate and elapsed-time comments) with
  the elapsed time at them: the total is known only at the end, so they are rewritten when the
  body is copied out (:meth:`fixed`);
* the slicer's own time line per feature (length / F of each original move, no acceleration:
  how the slicer's feeds add up) for the report's ``slicer_by_feature``;
* which cap bound each extruding move (its fastest written piece reached the cap), counted per
  cap and per feature.
"""

from __future__ import annotations

import operator
from collections.abc import Callable, Iterable, Iterator, Sequence
from typing import Any

from ..gcode.printer_times import is_time_line, retimed_lines
from ..gcode.reader import Item, Move, Passthrough
from ..gcode.writer import RetimedWriter
from ..machine import Extruder
from ..timing.travel import rest_time
from .caps import SpeedCaps
from .feeds import move_length_mm
from .report import RetimeReport

_FEED = operator.itemgetter(5)  # a polyline point's F (mm/min)
_LINE = operator.attrgetter("line")
CAP_REACHED = 0.99  # a move is "capped" when its fastest written piece is within 1 % of its cap


def feature_of(m: Move) -> str:
    """The report's feature name of a move (as the timing stages name it)."""
    if m.kind in ("travel", "retract"):
        return m.kind
    return m.feature or "unknown"


def slicer_time(m: Move) -> float:
    """The time (s) the slicer's own feed gives a move: its length over F (E-only: |E| / F)."""
    if m.kind == "retract":
        return rest_time(m.e_delta, m.feed)
    if m.is_zero_length or not m.feed:
        return 0.0
    return move_length_mm(m) / m.feed * 60.0


def write_items(items: Sequence[Item], pieces_of: Callable[[int], Any], writer: RetimedWriter,
                written: WrittenTimes | None, emit: Callable[[str], None]) -> None:
    """Write ``items`` in file order, each with the pieces ``pieces_of(line)`` gives its move (or
    verbatim), ``written`` (if given) watching each just before its lines go to ``emit``.  Where
    ``emit`` takes a list of lines at once (``emit.emit_lines``, as :meth:`WrittenTimes.counting`
    gives), all of them are watched (:meth:`WrittenTimes.items`), written
    (:meth:`RetimedWriter.batch_lines`) and emitted at once: the same lines."""
    # (the pieces are keyed by the moves' lines, and no other item has a move's line: a
    # passed-through line's pieces are None as it is)
    pieces = list(map(pieces_of, map(_LINE, items)))
    emit_lines = getattr(emit, "emit_lines", None)
    if emit_lines is not None:
        marks = written.items(items, pieces) if written is not None else []
        lines, starts = writer.batch_lines(items, pieces, marks)
        if written is not None:
            written.place(starts)
        emit_lines(lines)
        return
    item_lines = writer.item_lines
    for item, p in zip(items, pieces, strict=True):
        if written is not None:
            written.item(item, p)
        for line in item_lines(item, p):
            emit(line)


class WrittenTimes:
    """Elapsed time, time lines, the slicer's time per feature and the caps met, by output line."""

    def __init__(self, caps: SpeedCaps | None = None, extruder: Extruder | None = None):
        self.caps = SpeedCaps() if caps is None else caps
        self.extruder = extruder  # the machine's [extruder]: how long its E-only moves take
        self.t = 0.0  # s of the written moves so far
        self.lines = 0  # output lines emitted so far
        self.time_lines: list[tuple[int, float, str]] = []  # (output line index, elapsed s, text)
        self.slicer_by_feature: dict[str, float] = {}
        self.capped: dict[str, int] = {}
        self.capped_by_feature: dict[str, dict[str, int]] = {}
        self._pending: list[tuple[float, str]] = []  # (elapsed s, text) of the time lines of items()

    def counting(self, emit: Callable[[str], None]) -> Callable[[str], None]:
        """``emit`` that also counts the lines it is given (to index the time lines); its
        ``emit_lines(lines)`` emits a list of lines, counted at once (by ``emit``'s own
        ``emit_lines`` where it has one)."""
        def counted(line: str) -> None:
            emit(line)
            self.lines += 1

        inner = getattr(emit, "emit_lines", None)

        def emit_lines(lines: list[str]) -> None:
            if inner is not None:
                inner(lines)
            else:
                for line in lines:
                    emit(line)
            self.lines += len(lines)
        counted.emit_lines = emit_lines
        return counted

    def item(self, item: Item, pieces: Sequence[tuple[float, float]] | None) -> None:
        """``item`` is about to be written (with ``pieces``, or verbatim)."""
        if isinstance(item, Passthrough):
            if is_time_line(item.text):
                self.time_lines.append((self.lines, self.t, item.text))
            return
        self._move(item, pieces)

    def items(self, items: Sequence[Item], pieces: Sequence) -> list[int]:
        """:meth:`item` of each of ``items`` (with its ``pieces``), about to be written in one go:
        the indices of its time lines, whose output lines :meth:`place` is told.  (The commonest
        move, a polyline that is not a retraction, by :meth:`_move`'s steps inline, the state in
        locals; the others by :meth:`_move`.)"""
        marks, pending = [], []
        self._pending = pending
        by_feature, move, length_of = self.slicer_by_feature, self._move, move_length_mm
        caps = self.caps
        active, binding = caps.active, caps.binding
        capped: dict[tuple[str, str], int] = {}  # (feature, cap) -> moves, in the order met
        t = self.t
        for k, item in enumerate(items):
            if type(item) is Passthrough:
                if is_time_line(item.text):
                    marks.append(k)
                    pending.append((t, item.text))
                continue
            p = pieces[k]
            kind = item.kind
            points = getattr(p, "points", None) if p is not None else None
            if points is None or kind == "retract":
                if capped:  # (the counts so far first: the caps' keys stay in the order met)
                    self._add_capped(capped)
                self.t = t
                move(item, p)
                t = self.t
                continue
            feature = kind if kind == "travel" else item.feature or "unknown"
            start, end, arc = item.start, item.end, item.arc
            length_mm = None
            if (start == end and item.theta_start == item.theta_end and arc is None) or not item.feed:
                spent = 0.0
            else:
                length_mm = length_of(item)
                spent = length_mm / item.feed * 60.0
            by_feature[feature] = by_feature.get(feature, 0.0) + spent
            t += p.duration
            if kind == "extrude" and active:
                tip_m = None if length_mm is None else (length_mm * 1e-3 if arc is not None or start != end else 0.0)
                cap, which = binding(item, tip_m)
                if which is not None:
                    fastest = points[0][5] if len(points) == 1 else max(map(_FEED, points), default=0.0)
                    if fastest / 60.0 * 1e-3 >= CAP_REACHED * cap:
                        key = (feature, which)
                        capped[key] = capped.get(key, 0) + 1
        self.t = t
        self._add_capped(capped)
        return marks

    def _add_capped(self, capped: dict[tuple[str, str], int]) -> None:
        """Add the moves ``capped`` counts by (feature, cap), and empty it.  Added in the order
        they were met, the caps and features come in the order one move at a time gives them."""
        for (feature, which), n in capped.items():
            self.capped[which] = self.capped.get(which, 0) + n
            per = self.capped_by_feature.setdefault(feature, {})
            per[which] = per.get(which, 0) + n
        capped.clear()

    def place(self, starts: Sequence[int]) -> None:
        """Where the lines of the time lines of :meth:`items` start, counted from the next output line."""
        self.time_lines += [(self.lines + start, t, text)
                            for start, (t, text) in zip(starts, self._pending, strict=True)]
        self._pending = []

    def _move(self, item: Move, pieces) -> None:
        # (feature_of and slicer_time inline: this runs for every move of the file)
        kind = item.kind
        feature = kind if kind == "travel" or kind == "retract" else item.feature or "unknown"
        length_mm = None  # move_length_mm(item), where found
        if kind == "retract":
            spent = rest_time(item.e_delta, item.feed)
        elif (item.start == item.end and item.theta_start == item.theta_end and item.arc is None) or not item.feed:
            spent = 0.0
        else:
            length_mm = move_length_mm(item)
            spent = length_mm / item.feed * 60.0
        by_feature = self.slicer_by_feature
        by_feature[feature] = by_feature.get(feature, 0.0) + spent
        if pieces is None:
            if kind == "retract":
                self.t += rest_time(item.e_delta, item.feed, self.extruder)
            return
        if hasattr(pieces, "points"):  # a firmware encoding: F is a cap; the time is speedopt's
            self.t += pieces.duration
            fastest = None  # (pieces.peak_feed, found only where a cap may have bound)
        else:
            length, done, fastest = move_length_mm(item) if length_mm is None else length_mm, 0.0, 0.0
            for f, feed in pieces:
                self.t += (f - done) * length / feed * 60.0
                done, fastest = f, max(fastest, feed)
        if kind == "extrude" and self.caps.active:
            tip_m = None if length_mm is None else (  # (tip_length_m, from the length above)
                length_mm * 1e-3 if item.arc is not None or item.start != item.end else 0.0)
            cap, which = self.caps.binding(item, tip_m)
            if which is None:
                return
            if fastest is None:  # (PolylineEntry.peak_feed, without its generator: the same maximum)
                fastest = max(map(_FEED, pieces.points), default=0.0)
            if fastest / 60.0 * 1e-3 >= CAP_REACHED * cap:
                self.capped[which] = self.capped.get(which, 0) + 1
                per = self.capped_by_feature.setdefault(feature, {})
                per[which] = per.get(which, 0) + 1

    def fixed(self, lines: Iterable[str], total: float) -> Iterator[str]:
        """``lines`` (the output, without header) with the time lines rewritten for ``total`` s."""
        pending = iter(self.time_lines)
        nxt = next(pending, None)
        for index, line in enumerate(lines):
            if nxt is not None and index == nxt[0]:
                yield from retimed_lines(nxt[2], nxt[1], total)
                nxt = next(pending, None)
            else:
                yield line

    def fill(self, report: RetimeReport) -> None:
        """Put what was watched into the file's report."""
        report.slicer_by_feature = dict(self.slicer_by_feature)
        report.capped_moves = dict(self.capped)
        report.capped_by_feature = {k: dict(v) for k, v in self.capped_by_feature.items()}
        report.time_lines = self.counts()

    def counts(self) -> dict[str, int]:
        """How many time lines of each kind there are (for the report)."""
        out: dict[str, int] = {}
        for _, _, text in self.time_lines:
            kind = "m73" if text.lstrip()[:3].upper() == "M73" else "time_comments"
            out[kind] = out.get(kind, 0) + 1
        return out
