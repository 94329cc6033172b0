"""A view of part of a :class:`ToolPath`: the stretch ``[s0, s1]`` re-parameterised from 0.

Used by the windowed whole-file timing (:mod:`speedopt.timing.windows`): each window is solved
on a ``SubPath`` so that the solver only ever sees a bounded piece of geometry, while errors
still name the parent's source (the G-code file and line).  Everything is SI (m, rad).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ..arrays import clip, unique
from .base import PathSource, ToolPath

END_SIDE = 1e-12  # m: a view's end derivatives are evaluated this far inside it


class SubPath(ToolPath):
    """``parent`` restricted to ``[s0, s1]`` (m), with local arc length ``s - s0``.

    ``grid_hint`` (local s, m) are extra points returned by :meth:`breakpoints`, so that
    :func:`speedopt.timing.grid.make_grid` (which always includes every breakpoint) puts grid
    points there; they do not change the geometry.
    """

    def __init__(self, parent: ToolPath, s0: float, s1: float, grid_hint: np.ndarray | None = None):
        if not 0.0 <= s0 <= s1 <= parent.length * (1 + 1e-12) + 1e-15:
            raise ValueError(f"sub-path [{s0}, {s1}] m is not inside [0, {parent.length}] m")
        self.parent = parent
        self.s0, self.s1 = float(s0), float(min(s1, parent.length))
        self._name: str | tuple = (parent.name, self.s0, self.s1)  # formatted on first use (most views never are)
        self._hint = np.zeros(0) if grid_hint is None else np.asarray(grid_hint, dtype=float)

    @property
    def name(self) -> str:
        """The parent's name and the view's stretch in mm."""
        if isinstance(self._name, tuple):
            parent, s0, s1 = self._name
            self._name = f"{parent} [{s0 * 1e3:.3f}, {s1 * 1e3:.3f}] mm"
        return self._name

    @name.setter
    def name(self, value: str) -> None:
        self._name = value

    @property
    def length(self) -> float:
        """Length of the view (m)."""
        return self.s1 - self.s0

    def evaluate(self, s: np.ndarray, order: int = 0) -> np.ndarray:
        """The parent's tip pose or s-derivative at ``s0 + s`` (s clipped to the view).

        The view's end is its own: a parent is right-continuous (at a join it gives the segment
        starting there), so the derivatives at ``length`` are taken END_SIDE inside the view, from
        the segment that ends there (at a cusp the next one points the other way).
        """
        return self.evaluate_orders(s, (order,))[0]

    def evaluate_orders(self, s: np.ndarray, orders: Sequence[int] = (0, 1, 2)) -> list[np.ndarray]:
        """:meth:`evaluate` for each of ``orders``, in one call to the parent where the derivatives
        are taken at the same places as the pose (everywhere but at the view's end)."""
        length = self.length  # (the same, point by point in one compiled call of the parent's)
        view = (self.s0, length, self.s1 - min(END_SIDE, 0.5 * length), length > 0 and any(k > 0 for k in orders))
        out = self.parent._compiled_orders(s, orders, view)
        if out is not None:
            return out
        s = clip(np.asarray(s, dtype=float).reshape(-1), 0.0, self.length)
        at = self.s0 + s
        derivatives = self.length > 0 and any(k > 0 for k in orders)
        end = np.flatnonzero(s >= self.length) if derivatives else np.zeros(0, int)
        if len(end) == 0:
            return self.parent.evaluate_orders(at, orders)
        inside = at.copy()
        inside[end] = self.s1 - min(END_SIDE, 0.5 * self.length)
        outs = self.parent.evaluate_orders(inside, orders)
        if 0 in orders:  # the pose at the end itself (each point is evaluated on its own)
            pose = self.parent.evaluate_orders(at[end], (0,))[0]
            for k, out in zip(orders, outs, strict=True):
                if k == 0:
                    out[end] = pose
        return outs

    def source(self, s: float) -> PathSource:
        """The parent's source at ``s0 + s`` (e.g. the G-code line)."""
        return self.parent.source(self.s0 + min(max(float(s), 0.0), self.length))

    def _inside(self, bp: np.ndarray) -> np.ndarray:
        """The values of ``bp`` strictly inside (s0, s1), in local s: by two binary searches where
        the parent's breakpoints are sorted and unique (a ConcatPath's: the same values), else by
        masks."""
        if getattr(self.parent, "_bp", None) is bp:
            return bp[bp.searchsorted(self.s0, "right"):bp.searchsorted(self.s1, "left")] - self.s0
        return bp[(bp > self.s0) & (bp < self.s1)] - self.s0

    def breakpoints(self) -> np.ndarray:
        """The parent's breakpoints inside the view (local s), its ends, and the grid hints."""
        inside = self._inside(self.parent.breakpoints())
        hint = self._hint[(self._hint > 0.0) & (self._hint < self.length)]
        return unique(np.concatenate([[0.0], inside, hint, [self.length]]))

    def joins(self) -> np.ndarray:
        """The parent's joins inside the view (local s) and its ends; no grid hints."""
        inside = self._inside(self.parent.joins())
        return unique(np.concatenate([[0.0], inside, [self.length]]))
