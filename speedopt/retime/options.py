"""What a re-timing is asked to do: one frozen, picklable options object (SI units).

:class:`RetimeOptions` is built once per run (by :func:`~speedopt.retime.retime_gcode`, the CLI or
a slicer plug-in) and handed to every stage and to worker processes unchanged.  It holds the
machine and its limits, the geometry settings (tolerance, offset), the window settings of the
timing, the piece rule of the written feeds, the speed caps, and the streaming bounds that keep
memory independent of the file's length.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace
from typing import Any

from ..errors import SpeedoptError
from ..firmware.klipper import KlipperSettings
from ..gcode.slicer_config import SlicerSettings
from ..machine import Limits, Machine, reference_machine
from ..parallel import process_pool
from ..paths.blend import DEFAULT_TOLERANCE
from ..timing import default_limits
from ..timing.windows import WindowSettings
from .caps import SpeedCaps

# The written file rounds positions to 0.001 mm (up to 0.87 um off the path): a blend tolerance
# below that cannot be honoured; above 10 mm a "blend" is no longer the slicer's corner.
MIN_TOLERANCE = 1e-6  # m
MAX_TOLERANCE = 10e-3  # m
FIRMWARES = ("generic", "klipper")


@dataclass(frozen=True)
class PieceRule:
    """How a timed move is cut into pieces, each written with one F.

    A move is cut where the optimal speed has changed by more than ``split_fraction`` since the
    last cut, but no piece is shorter than ``min_length`` (m) and no move has more than
    ``max_pieces`` pieces: more pieces follow the profile more closely and make the file longer.
    """

    split_fraction: float = 0.2
    min_length: float = 0.5e-3  # m
    max_pieces: int = 16


@dataclass(frozen=True)
class StreamSettings:
    """Bounds of the streaming pass: they keep memory independent of the file's length.

    ``segment_moves``: a segment (timed on its own, possibly in a worker process) ends at the
    first rest point after this many moves.  ``max_segment_items``: a stretch with no rest point
    by then (a spiral vase is one chain) is streamed in this process.  ``chain_part_moves``: a
    long chain is timed in parts of about this many moves.  ``max_buffered``: items waiting for
    pending travels before those are planned early.  ``travel_batch``: travels planned together
    (one set of CasADi calls).  ``travel_check_spacing`` (m): travels are checked for
    reachability this densely.  ``min_batch_length`` (m): shorter chains are timed alone (a stop
    at both ends of a tiny stretch).  ``pool_factory`` makes the worker pool
    (:func:`speedopt.parallel.process_pool`'s signature).
    """

    segment_moves: int = 1000
    max_segment_items: int = 20000
    chain_part_moves: int = 2000
    max_buffered: int = 20000
    travel_batch: int = 64
    travel_check_spacing: float = 2e-3  # m
    min_batch_length: float = 1e-6  # m
    pool_factory: Any = field(default=process_pool, compare=False)


@dataclass(frozen=True)
class RetimeOptions:
    """Everything a re-timing needs besides its G-code lines (SI units).

    ``machine`` (default: the reference machine) and ``limits`` (default: the machine's own);
    ``tolerance`` (m) bounds the corner blends; ``file`` names the input in messages and the
    report; ``offset`` (m) is added to G-code coordinates to get machine coordinates; ``window``
    sets the windowed timing; ``pieces`` the feed pieces; ``caps`` caps the path speed besides
    the drive limits; ``flow_limit`` (default True) adds to them the flow the hot end can melt
    (the machine's ``[hotend]``) and the slicer's own flow limits (its settings in the file, and
    ``slicer``: settings known from elsewhere, e.g. a post-processing script's environment), the
    strictest applying (False: drive limits and ``caps`` only); ``jobs`` > 1 times segments in
    that many worker processes (the output is the same for any value); ``progress`` None shows
    a bar only on a terminal; ``csv_rows`` bounds the drive-trajectory CSV;
    ``keep_trajectories`` keeps every timed trajectory in the report (memory grows with the
    file; for tests and studies).  ``firmware``: ``generic`` writes
    one F per piece (the piece's average speed); ``klipper`` writes what Klipper's planner follows
    (:mod:`speedopt.firmware.encode`: chords on the blends, F = peak speed, an acceleration per
    line) with a prologue for, and an epilogue restoring, ``printer`` (the printer.cfg values).
    """

    machine: Machine = field(default_factory=reference_machine)
    limits: Limits | None = None
    tolerance: float = DEFAULT_TOLERANCE
    file: str | None = None
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    window: WindowSettings = WindowSettings()
    pieces: PieceRule = PieceRule()
    caps: SpeedCaps = SpeedCaps()
    flow_limit: bool = True
    slicer: tuple[SlicerSettings, ...] = ()
    stream: StreamSettings = StreamSettings()
    jobs: int = 1
    progress: bool | None = None
    csv_rows: int = 20000
    keep_trajectories: bool = False
    firmware: str = "generic"
    printer: KlipperSettings = KlipperSettings()
    chord_angle_deg: float = 10.0

    def __post_init__(self) -> None:
        if self.machine is None:
            object.__setattr__(self, "machine", reference_machine())
        if self.limits is None:
            object.__setattr__(self, "limits", default_limits(self.machine))
        object.__setattr__(self, "offset", tuple(float(v) for v in self.offset))
        object.__setattr__(self, "slicer", tuple(self.slicer))
        if not (math.isfinite(self.tolerance) and MIN_TOLERANCE <= self.tolerance <= MAX_TOLERANCE):
            raise SpeedoptError(f"the blend tolerance must be between {MIN_TOLERANCE * 1e3:g} and "
                                f"{MAX_TOLERANCE * 1e3:g} mm, got {self.tolerance * 1e3:g} mm: the written file "
                                "rounds positions to 0.001 mm, so a smaller one cannot be honoured")
        if self.firmware not in FIRMWARES:
            raise ValueError(f"firmware must be one of {', '.join(FIRMWARES)}, got {self.firmware!r}")
        if not 0 < self.chord_angle_deg <= 45:
            raise ValueError(f"chord_angle_deg must be in (0, 45], got {self.chord_angle_deg!r}")
        if int(self.jobs) != self.jobs or self.jobs < 1:
            raise ValueError(f"jobs must be a whole number >= 1, got {self.jobs!r}")

    @property
    def source_name(self) -> str:
        """The input's name in messages."""
        return self.file if self.file is not None else "<gcode>"

    def printable(self, file_settings: SlicerSettings | None) -> RetimeOptions:
        """The options a run times with: ``caps`` completed by :meth:`SpeedCaps.printable` from the
        machine's hot end and the slicer's settings (``file_settings``, read from the G-code
        file, then ``slicer``).  For Klipper, the printer's ``max_velocity`` caps every move too:
        the firmware would."""
        caps = self.caps
        if self.firmware == "klipper":
            top = self.printer.max_velocity * 1e-3
            caps = replace(caps, max_speed=top if caps.max_speed is None else min(caps.max_speed, top))
        caps = caps.printable(self.machine.hotend, (file_settings, *self.slicer), self.flow_limit)
        return replace(self, caps=caps)

    def updated(self, **changes: Any) -> RetimeOptions:
        """A copy with ``changes`` (field names of this class; an unknown name is a TypeError)."""
        unknown = set(changes) - {f.name for f in fields(self)}
        if unknown:
            raise TypeError(f"unexpected re-timing option(s): {', '.join(sorted(unknown))}")
        return replace(self, **changes)
