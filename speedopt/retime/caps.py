"""Speed caps besides the drive limits: a top speed, the flow a hot end can melt, the slicer's own
speeds on chosen features (SI).

Flow limits come from several places -- the machine file's ``[hotend]``, the slicer's settings in
the G-code file or in its post-processing environment, the command line or the caller -- and the
strictest one applies (:meth:`SpeedCaps.printable` gathers them at the start of a run).  Each
limit keeps where it came from, for the report.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field, replace
from functools import lru_cache
from operator import attrgetter
from typing import TYPE_CHECKING

import numpy as np

from ..gcode.reader import Move
from .feeds import move_lengths, tip_length_m

if TYPE_CHECKING:
    from ..gcode.slicer_config import SlicerSettings
    from ..machine import Hotend

DEFAULT_FILAMENT_DIAMETER = 1.75e-3  # m, when neither the caller, the slicer nor the machine says
# Which cap bounds a move, in the report's counts.
MAX_SPEED, FLOW, SLICER_SPEED = "max_speed", "flow", "slicer_speed"
# The caps of :meth:`SpeedCaps.bindings` by number (its ``which``): none, then the three above.
CAP_NAMES: tuple[str | None, ...] = (None, MAX_SPEED, FLOW, SLICER_SPEED)
_KIND, _E_DELTA, _FEED, _FEATURE = attrgetter("kind"), attrgetter("e_delta"), attrgetter("feed"), attrgetter("feature")
_EXTRUDE = "extrude".__eq__
ARRAY_MIN_MOVES = 32  # fewer moves than this: their caps are found one by one (cheaper than numpy's set-up)


@lru_cache(maxsize=256)
def feature_key(name: str | None) -> str:
    """A feature name compared case-, space- and punctuation-insensitively: PrusaSlicer's
    ``;TYPE:External perimeter`` is ``ExternalPerimeter`` or ``external_perimeter``."""
    return re.sub(r"[^0-9a-z]", "", (name or "").lower())


@dataclass(frozen=True)
class FlowLimit:
    """A volumetric flow limit (m^3/s) and where it came from: ``origin`` is "machine file",
    "slicer file", "environment", "command line" or "caller"; ``key`` names the setting."""

    value: float
    origin: str
    key: str

    def __post_init__(self) -> None:
        if not (math.isfinite(self.value) and self.value > 0):
            raise ValueError(f"flow limit {self.key} must be a positive number, got {self.value!r}")

    def as_json(self) -> dict[str, object]:
        return {"mm3_s": self.value * 1e9, "from": self.origin, "key": self.key}


def bound_arrays(lengths: list[float], bound: list[tuple[float, str | None]]
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:meth:`SpeedCaps.bindings`' arrays from :meth:`SpeedCaps.bindings_one_by_one`'s lists."""
    return np.array(lengths, dtype=float), np.array([c for c, _ in bound], dtype=float), \
        np.array([CAP_NAMES.index(w) for _, w in bound], dtype=np.int8)


@dataclass(frozen=True)
class SpeedCaps:
    """Caps on the path speed besides the drive limits, e.g. what the hot end can melt (SI).

    ``max_speed`` (m/s) caps every move, travels included.  Each extruding move is capped at the
    speed where its filament feed (its E per length, filament of ``filament_diameter`` m) reaches
    the strictest flow limit (m^3/s): ``max_flow`` (the caller's own) or one of ``flow_limits``.
    Extruding moves of the features in ``keep_slicer_speeds`` (names as in ``;TYPE:`` comments,
    compared by :func:`feature_key`) are capped at their own F, the slicer's speed.
    ``filament_diameter`` None: the slicer's, else the machine's, else 1.75 mm
    (:meth:`printable`); ``diameter_from`` says where a given one came from.  None: no cap.
    """

    max_speed: float | None = None
    max_flow: float | None = None
    filament_diameter: float | None = None
    flow_limits: tuple[FlowLimit, ...] = ()
    keep_slicer_speeds: tuple[str, ...] = ()
    diameter_from: str = "caller"
    _flow: FlowLimit | None = field(init=False, repr=False, compare=False, default=None)
    _keep: frozenset[str] = field(init=False, repr=False, compare=False, default=frozenset())
    # (binding's constants, worked out once: it runs about three times for every extruding move)
    _top: tuple[float, str | None] = field(init=False, repr=False, compare=False, default=(math.inf, None))
    _area: float = field(init=False, repr=False, compare=False, default=0.0)

    def __post_init__(self) -> None:
        for name in ("max_speed", "max_flow", "filament_diameter"):
            v = getattr(self, name)
            if v is not None and not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number, got {v!r}")
        object.__setattr__(self, "flow_limits", tuple(self.flow_limits))
        object.__setattr__(self, "keep_slicer_speeds", tuple(self.keep_slicer_speeds))
        limits = list(self.flow_limits)
        if self.max_flow is not None:
            limits.append(FlowLimit(self.max_flow, "caller", "max_flow"))
        object.__setattr__(self, "_flow", min(limits, key=lambda f: f.value) if limits else None)
        object.__setattr__(self, "_keep", frozenset(feature_key(f) for f in self.keep_slicer_speeds) - {""})
        object.__setattr__(self, "_top", (math.inf, None) if self.max_speed is None else (self.max_speed, MAX_SPEED))
        object.__setattr__(self, "_area", math.pi * self.diameter**2 / 4)

    @property
    def flow(self) -> FlowLimit | None:
        """The flow limit that applies: the strictest one (None: no flow cap)."""
        return self._flow

    @property
    def diameter(self) -> float:
        """The filament diameter the flow of a move is computed with (m)."""
        return DEFAULT_FILAMENT_DIAMETER if self.filament_diameter is None else self.filament_diameter

    @property
    def active(self) -> bool:
        return self.max_speed is not None or self._flow is not None or bool(self._keep)

    def keeps(self, feature: str | None) -> bool:
        """True when moves of ``feature`` keep the slicer's F as a cap."""
        return bool(self._keep) and feature_key(feature) in self._keep

    def binding(self, m: Move, length: float | None = None) -> tuple[float, str | None]:
        """The path-speed cap of one move (m/s; inf when none applies) and which cap it is
        (:data:`MAX_SPEED`, :data:`FLOW`, :data:`SLICER_SPEED`; None: none); ``length``: the
        move's :func:`tip_length_m` where the caller has it."""
        cap, which = self._top
        if m.kind != "extrude" or m.e_delta <= 0:
            return cap, which
        if length is None:
            length = tip_length_m(m)
        if length <= 0:
            return cap, which
        flow = self._flow
        if flow is not None:
            flow_cap = flow.value * length / (self._area * m.e_delta * 1e-3)
            if flow_cap < cap:
                cap, which = flow_cap, FLOW
        if self._keep and m.feed is not None and feature_key(m.feature) in self._keep:
            slicer_cap = m.feed / 60.0 * 1e-3  # F is mm/min along the move's tip path
            if slicer_cap < cap:
                cap, which = slicer_cap, SLICER_SPEED
        return cap, which

    def bindings(self, moves: Sequence[Move]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`binding` of many moves at once, the same caps: (each move's
        :func:`tip_length_m`, its cap in m/s, which cap it is as an index of :data:`CAP_NAMES`),
        the rule's tests and arithmetic on arrays (no Python per move but where slicer speeds
        are kept)."""
        n = len(moves)
        if n < ARRAY_MIN_MOVES:  # (move by move: numpy's cost per call is more than a few moves')
            return bound_arrays(*self.bindings_one_by_one(moves))
        lengths = move_lengths(moves)[1]
        top, top_which = self._top
        cap = np.full(n, top)
        which = np.full(n, CAP_NAMES.index(top_which), dtype=np.int8)
        if not n or (self._flow is None and not self._keep):
            return lengths, cap, which
        e_delta = np.array(list(map(_E_DELTA, moves)), dtype=float)
        # (binding's "skip unless extruding, e_delta > 0 and length > 0", NaN passing as it does there)
        capped = ~(e_delta <= 0) & ~(lengths <= 0)
        if not all(map(_EXTRUDE, map(_KIND, moves))):
            capped &= np.array(list(map(_EXTRUDE, map(_KIND, moves))), dtype=bool)
        flow = self._flow
        if flow is not None:
            with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
                flow_cap = flow.value * lengths / (self._area * e_delta * 1e-3)
            lower = capped & (flow_cap < cap)
            cap[lower] = flow_cap[lower]
            which[lower] = CAP_NAMES.index(FLOW)
        if self._keep:
            feeds = list(map(_FEED, moves))
            kept = np.fromiter((f is not None and feature_key(name) in self._keep
                                for f, name in zip(feeds, map(_FEATURE, moves), strict=True)), bool, n)
            slicer_cap = np.array([math.nan if f is None else f for f in feeds], float) / 60.0 * 1e-3
            lower = capped & kept & (slicer_cap < cap)
            cap[lower] = slicer_cap[lower]
            which[lower] = CAP_NAMES.index(SLICER_SPEED)
        return lengths, cap, which

    def bindings_one_by_one(self, moves: Sequence[Move]) -> tuple[list[float], list[tuple[float, str | None]]]:
        """Each move's :func:`tip_length_m` and its :meth:`binding` (cap, which), in lists: what
        :meth:`bindings` finds for a few moves (:func:`bound_arrays` makes them its arrays)."""
        lengths = list(map(tip_length_m, moves))
        return lengths, list(map(self.binding, moves, lengths))

    def move_cap(self, m: Move) -> float:
        """The path-speed cap of one move (m/s); inf when none applies."""
        return self.binding(m)[0]

    def for_moves(self, moves: list[Move], intervals: np.ndarray,
                  bound: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None) -> np.ndarray | None:
        """Caps (m/s) along a blended chain of ``moves`` occupying ``intervals`` (m).  A move's
        feed is written for its original length, longer than its blended interval (corners are
        cut), so the cap on the path is scaled by that ratio: the written F stays within it.
        ``bound``: the moves' :meth:`bindings`, where the caller has them."""
        if not self.active:
            return None
        original, caps, _ = self.bindings(moves) if bound is None else bound  # length 0 (A only): no scaling
        blended = intervals[:, 1] - intervals[:, 0]
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.where(original > 0, np.minimum(blended / original, 1.0), 1.0)
        return caps * ratio

    def printable(self, hotend: Hotend | None, settings: Iterable[SlicerSettings | None],
                  flow_limit: bool = True) -> SpeedCaps:
        """These caps with what a run brings in: with ``flow_limit``, the hot end's flow
        (``hotend``, from the machine file) and the flow limits set in the slicer's ``settings``
        (file first, then environment); the strictest flow limit applies.  The filament diameter,
        unless given: the slicer's, else the hot end's, else 1.75 mm."""
        settings = [s for s in settings if s is not None]
        limits = list(self.flow_limits)
        if flow_limit:
            if hotend is not None:
                limits.append(FlowLimit(hotend.max_flow, "machine file", "[hotend] max_flow_mm3_s"))
            limits += [FlowLimit(value, s.origin, key) for s in settings for key, value in s.flow_limits()]
        unique = list(dict.fromkeys(limits))  # the same limit gathered twice counts once
        diameter, origin = self.filament_diameter, self.diameter_from
        if diameter is None:
            found = [(s.filament_diameter, s.origin) for s in settings if s.filament_diameter is not None]
            if hotend is not None:
                found.append((hotend.filament_diameter, "machine file"))
            diameter, origin = found[0] if found else (DEFAULT_FILAMENT_DIAMETER, "default")
        return replace(self, flow_limits=tuple(unique), filament_diameter=diameter, diameter_from=origin)

    def as_json(self) -> dict[str, object]:
        out: dict[str, object] = {}
        if self.max_speed is not None:
            out["max_speed_mm_s"] = self.max_speed * 1e3
        if self._flow is not None:
            out["max_flow_mm3_s"] = self._flow.value * 1e9
            out["max_flow_from"] = self._flow.origin
            out["filament_diameter_mm"] = self.diameter * 1e3
            out["filament_diameter_from"] = self.diameter_from if self.filament_diameter is not None else "default"
            limits = list(self.flow_limits)
            if self.max_flow is not None:
                limits.append(FlowLimit(self.max_flow, "caller", "max_flow"))
            out["flow_limits"] = [f.as_json() for f in limits]
        if self.keep_slicer_speeds:
            out["keep_slicer_speeds"] = list(self.keep_slicer_speeds)
        return out
