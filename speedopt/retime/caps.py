"""Speed caps besides the drive limits: a top speed, and the flow a hot end can melt (SI)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..gcode.reader import Move
from .feeds import tip_length_m


@dataclass(frozen=True)
class SpeedCaps:
    """Caps on the path speed besides the drive limits, e.g. what the hot end can melt (SI).

    ``max_speed`` (m/s) caps every move, travels included; ``max_flow`` (m^3/s) caps each
    extruding move at the speed where its filament feed (its E per length, filament of
    ``filament_diameter`` m) reaches that volume rate.  None: no cap.
    """

    max_speed: float | None = None
    max_flow: float | None = None
    filament_diameter: float = 1.75e-3

    def __post_init__(self) -> None:
        for name in ("max_speed", "max_flow", "filament_diameter"):
            v = getattr(self, name)
            if v is not None and not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number, got {v!r}")

    @property
    def active(self) -> bool:
        return self.max_speed is not None or self.max_flow is not None

    def move_cap(self, m: Move) -> float:
        """The path-speed cap of one move (m/s); inf when none applies."""
        cap = math.inf if self.max_speed is None else self.max_speed
        if self.max_flow is not None and m.kind == "extrude" and m.e_delta > 0:
            length = tip_length_m(m)
            if length > 0:
                area = math.pi * self.filament_diameter**2 / 4
                cap = min(cap, self.max_flow * length / (area * m.e_delta * 1e-3))
        return cap

    def for_moves(self, moves: list[Move], intervals: np.ndarray) -> np.ndarray | None:
        """Caps (m/s) along a blended chain of ``moves`` occupying ``intervals`` (m).  A move's
        feed is written for its original length, longer than its blended interval (corners are
        cut), so the cap on the path is scaled by that ratio: the written F stays within it."""
        if not self.active:
            return None
        caps = np.array([self.move_cap(m) for m in moves])
        original = np.array([tip_length_m(m) for m in moves])  # 0 for A-only moves: no scaling
        blended = intervals[:, 1] - intervals[:, 0]
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.where(original > 0, np.minimum(blended / original, 1.0), 1.0)
        return caps * ratio

    def as_json(self) -> dict[str, float]:
        out = {}
        if self.max_speed is not None:
            out["max_speed_mm_s"] = self.max_speed * 1e3
        if self.max_flow is not None:
            out["max_flow_mm3_s"] = self.max_flow * 1e9
            out["filament_diameter_mm"] = self.filament_diameter * 1e3
        return out
