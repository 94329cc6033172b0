"""Geometric tool paths (tip position and platform angle over arc length, SI units)."""

from __future__ import annotations

from pathlib import Path as FilePath

from .base import PathSource, ToolPath
from .helix import HelixPath, paper_helix
from .spline import PathFileError, SplinePath, read_csv_path

__all__ = ["HelixPath", "PathFileError", "PathSource", "SplinePath", "ToolPath", "load_path", "paper_helix",
           "read_csv_path"]

PAPER_HELIX = "paper-helix"


def load_path(spec: str | ToolPath | None) -> ToolPath:
    """A path from 'paper-helix' (default), a CSV file (x, y, z[, theta] in m, rad) or a G-code file.

    For G-code, the longest continuous printing chain (corner-blended) is used; re-timing a whole
    file is :func:`speedopt.retime_gcode`.
    """
    if spec is None or isinstance(spec, ToolPath):
        return spec if spec is not None else paper_helix()
    if spec == PAPER_HELIX:
        return paper_helix()
    suffix = FilePath(spec).suffix.lower()
    if suffix == ".csv":
        return read_csv_path(spec)
    if suffix in (".gcode", ".gco", ".g", ".nc"):
        from .gcode_path import longest_chain_path

        return longest_chain_path(spec)
    raise PathFileError(f"{spec}: unknown path source; give '{PAPER_HELIX}', a .csv or a .gcode file")
