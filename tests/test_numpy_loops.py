"""C kernels call numpy's own float64 loops (speedopt/numpy_loops.c), so that their tan, sin,
arctan2, arccos and power are numpy's to the bit on every processor, SIMD versions included (on
AVX-512 machines numpy's differ from libm's in the last bit)."""

from __future__ import annotations

import ctypes
import math
import sys

import numpy as np
import pytest

from speedopt import numeric
from speedopt.numeric import NUMPY_LOOP_UFUNCS, NUMPY_LOOPS, CKernel, numpy_float64_loop

PROBE = r"""
/* each function one value at a time, and arccos over the whole array in one call */
void probe(long n, const double *x, const double *y, double *out)
{
    for (long i = 0; i < n; i++) {
        out[i] = np_tan(x[i]);
        out[n + i] = np_sin(x[i]);
        out[2 * n + i] = np_atan2(y[i], x[i]);
        out[3 * n + i] = np_acos(y[i]);
        out[5 * n + i] = np_pow(fabs(x[i]), y[i]);
    }
    np_unary_many(NP_ARCCOS, y, out + 4 * n, n);
}
"""


def _declare(lib: ctypes.CDLL) -> None:
    lib.probe.restype = None
    lib.probe.argtypes = [ctypes.c_long, *[ctypes.c_void_p] * 3]


def _probe(tmp_path, name: str):
    source = tmp_path / f"{name}.c"
    source.write_text(PROBE)
    lib = CKernel(source, name, "SPEEDOPT_TEST_PROBE", _declare, "", prelude=(NUMPY_LOOPS,)).load()
    if lib is None:
        pytest.skip("no C compiler")
    return lib


def _values() -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(3)
    x = np.concatenate([rng.uniform(-7.0, 7.0, 20000), 10.0 ** rng.uniform(-12, 3, 5000),
                        [0.0, -0.0, np.inf, -np.inf, np.nan, 1e300, -1e-310, np.pi / 2]])
    y = np.concatenate([rng.uniform(-1.0, 1.0, 20000), -(10.0 ** rng.uniform(-17, 0, 5000)),
                        [1.0, -1.0, 0.0, -0.0, np.nan, 1.0 + 1e-16, np.nextafter(1.0, 0.0), 2.0]])
    return x, y


def _run(lib, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    out = np.empty((6, len(x)))
    lib.probe(len(x), x.ctypes.data, y.ctypes.data, out.ctypes.data)
    return out


def test_a_kernel_computes_numpys_functions_to_the_bit(tmp_path):
    """One value at a time or many, the prelude's functions give numpy's arrays' values, NaN,
    infinities, signed zeros and denormals included."""
    x, y = _values()
    with np.errstate(all="ignore"):
        want = np.stack([np.tan(x), np.sin(x), np.arctan2(y, x), np.arccos(y), np.arccos(y), np.abs(x) ** y])
        got = _run(_probe(tmp_path, "numpy_loops_probe"), x, y)
    assert got.tobytes() == want.tobytes()


def test_loops_are_read_off_the_ufuncs_only_where_they_are_numpys(monkeypatch):
    """On CPython's default build every listed ufunc's float64 loop is found; a ufunc without
    one, or an object that is not a ufunc, gives None rather than an address."""
    if sys.implementation.name != "cpython":
        pytest.skip("the ufunc head is read on CPython only")
    for name in NUMPY_LOOP_UFUNCS:
        found = numpy_float64_loop(getattr(np, name))
        assert found is not None and found[0] != 0
    assert numpy_float64_loop(np.bitwise_and) is None  # (integer loops only)
    assert numpy_float64_loop(np.isnan) is None  # (float64 in, bool out)
    assert numpy_float64_loop(math.tan) is None


def test_without_numpys_loops_the_kernel_computes_libms(tmp_path, monkeypatch):
    """Where no loop can be read, libm's functions stand in (and a kernel's exactness check then
    decides whether it is used)."""
    monkeypatch.setattr(numeric, "numpy_float64_loop", lambda ufunc: None)
    x, y = _values()
    x, y = x[np.isfinite(x)][:3000], y[np.isfinite(x)][:3000]
    got = _run(_probe(tmp_path, "numpy_loops_probe_libm"), x, y)
    with np.errstate(all="ignore"):
        want = np.array([[math.tan(v) for v in x], [math.sin(v) for v in x],
                         [math.atan2(b, a) for a, b in zip(x, y)],
                         [math.acos(b) if abs(b) <= 1 else math.nan for b in y]])
    assert np.array_equal(got[:4], want, equal_nan=True)
    assert np.array_equal(got[5], [math.pow(abs(a), b) for a, b in zip(x, y)])
    assert np.array_equal(got[3], got[4], equal_nan=True)
