"""Numeric evaluation of CasADi Functions over many states: mapped, copy-free, compiled when it pays.

``BatchEvaluator(fn)(*arrays)`` evaluates ``fn`` on N states given as (N, n_i) arrays and returns
(N, r) arrays, or (N, r, c) for matrix outputs.  Three things make it fast:

* a compiled SX Function is also written as C that evaluates two states at a time
  (:func:`pairs_source`: CasADi's instructions on pairs of doubles, one SIMD operation for both
  states, so each state gets exactly CasADi's operations, at half the cost per state), called
  once for all states on the rows of the caller's arrays; a Function with an instruction it does
  not write runs CasADi's own code state by state through a small C loop (``eval_rows.c``).  Both
  are compiled and cached like the kernels (``SPEEDOPT_EVAL_KERNEL=0`` turns them off): no
  chunks, no copies, some 15 us per call less than the mapped path (the evaluations of a
  re-timing are mostly a few hundred states each);
* otherwise ``Function.map`` over chunks whose sizes are powers of two (a handful of mapped
  Functions per function, at most MIN_CHUNK - 1 padded states per call), with ``Function.buffer``:
  inputs and outputs bound once to preallocated numpy arrays, so a call converts nothing (going
  through DM costs more than the evaluation itself for wide outputs);
* tiered compilation: after JIT_AFTER states on CasADi's virtual machine, the Function is
  generated as C, compiled with the system compiler and loaded with ``casadi.external``.  The
  compiled code performs the same floating-point operations in the same order (no fast-math), so
  results do not change; only the speed does (about 10x).  The shared library is cached on disk
  under its source's hash (``$SPEEDOPT_CACHE`` or ``$XDG_CACHE_HOME/speedopt``), so a machine is
  compiled once, ever, and a Function whose library is in the cache uses it from its first
  evaluation.  The libraries are recorded under a hash of the serialized Function
  (:func:`function_key`), so a later process finds them without generating their C again (that
  cost 5-20 ms per Function, about 0.1 s per re-timing).  Without a working compiler the
  virtual machine is used.

``SPEEDOPT_JIT``: ``auto`` (default, as above), ``1`` (compile before the first evaluation) or
``0`` (never compile).  Symbolic code stays in the modules that build the Functions.
"""

from __future__ import annotations

import ctypes
import hashlib
import json
import logging
import math
import os
import shutil
import sys
import tempfile
import threading
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .arrays import data_address

if TYPE_CHECKING:
    import casadi as ca  # (imported where a Function is built or loaded: a process that finds its
    # Functions recorded (FunctionRecords) evaluates them without importing CasADi, ~40 ms)

log = logging.getLogger(__name__)

MIN_CHUNK = 16
MAX_CHUNK = 4096
JIT_AFTER = 50_000  # states: compiling (~0.2 s) costs about as much as this many VM evaluations
COMPILE_FLAGS = ("-O2", "-fPIC", "-shared")  # no -ffast-math: results must stay bit-identical


def jit_mode() -> str:
    """``auto``, ``always`` or ``never`` from the environment variable SPEEDOPT_JIT."""
    v = os.environ.get("SPEEDOPT_JIT", "auto").strip().lower()
    if v in ("1", "true", "yes", "always", "on"):
        return "always"
    if v in ("0", "false", "no", "never", "off"):
        return "never"
    return "auto"


def cache_dir() -> Path:
    """Where compiled Functions are kept."""
    if os.environ.get("SPEEDOPT_CACHE"):
        return Path(os.environ["SPEEDOPT_CACHE"])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "speedopt"


class CompileError(RuntimeError):
    """The system C compiler is missing or failed; the virtual machine is used instead."""


def cached_library(source: bytes, name: str, flags: Sequence[str], key: bytes = b"",
                   build: bool = True) -> Path | None:
    """The shared library built from the C ``source`` with ``flags``, cached on disk under a hash of
    the source, the flags and ``key`` (compiled now if missing, unless not ``build``: then None;
    a warm cache costs one stat).  Raises CompileError."""
    digest = hashlib.sha256(source + " ".join(flags).encode() + key).hexdigest()[:20]
    target = cache_dir() / f"{name}-{digest}.so"
    if target.exists():
        return target
    if not build:
        return None
    import subprocess  # (only to compile: a warm cache never does)

    compiler = shutil.which(os.environ.get("CC", "cc")) or shutil.which("gcc")
    if compiler is None:
        raise CompileError("no C compiler found (set CC)")
    tmp = tempfile.mkdtemp(prefix=f"speedopt-{name}-")
    src, so = Path(tmp, f"{name}.c"), Path(tmp, f"{name}.so")
    src.write_bytes(source)
    try:
        subprocess.run([compiler, *flags, str(src), "-o", str(so), "-lm"], check=True, capture_output=True,
                       timeout=300)
    except (OSError, subprocess.SubprocessError) as exc:
        detail = getattr(exc, "stderr", b"") or b""
        raise CompileError(f"{compiler} failed: {exc} {detail.decode(errors='replace')[:300]}") from None
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        staged = target.with_suffix(f".{os.getpid()}.tmp")
        shutil.copyfile(so, staged)
        os.replace(staged, target)  # atomic: concurrent processes see all or nothing
    except OSError:
        return so  # no writable cache: load from the temporary directory (kept for that)
    shutil.rmtree(tmp, ignore_errors=True)
    return target


KERNEL_FLAGS = ("-O2", "-fPIC", "-shared", "-ffp-contract=off")  # hand-written kernels: no FMA either
NUMPY_SUM = Path(__file__).with_name("numpy_sum.c")  # np_pairwise_sum: numpy's summation order, for a prelude
VECTOR_CHOICE = Path(__file__).with_name("vector_choice.c")  # vector_choice: AVX2 or scalar code, for a prelude
NUMPY_LOOPS = Path(__file__).with_name("numpy_loops.c")  # np_tan, np_atan2, ...: numpy's own loops, for a prelude
NUMPY_LOOP_UFUNCS = ("tan", "sin", "arctan2", "arccos", "power")  # numpy_loops.c's order (its enum)


class _UFuncHead(ctypes.Structure):
    """The head of numpy's PyUFuncObject (numpy/ufuncobject.h), up to its loops' type numbers."""

    _fields_ = [("ob_refcnt", ctypes.c_ssize_t), ("ob_type", ctypes.c_void_p), ("nin", ctypes.c_int),
                ("nout", ctypes.c_int), ("nargs", ctypes.c_int), ("identity", ctypes.c_int),
                ("functions", ctypes.POINTER(ctypes.c_void_p)), ("data", ctypes.POINTER(ctypes.c_void_p)),
                ("ntypes", ctypes.c_int), ("reserved1", ctypes.c_int), ("name", ctypes.c_char_p),
                ("types", ctypes.POINTER(ctypes.c_char))]


def numpy_float64_loop(ufunc: np.ufunc) -> tuple[int, int] | None:
    """The address of ``ufunc``'s inner loop for float64 arguments (the first of its loops whose
    types are all float64: the one numpy's type resolution picks) and of its data, read off the
    ufunc object; None where the object does not read as numpy's header says (its name, counts
    and types must all be the ufunc's own), or there is no such loop.  numpy fills the table with
    the loops its dispatch chose for this processor, so a kernel calling it computes what numpy
    computes (numpy_loops.c)."""
    if not isinstance(ufunc, np.ufunc) or sys.implementation.name != "cpython" or hasattr(sys, "gettotalrefcount") \
            or "t" in getattr(sys, "abiflags", ""):
        return None  # (the head's layout is that of CPython's default build: no debug, no free-threading)
    head = _UFuncHead.from_address(id(ufunc))
    if (head.nin, head.nout, head.nargs, head.ntypes) != (ufunc.nin, ufunc.nout, ufunc.nin + ufunc.nout, ufunc.ntypes) \
            or head.name != ufunc.__name__.encode() or not head.functions or not head.types:
        return None
    double, wanted = np.dtype(np.float64).num, "d" * ufunc.nin + "->d"
    for k, types in enumerate(ufunc.types[:head.ntypes]):
        if types == wanted:
            numbers = [head.types[k * head.nargs + a][0] for a in range(head.nargs)]
            if numbers != [double] * head.nargs or not head.functions[k]:
                return None
            return head.functions[k], head.data[k] or 0
    return None


def install_numpy_loops(lib: ctypes.CDLL) -> None:
    """Give a kernel compiled with the NUMPY_LOOPS prelude numpy's loops of NUMPY_LOOP_UFUNCS
    (a loop that cannot be read keeps libm's function, see numpy_loops.c)."""
    found = [numpy_float64_loop(getattr(np, name)) for name in NUMPY_LOOP_UFUNCS]
    loops = (ctypes.c_void_p * len(found))(*[f[0] if f else None for f in found])
    data = (ctypes.c_void_p * len(found))(*[f[1] if f else None for f in found])
    lib.set_numpy_loops.restype = None
    lib.set_numpy_loops.argtypes = [ctypes.c_void_p, ctypes.c_void_p]
    lib.set_numpy_loops(loops, data)


def checked_once(name: str, check: Callable[[], bool], key: bytes = b"") -> bool:
    """``check()`` (does a compiled routine agree with its numpy reference here? does a printer's
    region pass the workspace check?) run once per computer, not once per process: its verdict is
    kept in the cache directory under a hash of ``name``, ``key`` (e.g. the routine's library,
    which names its source's hash) and what the verdict depends on besides: numpy's version and
    the processor features numpy dispatches on (numpy picks SIMD versions of its functions by
    them), the C library's version (libm), the platform and Python.  An exception from ``check``
    records nothing.  Without a writable cache it runs in every process."""
    import platform
    import sys

    try:
        features = sorted(k for k, v in np._core._multiarray_umath.__cpu_features__.items() if v)
    except AttributeError:  # (numpy without the table: the processor as the OS names it)
        features = [platform.processor()]
    identity = repr((name, np.__version__, features, platform.libc_ver(), platform.machine(), sys.version))
    digest = hashlib.sha256(identity.encode() + key).hexdigest()[:20]
    marker = cache_dir() / f"{name}-{digest}.checked"
    try:
        verdict = marker.read_text("ascii")
        if verdict in ("same", "differs"):
            return verdict == "same"
    except OSError:
        pass
    same = bool(check())
    try:
        marker.parent.mkdir(parents=True, exist_ok=True)
        staged = marker.with_suffix(f".{os.getpid()}.tmp")
        staged.write_text("same" if same else "differs", "ascii")
        os.replace(staged, marker)  # atomic: concurrent processes see all or nothing
    except OSError:
        pass
    return same


def kernel_switched_on(variable: str) -> bool:
    """False when the environment ``variable`` says 0/no/off/never (the reference code is used)."""
    value = os.environ.get(variable)  # (read on every call: a kernel is switched at run time)
    return value is None or value.strip().lower() not in ("0", "false", "no", "off", "never")


def array_pointer(dtype) -> type:
    """A ctypes argument type for a C-contiguous numpy array of ``dtype`` (passed as its data
    pointer): numpy's ``ndpointer`` checks the same, but through four Python calls per argument
    (about 5 us); a kernel called hundreds of times per window with ten arrays pays that.  A
    writable array's address comes from its buffer (the buffer protocol checks that it is
    C-contiguous), passed by reference to the buffer's first byte (which also holds the buffer
    for the call): about 0.4 us, against 0.9 us for the checks written out, which read-only and
    empty arrays take (the encoder passes some 110 arrays per release)."""
    want = np.dtype(dtype)
    from_buffer, by_reference, ndarray = ctypes.c_char.from_buffer, ctypes.byref, np.ndarray

    class ArrayPointer:
        @staticmethod
        def from_param(a: np.ndarray):
            if a.__class__ is ndarray and a.dtype is want:
                try:
                    return by_reference(from_buffer(a))
                except (TypeError, ValueError):  # (read-only, empty, or not C-contiguous)
                    pass
            if a.__class__ is not ndarray or (a.dtype is not want and a.dtype != want) \
                    or not a.flags.c_contiguous:
                raise TypeError(f"a C-contiguous {want} numpy array is needed, not {type(a).__name__} "
                                f"{getattr(a, 'dtype', '')}")
            return ctypes.c_void_p(data_address(a))

    ArrayPointer.__name__ = f"ArrayPointer_{want}"
    return ArrayPointer


class CKernel:
    """A hand-written C ``source`` compiled with :data:`KERNEL_FLAGS` (cached like the Functions)
    and loaded with ctypes, its functions typed by ``declare``: tried once per process, the outcome
    kept.  :meth:`load` gives None where the environment ``variable`` switches it off (see
    :func:`kernel_switched_on`) or no compiler works (logged, saying ``instead`` what is used)."""

    def __init__(self, source: Path, name: str, variable: str, declare: Callable[[ctypes.CDLL], None],
                 instead: str, prelude: Sequence[Path] = ()):
        self.source, self.name, self.variable, self.declare, self.instead = source, name, variable, declare, instead
        self.prelude = tuple(prelude)  # C put before the source (code several kernels share, e.g. NUMPY_SUM)
        self.loaded: list = []  # [library or None] once tried
        self._lock = threading.Lock()

    def enabled(self) -> bool:
        """False when the environment variable says 0/no/off/never (the reference code is used)."""
        return kernel_switched_on(self.variable)

    def code(self) -> bytes:
        """The C compiled: the prelude's files, then the source."""
        return b"".join(p.read_bytes() for p in (*self.prelude, self.source))

    def load(self) -> ctypes.CDLL | None:
        """The loaded library, or None (switched off, no compiler, or a failed build)."""
        if not self.enabled():
            return None
        if self.loaded:  # (tried: no lock needed to read the outcome)
            return self.loaded[0]
        with self._lock:
            if not self.loaded:
                lib = None
                try:
                    lib = ctypes.CDLL(str(cached_library(self.code(), self.name, KERNEL_FLAGS)))
                    if NUMPY_LOOPS in self.prelude:
                        install_numpy_loops(lib)
                    self.declare(lib)
                except (OSError, CompileError) as exc:
                    log.info("%s unavailable, %s: %s", self.name, self.instead, exc)
                    lib = None
                self.loaded.append(lib)
            return self.loaded[0]


def function_key(fn: ca.Function) -> str:
    """A name for what the code generated from ``fn`` depends on: the Function itself (its
    serialized form), CasADi's version and this module's source (:func:`pairs_source`), hashed.
    Finding a Function's libraries by it costs one serialization (1-3 ms) instead of generating
    their C (5-20 ms per Function, every process)."""
    import casadi as ca

    if not _MODULE_DIGEST:
        _MODULE_DIGEST.append(hashlib.sha256(Path(__file__).read_bytes() + ca.__version__.encode()).digest())
    return hashlib.sha256(fn.serialize().encode() + _MODULE_DIGEST[0]).hexdigest()[:24]


_MODULE_DIGEST: list[bytes] = []  # [this module's source and CasADi's version, hashed] once computed


def _known_library(fn: ca.Function | str, key: str, kind: str) -> Path | str | None:
    """The library of ``kind`` ("casadi" or "pairs") recorded for ``fn`` (or its name) under
    ``key``; "none" where none can be made (pairs_source does not write the Function); None if
    not recorded or the library is gone."""
    try:
        name = (cache_dir() / f"{fn if isinstance(fn, str) else fn.name()}-{key}.{kind}").read_text("utf-8").strip()
    except OSError:
        return None
    if name == "none":
        return name
    target = cache_dir() / name
    return target if name and "/" not in name and target.exists() else None


def _record_library(fn: ca.Function, key: str, kind: str, target: Path | None) -> None:
    """Record ``target`` (a library in the cache directory; None: none can be made) for
    :func:`_known_library`; nothing where the cache is not writable."""
    if target is not None and target.parent != cache_dir():
        return  # (built outside the cache: not kept)
    record = cache_dir() / f"{fn.name()}-{key}.{kind}"
    try:
        staged = record.with_suffix(f".{os.getpid()}.tmp")
        staged.write_text("none" if target is None else target.name, "utf-8")
        os.replace(staged, record)  # atomic: concurrent processes see all or nothing
    except OSError:
        pass


def compiled_library(fn: ca.Function, build: bool = True) -> Path | None:
    """The shared library of ``fn`` generated as C and compiled (or found in the cache); None if
    it is not in the cache and not ``build``.  Raises CompileError."""
    import casadi as ca

    with tempfile.TemporaryDirectory(prefix="speedopt-jit-", ignore_cleanup_errors=True) as tmp:
        name = f"{fn.name()}.c"
        gen = ca.CodeGenerator(name, {"with_header": False})
        gen.add(fn)
        gen.generate(tmp + os.sep)
        source = Path(tmp, name).read_bytes()
    return cached_library(source, fn.name(), COMPILE_FLAGS, ca.__version__.encode(), build)


def compile_function(fn: ca.Function, build: bool = True) -> ca.Function | None:
    """``fn`` generated as C, compiled (or found in the cache) and loaded; None if it is not in
    the cache and not ``build``.  Raises CompileError."""
    target = compiled_library(fn, build)
    if target is None:
        return None
    return _external(fn.name(), target)


def _external(name: str, target: Path) -> ca.Function:
    """The Function ``name`` of the compiled library ``target``.  Raises CompileError."""
    import casadi as ca

    try:
        return ca.external(name, str(target))
    except RuntimeError as exc:
        raise CompileError(f"loading {target} failed: {exc}") from None


def _declare_rows(lib: ctypes.CDLL) -> None:
    lib.eval_rows.restype = ctypes.c_int
    lib.eval_rows.argtypes = [ctypes.c_void_p, ctypes.c_int64, ctypes.c_int64, ctypes.c_void_p, ctypes.c_void_p,
                              ctypes.c_int64, *[ctypes.c_void_p] * 6]


EVAL_ROWS = CKernel(Path(__file__).with_name("eval_rows.c"), "eval_rows", "SPEEDOPT_EVAL_KERNEL", _declare_rows,
                    "Function.map is used")


class FunctionLayout:
    """What evaluating a Function needs to know of it besides its code: its name, the nonzero
    counts of its (dense) inputs, and its outputs' names, shapes and nonzero places.  Kept with a
    Function's record (:class:`FunctionRecords`) as plain JSON, so that a later process evaluates
    the compiled code without CasADi's Function object (nor importing CasADi)."""

    __slots__ = ("name", "nnz_in", "names_out", "shapes_out", "places_out")

    def __init__(self, name: str, nnz_in: Sequence[int], names_out: Sequence[str],
                 shapes_out: Sequence[tuple[int, int]], places_out: Sequence[Sequence[int] | None]):
        self.name = name
        self.nnz_in = list(nnz_in)
        self.names_out = list(names_out)
        self.shapes_out = [(int(r), int(c)) for r, c in shapes_out]  # (rows, columns) of each output
        # each output's nonzeros as flat C-order indices into its (rows, columns); None: dense
        self.places_out = [None if p is None else list(p) for p in places_out]

    @classmethod
    def of(cls, fn: ca.Function) -> FunctionLayout:
        """``fn``'s layout.  Raises ValueError for an input that is not dense."""
        for i in range(fn.n_in()):
            if not fn.sparsity_in(i).is_dense():
                raise ValueError(f"{fn.name()}: input {fn.name_in(i)} is not dense")
        places = []
        for i in range(fn.n_out()):
            sp = fn.sparsity_out(i)
            rows, cols = sp.get_triplet()
            places.append(None if sp.is_dense() else [r * fn.size2_out(i) + c for r, c in zip(rows, cols)])
        return cls(fn.name(), [fn.nnz_in(i) for i in range(fn.n_in())], fn.name_out(),
                   [(fn.size1_out(i), fn.size2_out(i)) for i in range(fn.n_out())], places)

    @property
    def nnz_out(self) -> list[int]:
        return [r * c if p is None else len(p) for (r, c), p in zip(self.shapes_out, self.places_out)]

    def to_json(self) -> dict:
        return {"name": self.name, "nnz_in": self.nnz_in, "names_out": self.names_out,
                "shapes_out": [list(x) for x in self.shapes_out], "places_out": self.places_out}

    @classmethod
    def from_json(cls, data: dict) -> FunctionLayout:
        """The layout ``to_json`` wrote.  Raises KeyError, TypeError or ValueError if it is not one."""
        return cls(str(data["name"]), [int(k) for k in data["nnz_in"]], [str(k) for k in data["names_out"]],
                   [(int(r), int(c)) for r, c in data["shapes_out"]],
                   [None if p is None else [int(k) for k in p] for p in data["places_out"]])


class _DirectCall:
    """One call evaluates all the states, on the rows of the caller's arrays: no chunks, no
    copies in or out (a subclass runs the compiled code: :meth:`_run`)."""

    def __init__(self, layout: FunctionLayout):
        self.n_in, self.n_out = len(layout.nnz_in), len(layout.names_out)
        self.nnz_out = layout.nnz_out
        self._in = np.zeros(self.n_in, np.uintp)
        self._out = np.zeros(self.n_out, np.uintp)
        self._in_width = np.array(layout.nnz_in, np.int64)
        self._out_width = np.array(self.nnz_out, np.int64)
        self._out_offsets = np.cumsum([0, *self.nnz_out]).astype(np.int64)
        self._out_bounds = list(zip(self._out_offsets[:-1].tolist(), self._out_offsets[1:].tolist()))
        self._pointers = [data_address(a) for a in (self._in, self._in_width, self._out, self._out_width)]

    def __call__(self, arrays: list[np.ndarray], n: int) -> list[np.ndarray]:
        """Outputs' nonzeros (n, nnz_j) for the C-contiguous float inputs (n, nnz_i), n > 0."""
        for j, a in enumerate(arrays):
            self._in[j] = data_address(a)
        # All outputs in one block, each one's (n, nnz_j) rows a contiguous part of it.
        block = np.empty(n * self._out_offsets[-1])
        self._out[:] = data_address(block) + (8 * n) * self._out_offsets[:-1]
        status = self._run(n)
        if status != 0:
            raise RuntimeError(f"evaluation failed (code {status})")
        return [block[a * n:b * n].reshape(n, b - a) for a, b in self._out_bounds]

    def _run(self, n: int) -> int:
        raise NotImplementedError


class _RowsCall(_DirectCall):
    """CasADi's generated C entry point (the library ``casadi.external`` loads) called once per
    state by ``eval_rows`` (``eval_rows.c``): the same compiled code, so the same values.
    Raises OSError, AttributeError or CompileError where the library lacks what this needs."""

    def __init__(self, layout: FunctionLayout, library: Path, rows: ctypes.CDLL):
        super().__init__(layout)
        lib = ctypes.CDLL(str(library))
        name = layout.name
        int_size = getattr(lib, f"{name}_casadi_int_size")  # (the generated file's prefix is the name)
        int_size.restype = ctypes.c_int
        if int_size() != ctypes.sizeof(ctypes.c_longlong):
            raise CompileError(f"{library}: casadi_int is not a long long")
        sizes = [ctypes.c_longlong() for _ in range(4)]
        work = getattr(lib, f"{name}_work")
        work.restype = ctypes.c_int
        if work(*(ctypes.byref(x) for x in sizes)) != 0:
            raise CompileError(f"{library}: {name}_work failed")
        sz_arg, sz_res, sz_iw, sz_w = (max(x.value, 1) for x in sizes)
        incref = getattr(lib, f"{name}_incref", None)
        if incref is not None:
            incref()
        self._lib, self._rows = lib, rows  # (kept loaded)
        self._entry = ctypes.cast(getattr(lib, name), ctypes.c_void_p).value
        self._work = [np.zeros(sz_arg, np.uintp), np.zeros(sz_res, np.uintp), np.zeros(sz_iw, np.int64),
                      np.zeros(sz_w)]
        self._work_pointers = [data_address(a) for a in self._work]

    def _run(self, n: int) -> int:
        ins, in_width, out, out_width = self._pointers
        return self._rows.eval_rows(self._entry, n, self.n_in, ins, in_width, self.n_out, out, out_width,
                                    *self._work_pointers)


# CasADi's SX instructions that pairs_source writes, as C of the pair operands a and b: the
# operations CasADi's own generated C (and its virtual machine) performs, lane by lane.  Only
# those speedopt's Functions use, each held to CasADi's results by the tests; any other
# instruction leaves the Function to CasADi's code.
_PAIR_OPERATORS = {"OP_ADD": "{a} + {b}", "OP_SUB": "{a} - {b}", "OP_MUL": "{a} * {b}", "OP_DIV": "{a} / {b}",
                   "OP_NEG": "-{a}", "OP_TWICE": "2. * {a}", "OP_SQ": "{a} * {a}"}  # (by CasADi's constant names)
_PAIR_CALLS = {"OP_SQRT": "sqrt", "OP_SIN": "sin", "OP_COS": "cos", "OP_TANH": "tanh"}


def _c_double(value: float) -> str:
    if math.isnan(value):
        return "NAN"
    if math.isinf(value):
        return "INFINITY" if value > 0 else "(-INFINITY)"
    return value.hex()  # (exact)


def pairs_source(fn: ca.Function, name: str) -> bytes | None:
    """C for ``fn`` (an SX Function) evaluated two states at a time: each instruction of CasADi's
    algorithm applied to a pair of doubles (GCC/Clang vector extensions: one SIMD operation for
    both, a library call per lane for sin, cos, ...), so each state gets exactly the operations
    CasADi's code performs, in the same order, at about half the cost per state.  On an x86
    processor with AVX2 the same code runs four states at a time (chosen at the first call;
    ``name_lanes(2)`` keeps two, any other value as many as the processor allows): every lane the
    same operations, so the same results, at some 0.6-0.8x the cost of pairs.  None where ``fn`` is
    not an SX Function or has an instruction not written here.

    ``int name(n, in, in_width, out, out_width)``: input j's rows in[j] (n, in_width[j]), output
    j's nonzeros out[j] (n, out_width[j]), C-contiguous."""
    if not fn.is_a("SXFunction"):
        return None
    signature = "(int64_t n, const double *const *in, const int64_t *in_width, double *const *out, " \
                "const int64_t *out_width)"
    pairs = _lanes_body(fn, 2)
    if pairs is None:
        return None
    lines = ["#include <math.h>", "#include <stdint.h>",
             "typedef double vec2 __attribute__((vector_size(16)));",
             f"static int {name}_2{signature} {{", *pairs,
             "#if defined(__x86_64__) || defined(__i386__)",
             "typedef double vec4 __attribute__((vector_size(32)));",
             f"__attribute__((target(\"avx2\"))) static int {name}_4{signature} {{", *_lanes_body(fn, 4),
             "#define HAS_LANES_4 1",
             "#endif",
             "static int lanes;  /* 2 or 4; 0: not chosen yet */",
             f"int {name}_lanes(int want) {{  /* 2; else as many as the processor allows */",
             "    int most = 2;",
             "#ifdef HAS_LANES_4",
             "    __builtin_cpu_init();",
             "    if (__builtin_cpu_supports(\"avx2\"))",
             "        most = 4;",
             "#endif",
             "    lanes = want == 2 ? 2 : most;",
             "    return lanes;",
             "}",
             f"int {name}{signature} {{",
             "    if (!lanes)",
             f"        {name}_lanes(0);",
             "#ifdef HAS_LANES_4",
             "    if (lanes == 4)",
             f"        return {name}_4(n, in, in_width, out, out_width);",
             "#endif",
             f"    return {name}_2(n, in, in_width, out, out_width);",
             "}", ""]
    return "\n".join(lines).encode()


def _lanes_body(fn: ca.Function, lanes: int) -> list[str] | None:
    """The body of :func:`pairs_source`'s function for ``lanes`` states per vector (type
    ``vec{lanes}``): the last states of an uneven count repeat the last state (their lanes
    compute it again and store the same values)."""
    import casadi as ca

    operators = {getattr(ca, k): v for k, v in _PAIR_OPERATORS.items()}
    calls = {getattr(ca, k): v for k, v in _PAIR_CALLS.items()}
    vec = f"vec{lanes}"
    rows = ["i", *(f"i{j}" for j in range(1, lanes))]
    lines = [f"    {vec} {', '.join(f'w{k}' for k in range(x, min(x + 16, fn.sz_w())))};"
             for x in range(0, fn.sz_w(), 16)]
    lines += [f"    for (int64_t i = 0; i < n; i += {lanes}) {{"]
    lines += [f"        int64_t i{j} = i + {j} < n ? i + {j} : n - 1;" for j in range(1, lanes)]
    for k in range(fn.n_instructions()):
        op, out, arg = fn.instruction_id(k), fn.instruction_output(k), fn.instruction_input(k)
        if op == ca.OP_INPUT:
            at = f"in[{arg[0]}][%s * in_width[{arg[0]}] + {arg[1]}]"
            code = f"w{out[0]} = ({vec}){{{', '.join(at % r for r in rows)}}};"
        elif op == ca.OP_OUTPUT:
            at = f"out[{out[0]}][%s * out_width[{out[0]}] + {out[1]}]"
            code = " ".join(f"{at % r} = w{arg[0]}[{j}];" for j, r in enumerate(rows))
        elif op == ca.OP_CONST:
            c = _c_double(float(fn.instruction_constant(k)))
            code = f"w{out[0]} = ({vec}){{{', '.join([c] * lanes)}}};"
        elif op in operators:
            code = f"w{out[0]} = " + operators[op].format(a=f"w{arg[0]}", b=f"w{arg[-1]}") + ";"
        elif op in calls:
            f = calls[op]
            code = f"w{out[0]} = ({vec}){{{', '.join(f'{f}(w{arg[0]}[{j}])' for j in range(lanes))}}};"
        else:
            return None
        lines.append("        " + code)
    return [*lines, "    }", "    return 0;", "}"]


class _PairsCall(_DirectCall):
    """A Function as :func:`pairs_source`'s code, compiled (and cached) like the kernels: ``library``."""

    def __init__(self, layout: FunctionLayout, library: Path):
        super().__init__(layout)
        name = f"{layout.name}_pairs"
        self._lib = ctypes.CDLL(str(library))
        self._entry = getattr(self._lib, name)
        self._entry.restype = ctypes.c_int
        self._entry.argtypes = [ctypes.c_int64, *[ctypes.c_void_p] * 4]
        self._lanes = getattr(self._lib, f"{name}_lanes")
        self._lanes.restype = ctypes.c_int
        self._lanes.argtypes = [ctypes.c_int]

    def lanes(self, want: int = 0) -> int:
        """Evaluate 2 states per vector instruction from now on (``want`` 2), else as many as the
        processor allows (4 with AVX2); returns the number used.  (For the tests: the results are
        the same.)"""
        return self._lanes(want)

    def _run(self, n: int) -> int:
        return self._entry(n, *self._pointers)


class _Bound:
    """One mapped size with its buffers bound: inputs (size, n_i), output nonzeros (size, nnz)."""

    def __init__(self, fn: ca.Function, size: int):
        self.mapped = fn.map(size)
        self.buffer, self.run = self.mapped.buffer()
        self.inputs = [np.zeros((size, fn.nnz_in(i))) for i in range(fn.n_in())]
        self.outputs = [np.zeros((size, fn.nnz_out(i))) for i in range(fn.n_out())]
        for i, a in enumerate(self.inputs):
            self.buffer.set_arg(i, memoryview(a))
        for i, a in enumerate(self.outputs):
            self.buffer.set_res(i, memoryview(a))


class FunctionRecords:
    """Which :func:`function_key` each Function of one object (a machine's dynamics or
    kinematics) has, kept in the cache directory for later processes, under a hash of the
    object's ``identity`` (e.g. the machine's repr: every field, floats exactly) and of what
    builds its Functions: CasADi's version and the size and modification time of every module of
    this package (the way Python checks its bytecode caches), so that any change of the code is a
    new record.  A process that finds a record evaluates the Function from its compiled code
    (:func:`recorded_evaluator`) without building it."""

    def __init__(self, kind: str, identity: str):
        self.kind, self.identity = kind, identity
        self._path: Path | None = None
        self._entries: dict[str, tuple[str, dict]] | None = None

    def path(self) -> Path:
        if self._path is None:
            digest = hashlib.sha256(f"{self.kind}\n{self.identity}\n{code_signature()}".encode()).hexdigest()[:24]
            self._path = cache_dir() / f"{self.kind}-{digest}.json"
        return self._path

    def _read(self) -> dict[str, tuple[str, dict]]:
        if self._entries is None:
            self._entries = {}
            try:
                for name, entry in json.loads(self.path().read_text("utf-8")).items():
                    if isinstance(entry, list) and len(entry) == 2 and isinstance(entry[0], str) \
                            and isinstance(entry[1], dict):
                        self._entries[name] = (entry[0], entry[1])
            except (OSError, ValueError, AttributeError):
                pass
        return self._entries

    def get(self, name: str) -> tuple[str, FunctionLayout] | None:
        """(function key, layout) of the Function recorded for ``name`` (None: not recorded, or
        the record is not readable)."""
        entry = self._read().get(name)
        if entry is None:
            return None
        try:
            return entry[0], FunctionLayout.from_json(entry[1])
        except (KeyError, TypeError, ValueError):
            return None

    def note(self, name: str, fn: ca.Function) -> None:
        """Record ``fn`` under ``name`` (nothing where the cache is not writable)."""
        entries = self._read()
        entry = (function_key(fn), FunctionLayout.of(fn).to_json())
        if entries.get(name) == entry:
            return
        entries[name] = entry
        try:
            target = self.path()
            target.parent.mkdir(parents=True, exist_ok=True)
            staged = target.with_suffix(f".{os.getpid()}.tmp")
            staged.write_text(json.dumps({k: list(v) for k, v in entries.items()}, sort_keys=True), "utf-8")
            os.replace(staged, target)  # atomic: concurrent processes see all or nothing
        except OSError:
            pass


_CODE_SIGNATURE: list[str] = []


def code_signature() -> str:
    """CasADi's installed files and every module of this package by size and modification time
    (once per process; CasADi's without importing it)."""
    if not _CODE_SIGNATURE:
        package = Path(__file__).resolve().parent
        parts = _casadi_files()
        for folder, dirs, files in os.walk(package):
            dirs[:] = sorted(d for d in dirs if d != "__pycache__")
            for name in sorted(files):
                if name.endswith(".py"):
                    path = os.path.join(folder, name)
                    st = os.stat(path)
                    parts.append(f"{os.path.relpath(path, package)}:{st.st_size}:{st.st_mtime_ns}")
        _CODE_SIGNATURE.append("\n".join(parts))
    return _CODE_SIGNATURE[0]


def _casadi_files() -> list[str]:
    """The files of the installed CasADi package (its Python and its core libraries) by name,
    size and modification time: what an installed version of it is, found without the ~40 ms of
    importing it.  Raises CompileError where it is not installed."""
    import importlib.util

    spec = importlib.util.find_spec("casadi")
    if spec is None or not spec.submodule_search_locations:
        raise CompileError("CasADi is not installed")
    parts = []
    for folder in spec.submodule_search_locations:
        for name in sorted(os.listdir(folder)):
            if name in ("__init__.py", "casadi.py") or name.startswith(("_casadi.", "libcasadi.")):
                st = os.stat(os.path.join(folder, name))
                parts.append(f"casadi/{name}:{st.st_size}:{st.st_mtime_ns}")
    return parts


def recorded_evaluator(key: str, layout: FunctionLayout, mode: str | None = None) -> BatchEvaluator | None:
    """A :class:`BatchEvaluator` of the Function laid out as ``layout`` whose :func:`function_key`
    is ``key``, made from its compiled libraries alone (recorded by an earlier process), without
    the symbolic Function (nor CasADi, where the compiled code is called directly); None where
    they are not all recorded or the mode never compiles.  The same code, so the same results,
    without building the Function (the dynamics' take about 0.15 s)."""
    mode = mode or jit_mode()
    if mode == "never":
        return None
    name = layout.name
    casadi = _known_library(name, key, "casadi")
    pairs = _known_library(name, key, "pairs") if EVAL_ROWS.enabled() else "none"
    if not isinstance(casadi, Path) or pairs is None:
        return None
    try:
        ev = BatchEvaluator(None, "done", layout=layout)
        ev._key, ev._library, ev.compiled = key, casadi, True
        ev._direct = _PairsCall(layout, pairs) if isinstance(pairs, Path) else ev._rows_call(casadi)
    except (OSError, AttributeError, CompileError, RuntimeError) as exc:
        log.info("%s: its recorded libraries cannot be loaded (%s); it is built instead", name, exc)
        return None
    return ev


class BatchEvaluator:
    """Evaluate one CasADi Function on many states; see the module docstring."""

    def __init__(self, fn: ca.Function | None, mode: str | None = None, pairs: bool = True,
                 layout: FunctionLayout | None = None):
        """``fn``, or (for :func:`recorded_evaluator`, which sets the compiled code up) its ``layout``
        alone: the Function is then loaded from its compiled library only if the code needs it."""
        self.layout = layout = layout or FunctionLayout.of(fn)
        self._fn = fn
        self._library: Path | None = None  # (the compiled library the Function comes from, once known)
        self.mode = mode or jit_mode()
        self.compiled = False
        self.states = 0
        self._bound: dict[int, _Bound] = {}
        self._direct: _DirectCall | None = None
        self.pairs = pairs  # the compiled Function as pairs_source's code where it can be
        self._key: str | None = None  # function_key, once needed
        self._lock = threading.Lock()
        # Output i's nonzero t sits at (row, col) of a (rows, cols) state: its flat C-order index
        # (None for a dense column: its nonzeros are the result; "dense" for a dense matrix).
        self._scatter = [("dense" if c > 1 else None) if idx is None else np.asarray(idx, dtype=np.intp)
                         for (r, c), idx in zip(layout.shapes_out, layout.places_out)]
        # (N, r) for column outputs, (N, r, c) for matrices: the per-state shape of each output
        self._shapes = [(r,) if c == 1 else (r, c) for r, c in layout.shapes_out]
        self._widths = [r * c for r, c in layout.shapes_out]
        self._all_dense_vectors = all(idx is None for idx in self._scatter)  # nonzeros (N, r) are the results
        self._nnz_in = layout.nnz_in
        if self.mode == "always":
            self._compile()

    @property
    def fn(self) -> ca.Function:
        """The Function (where the evaluator was made from a layout: loaded from its compiled
        library on first use)."""
        if self._fn is None:
            self._fn = _external(self.layout.name, self._library)
        return self._fn

    def compile_now(self) -> None:
        """Compile before the next evaluation, whatever the mode (one attempt; no-op if done)."""
        with self._lock:
            if self.mode != "done":
                self._compile()

    def _compile(self, build: bool = True) -> None:
        """Compile (or load from the cache); with ``build`` False only load, and try once more later.
        The libraries found are recorded under the Function's :func:`function_key`, so that a
        later process finds them without generating their code again."""
        self.mode = "done" if build else "auto-tried"  # one attempt to build only
        try:
            self._key = self._key or function_key(self.fn)
            target = _known_library(self.fn, self._key, "casadi")
            if not isinstance(target, Path):
                target = compiled_library(self.fn, build)
                if target is not None:
                    _record_library(self.fn, self._key, "casadi", target)
            fn = None if target is None else _external(self.fn.name(), target)
        except CompileError as exc:
            self.mode = "done"
            log.info("%s stays on the CasADi virtual machine: %s", self.layout.name, exc)
            return
        if fn is None:
            return
        self._direct = self._direct_call(target)
        self._fn, self._library, self.mode, self.compiled = fn, target, "done", True
        self._bound.clear()

    def _direct_call(self, target: Path) -> _DirectCall | None:
        """The compiled code called once for all states on the arrays themselves: the Function
        two states at a time (:func:`pairs_source`), else CasADi's library state by state; None
        where the kernel is off or neither works (Function.map is used)."""
        if not EVAL_ROWS.enabled():  # (SPEEDOPT_EVAL_KERNEL=0 switches both off)
            return None
        if self.pairs:
            try:
                library = self._pairs_library()
                if library is not None:
                    return _PairsCall(self.layout, library)
            except (OSError, AttributeError, CompileError) as exc:
                log.info("%s: two states at a time failed (%s), one at a time instead", self.layout.name, exc)
        return self._rows_call(target)

    def _rows_call(self, target: Path) -> _DirectCall | None:
        """CasADi's library ``target`` called state by state (``eval_rows.c``); None where that fails."""
        rows = EVAL_ROWS.load()
        if rows is None:
            return None
        try:
            return _RowsCall(self.layout, target, rows)
        except (OSError, AttributeError, CompileError) as exc:
            log.info("%s: %s, Function.map is used", self.layout.name, exc)
            return None

    def _pairs_library(self) -> Path | None:
        """:func:`pairs_source`'s library for the Function (found by its key, else written and
        compiled, and recorded); None where pairs_source does not write it.  Raises CompileError."""
        known = _known_library(self.fn, self._key, "pairs")
        if isinstance(known, Path):
            return known
        if known == "none":
            return None
        source = pairs_source(self.fn, f"{self.fn.name()}_pairs")
        library = None if source is None else cached_library(source, f"{self.fn.name()}_pairs", KERNEL_FLAGS)
        _record_library(self.fn, self._key, "pairs", library)
        return library

    def pairs_entry(self) -> int | None:
        """The address of the compiled pairs code (:func:`pairs_source`: ``int f(n, in, in_width,
        out, out_width)``) this evaluator calls for all states at once, once it is compiled; None
        before that or where it evaluates another way.  For a kernel that evaluates the Function
        on its own arrays: the same code, so the same values (the caller adds its states to
        ``states``)."""
        direct = self._direct
        if self.mode != "done" or direct.__class__ is not _PairsCall:
            return None
        return ctypes.cast(direct._entry, ctypes.c_void_p).value

    def _chunks(self, n: int) -> list[tuple[int, int, int]]:
        """(start, count, mapped size) covering n states: powers of two, the last one padded."""
        out, start = [], 0
        while start < n:
            rest = n - start
            size = MAX_CHUNK if rest >= MAX_CHUNK else max(MIN_CHUNK, 1 << (rest.bit_length() - 1))
            count = min(size, rest)
            out.append((start, count, size))
            start += count
        return out

    def __call__(self, *arrays: np.ndarray) -> list[np.ndarray]:
        arrays = [np.ascontiguousarray(a, dtype=float).reshape(len(a), k) for a, k in zip(arrays, self._nnz_in)]
        n = len(arrays[0])
        if n == 0:
            return [np.zeros((0, *s)) for s in self._shapes]
        with self._lock:
            self.states += n
            if self.mode == "auto":  # first evaluation: the compiled Function if the cache has it
                self._compile(build=False)
            if self.mode == "auto-tried" and self.states > JIT_AFTER:
                self._compile()
            nonzeros = self._direct(arrays, n) if self._direct is not None else self._mapped(arrays, n)
        if self._all_dense_vectors:
            return nonzeros
        results = []
        for out, idx, w, s in zip(nonzeros, self._scatter, self._widths, self._shapes):
            if idx is None:  # a dense column: its nonzeros
                pass
            elif isinstance(idx, str):  # a dense matrix: its nonzeros are column by column
                out = np.ascontiguousarray(out.reshape(n, s[1], s[0]).transpose(0, 2, 1))
            else:  # a sparse output: its nonzeros in their places
                full = np.zeros((n, w))
                full[:, idx] = out
                out = full.reshape(n, *s)
            results.append(out)
        return results

    def _mapped(self, arrays: list[np.ndarray], n: int) -> list[np.ndarray]:
        """The outputs' nonzeros (n, nnz) by Function.map over chunks (see :meth:`_chunks`)."""
        nonzeros = [np.empty((n, k)) for k in self.layout.nnz_out]
        for start, count, size in self._chunks(n):
            b = self._bound.get(size)
            if b is None:
                b = self._bound[size] = _Bound(self.fn, size)
            for buf, a in zip(b.inputs, arrays):
                buf[:count] = a[start:start + count]
                if count < size:
                    buf[count:] = a[start + count - 1]  # pad with the last state
            b.run()
            if b.buffer.ret() != 0:
                raise RuntimeError(f"{self.layout.name}: evaluation failed (code {b.buffer.ret()})")
            for res, out in zip(nonzeros, b.outputs):
                res[start:start + count] = out[:count]
        return nonzeros
