"""A helix tip path, the paper's test case (Table 1: 20 turns, radius 50 mm, 10 mm high)."""

from __future__ import annotations

import math

import numpy as np

from .base import ToolPath


class HelixPath(ToolPath):
    """Helix about a vertical axis through ``centre`` (x, y), rising ``height`` over ``turns``.

    Parameterised exactly by arc length; starts at angle ``start_angle`` (rad) from +x at
    height ``z0``; the platform angle is the constant ``theta`` (rad).  SI units.
    """

    def __init__(self, radius: float = 0.05, turns: float = 20.0, height: float = 0.01,
                 centre: tuple[float, float] = (0.0, 0.0), z0: float = 0.0,
                 start_angle: float = 0.0, theta: float = 0.0, name: str = "helix"):
        if radius <= 0 or turns <= 0 or height < 0:
            raise ValueError("helix needs radius > 0, turns > 0 and height >= 0")
        self.radius, self.turns, self.height = radius, turns, height
        self.centre, self.z0, self.start_angle, self.theta = centre, z0, start_angle, theta
        self.name = name
        self._length = turns * math.hypot(2 * math.pi * radius, height / turns)
        self._omega = 2 * math.pi * turns / self._length  # rad of angle per m of arc
        self._rise = height / self._length  # dz/ds

    @property
    def length(self) -> float:
        return self._length

    def evaluate(self, s: np.ndarray, order: int = 0) -> np.ndarray:
        s = np.atleast_1d(np.asarray(s, dtype=float))
        phi = self.start_angle + self._omega * s
        w, r = self._omega, self.radius
        out = np.zeros((len(s), 4))
        # d^k/ds^k of r cos(phi) is r w^k cos(phi + k pi/2)
        out[:, 0] = r * w**order * np.cos(phi + order * math.pi / 2)
        out[:, 1] = r * w**order * np.sin(phi + order * math.pi / 2)
        if order == 0:
            out[:, 0] += self.centre[0]
            out[:, 1] += self.centre[1]
            out[:, 2] = self.z0 + self._rise * s
            out[:, 3] = self.theta
        elif order == 1:
            out[:, 2] = self._rise
        return out


def paper_helix() -> HelixPath:
    """The paper's cylinder (Table 1) as one continuous helix starting at (0.05, 0, 0)."""
    return HelixPath(radius=0.05, turns=20, height=0.01, name="paper-helix")
