"""Several tool paths laid end to end along one arc length, for timing them as one problem.

The retimer batches short print chains (:mod:`speedopt.retime`) into one
:class:`ConcatPath` so that one windowed topp solve and one exact re-check serve many chains;
the timing forces a stop (sd = 0) at every joint, where the position may jump (a travel
happens there).  ``evaluate`` is right-continuous like every path here: at a joint it gives the
next part's start; just before it the previous part's end.  Units SI (m, rad).
"""

from __future__ import annotations

from collections.abc import Sequence
from itertools import chain, repeat
from operator import attrgetter, is_

import numpy as np

from .. import path_kernel
from ..arrays import clip, union, unique
from .base import PathSource, ToolPath
from .blend import SegmentPath

_BREAKPOINTS, _S0 = attrgetter("breakpoints"), attrgetter("s0")
SNAP = 1e-13  # m: positions this close to a part's breakpoint are that breakpoint (rounding of offsets)


def _breakpoints_by_part(parts: Sequence[ToolPath]) -> tuple[np.ndarray, np.ndarray]:
    """Every part's breakpoints clipped into it and with 0 (local s, in order, part by part) and
    the part of each."""
    local, owner = [], []
    for i, p in enumerate(parts):
        b = union(np.clip(np.asarray(p.breakpoints(), float), 0.0, p.length), [0.0])
        local.append(b)
        owner.append(np.full(len(b), i))
    return np.concatenate(local), np.concatenate(owner)


def _segment_breakpoints(parts: Sequence[SegmentPath]) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_breakpoints_by_part` of segment paths from their segment starts, all at once: a
    part's breakpoints are its segment starts (0 first, none decreasing) and its length, without
    repeats (the same values)."""
    n = len(parts)
    counts = np.fromiter(map(len, map(_S0, parts)), np.intp, n)
    values = np.concatenate(list(chain.from_iterable((p.s0, (p.length,)) for p in parts)))  # each part's length last
    owner = np.arange(n).repeat(counts + 1)
    keep = np.empty(len(values), bool)
    keep[0] = True
    np.not_equal(values[1:], values[:-1], out=keep[1:])
    keep[(counts + 1).cumsum()[:-1]] = True  # each part's first value (a repeat of the last part's end is its own)
    return values[keep], owner[keep]


class ConcatPath(ToolPath):
    """``parts`` one after the other: part i occupies ``[offsets[i], offsets[i] + length_i]`` (m)."""

    def __init__(self, parts: Sequence[ToolPath], name: str = "chains"):
        if not parts:
            raise ValueError("a concatenated path needs at least one part")
        self.parts = list(parts)
        lengths = np.array([p.length for p in self.parts], dtype=float)
        self._lengths = lengths
        self.offsets = np.concatenate([[0.0], lengths.cumsum()])
        self.name = name
        self.moves = list(chain.from_iterable(getattr(p, "moves", ()) for p in self.parts))
        # Each part's own breakpoints (exact local values) and where they sit along this path:
        # s near one (s - offset rounds) is evaluated exactly there, so that a grid point at a
        # breakpoint sees the segment starting there, as on the part itself.  A part's end is
        # left out: there the next part starts (right-continuous).
        if all(map(is_, map(_BREAKPOINTS, map(type, self.parts)), repeat(SegmentPath.breakpoints))):
            b, part = _segment_breakpoints(self.parts)
        else:
            b, part = _breakpoints_by_part(self.parts)
        self._bp = unique(np.concatenate([b + self.offsets[part], self.offsets]))
        inner = (part == len(self.parts) - 1) | (b < lengths[part])
        self._snap_local, self._snap_part = b[inner], part[inner]
        self._snap_s = self._snap_local + self.offsets[self._snap_part]
        # Parts made of line/arc segments (G-code chains) are evaluated in one go from one table
        # of all their segments: a part's segment k is row first[part] + k.
        self._table = None
        if all(map(isinstance, self.parts, repeat(SegmentPath))):
            counts = np.array([len(p.s0) for p in self.parts])
            self._table = SegmentPath.stacked(self.parts)
            self._first = np.concatenate([[0], counts.cumsum()[:-1]])
            self._count = counts
        if self._table is not None:  # (the keys of segment_rows)
            self._span = float(self._lengths.max()) * 4.0 + 1.0
            self._keys = np.arange(len(self.parts)).repeat(self._count) * self._span + self._table.s0

    @property
    def length(self) -> float:
        return float(self.offsets[-1])

    @property
    def joints(self) -> np.ndarray:
        """Interior joints between parts (m)."""
        return self.offsets[1:-1]

    def _index(self, s: np.ndarray) -> np.ndarray:
        return clip(self.offsets.searchsorted(s, side="right") - 1, 0, len(self.parts) - 1)

    def _kernel(self):
        """(library, table) of the compiled evaluation (:mod:`speedopt.path_kernel`; parts that
        are all segment paths, the table made on first use), or None: numpy evaluates."""
        if self._table is None:
            return None
        return path_kernel.table_of(self, path_kernel.concat_table)

    def evaluate(self, s: np.ndarray, order: int = 0) -> np.ndarray:
        return self.evaluate_orders(s, (order,))[0]

    def evaluate_orders(self, s: np.ndarray, orders: Sequence[int] = (0, 1, 2)) -> list[np.ndarray]:
        """:meth:`evaluate` for each of ``orders``, each s's part and segment found once."""
        out = self._compiled_orders(s, orders)
        if out is not None:
            return out
        s = clip(np.asarray(s, dtype=float).reshape(-1), 0.0, self.length)
        idx = self._index(s)
        local = s - self.offsets[idx]
        g = self._snap_s
        j = clip(g.searchsorted(s), 1, len(g) - 1)
        j = np.where(np.abs(g[j - 1] - s) <= np.abs(g[j] - s), j - 1, j)
        snap = np.abs(g[j] - s) <= SNAP
        idx = np.where(snap, self._snap_part[j], idx)
        local = np.where(snap, self._snap_local[j], local)
        if self._table is not None:
            return self._evaluate_table(idx, local, orders)
        outs = [np.empty((len(s), 4)) for _ in orders]
        for i in unique(idx):
            sel = idx == i
            part = self.parts[i]
            for out, value in zip(outs, part.evaluate_orders(np.clip(local[sel], 0.0, part.length), orders),
                                  strict=True):
                out[sel] = value
        return outs

    @property
    def segment_table(self) -> tuple[SegmentPath, np.ndarray] | None:
        """Every part's segments in one table (for evaluation by row: its s0 are the parts' own)
        and the part of each row, in order; None unless every part is a :class:`SegmentPath`."""
        if self._table is None:
            return None
        return self._table, np.arange(len(self.parts)).repeat(self._count)

    def segment_rows(self, part: np.ndarray, local: np.ndarray) -> np.ndarray:
        """The row of :attr:`segment_table` each (part, local s) falls in: the part's own segment
        lookup (``searchsorted(s0, local, "right") - 1`` clipped into the part, as
        SegmentPath.evaluate does), for all parts at once.  Found on keys part * span + s0
        (span exceeds every part length: sorted by part, then s0), then moved to the exact row
        where the keys' rounding put it off."""
        kernel = self._kernel()
        if kernel is not None:
            rows = path_kernel.segment_rows(*kernel, part, local)
            if rows is not None:
                return rows
        s0, first = self._table.s0, self._first[part]
        last = first + self._count[part] - 1
        i = clip(self._keys.searchsorted(part * self._span + local, side="right") - 1, first, last)
        while True:
            down = (i > first) & (s0[i] > local)
            up = (i < last) & (s0[np.minimum(i + 1, len(s0) - 1)] <= local)
            if not (down.any() or up.any()):
                return i
            i = i - down + up

    def _evaluate_table(self, part: np.ndarray, local: np.ndarray, orders: Sequence[int]) -> list[np.ndarray]:
        """Each part's own segment evaluation, for all parts at once on the stacked table."""
        t = self._table
        local = clip(local, 0.0, self._lengths[part])
        i = self.segment_rows(part, local)
        sl = np.minimum(local - t.s0[i], t.seg_length[i])
        return t.evaluate_segments_orders(i, sl, orders)

    def breakpoints(self) -> np.ndarray:
        return self._bp

    def _part(self, s: float) -> tuple[ToolPath, float]:
        i = int(self._index(np.array([min(max(float(s), 0.0), self.length)]))[0])
        return self.parts[i], min(max(float(s) - float(self.offsets[i]), 0.0), self.parts[i].length)

    def source(self, s: float) -> PathSource:
        part, local = self._part(s)
        return part.source(local)

    def move_at(self, s: float):
        """The G-code move at s (parts that are blended G-code chains)."""
        part, local = self._part(s)
        return part.move_at(local)
