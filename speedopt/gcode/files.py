"""G-code files on disk: strict UTF-8 reading with line numbers, and atomic replacement.

A re-timed file is never left half-written: output goes to ``.<name>.speedopt-<pid>-<random>.tmp``
beside the target and is renamed over it only when complete (:func:`atomic_output`, shared
with the reports in :mod:`speedopt.fileio`); a temporary file left by a killed run is removed by
the next run for the same target.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

from ..fileio import OutputError, atomic_output, atomic_write_lines, clean_stale_temps, strict_utf8_lines
from .reader import GcodeError, Item, parse_gcode

__all__ = ["OutputError", "atomic_output", "atomic_write_lines", "clean_stale_temps", "iter_lines", "read_gcode",
           "read_lines"]


def iter_lines(path: str | Path) -> Iterator[str]:
    """The lines of a G-code file, read lazily (strict UTF-8; a bad byte raises GcodeError with its
    line), newlines removed."""
    return strict_utf8_lines(path, GcodeError, strip_newlines=True)


def read_gcode(path: str | Path) -> Iterator[Item]:
    """Parse a G-code file (strict UTF-8), streaming; a bad byte raises GcodeError with its line."""
    return parse_gcode(iter_lines(path), str(path))


def read_lines(path: str | Path) -> list[str]:
    """The lines of a G-code file (strict UTF-8, numbered like :func:`read_gcode`), newlines removed."""
    return list(iter_lines(path))
