"""numpy calls on small arrays without numpy's Python-level overhead: the same values.

A window of the re-timing makes hundreds of numpy calls on arrays of a few hundred values; on such
arrays some of numpy's wrappers cost more than the work (numpy 2.4).  These helpers give the
same results, to the bit, more cheaply.  numpy only: every stage may use them.
"""

from __future__ import annotations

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
