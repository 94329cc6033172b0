"""The compiled TOPP-RA passes (``toppra_kernel.c``), loaded with ctypes; toppra is the reference.

:func:`topp_passes` runs TOPP-RA's backward pass (controllable sets, two 2-variable LPs per grid
point) and forward pass (greedy, one 1-variable LP per grid point) on rows ``a u + b x + c <= 0``
with the same floating-point operations in the same order as toppra 0.6 with its Seidel solver
wrapper, so the profile is bit-identical to toppra's on the same rows (tests/timing/test_kernel.py checks
it), at about a tenth of toppra's cost per grid point (its Python loop and set-up copies go).
Where the processor has AVX2 the passes take eight rows at a time in vectors, bit-identical to the
scalar code (:func:`use_vectors`); where it has AVX-512 too, a second build of the same source
compiles those passes for it (:data:`KERNEL_AVX512`: the same operations, fewer cycles).

:func:`topp_rows_passes` builds the rows in C first, from the grid's coefficients (the same
operations in the same order as :func:`speedopt.timing.topp.constraint_rows`, so the rows are
bit-identical to it), so that the kernel path builds no (n, r) row matrices in Python.

The source is compiled once with the system C compiler (no fast-math, no fused multiply-adds) and
the shared library cached on disk under the source's hash, next to the compiled CasADi Functions
(:func:`speedopt.numeric.cache_dir`), so a warm cache costs one dlopen.  Without a compiler, or
with ``SPEEDOPT_TOPP_KERNEL=0``, :func:`load_kernel` returns None and the caller uses toppra.
"""

from __future__ import annotations

import ctypes
from pathlib import Path

import numpy as np

from ..numeric import NUMPY_LOOPS, VECTOR_CHOICE, CKernel, array_pointer, data_address

SOURCE = Path(__file__).with_name("toppra_kernel.c")

# topp_passes status codes (see the C source)
DONE, UNCONTROLLABLE, START_NOT_CONTROLLABLE = 0, 1, 2

def _declare(lib: ctypes.CDLL) -> None:
    dp, lp = array_pointer(np.float64), array_pointer(np.int64)
    lib.topp_passes.restype = ctypes.c_int
    lib.topp_passes.argtypes = [ctypes.c_long, ctypes.c_long, dp, dp, dp, dp, lp, dp, dp, dp, dp,
                                ctypes.c_double, ctypes.c_double, dp, dp]
    pp, gp = ctypes.POINTER(RowParams), ctypes.POINTER(RowPoints)
    lib.topp_rows_passes.restype = ctypes.c_int
    lib.topp_rows_passes.argtypes = [pp, gp, gp, dp, lp, dp, ctypes.c_double, ctypes.c_double, dp, dp]
    lib.build_rows.restype = None
    lib.build_rows.argtypes = [pp, gp, dp, dp, dp]
    lib.row_bounds.restype = ctypes.c_int
    lib.row_bounds.argtypes = [pp, gp, dp, dp, dp]
    lib.normal_rows.restype = None
    lib.normal_rows.argtypes = [ctypes.c_long, dp, dp, ctypes.c_double, ctypes.c_long, dp]
    lib.creep_bound.restype = None
    lib.creep_bound.argtypes = [ctypes.c_long, dp, dp, dp, ctypes.c_double, ctypes.c_double, ctypes.c_double, dp]
    lib.topp_estimate_passes.restype = ctypes.c_int
    vp = ctypes.c_void_p  # an array's address or None
    lib.topp_estimate_passes.argtypes = [pp, pp, gp, gp, lp, dp, lp, dp, ctypes.c_double, ctypes.c_double,
                                         vp, vp, dp, dp, dp, dp, dp, dp, dp, dp]
    lg, vp = ctypes.c_long, ctypes.c_void_p  # the grid's functions take addresses (into one block each)
    lib.grid_start.restype = lg
    lib.grid_start.argtypes = [lg, ctypes.c_double, vp, lg, vp, vp, vp]
    lib.grid_turn_dots.restype = lg
    lib.grid_turn_dots.argtypes = [lg, vp, vp, vp, vp]
    lib.grid_finish.restype = lg
    lib.grid_finish.argtypes = [lg, vp, vp, vp, ctypes.c_double, ctypes.c_double, ctypes.c_double, lg, vp, vp]
    lib.grid_sides.restype = lg
    lib.grid_sides.argtypes = [lg, vp, lg, vp, ctypes.c_double, vp, vp]
    lib.grid_setup.restype = lg
    lib.grid_setup.argtypes = [lg, lg, vp, vp, lg, ctypes.c_double, ctypes.c_double, vp, lg, vp, ctypes.c_double,
                               lg, lg, ctypes.c_double, ctypes.c_double, vp, vp, vp, vp, vp, vp, vp]
    lib.grid_rests.restype = lg
    lib.grid_rests.argtypes = [lg, vp, lg, vp, ctypes.c_double, lg, lg, vp, vp]
    lib.first_outside.restype = lg
    lib.first_outside.argtypes = [lg, vp, ctypes.c_double, ctypes.c_double, ctypes.c_double, ctypes.c_double]
    lib.topp_estimate_profile.restype = ctypes.c_long
    lib.topp_estimate_profile.argtypes = [pp, pp, gp, gp, vp, vp, vp, ctypes.c_double, ctypes.c_double, vp, vp,
                                          vp, ctypes.c_long, vp, vp]
    lib.topp_vectors.restype = ctypes.c_int
    lib.topp_vectors.argtypes = [ctypes.c_int]
    lib.topp_window.restype = ctypes.c_long
    lib.topp_window.argtypes = [ctypes.c_void_p]
    lib.topp_cpu_avx512.restype = ctypes.c_int
    lib.topp_cpu_avx512.argtypes = []


KERNEL = CKernel(SOURCE, "toppra_kernel", "SPEEDOPT_TOPP_KERNEL", _declare, "toppra is used",
                 prelude=(VECTOR_CHOICE, NUMPY_LOOPS))
# The same source with its passes compiled for AVX-512 too (TOPP_AVX512: the same operations; see the
# C source), used instead of KERNEL where the processor has AVX-512 (its own library, so that the
# AVX2 build stays what every other processor runs and the tests compare both with the scalar code).
KERNEL_AVX512 = CKernel(SOURCE, "toppra_kernel_avx512", "SPEEDOPT_TOPP_KERNEL", _declare, "its AVX2 build is used",
                        prelude=(VECTOR_CHOICE, Path(__file__).with_name("toppra_avx512.c"), NUMPY_LOOPS))
_CHOSEN: list = []  # [(KERNEL's library, the one load_kernel returns)] once chosen


def load_kernel():
    """The loaded kernel library, or None (no compiler, failed build, or disabled); tried once:
    KERNEL_AVX512's where it builds and the processor has AVX-512, else KERNEL's (which decides:
    where KERNEL gives None, so does this)."""
    lib = KERNEL.load()
    if lib is None:
        return None
    if _CHOSEN and _CHOSEN[0][0] is lib:
        return _CHOSEN[0][1]
    wide = KERNEL_AVX512.load() if lib.topp_cpu_avx512() else None
    chosen = lib if wide is None else wide
    _CHOSEN[:] = [(lib, chosen)]
    return chosen


def kernel_code() -> bytes:
    """The C that :func:`load_kernel`'s library was compiled from (for keys of checked verdicts)."""
    lib = load_kernel()
    return (KERNEL_AVX512 if lib is not None and lib is not KERNEL.load() else KERNEL).code()


def use_vectors(lib, want: bool | None = None) -> bool:
    """Whether the passes run in AVX2 vectors (the same results bit for bit as the scalar code):
    ``want`` None the default (where the processor has AVX2), False the scalar code, True the
    vectors where the processor has them.  Returns the choice in effect (for the tests)."""
    return bool(lib.topp_vectors(-1 if want is None else int(want)))


def _rows(x: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(x, dtype=np.float64)


def topp_passes(lib, s: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray, redo: np.ndarray,
                la: np.ndarray, lb: np.ndarray, lc: np.ndarray, xbound: np.ndarray, x_start: float,
                x_end: float) -> tuple[int, np.ndarray, np.ndarray]:
    """Status, x = sd^2 (n,) and the controllable sets K (n, 2) on the grid ``s`` (m).

    ``a, b, c`` (n, r): the rows at each grid point; ``la, lb, lc`` (len(redo), r): the rows just
    before the grid points ``redo`` where they differ (elsewhere the left rows are the rows);
    ``xbound`` (n,): upper bounds on x; ``x_start``, ``x_end``: x at the ends.
    """
    n, r = a.shape
    left_index = np.full(n, -1, dtype=np.int64)
    left_index[np.asarray(redo, dtype=np.int64)] = np.arange(len(redo), dtype=np.int64)
    if len(redo) == 0:
        la = lb = lc = np.zeros((1, r))
    K = np.zeros((n, 2))
    x = np.zeros(n)
    status = lib.topp_passes(n, r, _rows(s), _rows(a), _rows(b), _rows(c), left_index, _rows(la), _rows(lb),
                             _rows(lc), _rows(xbound), float(x_start), float(x_end), K, x)
    if status < 0:
        raise MemoryError("TOPP-RA kernel: out of memory")
    return status, x, K


class RowParams(ctypes.Structure):
    """What every point's rows share (``row_params`` in the C source)."""

    _fields_ = [(name, ctypes.c_double) for name in
                ("force", "acceleration", "coulomb", "viscous", "sat_coulomb", "sign_rate3")] + \
               [(name, ctypes.c_long) for name in
                ("has_force", "has_power", "has_acceleration", "has_x0", "m_dirs", "n_rows", "r")] + \
               [(name, ctypes.c_double) for name in ("polygon_mu", "normal_mu", "power")] + [("dirs", ctypes.c_void_p)]


class RowPoints(ctypes.Structure):
    """The coefficients of n points the rows are built from (``row_points`` in the C source)."""

    _fields_ = [("n", ctypes.c_long)] + [(name, ctypes.c_void_p) for name in
                                         ("a", "b", "c", "k", "k2", "na", "nb", "nc", "reversal", "live", "x0",
                                          "xmax", "g0", "g1", "normal_a", "normal_b", "normal_c")]


class WindowCall(ctypes.Structure):
    """A window's solve in one call (``window_call`` in the C source, :func:`topp_window`)."""

    _fields_ = [("n", ctypes.c_long), ("nj", ctypes.c_long)] + \
               [(name, ctypes.c_void_p) for name in ("s", "a", "b", "c", "k", "k2", "normal_a", "normal_b", "normal_c",
                                                     "jumps")] + \
               [("has_velocity", ctypes.c_long), ("velocity", ctypes.c_double), ("cap", ctypes.c_double),
                ("xcap", ctypes.c_void_p), ("nat", ctypes.c_long), ("at", ctypes.c_void_p), ("x_stop", ctypes.c_double),
                ("has_power", ctypes.c_long), ("has_force", ctypes.c_long), ("force", ctypes.c_double),
                ("power", ctypes.c_double), ("rest", ctypes.c_void_p), ("nrest", ctypes.c_long)] + \
               [(name, ctypes.c_void_p) for name in ("P0", "P1", "P1_power")] + \
               [("x_start", ctypes.c_double), ("x_end", ctypes.c_double)] + \
               [(name, ctypes.c_void_p) for name in ("xbound", "flags", "ints", "x_out", "info")] + \
               [("nredo", ctypes.c_long)]


def topp_window(lib, call: WindowCall) -> int:
    """``topp_window``: grid_setup, the left rows and :func:`topp_estimate_profile` of one window in
    one call (see the C source for what ``call`` holds); its status (-3: grid_setup hands over to
    numpy, -4: one left side only, whose polygon rows must be numpy's)."""
    status = lib.topp_window(ctypes.addressof(call))
    if status == -1:
        raise MemoryError("TOPP-RA kernel: out of memory")
    return status


# what every call of one row source passes the same (the others depend on the tangent points)
SHARED_POINTS = frozenset(("a", "b", "c", "k", "k2", "na", "nb", "nc", "reversal", "xmax", "normal_a", "normal_b",
                           "normal_c"))


_F64, _BOOL = np.dtype(np.float64), np.dtype(bool)
_address, _from_buffer = ctypes.addressof, ctypes.c_char.from_buffer


def raw_points(n: int, a, b, c, k, k2, reversal, live, xmax, normal_a, normal_b, normal_c) -> RowPoints:
    """:func:`row_points` of a grid's coefficients with its raw normal coefficients (no polygon rows,
    tangent points or power tangents: what :func:`topp_estimate_passes` fills in), the arrays
    given in the order of the fields (None: NULL), without the dictionary."""
    keep, addresses = [], []
    for value in (a, b, c, k, k2, reversal, live, xmax, normal_a, normal_b, normal_c):
        if value is None:
            addresses.append(None)
            continue
        if value.__class__ is not np.ndarray or (value.dtype is not _F64 and value.dtype is not _BOOL):
            value = np.ascontiguousarray(value).view(np.uint8) if value.dtype == bool \
                else np.ascontiguousarray(value, dtype=np.float64)
        keep.append(value)
        try:  # (the buffer protocol checks that it is C-contiguous)
            addresses.append(_address(_from_buffer(value)))
        except (TypeError, ValueError):  # read-only, empty or not contiguous
            if not value.size:
                addresses.append(None)
                continue
            value = np.ascontiguousarray(value)
            keep.append(value)
            addresses.append(data_address(value))
    a, b, c, k, k2, reversal, live, xmax, normal_a, normal_b, normal_c = addresses
    points = RowPoints(n, a, b, c, k, k2, None, None, None, reversal, live, None, xmax, None, None, normal_a, normal_b,
                       normal_c)
    points.arrays = keep
    return points


def row_points(n: int, arrays: dict[str, np.ndarray | None], known: dict | None = None) -> RowPoints:
    """A :class:`RowPoints` over ``arrays`` (name -> array or None; made contiguous float64 here,
    bool arrays bytes), which keeps the arrays it points into alive as long as itself.

    ``known``: a dict this fills with the converted arrays and their addresses by name, and on
    later calls reads for the names it holds (the caller's arrays for those names must be the
    same), so that what several calls share is converted once."""
    keep, pointers = [], {}
    if known:
        for name, (arr, address) in known.items():
            keep.append(arr)
            pointers[name] = address
    for name, value in arrays.items():
        if name in pointers:
            continue
        if value is None:  # a field not given is NULL
            continue
        if value.dtype == bool:  # numpy's bools are bytes of 0 and 1: viewed, not converted
            arr = np.ascontiguousarray(value).view(np.uint8)
        else:
            arr = np.ascontiguousarray(value, dtype=np.float64)
        keep.append(arr)
        pointers[name] = data_address(arr)
        if known is not None and name in SHARED_POINTS:
            known[name] = (arr, pointers[name])
    points = RowPoints(n, **pointers)
    points.arrays = keep
    return points


def topp_rows_passes(lib, params: RowParams, right: RowPoints, left: RowPoints, s: np.ndarray, redo: np.ndarray,
                     xbound: np.ndarray, x_start: float, x_end: float) -> tuple[int, np.ndarray, np.ndarray]:
    """:func:`topp_passes` on the rows the C code builds from ``right`` (every grid point) and
    ``left`` (the left side at the grid points ``redo``)."""
    n = right.n
    left_index = np.full(n, -1, dtype=np.int64)
    left_index[np.asarray(redo, dtype=np.int64)] = np.arange(len(redo), dtype=np.int64)
    K = np.zeros((n, 2))
    x = np.zeros(n)
    status = lib.topp_rows_passes(ctypes.byref(params), ctypes.byref(right), ctypes.byref(left), _rows(s),
                                  left_index, _rows(xbound), float(x_start), float(x_end), K, x)
    if status < 0:
        raise MemoryError("TOPP-RA kernel: out of memory")
    return status, x, K


def build_rows(lib, params: RowParams, points: RowPoints) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The rows (a, b, c), each (n, r), as the C code builds them."""
    a, b, c = (np.zeros((points.n, params.r)) for _ in range(3))
    lib.build_rows(ctypes.byref(params), ctypes.byref(points), a, b, c)
    return a, b, c


def row_bounds(lib, params: RowParams, points: RowPoints) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per point, the smallest -c/b over b > 0, -c/a over a > 0 and c/a over a < 0 of its rows."""
    cap, u_up, u_dn = (np.zeros(points.n) for _ in range(3))
    if lib.row_bounds(ctypes.byref(params), ctypes.byref(points), cap, u_up, u_dn) < 0:
        raise MemoryError("TOPP-RA kernel: out of memory")
    return cap, u_up, u_dn


def topp_estimate_passes(lib, params: tuple[RowParams, RowParams], right: RowPoints, left: RowPoints, s: np.ndarray,
                         redo: np.ndarray, xbound: np.ndarray, x_start: float, x_end: float,
                         x_creep: tuple[np.ndarray | None, np.ndarray | None]
                         ) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
    """Status, x (n,), K (n, 2) and the tangent points x0 (n,): the estimate of
    :func:`speedopt.timing.topp._estimate_from` on the bounds of ``right``'s rows without tangent
    points (``params[0]``), then :func:`topp_rows_passes` on the rows of ``params[1]`` at those
    tangent points, with the power tangents there (where ``params[1]`` has power rows; ``x_creep``
    per point of ``right`` and ``left``, None: :func:`creep_bound`'s, worked out in C), in one
    call.  Points without polygon rows (``na`` None) get them from their raw coefficients
    (:func:`normal_rows`)."""
    n, nl = right.n, left.n
    redo = np.ascontiguousarray(redo, dtype=np.int64)
    left_index = np.full(n, -1, dtype=np.int64)
    left_index[redo] = np.arange(len(redo), dtype=np.int64)
    x0, g0, g1, K, x = np.empty(n), np.empty(n), np.empty(n), np.zeros((n, 2)), np.zeros(n)
    x0l, g0l, g1l = np.empty(max(nl, 1)), np.empty(max(nl, 1)), np.empty(max(nl, 1))
    creep = [None if c is None else _rows(c) for c in x_creep]
    status = lib.topp_estimate_passes(ctypes.byref(params[0]), ctypes.byref(params[1]), ctypes.byref(right),
                                      ctypes.byref(left), redo, _rows(s), left_index, _rows(xbound), float(x_start),
                                      float(x_end), *(None if c is None else data_address(c)
                                                      for c in creep), x0, g0, g1, x0l, g0l, g1l, K, x)
    if status < 0:
        raise MemoryError("TOPP-RA kernel: out of memory")
    return status, x, K, x0


def topp_estimate_profile(lib, params: tuple[RowParams, RowParams], right: RowPoints, left: RowPoints,
                          s: np.ndarray, redo: np.ndarray, xbound: np.ndarray, x_start: float, x_end: float,
                          x_creep: tuple[np.ndarray | None, np.ndarray | None], rest: np.ndarray
                          ) -> tuple[int, np.ndarray, int, int]:
    """Status, x (n,) and two indices: :func:`topp_estimate_passes`' profile as
    :func:`speedopt.timing.topp.topp_profile` makes it of the passes' x (sd = sqrt(x), then
    sd**2, 0 at the points ``rest``), the first point whose x is not finite and the first grid
    interval of positive length with both ends still (x <= 0) (-1: none of either), in one call.
    x is meaningful only where the status is DONE (then the passes' K and x0 are not kept: ask
    :func:`topp_estimate_passes` for them)."""
    n = right.n
    redo, rest = _indices(redo), _indices(rest)
    out = np.empty(n + 2)  # x (n), then the two indices
    address = data_address(out)
    info = address + 8 * n
    creep = [None if c is None else _rows(c) for c in x_creep]
    status = lib.topp_estimate_profile(ctypes.byref(params[0]), ctypes.byref(params[1]), ctypes.byref(right),
                                       ctypes.byref(left), data_address(redo) if len(redo) else None,
                                       data_address(_rows(s)), data_address(_rows(xbound)), float(x_start),
                                       float(x_end), *(None if c is None else data_address(c) for c in creep),
                                       data_address(rest) if len(rest) else None, len(rest), address, info)
    if status < 0:
        raise MemoryError("TOPP-RA kernel: out of memory")
    x = out[:n]
    flags = out[n:n + 2].view(np.int64) if status == DONE else np.array([-1, -1])
    return status, x, int(flags[0]), int(flags[1])


def _indices(i: np.ndarray) -> np.ndarray:
    if i.__class__ is np.ndarray and i.dtype == np.int64 and i.flags.c_contiguous:
        return i
    return np.ascontiguousarray(i, dtype=np.int64)


def normal_rows(lib, normal: np.ndarray, dirs: np.ndarray, mu: float) -> np.ndarray:
    """mu (d . N) per point, drive and direction, (n, 4, m): ``normal`` (n, 4, 3) the normal
    reaction coefficients, ``dirs`` (4, m, 3) each drive's directions; each dot product
    accumulated with fused multiply-adds in the order of its terms (as a BLAS matrix product
    does: :func:`speedopt.timing.topp.compiled_normals_exact` checks it before they are used)."""
    n, m = len(normal), dirs.shape[1]
    out = np.empty((n, 4, m))
    lib.normal_rows(n, _rows(normal), _rows(dirs), float(mu), m, out)
    return out


def creep_bound(lib, c: np.ndarray, k: np.ndarray, normal_c: np.ndarray, coulomb: float, mu: float,
                power: float) -> np.ndarray:
    """:func:`speedopt.timing.topp.power_speed_bound` squared, per point (the same values)."""
    out = np.empty(len(c))
    lib.creep_bound(len(c), _rows(c), _rows(k), _rows(normal_c), float(coulomb), float(mu), float(power), out)
    return out
