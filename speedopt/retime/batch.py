"""Short print chains timed together: one topp solve and one exact re-check for many chains.

A box's perimeters and infill lines are short chains.  Queued here and concatenated
(:class:`~speedopt.paths.concat.ConcatPath`), they are timed with a forced stop at every joint
and cusp, so each chain still starts and ends at rest (the same timing model as alone) while
one window serves many of them; the re-check runs on the real chains' geometry.  If the batch
cannot be timed, its chains are timed one by one instead (each with the safe profile if it must,
see :mod:`speedopt.retime.safe`); an error of bad input names the line of the first chain.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from itertools import chain

import numpy as np

from ..arrays import unique
from ..errors import SpeedoptError
from ..gcode.reader import Move
from ..paths.blend import BlendedPath, blend_corners
from ..paths.concat import ConcatPath
from ..timing.windows import WindowedTiming
from .chain import ChainTimer
from .feeds import has_arcs, line_length_sum, shifted_all
from .options import RetimeOptions
from .safe import is_timing_failure
from .timeline import Timeline


class ShortChainBatch:
    """A queue of whole short chains (with their blended paths), timed by :meth:`time`."""

    def __init__(self, options: RetimeOptions, timeline: Timeline):
        self.options, self.timeline = options, timeline
        self.queue: list[tuple[list[Move], BlendedPath]] = []
        self.length = 0.0  # m, of the queued paths

    @property
    def first_line(self) -> float:
        return self.queue[0][0][0].line if self.queue else math.inf

    def offer(self, moves: list[Move], before_timing: Callable[[], None]) -> bool:
        """Queue a whole chain; False if it must be timed alone (too long, too short, or the time
        line must be in order).  ``before_timing`` runs if the queue is full and timed first."""
        opts, st = self.options, self.options.window
        if self.timeline.csv is not None or not moves or line_length_sum(moves) > \
                st.batch_length:
            return False  # the CSV wants the time line in order; long chains take the windowed route
        path = blend_corners(shifted_all(moves, opts.offset), opts.tolerance, file=opts.source_name)
        if not opts.stream.min_batch_length < path.length <= st.batch_length:
            return False
        if self.queue and self.length + path.length > st.batch_length + st.lookahead:
            before_timing()
        self.queue.append((moves, path))
        self.length += path.length
        self.timeline.report.chains += 1
        self.timeline.bar.update(len(moves))
        return True

    def time(self, before_error: Callable[[int], None]) -> None:
        """Time the queued chains.  If one of them fails, ``before_error(line)`` runs first (it
        plans what came before that line, whose own error wins) and the error is raised."""
        batch, self.queue, self.length = self.queue, [], 0.0
        if not batch:
            return
        tl = self.timeline
        if len(batch) > 1:
            saved = tl.snapshot()
            try:
                self._together(batch)
                return
            except Exception as exc:
                # One by one instead: a timing failure gets each chain's own fallback, and an
                # error of bad input is then raised for the first chain that has it.
                if not (isinstance(exc, SpeedoptError) or is_timing_failure(exc)):
                    raise
                tl.restore(saved)
                for moves, _ in batch:
                    for m in moves:
                        tl.entries.pop(m.line, None)
        for moves, _ in batch:
            tl.bar.update(-len(moves))  # ChainTimer.add counts them again
            try:
                ChainTimer(self.options, tl, None).add(moves, more=False)
            except SpeedoptError:
                before_error(moves[0].line)
                raise

    def _together(self, batch: list[tuple[list[Move], BlendedPath]]) -> None:
        opts, tl = self.options, self.timeline
        paths = [p for _, p in batch]
        path = ConcatPath(paths, name=f"{opts.source_name}, {len(paths)} chains")
        off = path.offsets[:-1]
        # every part's move intervals and cusps plus its offset, in one addition each (the same sums)
        intervals = [p.intervals for p in paths]
        ivl = np.concatenate(intervals) + off.repeat(np.fromiter(map(len, intervals), np.intp, len(paths)))[:, None]
        cusps = [np.asarray(p.cusps, float) for p in paths]
        cusps = np.concatenate(cusps) + off.repeat(np.fromiter(map(len, cusps), np.intp, len(paths)))
        rep = tl.report
        for p in paths:  # measured only where it may raise the maximum
            if p.may_deviate_beyond(rep.max_blend_deviation_mm * 1e-3):
                rep.max_blend_deviation_mm = max(rep.max_blend_deviation_mm, p.max_deviation_m * 1e3)
        moves = list(chain.from_iterable(moves for moves, _ in batch))
        stops = unique(np.concatenate([path.joints, cusps]))
        timer = ChainTimer(opts, tl, None, moves, ivl)
        wt = WindowedTiming(path, opts.machine, opts.limits, opts.window, move_intervals=ivl,
                            move_speed_caps=timer.speed_caps(moves, ivl),
                            joints=stops[(stops > 0) & (stops < path.length)])
        if timer.encoder is not None:
            timer.encoder.set_path(path, 0.0, has_arcs(moves))
        timer.take(wt.spans(None), path.length)
        rep.add_solver_counts(wt.windows_solved, wt.fallbacks, wt.grid_points)
