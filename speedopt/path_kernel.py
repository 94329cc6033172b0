"""Compiled evaluation of line/arc tip paths and of the poses under them (``path_kernel.c``).

A window's solve and re-check evaluate the path at a few hundred s at a time, a thousand times a
file; numpy spends most of such a call in the overhead of some eighty small operations.  The
kernel does the same arithmetic point by point in one call: :func:`evaluate` is
``SegmentPath``/``ConcatPath``/``SubPath.evaluate_orders`` and :func:`poses` is
:func:`speedopt.kinematics.pose_from_tip`, bit for bit (the same operations in the same order,
tests/test_path_kernel.py holds them to numpy).  Their cos and sin are libm's: the kernel is used
only after a check, once per process, that they equal numpy's on a probe set (numpy may use SIMD
trigonometry of its own on some machines).  ``SPEEDOPT_PATH_KERNEL=0`` switches it off (numpy
is the reference and the fallback: no compiler, a failed build, orders above 2, NaN positions).
SI units throughout (m, rad).
"""

from __future__ import annotations

import ctypes
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from .arrays import data_address
from .numeric import CKernel

SOURCE = Path(__file__).with_name("path_kernel.c")
ORDERS = frozenset((0, 1, 2))  # the derivative orders the kernel evaluates (order 3 stays with numpy)


# a SegmentPath's arrays the kernel reads, in the order of the C struct's fields
COLUMNS = ("s0", "seg_length", "_c", "_e1", "_e2", "_v", "_r", "_rr", "_phi0", "_omega")
COLUMN_WIDTHS = (1, 1, 4, 4, 4, 4, 1, 1, 1, 1)
BLOCK_WIDTH = sum(COLUMN_WIDTHS)  # values per segment in SegmentPath.stacked's block
_BLOCK_STARTS = tuple(sum(COLUMN_WIDTHS[:k]) for k in range(len(COLUMNS)))  # each column's, in segment counts


class PathTable(ctypes.Structure):
    """The C ``path_table``: a path's segment rows and, for a concatenation, its parts."""

    _fields_ = [("concat", ctypes.c_int64), ("nseg", ctypes.c_int64),
                *((name, ctypes.c_void_p) for name in COLUMNS), ("length", ctypes.c_double),
                ("nparts", ctypes.c_int64), ("offsets", ctypes.c_void_p),
                ("lengths", ctypes.c_void_p), ("first", ctypes.c_void_p), ("count", ctypes.c_void_p),
                ("nsnap", ctypes.c_int64), ("snap_s", ctypes.c_void_p), ("snap_local", ctypes.c_void_p),
                ("snap_part", ctypes.c_void_p)]


def _declare(lib: ctypes.CDLL) -> None:
    vp, i64, dbl = ctypes.c_void_p, ctypes.c_int64, ctypes.c_double
    lib.path_evaluate.restype = ctypes.c_int
    lib.path_evaluate.argtypes = [vp, i64, vp, i64, dbl, dbl, dbl, i64, vp, vp, vp]
    lib.pose_from_tip.restype = None
    lib.pose_from_tip.argtypes = [i64, vp, i64, vp, vp, vp, vp, vp, vp]
    lib.segment_rows.restype = ctypes.c_int
    lib.segment_rows.argtypes = [vp, i64, vp, vp, vp]
    lib.table_valid.restype = ctypes.c_int
    lib.table_valid.argtypes = [vp]
    lib.trig_probe.restype = None
    lib.trig_probe.argtypes = [i64, vp, vp, vp]


VARIABLE = "SPEEDOPT_PATH_KERNEL"
KERNEL = CKernel(SOURCE, "path_kernel", VARIABLE, _declare, "numpy evaluates paths and poses")
_checked: list = []  # [library or None] once built and its trigonometry compared with numpy's


def trig_probe_values() -> np.ndarray:
    """Angles (rad) on which libm's cos and sin must equal numpy's: dense over the turns the
    paths and the platform use, near multiples of pi/2, tiny and large ones."""
    quarter = np.arange(-16, 17) * (np.pi / 2)
    return np.concatenate([
        np.linspace(-8.0, 8.0, 4001), (np.arange(4000) * 0.7390851332151607) % 20.0 - 10.0,
        np.linspace(-1e-3, 1e-3, 501), np.geomspace(1e-15, 1e4, 400), -np.geomspace(1e-15, 1e4, 400),
        quarter, quarter + 1e-9, quarter - 1e-9, np.nextafter(quarter, np.inf), [0.0, -0.0]])


def trig_exact(lib: ctypes.CDLL) -> bool:
    """Whether the kernel's cos and sin equal numpy's, to the bit, on :func:`trig_probe_values`."""
    x = trig_probe_values()
    c, s = np.empty_like(x), np.empty_like(x)
    lib.trig_probe(len(x), data_address(x), data_address(c), data_address(s))
    return bool((c.view(np.int64) == np.cos(x).view(np.int64)).all()
                and (s.view(np.int64) == np.sin(x).view(np.int64)).all())


def load() -> ctypes.CDLL | None:
    """The kernel library when it is switched on, built and its trigonometry is numpy's; else None."""
    if not KERNEL.enabled():  # (read on every call: a test may switch it)
        return None
    if not _checked:
        lib = KERNEL.load()
        _checked.append(lib if lib is not None and trig_exact(lib) else None)
    return _checked[0]


def table_of(path, build: Callable) -> tuple[ctypes.CDLL, PathTable] | None:
    """(library, table) of ``path``'s compiled evaluation, the table made by ``build(lib, path)``
    on first use and kept on the path; None where numpy evaluates (no kernel, or no table)."""
    lib = load()
    if lib is None:
        return None
    table = path.__dict__.get("_kernel_table", _UNSET)
    if table is _UNSET:
        table = path._kernel_table = build(lib, path)
    return None if table is None else (lib, table)


_UNSET = object()


def _columns(path) -> tuple[list[np.ndarray], list[int]] | None:
    """The path's :data:`COLUMNS`, each C-contiguous float64 of the segments' count, and their
    addresses (None otherwise)."""
    cols = [getattr(path, name) for name in COLUMNS]
    n = len(cols[0])
    block = path.__dict__.get("_block")
    if block is not None and n and all(a.base is block for a in cols):  # SegmentPath.stacked's: at known places
        base = data_address(block)
        return cols, [base + 8 * n * at for at in _BLOCK_STARTS]
    for a, width in zip(cols, COLUMN_WIDTHS, strict=True):
        if a.__class__ is not np.ndarray or a.dtype != np.float64 or not a.flags.c_contiguous \
                or a.shape != ((n,) if width == 1 else (n, width)):
            return None
    return (cols, [data_address(a) for a in cols]) if n else None


def segment_table(lib: ctypes.CDLL, path) -> PathTable | None:
    """The C table of a :class:`speedopt.paths.blend.SegmentPath` (its own arrays, kept by the
    table: no copy), or None when its segment starts decrease or are NaN (then numpy's
    searchsorted has no unique answer for the kernel to find: the C ``table_valid``)."""
    columns = _columns(path)
    if columns is None:
        return None
    cols, addresses = columns
    table = PathTable(0, len(cols[0]), *addresses, float(path.length))
    table.keep = cols
    return table if lib.table_valid(ctypes.addressof(table)) else None


def concat_table(lib: ctypes.CDLL, path) -> PathTable | None:
    """The C table of a :class:`speedopt.paths.concat.ConcatPath` whose parts are segment paths
    (their stacked table), or None (see :func:`segment_table`; the offsets and snap points too)."""
    stacked = getattr(path, "_table", None)
    if stacked is None or not len(path._snap_s):
        return None
    columns = _columns(stacked)
    if columns is None:
        return None
    cols, addresses = columns
    keep = [np.ascontiguousarray(a, dtype=dt) for a, dt in
            ((path.offsets, float), (path._lengths, float), (path._first, np.int64), (path._count, np.int64),
             (path._snap_s, float), (path._snap_local, float), (path._snap_part, np.int64))]
    offsets, lengths, first, count, snap_s, snap_local, snap_part = keep
    if not (len(offsets) == len(lengths) + 1 == len(first) + 1 == len(count) + 1
            and len(snap_s) == len(snap_local) == len(snap_part)):
        return None
    table = PathTable(1, len(cols[0]), *addresses, float(path.length), len(lengths),
                      *(data_address(a) for a in keep[:4]), len(snap_s), data_address(snap_s),
                      data_address(snap_local), data_address(snap_part))
    table.keep = (cols, keep)
    return table if lib.table_valid(ctypes.addressof(table)) else None


def evaluate(lib: ctypes.CDLL, table: PathTable, s: np.ndarray, orders: Sequence[int],
             view: tuple[float, float, float, bool] | None = None) -> list[np.ndarray] | None:
    """The path's ``evaluate_orders(s, orders)`` (orders among 0, 1, 2, each once), or, with
    ``view = (s0, length, inside, derivatives)``, its SubPath's (see SubPath.evaluate_orders);
    None where numpy must do it (no points, a NaN s)."""
    n = len(s)
    if not n or len(set(orders)) != len(orders):
        return None
    block = np.empty((len(orders), n, 4))  # one allocation: the orders' tables are its rows
    address, size = data_address(block), 32 * n
    where = {k: address + size * j for j, k in enumerate(orders)}
    o0, o1, o2 = (where.get(k) for k in (0, 1, 2))
    if view is None:
        status = lib.path_evaluate(ctypes.addressof(table), n, data_address(s), 0, 0.0, 0.0, 0.0, 0, o0, o1, o2)
    else:
        status = lib.path_evaluate(ctypes.addressof(table), n, data_address(s), 1, view[0], view[1], view[2],
                                   1 if view[3] else 0, o0, o1, o2)
    if status != 0:
        return None
    return list(block)


def segment_rows(lib: ctypes.CDLL, table: PathTable, part: np.ndarray, local: np.ndarray) -> np.ndarray | None:
    """ConcatPath.segment_rows of a concatenation's table, or None where numpy must do it (other
    types or shapes, no points, NaN, a part out of range)."""
    n = len(part)
    if not n or part.__class__ is not np.ndarray or local.__class__ is not np.ndarray or part.dtype != np.int64 \
            or local.dtype != np.float64 or part.shape != (n,) or local.shape != (n,) or not part.flags.c_contiguous \
            or not local.flags.c_contiguous:
        return None
    rows = np.empty(n, dtype=np.int64)
    if lib.segment_rows(ctypes.addressof(table), n, data_address(part), data_address(local), data_address(rows)):
        return None
    return rows


def poses(lib: ctypes.CDLL, nozzle: np.ndarray, tips: Sequence[np.ndarray]) -> list[np.ndarray] | None:
    """``pose_from_tip`` of tips and their first and second s-derivatives (1 to 3 arrays (n, 4)),
    or None where numpy must do it (other shapes or types, no points)."""
    m = len(tips)
    if not 1 <= m <= 3:
        return None
    n = len(tips[0])
    for t in tips:
        if t.__class__ is not np.ndarray or t.dtype != np.float64 or t.shape != (n, 4) or not t.flags.c_contiguous:
            return None
    if not n:
        return None
    block = np.empty((m, n, 4))
    address = data_address(block)
    ptr = [data_address(a) for a in tips] + [None] * (3 - m)
    optr = [address + 32 * n * k if k < m else None for k in range(3)]
    lib.pose_from_tip(n, data_address(nozzle), m, *ptr, *optr)
    return list(block)
