"""numpy calls on small arrays without numpy's Python-level overhead: the same values.

A window of the re-timing makes hundreds of numpy calls on arrays of a few hundred values; on such
arrays some of numpy's wrappers cost more than the work (numpy 2.4).  These helpers give the
same results, to the bit, more cheaply.  numpy only: every stage may use them.
"""

from __future__ import annotations

import ctypes

import numpy as np

# np.clip's ufunc itself: np.clip(a, lo, hi) with both bounds given calls exactly this after some
# Python-level checks that cost several times the clipping of a small array (same values, the
# sign of a zero included, which np.minimum(np.maximum(...)) does not keep)
clip = (np._core if hasattr(np, "_core") else np.core).umath.clip  # (numpy 2 renamed core to _core)


def column_max(values: np.ndarray) -> np.ndarray:
    """``values.max(axis=0)`` of an (n, k) array, column by column: the same maxima (NaN where a
    column has one), several times faster for a few columns (numpy reduces such an array over
    its long axis some ten times slower)."""
    return np.array([values[:, j].max() for j in range(values.shape[1])])


def row_sums(x: np.ndarray) -> np.ndarray:
    """``x.sum(axis=1)`` of an (n, k) array, column by column in numpy's own order for so few
    terms (0.0, then each column in turn: the same values and signed zeros), much faster."""
    out = 0.0 + x[:, 0]
    for j in range(1, x.shape[1]):
        out += x[:, j]
    return out


def row_max(x: np.ndarray) -> np.ndarray:
    """``x.max(axis=1)`` of an (n, k) array, column by column (a maximum is exact; NaN propagates
    as in numpy's), much faster."""
    out = x[:, 0].copy()
    for j in range(1, x.shape[1]):
        np.maximum(out, x[:, j], out=out)
    return out


def row_all(x: np.ndarray) -> np.ndarray:
    """``x.all(axis=1)`` of an (n, k) boolean array, column by column."""
    out = x[:, 0].copy()
    for j in range(1, x.shape[1]):
        out &= x[:, j]
    return out


def row_any(x: np.ndarray) -> np.ndarray:
    """``x.any(axis=1)`` of an (n, k) boolean array, column by column."""
    out = x[:, 0].copy()
    for j in range(1, x.shape[1]):
        out |= x[:, j]
    return out


def unique(values: np.ndarray) -> np.ndarray:
    """``np.unique(values)`` of a 1-D float or integer array: sorted (numpy's default sort), the
    first of each run of equal values kept, every NaN after the first dropped, as numpy does for
    an array it cannot hash (floats; numpy 2.4).  Without np.unique's wrappers, and without its
    first call importing numpy.ma (some 0.03 s of every process's start-up)."""
    out = np.sort(values, axis=None)
    if len(out) < 2:
        return out
    keep = np.empty(len(out), bool)
    keep[0] = True
    np.not_equal(out[1:], out[:-1], out=keep[1:])
    if out.dtype.kind == "f" and out[-1] != out[-1]:  # NaN sorts last: keep the first
        first_nan = int(out.searchsorted(out[-1], "left"))
        keep[first_nan] = True
        keep[first_nan + 1:] = False
    return out[keep]


def union(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``np.union1d(a, b)``: :func:`unique` of both, as numpy computes it."""
    return unique(np.concatenate((a, b), axis=None))


def data_address(a: np.ndarray) -> int:
    """The address of ``a``'s first element (``a`` C-contiguous and not empty), for a compiled
    kernel: through the buffer protocol, three times faster than ``__array_interface__``, which
    builds a dictionary (and is needed for a read-only array only)."""
    try:
        return ctypes.addressof(ctypes.c_char.from_buffer(a))
    except (TypeError, ValueError):
        return a.__array_interface__["data"][0]
