"""A single tool path from a G-code file, for studies of one continuous print (optimise-duration).

Whole files are re-timed by :func:`speedopt.retime_gcode`; this picks the longest continuous
printing chain (between travels and retractions, and between cusps where the tangent reverses),
corner-blended within ``tolerance`` (m).
"""

from __future__ import annotations

from pathlib import Path as FilePath

import numpy as np

from ..gcode.chains import chains
from ..gcode.files import read_gcode
from ..gcode.reader import GcodeError
from .blend import DEFAULT_TOLERANCE, BlendedPath, blend_corners


def longest_chain_path(file: str | FilePath, tolerance: float = DEFAULT_TOLERANCE) -> BlendedPath:
    """The longest printing chain of ``file`` as a blended path (raises GcodeError if none)."""
    best: list = []
    best_len = 0.0
    for kind, moves in chains(read_gcode(file)):
        if kind != "print":
            continue
        length = sum(float(np.linalg.norm(np.subtract(m.end, m.start))) for m in moves)
        if length > best_len:
            best, best_len = moves, length
    if not best:
        raise GcodeError("no printing moves (G1 with positive E) found", line=0, file=str(file))
    path = blend_corners(best, tolerance, file=FilePath(file).name)
    if len(path.cusps):
        # A reversal forces a stop; keep the longest cusp-free stretch.
        cuts = np.concatenate([[0.0], np.sort(path.cusps), [path.length]])
        j = int(np.argmax(np.diff(cuts)))
        lo, hi = cuts[j], cuts[j + 1]
        moves = [m for m, (a, b) in zip(path.moves, path.intervals, strict=True) if a >= lo - 1e-12 and b <= hi + 1e-12]
        path = blend_corners(moves, tolerance, file=FilePath(file).name)
    path.name = f"{FilePath(file).name} (longest printing chain, lines {best[0].line}-{best[-1].line})"
    return path
