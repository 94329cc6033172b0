"""Machine-readable outputs: CSV and JSON, written atomically (:func:`speedopt.fileio.atomic_output`)."""

from __future__ import annotations

import io
import json
import os
import sys
from collections.abc import Sequence
from typing import Any, TextIO

import numpy as np

from .fileio import atomic_output


def format_csv(columns: Sequence[str], rows: np.ndarray, fh: TextIO) -> None:
    fh.write(",".join(columns) + "\n")
    np.savetxt(fh, np.asarray(rows, dtype=float), delimiter=",", fmt="%.10g")


def write_csv(path: str | os.PathLike | None, columns: Sequence[str], rows: np.ndarray) -> None:
    """Write a table with a header; ``path`` None or '-' means standard output."""
    if path is None or str(path) == "-":
        buf = io.StringIO()
        format_csv(columns, rows, buf)
        sys.stdout.write(buf.getvalue())
        return
    with atomic_output(path) as fh:
        format_csv(columns, rows, fh)


def write_json(path: str | os.PathLike, data: Any) -> None:
    with atomic_output(path) as fh:
        json.dump(data, fh, indent=2)
        fh.write("\n")


def rounded(x: Any, digits: int = 6) -> Any:
    """JSON-friendly: numpy to lists/floats, rounded to ``digits`` significant digits."""
    if isinstance(x, dict):
        return {k: rounded(v, digits) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [rounded(v, digits) for v in x]
    if isinstance(x, np.ndarray):
        return rounded(x.tolist(), digits)
    if isinstance(x, np.floating | float):
        v = float(x)
        return float(f"{v:.{digits}g}") if np.isfinite(v) else None
    if isinstance(x, np.integer):
        return int(x)
    return x
