"""The re-timing report: totals, peaks, time per feature; and the header lines it puts in the file."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, fields
from functools import reduce
from itertools import groupby
from operator import add, attrgetter, itemgetter
from typing import Any

import numpy as np

from .. import __version__
from ..paths.blend import DEFAULT_TOLERANCE
from ..timing.check import LimitCheck
from ..timing.trajectory import Trajectory

_FEATURE, _FIRST, _SECOND = attrgetter("feature"), itemgetter(0), itemgetter(1)
# Fields that add up when the reports of two parts of a file are merged.
_ADDED = ("moves", "duration_s", "chains", "travels", "retractions", "windows", "fallbacks", "grid_points",
          "safe_fallbacks")


@dataclass
class StreamStats:
    """How the file went through the streaming pass (not part of the JSON report): segments and
    stretches streamed without a rest point, and the most items, feed entries and chain moves
    held at once (what memory is bounded by)."""

    segments: int = 0
    streamed: int = 0
    peak_buffered: int = 0
    peak_entries: int = 0
    peak_chain_moves: int = 0

    def merge(self, other: StreamStats) -> None:
        self.segments += other.segments
        self.streamed += other.streamed
        self.peak_buffered = max(self.peak_buffered, other.peak_buffered)
        self.peak_entries = max(self.peak_entries, other.peak_entries)
        self.peak_chain_moves = max(self.peak_chain_moves, other.peak_chain_moves)


@dataclass
class RetimeReport:
    """What a re-timing found.  ``as_json()`` is the JSON report (seconds, N, W, mm)."""

    file: str | None
    machine: str
    moves: int = 0
    duration_s: float = 0.0
    slicer_estimate_s: float | None = None
    peak_force_N: list[float] = field(default_factory=lambda: [0.0] * 4)
    peak_power_W: list[float] = field(default_factory=lambda: [0.0] * 4)
    max_blend_deviation_mm: float = 0.0
    by_feature: dict[str, float] = field(default_factory=dict)
    chains: int = 0
    travels: int = 0
    retractions: int = 0
    windows: int = 0
    fallbacks: int = 0  # windows whose entry speed had to be lowered (see timing.windows)
    grid_points: int = 0
    safe_fallbacks: int = 0  # chains timed with the safe profile (see speedopt.retime.safe)
    warnings: list[str] = field(default_factory=list)
    already_retimed: bool = False  # speedopt's own output: left unchanged
    tolerance_mm: float = DEFAULT_TOLERANCE * 1e3
    limits: dict[str, float | None] = field(default_factory=dict)
    speed_caps: dict[str, Any] = field(default_factory=dict)  # SpeedCaps.as_json()
    # Set once for the whole file (by the entry points, not merged from segments):
    slicer_by_feature: dict[str, float] = field(default_factory=dict)  # the slicer's length / F per feature
    capped_moves: dict[str, int] = field(default_factory=dict)  # extruding moves at each kind of cap
    capped_by_feature: dict[str, dict[str, int]] = field(default_factory=dict)
    slicer_settings: list[dict[str, Any]] = field(default_factory=list)  # SlicerSettings.as_json()
    time_lines: dict[str, int] = field(default_factory=dict)  # M73 and time comments rewritten
    realised: dict[str, Any] | None = None  # the written file replayed by the firmware (retime.realised)
    trajectories: list[tuple[str, float, Trajectory]] = field(default_factory=list, repr=False)
    stats: StreamStats = field(default_factory=StreamStats, repr=False)

    @classmethod
    def empty(cls, options: Any) -> RetimeReport:
        """A report with nothing timed yet, for a run of :class:`~speedopt.retime.RetimeOptions`."""
        return cls(file=options.file, machine=options.machine.name, tolerance_mm=options.tolerance * 1e3,
                   limits=options.limits.as_dict(), speed_caps=options.caps.as_json())

    def as_json(self) -> dict[str, Any]:
        """The report as JSON-ready data (``trajectories`` and ``stats`` left out)."""
        out = {
            "file": self.file,
            "machine": self.machine,
            "moves": self.moves,
            "duration_s": self.duration_s,
            "peak_force_N": list(self.peak_force_N),
            "peak_power_W": list(self.peak_power_W),
            "max_blend_deviation_mm": self.max_blend_deviation_mm,
            "by_feature": dict(self.by_feature),
            "chains": self.chains,
            "travels": self.travels,
            "retractions": self.retractions,
            "windows": self.windows,
            "fallbacks": self.fallbacks,
            "grid_points": self.grid_points,
            "tolerance_mm": self.tolerance_mm,
            "limits": dict(self.limits),
        }
        if self.speed_caps:
            out["speed_caps"] = dict(self.speed_caps)
        if self.safe_fallbacks:
            out["safe_fallbacks"] = self.safe_fallbacks
        if self.warnings:
            out["warnings"] = list(self.warnings)
        if self.already_retimed:
            out["already_retimed"] = True
        for name in ("slicer_by_feature", "capped_moves", "capped_by_feature", "slicer_settings", "time_lines"):
            value = getattr(self, name)
            if value or (name == "capped_moves" and self.speed_caps):
                out[name] = value.copy()
        if self.slicer_estimate_s is not None:
            out["slicer_estimate_s"] = self.slicer_estimate_s
        if self.realised is not None:
            out["realised"] = dict(self.realised)
        return out

    def add_check(self, check: LimitCheck) -> None:
        """Raise the peaks to those of a re-checked trajectory (np.maximum's rule, NaN included, on
        four numbers: in Python, as every window and travel calls this)."""
        self.peak_force_N = [a if a > b or a != a else b
                             for a, b in zip(self.peak_force_N, check.peaks["force"].tolist(), strict=True)]
        self.peak_power_W = [a if a > b or a != a else b
                             for a, b in zip(self.peak_power_W, check.peaks["power"].tolist(), strict=True)]

    def add_time(self, feature: str, seconds: float) -> None:
        self.by_feature[feature] = self.by_feature.get(feature, 0.0) + seconds
        self.duration_s += seconds

    def add_times(self, moves: Sequence[Any], seconds: list[float], feature: str | None = None) -> None:
        """:meth:`add_time` of each of ``moves`` in turn under ``feature or m.feature or "unknown"``,
        the same sums (each added in order, by ``functools.reduce``: no Python per move)."""
        if not seconds:
            return
        by = self.by_feature
        if feature:
            by[feature] = reduce(add, seconds, by.get(feature, 0.0))
        else:
            for name, run in groupby(zip(map(_FEATURE, moves), seconds, strict=True), _FIRST):
                name = name or "unknown"
                by[name] = reduce(add, map(_SECOND, run), by.get(name, 0.0))
        self.duration_s = reduce(add, seconds, self.duration_s)

    def warn(self, message: str) -> None:
        """Something the user should know about the output (a fallback, with its lines)."""
        self.warnings.append(message)

    def add_solver_counts(self, windows: int, fallbacks: int, grid_points: int) -> None:
        self.windows += windows
        self.fallbacks += fallbacks
        self.grid_points += grid_points

    def merge(self, other: RetimeReport) -> None:
        """Add a segment's report (timed on its own) to this one."""
        for name in _ADDED:
            setattr(self, name, getattr(self, name) + getattr(other, name))
        self.peak_force_N = np.maximum(self.peak_force_N, other.peak_force_N).tolist()
        self.peak_power_W = np.maximum(self.peak_power_W, other.peak_power_W).tolist()
        self.max_blend_deviation_mm = max(self.max_blend_deviation_mm, other.max_blend_deviation_mm)
        for feature, seconds in other.by_feature.items():
            self.by_feature[feature] = self.by_feature.get(feature, 0.0) + seconds
        self.trajectories.extend(other.trajectories)
        self.warnings.extend(other.warnings)
        self.stats.merge(other.stats)

    def snapshot(self) -> RetimeReport:
        """A copy to :meth:`restore` if what follows must be undone (every batch of short chains
        takes one: its fields copied as they are, without the constructor, the lists and
        dictionaries the timing adds to copied too)."""
        saved = object.__new__(RetimeReport)
        saved.__dict__.update(self.__dict__)
        saved.peak_force_N, saved.peak_power_W = list(self.peak_force_N), list(self.peak_power_W)
        saved.by_feature, saved.trajectories = dict(self.by_feature), list(self.trajectories)
        saved.warnings, saved.stats = list(self.warnings), object.__new__(StreamStats)
        saved.stats.__dict__.update(self.stats.__dict__)
        return saved

    def restore(self, saved: RetimeReport) -> None:
        """Back to a :meth:`snapshot` (in place: others hold this report)."""
        for f in fields(self):
            setattr(self, f.name, getattr(saved, f.name))


def format_duration(seconds: float) -> str:
    """``1d 2h 3m 4s`` as slicers write it."""
    if not math.isfinite(seconds):
        return str(seconds)
    s = int(round(seconds))
    d, s = divmod(s, 86400)
    h, s = divmod(s, 3600)
    m, s = divmod(s, 60)
    return (f"{d}d " if d else "") + (f"{h}h " if h or d else "") + f"{m}m {s}s"


HEADER_MARK = "; re-timed by speedopt"  # the first header line starts so: speedopt's own output


def header_lines(report: RetimeReport) -> list[str]:
    """The comment lines speedopt puts at the top of a re-timed file."""
    est = report.slicer_estimate_s
    slicer = f"; slicer estimate {format_duration(est)} ({est:.0f} s)" if est is not None else ""
    return [f"{HEADER_MARK} {__version__} for machine {report.machine!r} "
            f"(blend tolerance {report.tolerance_mm:g} mm, every limit re-checked with the exact inverse dynamics)",
            f"; speedopt estimated printing time = {format_duration(report.duration_s)} "
            f"({report.duration_s:.1f} s){slicer}"]
