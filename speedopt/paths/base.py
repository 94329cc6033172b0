"""Geometric tool paths: the nozzle tip and platform angle as functions of arc length.

A :class:`ToolPath` knows geometry only (no masses, no time).  Its parameter ``s`` is the
arc length of the tip in metres, with platform rotation counted as ``ROTATION_RADIUS * |dtheta|``
so that a pure rotation still advances ``s``.  Everything is SI: metres and radians.

``evaluate(s, order)`` returns an ``(N, 4)`` array of ``(x, y, z, theta)`` of the *tip*, or of
its ``order``-th derivative with respect to ``s`` (orders 0 to 3); ``evaluate_orders(s, orders)``
gives several orders from one call.  The kinematics stage turns tip paths into platform poses
(see :func:`speedopt.kinematics.pose_from_tip`).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .. import path_kernel

# Rotation contributes to the path parameter as if a point this far from the axis moved.
ROTATION_RADIUS = 0.05  # m


@dataclass(frozen=True)
class PathSource:
    """Where a point of a path came from, for error messages (``line`` is 1-based, or None)."""

    description: str
    line: int | None = None

    def __str__(self) -> str:
        return f"{self.description}, line {self.line}" if self.line is not None else self.description


class ToolPath(ABC):
    """A tip path ``(x, y, z, theta)(s)`` for ``0 <= s <= length``."""

    name: str = "path"

    @property
    @abstractmethod
    def length(self) -> float:
        """Total path parameter (m)."""

    @abstractmethod
    def evaluate(self, s: np.ndarray, order: int = 0) -> np.ndarray:
        """Tip pose (order 0) or its ``order``-th derivative with respect to s, shape ``(len(s), 4)``."""

    def evaluate_orders(self, s: np.ndarray, orders: Sequence[int] = (0, 1, 2)) -> list[np.ndarray]:
        """:meth:`evaluate` at ``s`` for each of ``orders``, the same values; paths override it
        where the orders share work (finding the segment of each s, its angles)."""
        return [self.evaluate(s, k) for k in orders]

    def _kernel(self):
        """(library, table) for :func:`speedopt.path_kernel.evaluate` of this path's own
        :meth:`evaluate_orders`, or None (numpy evaluates it): paths made of segment tables
        override it."""
        return None

    def _compiled_orders(self, s: np.ndarray, orders: Sequence[int],
                         view: tuple[float, float, float, bool] | None = None) -> list[np.ndarray] | None:
        """:meth:`evaluate_orders` (or, with ``view``, a SubPath's of this path) by the compiled
        kernel, the same values; None where numpy must evaluate (no kernel or table, order 3)."""
        if not path_kernel.ORDERS.issuperset(orders):
            return None
        kernel = self._kernel()
        if kernel is None:
            return None
        return path_kernel.evaluate(*kernel, np.ascontiguousarray(s, dtype=float).reshape(-1), orders, view)

    def source(self, s: float) -> PathSource:
        """Human-readable place on the path, e.g. a G-code line; override where known."""
        return PathSource(f"{self.name} at s = {s * 1e3:.2f} mm of {self.length * 1e3:.2f} mm")

    def breakpoints(self) -> np.ndarray:
        """Values of s where the geometry is only C0/C1 (segment joins); the grid includes them."""
        return np.array([0.0, self.length])

    def joins(self) -> np.ndarray:
        """The breakpoints where derivatives may really jump (not mere grid hints); default: all."""
        return self.breakpoints()
