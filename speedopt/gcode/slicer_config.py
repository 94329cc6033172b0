"""The slicer's own settings: read from the G-code file, or from a post-processing script's environment.

Where slicers put them:

* PrusaSlicer writes its whole configuration at the end of the file, ``; key = value`` lines
  between ``; prusaslicer_config = begin`` and ``; prusaslicer_config = end``;
* OrcaSlicer / Bambu Studio the same lines between ``; CONFIG_BLOCK_START`` and
  ``; CONFIG_BLOCK_END`` (at the end; for Bambu printers near the start);
* Cura states little in its header: ``;FLAVOR:Marlin`` and, for Ultimaker printers,
  ``;EXTRUDER_TRAIN.0.NOZZLE.DIAMETER:0.4``; it has no flow limit;
* PrusaSlicer (and OrcaSlicer) run a post-processing script with every setting in the
  environment as ``SLIC3R_<KEY>`` (``SLIC3R_FILAMENT_MAX_VOLUMETRIC_SPEED=15``).

Values of multi-extruder settings are comma-separated (``; nozzle_diameter = 0.4,0.4``).  These
slicers write ``0`` for a limit that is not set.  The configuration is at the end of the file
while re-timing streams from the start, so :func:`read_file_settings` reads it first by scanning
the file's tail backwards (then its head, for Cura and for a block near the start); for lines in
memory, :func:`settings_from_lines`.  Values are kept as the slicer wrote them (mm, mm^3/s);
the properties of :class:`SlicerSettings` give them in SI.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

# The firmware encodings of the re-timed output (``retime --firmware``): only Klipper's cares
# which firmware the file was sliced for.
FIRMWARES = ("klipper", "generic")

# The settings speedopt uses: the volumetric flow limits of the filament and of the print
# settings (mm^3/s, 0 = not set), the filament and nozzle diameters (mm), the G-code flavour.
FLOW_KEYS = ("filament_max_volumetric_speed", "max_volumetric_speed")
SETTING_KEYS = (*FLOW_KEYS, "filament_diameter", "nozzle_diameter", "gcode_flavor")

_BLOCKS = {  # start marker -> end marker (lower case, after the leading ';' and blanks)
    "prusaslicer_config = begin": "prusaslicer_config = end",
    "config_block_start": "config_block_end",
}
_CURA_KEYS = {"flavor": "gcode_flavor", "extruder_train.0.nozzle.diameter": "nozzle_diameter"}
TAIL_CHUNK = 1 << 16  # bytes read per step of the backward scan
TAIL_LIMIT = 4 << 20  # bytes: a configuration block larger than this is not looked for further
_MOVES = {"G0", "G1", "G2", "G3"}
HEAD_LINES = 20000  # lines of the head scanned for Cura's header or a block near the start


@dataclass(frozen=True)
class SlicerSettings:
    """The settings speedopt uses, as the slicer wrote them, and where they came from.

    ``values``: ``(key, text)`` pairs for the keys of :data:`SETTING_KEYS` that were found;
    ``origin``: ``"slicer file"`` or ``"environment"``; ``slicer``: the slicer's name when known.
    """

    values: tuple[tuple[str, str], ...] = ()
    origin: str = "slicer file"
    slicer: str | None = None

    def get(self, key: str) -> str | None:
        for k, v in self.values:
            if k == key:
                return v
        return None

    def numbers(self, key: str) -> list[float]:
        """The values of ``key`` that are set: finite and > 0, one per extruder (comma-separated)."""
        text = self.get(key)
        out = []
        for part in (text or "").replace(";", ",").split(","):
            try:
                value = float(part.strip().rstrip("%"))
            except ValueError:
                continue
            if math.isfinite(value) and value > 0:
                out.append(value)
        return out

    def flow_limits(self) -> list[tuple[str, float]]:
        """``(key, m^3/s)`` of every flow limit that is set; of several extruders' values the
        strictest (speedopt does not track which extruder prints a move)."""
        return [(key, min(values) * 1e-9) for key in FLOW_KEYS if (values := self.numbers(key))]

    @property
    def filament_diameter(self) -> float | None:
        """m; of several extruders' values the largest, so the flow of any move is not underestimated."""
        values = self.numbers("filament_diameter")
        return max(values) * 1e-3 if values else None

    @property
    def nozzle_diameter(self) -> float | None:
        """m (the first extruder's)."""
        values = self.numbers("nozzle_diameter")
        return values[0] * 1e-3 if values else None

    @property
    def gcode_flavor(self) -> str | None:
        return self.get("gcode_flavor")

    def as_json(self) -> dict[str, object]:
        out: dict[str, object] = {"from": self.origin}
        if self.slicer:
            out["slicer"] = self.slicer
        out.update(self.values)
        return out


def config_line(line: str) -> tuple[str, str] | None:
    """``(key, value)`` of a ``; key = value`` configuration line, else None."""
    if not line.startswith(";") or " = " not in line:
        return None
    key, _, value = line[1:].partition(" = ")
    key = key.strip()
    if not key or " " in key:
        return None
    return key, value.strip()


def _slicer_name(line: str) -> str | None:
    body = line.lstrip("; ").strip()
    if body.lower().startswith("generated by "):
        words = body[13:].split()
        return words[0] if words else None
    if body.lower().startswith("generated with cura"):
        return "Cura"
    return None


class _Collector:
    """Settings from comment lines: configuration blocks, and Cura's header keys."""

    def __init__(self) -> None:
        self.found: dict[str, str] = {}
        self.slicer: str | None = None
        self.end: str | None = None  # the end marker of the block being read
        self.blocks = 0

    def add(self, line: str) -> None:
        if not line.startswith(";"):
            return
        body = line[1:].strip()
        low = body.lower()
        if self.end is not None:
            if low == self.end:
                self.end = None
                return
            pair = config_line(line)
            if pair is not None and pair[0] in SETTING_KEYS:
                self.found.setdefault(*pair)
            return
        if low in _BLOCKS:
            self.end, self.blocks = _BLOCKS[low], self.blocks + 1
            return
        if self.slicer is None:
            self.slicer = _slicer_name(line)
        key, sep, value = body.partition(":")
        target = _CURA_KEYS.get(key.strip().lower()) if sep else None
        if target is not None:
            self.found.setdefault(target, value.strip())

    def settings(self, origin: str = "slicer file") -> SlicerSettings:
        return SlicerSettings(tuple((k, self.found[k]) for k in SETTING_KEYS if k in self.found), origin,
                              self.slicer)


def _block_start(lines: Sequence[str]) -> int | None:
    """Index of the last configuration block's start line in ``lines``, scanning backwards."""
    for i in range(len(lines) - 1, -1, -1):
        line = lines[i]
        if line.startswith(";") and line[1:].strip().lower() in _BLOCKS:
            return i
    return None


def _scan_head(lines: Iterable[str], collector: _Collector) -> int:
    """Feed the head of a file to ``collector``: up to its first move (headers come before any)
    or :data:`HEAD_LINES` lines, and to the end of a block begun by then.  Returns the number of
    lines read."""
    n = 0
    for line in lines:
        if collector.end is None and (n >= HEAD_LINES or line[:2].upper() in _MOVES):
            break
        collector.add(line)
        n += 1
    return n


def settings_from_lines(lines: Sequence[str]) -> SlicerSettings:
    """The slicer's settings in G-code ``lines`` held in memory (with or without newlines):
    the head (Cura's header keys, the slicer's name, a block near the start) and the last
    configuration block, found scanning back from the end."""
    collector = _Collector()  # its tests strip what they read: newlines may stay
    read = _scan_head(lines, collector)
    start = _block_start(lines)
    if start is not None and start >= read:
        for line in lines[start:]:
            collector.add(line)
    return collector.settings()


def _tail_lines(f, size: int, limit: int) -> list[str]:
    """The file's last lines, back to a configuration block's start line (or ``limit`` bytes)."""
    data = b""
    pos = size
    markers = (b"; prusaslicer_config = begin", b"; CONFIG_BLOCK_START")
    while pos > 0 and size - pos < limit:
        step = min(TAIL_CHUNK, pos)
        pos -= step
        f.seek(pos)
        data = f.read(step) + data
        if any(m in data for m in markers):
            break
    lines = data.decode("utf-8", errors="replace").splitlines()
    return lines[1:] if pos > 0 else lines  # the first line may be cut


def read_file_settings(path: str | Path, limit: int = TAIL_LIMIT) -> SlicerSettings:
    """The slicer's settings in the G-code file ``path``, read cheaply before the file is streamed:
    its tail, scanned backwards to the configuration block's start (at most ``limit`` bytes), and
    its head (Cura's header, a block near the start, the slicer's name).  A file without any gives
    empty settings.  Bad bytes are replaced here: the streaming pass reports them with their line."""
    with open(path, "rb") as f:
        size = f.seek(0, os.SEEK_END)
        tail = _tail_lines(f, size, limit)
        f.seek(0)
        collector = _Collector()
        _scan_head((raw.decode("utf-8", errors="replace").rstrip("\r\n") for raw in f), collector)
    start = _block_start(tail)
    if start is not None:  # read twice when the head reached it: the first value of a key is kept
        for line in tail[start:]:
            collector.add(line)
    return collector.settings()


def settings_from_environment(env: Mapping[str, str] | None = None) -> SlicerSettings | None:
    """The settings a slicer passes to a post-processing script as ``SLIC3R_<KEY>`` variables
    (default: this process's environment), or None when there are none."""
    env = os.environ if env is None else env
    found = [(key, env[f"SLIC3R_{key.upper()}"].strip()) for key in SETTING_KEYS if f"SLIC3R_{key.upper()}" in env]
    if not found:
        return None
    return SlicerSettings(tuple(found), "environment", None)



def gcode_flavour(source: SlicerSettings | Sequence[str] | None) -> str | None:
    """The firmware the file was sliced for, in lower case: PrusaSlicer's / OrcaSlicer's
    ``; gcode_flavor = klipper`` (``marlin2``, ``reprapfirmware``, ...) or Cura's ``;FLAVOR:Marlin``
    (``griffin``, ``reprap``, ...); None when the file does not say.

    ``source``: settings already read (:func:`read_file_settings`, :func:`settings_from_lines`,
    :func:`settings_from_environment`), so the file is not read again, or the G-code lines themselves.
    """
    if source is None:
        return None
    settings = source if isinstance(source, SlicerSettings) else settings_from_lines(source)
    flavour = (settings.gcode_flavor or "").strip().lower()
    return flavour or None


def flavour_warning(flavour: str | None, firmware: str) -> str | None:
    """A one-line warning when a file sliced for ``flavour`` (:func:`gcode_flavour`) is re-timed
    for ``firmware`` (one of :data:`FIRMWARES`) and the two disagree, else None.

    Only ``"klipper"`` output depends on the firmware (its velocity-limit commands); ``"generic"``
    (F words only) runs anywhere, and an unknown flavour gives no warning."""
    if firmware not in FIRMWARES:
        raise ValueError(f"firmware must be one of {', '.join(FIRMWARES)}, got {firmware!r}")
    if firmware != "klipper" or flavour is None or flavour == "klipper":
        return None
    return (f"the slicer's G-code flavour is '{flavour}', not klipper, but the output is encoded for Klipper "
            f"(SET_VELOCITY_LIMIT): if the printer does not run Klipper, re-time with --firmware generic")
