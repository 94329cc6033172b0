"""Batched numeric evaluation of CasADi Functions (speedopt.numeric)."""

from __future__ import annotations

import json

import casadi as ca
import numpy as np
import pytest

from speedopt.dynamics import dynamics_for
from speedopt.numeric import BatchEvaluator, compile_function


def _direct(fn: ca.Function, arrays: list[np.ndarray]) -> list[np.ndarray]:
    """One plain DM call per state: the reference."""
    out = [[] for _ in range(fn.n_out())]
    for row in zip(*arrays):
        res = fn(*row)
        res = res if isinstance(res, tuple) else (res,)
        for i, r in enumerate(res):
            out[i].append(np.asarray(r).reshape(fn.size_out(i)))
    return [np.array(o).reshape(len(arrays[0]), *((fn.size1_out(i),) if fn.size2_out(i) == 1 else fn.size_out(i)))
            for i, o in enumerate(out)]


@pytest.fixture(scope="module")
def states():
    rng = np.random.default_rng(3)
    n = 37
    p = np.column_stack([rng.uniform(-0.03, 0.03, n), rng.uniform(-0.03, 0.03, n), rng.uniform(0.0, 0.05, n),
                         rng.uniform(-0.3, 0.3, n)])
    return [p, rng.normal(0.0, 0.2, (n, 4)), rng.normal(0.0, 3.0, (n, 4))]


def test_matches_plain_calls_with_sparse_and_matrix_outputs(machine, states):
    dyn = dynamics_for(machine, jit=False)
    fn = dyn.newton_euler  # has a 3 x 4 matrix output
    got = BatchEvaluator(fn, "never")(*states)
    want = _direct(fn, states)
    for g, w in zip(got, want, strict=True):
        assert g.shape == w.shape
        np.testing.assert_allclose(g, w, rtol=0, atol=1e-12)
    # path_coefficients has structurally sparse outputs (normal reaction coefficients)
    pc = dyn.path_coefficients
    assert any(not pc.sparsity_out(i).is_dense() for i in range(pc.n_out()))
    for g, w in zip(BatchEvaluator(pc, "never")(*states), _direct(pc, states), strict=True):
        np.testing.assert_allclose(g, w, rtol=0, atol=1e-12)


@pytest.mark.parametrize("n", [1, 15, 16, 17, 300, 4097])
def test_every_size_covered_once(machine, n):
    """Chunks of powers of two (the last padded) give each state its own result."""
    fn = dynamics_for(machine, jit=False).inverse_dynamics
    rng = np.random.default_rng(n)
    p = np.column_stack([rng.uniform(-0.02, 0.02, (n, 2)), rng.uniform(0.0, 0.04, n), np.zeros(n)])
    pd, pdd = rng.normal(0, 0.1, (n, 4)), rng.normal(0, 2.0, (n, 4))
    ev = BatchEvaluator(fn, "never")
    got = ev(p, pd, pdd)[0]
    idx = [0, n // 2, n - 1]
    np.testing.assert_allclose(got[idx], _direct(fn, [p[idx], pd[idx], pdd[idx]])[0], rtol=0, atol=1e-12)
    assert ev.states == n
    assert ev(p[:0], pd[:0], pdd[:0])[0].shape == (0, 4)


def test_compiled_is_bit_identical(machine, states, tmp_path, monkeypatch):
    """The compiled code performs the same operations: switching to it changes no result."""
    monkeypatch.setenv("SPEEDOPT_CACHE", str(tmp_path))
    fn = dynamics_for(machine, jit=False).path_coefficients
    ev = BatchEvaluator(fn, "always")
    if not ev.compiled:
        pytest.skip("no working C compiler")
    for g, w in zip(ev(*states), BatchEvaluator(fn, "never")(*states), strict=True):
        assert np.array_equal(g, w)
    assert list(tmp_path.glob("path_coefficients-*.so"))  # cached for the next process
    again = compile_function(fn)  # found in the cache, not rebuilt
    assert again.name() == fn.name()


def test_auto_compiles_after_enough_states(machine, states, tmp_path, monkeypatch):
    import speedopt.numeric as numeric

    monkeypatch.setenv("SPEEDOPT_CACHE", str(tmp_path))
    monkeypatch.setattr(numeric, "JIT_AFTER", 50)
    ev = BatchEvaluator(dynamics_for(machine, jit=False).inverse_dynamics, "auto")
    first = ev(*states)[0]
    assert not ev.compiled
    second = ev(*states)[0]  # 74 states > 50: compiled (if a compiler works) before this call
    assert np.array_equal(first, second)
    assert ev.mode == "done"


def test_missing_compiler_falls_back(machine, states, monkeypatch, tmp_path):
    monkeypatch.setenv("CC", "/nonexistent/cc")
    monkeypatch.setenv("PATH", str(tmp_path))  # no gcc either
    monkeypatch.setenv("SPEEDOPT_CACHE", str(tmp_path / "cache"))  # and nothing compiled before (a warm cache serves)
    fn = dynamics_for(machine, jit=False).inverse_dynamics
    ev = BatchEvaluator(fn, "always")
    assert not ev.compiled
    np.testing.assert_allclose(ev(*states)[0], _direct(fn, states)[0], rtol=0, atol=1e-12)


@pytest.mark.parametrize("jit", ["never", "always"])
def test_drive_states_are_the_full_outputs_bit_for_bit(machine, states, jit):
    """The limit check's lean Function (f, q, qd, qdd) is the same expressions as the Newton-Euler
    one: the same values to the last bit, on the VM and compiled."""
    from speedopt.dynamics import Dynamics

    dyn = Dynamics(machine, jit=jit)
    full, drives = dyn.full(*states), dyn.drives(*states)
    assert set(drives) == {"f", "q", "qd", "qdd"}
    for name, value in drives.items():
        assert np.array_equal(value, full[name]), name
    assert np.abs(drives["f"]).max() > 0.1  # moving states with real forces, not a trivial match


@pytest.mark.parametrize("jit", ["never", "always"])
def test_three_rates_are_the_full_outputs_bit_for_bit(machine, states, jit):
    """The travel profile's Function (one pose, three rate sets, the pose's terms merged) gives
    the Newton-Euler outputs of each rate set to the last bit (and their signs), at rest too."""
    from speedopt.dynamics import THREE_RATES, Dynamics

    dyn = Dynamics(machine, jit=jit)
    p, pd, pdd = states
    rates = [(pd, pdd), (np.zeros_like(pd), np.zeros_like(pdd)), (pd * 0.7071067811865476, pdd * 0.5)]
    got = dyn.at_three_rates(p, rates)
    for (rpd, rpdd), names, out in zip(rates, THREE_RATES, got, strict=True):
        full = dyn.full(p, rpd, rpdd)
        assert list(out) == list(names)
        for name in names:
            assert np.array_equal(out[name], full[name]) and np.array_equal(np.signbit(out[name]),
                                                                            np.signbit(full[name])), name
    assert dyn.three_rates.n_instructions() < 0.8 * 3 * dyn.newton_euler.n_instructions()  # merged
    assert not np.array_equal(got[0]["f_rigid"], got[1]["f_rigid"])  # moving and resting differ


def test_dynamics_compile_now(machine, tmp_path, monkeypatch):
    from speedopt.dynamics import Dynamics

    monkeypatch.setenv("SPEEDOPT_CACHE", str(tmp_path))
    dyn = Dynamics(machine, jit="auto")
    compiled = dyn.compile()
    assert compiled == all(dyn.evaluator(f).compiled for f in (dyn.newton_euler, dyn.drive_states,
                                                              dyn.path_coefficients))
    assert not Dynamics(machine, jit="never").compile()


def test_auto_uses_a_cached_library_from_the_first_evaluation(machine, states, tmp_path, monkeypatch):
    """A Function compiled by an earlier process is used compiled at once (not after JIT_AFTER
    states on the virtual machine); a cold cache builds nothing for a few states."""
    monkeypatch.setenv("SPEEDOPT_CACHE", str(tmp_path))
    fn = dynamics_for(machine, jit=False).inverse_dynamics
    cold = BatchEvaluator(fn, "auto")
    reference = cold(*states)[0]
    assert not cold.compiled and not list(tmp_path.glob("*.so"))
    if not BatchEvaluator(fn, "always").compiled:  # builds the library: "an earlier process"
        pytest.skip("no working C compiler")
    warm = BatchEvaluator(fn, "auto")
    assert np.array_equal(warm(*states)[0], reference)
    assert warm.compiled and warm.states == len(states[0])


def test_array_pointer_passes_only_what_a_kernel_can_read():
    """The kernels' fast argument type: the data pointer of a C-contiguous array of its dtype, and a
    TypeError (ctypes' ArgumentError at a call) for a strided view, another dtype or byte order, or a list."""
    import ctypes

    from speedopt.numeric import array_pointer

    f64, u8 = array_pointer(np.float64), array_pointer(np.uint8)
    a = np.arange(6.0).reshape(2, 3)
    for bad in (a[:, ::2], a.T, a.astype(np.float32), a.astype(">f8"), a.tolist(), np.arange(6)):
        with pytest.raises(TypeError):
            f64.from_param(bad)
    libc = ctypes.CDLL(None)  # real calls through the type: memset returns the pointer it was given
    libc.memset.argtypes, libc.memset.restype = [f64, ctypes.c_int, ctypes.c_size_t], ctypes.c_void_p
    read_only = np.arange(3.0)
    read_only.flags.writeable = False
    assert libc.memset(a, 0, 0) == a.ctypes.data and libc.memset(read_only, 0, 0) == read_only.ctypes.data
    assert libc.memset(a[1], 0, 0) == a[1].ctypes.data  # (a row: its own first byte)
    memset_u8 = ctypes.CDLL(None).memset
    memset_u8.argtypes, memset_u8.restype = [u8, ctypes.c_int, ctypes.c_size_t], ctypes.c_void_p
    b = np.ones(4, np.uint8)
    assert memset_u8(b, 0, 4) == b.ctypes.data and not b.any()
    libc.memset(a, 0, a.nbytes)
    assert not a.any()
    with pytest.raises(ctypes.ArgumentError):
        libc.memset(a[:, ::2], 0, 8)


@pytest.mark.parametrize("n", [1, 2, 17, 300])
def test_direct_calls_are_the_mapped_calls_bit_for_bit(machine, n, monkeypatch):
    """A compiled Function evaluated on the arrays themselves, two or four states at a time
    (pairs_source's code) or state by state (CasADi's code through eval_rows.c), gives what
    Function.map over chunks gives, to the last bit and sign, in the same shapes: for matrix and
    structurally sparse outputs too, odd counts (the last state alone), and strided inputs."""
    from speedopt.dynamics import Dynamics
    from speedopt.numeric import _PairsCall, _RowsCall

    rng = np.random.default_rng(n)
    p = np.column_stack([rng.uniform(-0.03, 0.03, (n, 2)), rng.uniform(0.0, 0.05, n), rng.uniform(-0.3, 0.3, n)])
    wide = rng.normal(0.0, 0.5, (n, 8))
    wide[0, :2] = [0.0, -0.0]  # (at rest, a signed zero: the friction's smoothed sign sees it)
    states = [p, wide[:, ::2], wide[:, 1::2] * 5.0]  # (strided views: copied once, as the map path reads them)
    names = ("newton_euler", "path_coefficients", "drive_states", "three_rates")
    dyn = Dynamics(machine, jit="always")
    used = set()
    for name in names:
        fn = getattr(dyn, name)
        args = states if fn.n_in() == 3 else [p, *states[1:], states[1] * 0.5, states[2], -states[1], states[2] * 2]
        pairs = BatchEvaluator(fn, "always")
        rows = BatchEvaluator(fn, "always", pairs=False)
        if not pairs.compiled:
            pytest.skip("no working C compiler")
        monkeypatch.setenv("SPEEDOPT_EVAL_KERNEL", "0")
        mapped = BatchEvaluator(fn, "always")
        monkeypatch.delenv("SPEEDOPT_EVAL_KERNEL")
        assert isinstance(pairs._direct, _PairsCall) and isinstance(rows._direct, _RowsCall)
        assert mapped._direct is None  # (the three paths are compared)
        want = mapped(*args)
        runs = []
        for lanes in (2, 4):  # (four states per vector where the processor has AVX2)
            used.add(pairs._direct.lanes(lanes))
            runs.append(pairs(*args))
        pairs._direct.lanes(0)
        for got in (*runs, rows(*args)):
            for g, w in zip(got, want, strict=True):
                assert g.shape == w.shape and g.flags.c_contiguous
                assert np.array_equal(g, w) and np.array_equal(np.signbit(g), np.signbit(w)), name
        assert pairs.states == 2 * n
    assert 2 in used


def test_pairs_source_writes_only_what_it_knows():
    """An instruction pairs_source does not write (here a comparison) gives no source: the
    evaluator then calls CasADi's own code; and a constant is written exactly."""
    from speedopt.numeric import pairs_source

    x = ca.SX.sym("x")
    assert pairs_source(ca.Function("f", [x], [ca.if_else(x < 0.5, x, 2 * x)]), "f") is None
    third = pairs_source(ca.Function("g", [x], [x * 0.1 + ca.sin(x)]), "g").decode()
    assert (0.1).hex() in third and "sin(w" in third
    m = ca.MX.sym("m")
    assert pairs_source(ca.Function("h", [m], [2 * m]), "h") is None  # (an MX Function: not SX instructions)


def test_data_address_of_writable_and_read_only_arrays():
    from speedopt.numeric import data_address

    a = np.arange(12.0).reshape(3, 4)
    assert data_address(a) == a.ctypes.data
    frozen = a[1:].copy()
    frozen.flags.writeable = False
    assert data_address(frozen) == frozen.ctypes.data


def test_a_check_runs_once_per_machine_and_its_verdict_is_kept(tmp_path, monkeypatch):
    """checked_once keeps each verdict (agrees or not) in the cache, keyed by the name and key;
    without a writable cache the check runs every time."""
    from speedopt.numeric import checked_once

    monkeypatch.setenv("SPEEDOPT_CACHE", str(tmp_path / "cache"))
    calls = []

    def check(verdict):
        def run():
            calls.append(verdict)
            return verdict
        return run

    assert checked_once("probe", check(True), b"v1") and checked_once("probe", check(False), b"v1")
    assert not checked_once("probe", check(False), b"v2") and not checked_once("probe", check(True), b"v2")
    assert not checked_once("other", check(False), b"v1")
    assert calls == [True, False, False]
    assert sorted(p.read_text() for p in (tmp_path / "cache").glob("*.checked")) == ["differs", "differs", "same"]
    (tmp_path / "file").write_text("")
    monkeypatch.setenv("SPEEDOPT_CACHE", str(tmp_path / "file" / "cache"))  # cannot be created
    assert checked_once("probe", check(True)) and checked_once("probe", check(True)) and len(calls) == 5


def test_a_later_process_finds_the_libraries_by_the_functions_key(machine, states, tmp_path, monkeypatch):
    """Once compiled, a Function's libraries (CasADi's code and the two-states-at-a-time code)
    are found by its function_key without generating their code again, with the same results;
    a record whose library is gone, or another Function, generates it anew."""
    import speedopt.numeric as numeric

    monkeypatch.setenv("SPEEDOPT_CACHE", str(tmp_path))
    fn = dynamics_for(machine, jit=False).drive_states
    first = BatchEvaluator(fn, "always")
    if not first.compiled:
        pytest.skip("no working C compiler")
    reference = first(*states)
    assert {p.suffix for p in tmp_path.glob(f"drive_states-{numeric.function_key(fn)}.*")} == {".casadi", ".pairs"}

    def no_code(*args, **kwargs):
        raise AssertionError("code generated again")

    with monkeypatch.context() as m:
        m.setattr(numeric, "compiled_library", no_code)
        m.setattr(numeric, "pairs_source", no_code)
        later = BatchEvaluator(fn, "auto")
        out = later(*states)
        assert later.compiled and isinstance(later._direct, numeric._PairsCall)
        assert all(np.array_equal(a, b) for a, b in zip(out, reference, strict=True))
        with pytest.raises(AssertionError, match="generated again"):
            BatchEvaluator(dynamics_for(machine, jit=False).inverse_dynamics, "always")
    pairs = next(tmp_path.glob("drive_states_pairs-*.so"))
    pairs.unlink()  # the record now names a missing library: made again
    again = BatchEvaluator(fn, "always")
    assert isinstance(again._direct, numeric._PairsCall) and pairs.exists()
    assert all(np.array_equal(a, b) for a, b in zip(again(*states), reference, strict=True))


def test_a_later_process_evaluates_the_dynamics_without_building_them(machine, states, tmp_path, monkeypatch):
    """Once a process has compiled a machine's Functions, a later one (a new Dynamics) evaluates
    them from their recorded compiled code without building any symbolic Function, with the same
    results bit for bit; another machine, or a Dynamics that never compiles, builds its own."""
    from speedopt.dynamics import Dynamics
    from speedopt.numeric import FunctionRecords

    monkeypatch.setenv("SPEEDOPT_CACHE", str(tmp_path))
    first = Dynamics(machine, "always")
    if not first.compile():
        pytest.skip("no working C compiler")
    expected = (first.drives(*states), first.full(*states), first.forces(*states),
                first.evaluate("path_coefficients", *states), first.at_three_rates(states[0], [states[1:]] * 3))
    later = Dynamics(machine, "auto")
    got = (later.drives(*states), later.full(*states), later.forces(*states),
           later.evaluate("path_coefficients", *states), later.at_three_rates(states[0], [states[1:]] * 3))
    assert later._functions == {}  # nothing symbolic was built
    flat = [v for part in (got, expected) for v in _flatten(part)]
    half = len(flat) // 2
    assert half > 20 and all(np.array_equal(a, b) for a, b in zip(flat[:half], flat[half:], strict=True))
    assert later.path_coefficients.name() == "path_coefficients"  # the symbolic Functions on demand
    heavier = machine.with_values(platform_mass=machine.platform_mass * 2)
    assert FunctionRecords("dynamics", repr(heavier)).path() != FunctionRecords("dynamics", repr(machine)).path()
    assert FunctionRecords("dynamics", repr(heavier)).get("drive_states") is None
    key, layout = FunctionRecords("dynamics", repr(machine)).get("drive_states")
    assert key == first.evaluator("drive_states")._key and layout.name == "drive_states"
    assert layout.names_out == ["f", "q", "qd", "qdd"] and layout.nnz_in == [4, 4, 4]
    never = Dynamics(machine, "never")
    never.drives(*states)
    assert "drive_states" in never._functions


def test_a_recorded_layout_evaluates_sparse_and_matrix_outputs_as_the_function(states, tmp_path, monkeypatch):
    """An evaluator made from a recorded layout and the compiled code alone (no Function) places
    dense columns, dense matrices (column-major nonzeros) and sparse outputs as the Function's
    own evaluator does, bit for bit, and loads the Function itself only when asked for it."""
    from speedopt.numeric import FunctionLayout, function_key, recorded_evaluator

    monkeypatch.setenv("SPEEDOPT_CACHE", str(tmp_path))
    p, pd, _ = (ca.SX.sym(n, 4) for n in ("p", "pd", "pdd"))
    outer = ca.mtimes(p, pd.T)[:, :3]  # a dense 4 x 3 matrix
    sparse = ca.diag(ca.sin(p)) + ca.SX(ca.Sparsity.triplet(4, 4, [0], [3]), pd[1])  # 5 nonzeros of 16
    fn = ca.Function("layout_probe", [p, pd], [ca.sqrt(p * p + pd * pd), outer, sparse], ["p", "pd"],
                     ["column", "outer", "sparse"])
    first = BatchEvaluator(fn, "always")
    if not first.compiled:
        pytest.skip("no working C compiler")
    layout = FunctionLayout.from_json(json.loads(json.dumps(FunctionLayout.of(fn).to_json())))
    assert layout.places_out[:2] == [None, None] and len(layout.places_out[2]) == 5
    later = recorded_evaluator(function_key(fn), layout, "auto")
    assert later is not None and later._fn is None
    want, got = first(*states[:2]), later(*states[:2])
    assert [g.shape for g in got] == [(37, 4), (37, 4, 3), (37, 4, 4)]
    assert all(np.array_equal(a, b) for a, b in zip(got, want, strict=True))
    assert all(np.array_equal(a, b) for a, b in zip(want, _direct(fn, states[:2]), strict=True))
    assert later.fn.name() == "layout_probe" and later.fn.name_out() == ["column", "outer", "sparse"]


def test_a_later_process_evaluates_recorded_functions_without_importing_casadi(machine, tmp_path):
    """A process that finds its machine's Functions recorded evaluates the dynamics and the
    kinematics from their compiled code without importing CasADi (about 40 ms of start-up), with
    the values the process that built them had, bit for bit."""
    import os
    import subprocess
    import sys

    script = (
        "import sys, numpy as np\n"
        "from speedopt.dynamics import Dynamics\n"
        "from speedopt.kinematics import Kinematics\n"
        "from speedopt.machine import reference_machine\n"
        "m = reference_machine()\n"
        "x = np.linspace(-1, 1, 60).reshape(15, 4) * [0.02, 0.02, 0.02, 0.2] + [0, 0, 0.03, 0]\n"
        "v = Dynamics(m, sys.argv[1]).forces(x, x * 0.5, x * 3.0)\n"
        "q = Kinematics(m).drive_positions(x)\n"
        "print('casadi' in sys.modules, np.concatenate([v.ravel(), q.ravel()]).tobytes().hex())\n")
    env = {**os.environ, "SPEEDOPT_CACHE": str(tmp_path)}
    runs = [subprocess.run([sys.executable, "-c", script, mode], capture_output=True, text=True, check=True,
                           env={**env, "SPEEDOPT_JIT": mode}).stdout.split() for mode in ("always", "auto")]
    if runs[0][0] != "True":
        pytest.fail("the building process should have imported CasADi")
    if not list(tmp_path.glob("dynamics-*.json")):
        pytest.skip("no working C compiler")
    assert runs[1] == ["False", runs[0][1]]


def _flatten(x):
    if isinstance(x, dict):
        for k in sorted(x):
            yield from _flatten(x[k])
    elif isinstance(x, (list, tuple)):
        for v in x:
            yield from _flatten(v)
    else:
        yield x
