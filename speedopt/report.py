"""Machine-readable outputs: CSV and JSON, written atomically (temporary file, then replace)."""

from __future__ import annotations

import contextlib
import io
import json
import os
import sys
import tempfile
from collections.abc import Iterator, Sequence
from pathlib import Path as FilePath
from typing import Any, TextIO

import numpy as np


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike) -> Iterator[TextIO]:
    """Open ``path`` for writing so that it is either fully written or left untouched.

    Writes go to a temporary file in the same directory, which is flushed, fsynced and renamed
    over ``path`` only when the block finishes without an exception.
    """
    target = FilePath(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent or ".")
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="") as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        with contextlib.suppress(OSError):  # keep the file's mode, or give a new one the usual mode
            os.chmod(tmp, target.stat().st_mode & 0o7777 if target.exists() else 0o666 & ~_umask())
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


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
    with atomic_open(path) as fh:
        format_csv(columns, rows, fh)


def write_json(path: str | os.PathLike, data: Any) -> None:
    with atomic_open(path) as fh:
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
