"""speedopt.arrays: cheaper forms of numpy calls, the same values to the bit."""

from __future__ import annotations

import numpy as np

from speedopt.arrays import clip, column_max, union, unique


def test_clip_is_np_clip_bit_for_bit():
    """Floats with signed zeros, NaN and infinities, ints, array bounds and scalars: the values,
    dtypes and signs of zero np.clip gives."""
    rng = np.random.default_rng(0)
    x = np.concatenate([rng.normal(size=200), [-0.0, 0.0, np.nan, np.inf, -np.inf, 1.0, -1.0]])
    lo, hi = rng.uniform(-1, 0, len(x)), rng.uniform(0, 1, len(x))
    for args in ((x, 0.0, 1.0), (x, -1.0, 1.0), (x, lo, hi), (np.arange(-5, 6), 0, 3), (-0.0, 0.0, 1.0),
                 (np.int64(7), 1, 4)):
        a, b = np.asarray(clip(*args)), np.asarray(np.clip(*args))
        assert a.dtype == b.dtype
        np.testing.assert_array_equal(a, b)
        assert np.array_equal(np.signbit(a), np.signbit(b))


def test_column_max_is_max_over_axis_0():
    rng = np.random.default_rng(1)
    v = rng.normal(size=(300, 4))
    v[17, 2] = np.nan
    np.testing.assert_array_equal(column_max(v), v.max(axis=0))


def test_unique_is_np_unique_bit_for_bit():
    """Repeats, signed zeros (which of -0.0 and 0.0 is kept follows the sort), NaNs, infinities,
    ints, one value, none: the values, dtypes and signs np.unique gives."""
    rng = np.random.default_rng(2)
    grid = np.round(rng.uniform(0, 1, 300), 2)  # many repeats
    cases = [grid, np.concatenate([grid, [0.0, -0.0, -0.0, 0.0]]), np.array([-0.0, 0.0]), np.array([0.0, -0.0]),
             np.concatenate([grid, [np.nan, 1.0, np.nan, np.inf, -np.inf]]), np.array([np.nan, np.nan]),
             rng.integers(-5, 6, 50), np.array([3.0]), np.zeros(0), grid.reshape(30, 10)]
    for x in cases:
        a, b = unique(x), np.unique(x)
        assert a.dtype == b.dtype and a.shape == b.shape
        np.testing.assert_array_equal(a, b)
        if a.dtype.kind == "f":
            assert np.array_equal(np.signbit(a), np.signbit(b))
    assert len(unique(cases[1])) < len(cases[1])  # (duplicates were there to drop)


def test_union_is_np_union1d_bit_for_bit():
    rng = np.random.default_rng(3)
    a = np.round(rng.uniform(0, 1, 100), 2)
    for x, y in ((a, a[::3] + 0.005), (a, [0.0]), (np.array([-0.0, 1.0]), np.array([0.0])), (a[:0], a[:0]),
                 (np.array([np.nan]), a), (rng.integers(0, 9, 20), rng.integers(5, 15, 20))):
        u, v = union(x, y), np.union1d(x, y)
        assert u.dtype == v.dtype
        np.testing.assert_array_equal(u, v)
        assert np.array_equal(np.signbit(u), np.signbit(v))
