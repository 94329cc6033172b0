"""The acceleration caps of written lines: the direct solve against a bisection and a dense sweep."""

from __future__ import annotations

import math

import numpy as np
import pytest

from speedopt.dynamics import dynamics_for
from speedopt.firmware import encode
from speedopt.firmware.kernel import caps_vectors, load_kernel
from speedopt.kinematics import pose_from_tip
from speedopt.machine import load_machine


@pytest.fixture(scope="module")
def lines():
    """Random lines in the printable region: 0.1-20 mm long, speeds up to 1.5 m/s, all signs."""
    rng = np.random.default_rng(7)
    n = 400
    p0 = np.array([0.0, 0.0, 0.05, 0.0]) + rng.uniform(-0.04, 0.04, (n, 4)) * [1, 1, 0.5, 0]
    d = rng.normal(size=(n, 4)) * [1, 1, 0.3, 0]
    d /= np.linalg.norm(d[:, :3], axis=1)[:, None]
    p1 = p0 + d * rng.choice([1e-4, 1e-3, 5e-3, 2e-2], n)[:, None]
    v = rng.uniform(0.0, 1.5, n)
    return p0, p1, v, v * rng.uniform(0, 1, n), rng.choice([-1.0, 0.0, 1.0], n)


def test_direct_caps_are_the_bisection_limit(lines):
    """Solved directly, each point's cap is where its check flips: passing just below, failing just
    above, and at or above a 9-step bisection of the same check (within its 1.8 % step)."""
    machine = load_machine()
    p0, p1, v, low, sign = lines
    loads = encode._LineLoads(machine, machine.limits, p0, p1).at(v, low, sign)
    cap = loads.largest()
    inner = (cap > encode.MIN_ACCEL) & (cap < encode.MAX_ACCEL)
    assert inner.mean() > 0.9
    assert loads.ok(cap * (1 - 1e-7))[inner].mean() > 0.98  # the rest: cruising breaks a limit (bisected)
    assert not loads.ok(cap * (1 + 1e-6))[inner].any() or loads.ok(cap * (1 + 1e-6))[inner].mean() < 0.01
    bisected = loads.bisected()
    ratio = cap / bisected
    assert ratio.min() >= 1 - 1e-9 and ratio.max() <= np.exp(np.log(encode.MAX_ACCEL / encode.MIN_ACCEL) / 2**9) + 1e-9


def test_caps_hold_over_the_whole_speed_range():
    """A Klipper trapezoid on a line passes every speed from rest to its peak: at the cap, every
    drive's force stays within the margin at every speed of a dense sweep, also where it peaks
    between the two ends (a drive with b < 0: the old rest-and-peak check missed it by 1 %)."""
    machine = load_machine()
    lim = machine.limits
    p0 = np.array([[9.775e-3, -4.860e-3, 19.95e-3, 0.0], [0.02, 0.01, 0.04, 0.0], [-0.03, 0.0, 0.1, 0.0]])
    p1 = p0 + np.array([[0.0, 3.973e-3, 0.0, 0.0], [4e-3, -2e-3, 0.0, 0.0], [0.0, 0.0, -2e-3, 0.0]])
    v = np.array([0.807, 1.2, 0.6])
    cap = encode.accel_caps(machine, lim, p0, p1, v)
    dyn = dynamics_for(machine)
    for i in range(len(p0)):
        u = (p1[i] - p0[i]) / np.linalg.norm((p1[i] - p0[i])[:3])
        sd = np.concatenate([[0.0, 1e-4, 1e-3], np.linspace(0.0, v[i], 200)])
        for pt in (p0[i], p1[i], 0.5 * (p0[i] + p1[i])):
            for sign in (1.0, -1.0):
                tip = np.repeat(pt[None], len(sd), axis=0)
                pose = pose_from_tip(machine, [tip, sd[:, None] * u, np.repeat(sign * cap[i] * u[None], len(sd), 0)])
                f = dyn.full(*pose)["f"]
                assert np.abs(f).max() <= lim.force * encode.LOAD_MARGIN * (1 + 1e-6)


@pytest.mark.parametrize("limits", [{}, {"power": math.inf}, {"force": math.inf}, {"acceleration": math.inf},
                                    {"force": 5.0, "power": 2.0}])
def test_compiled_caps_agree_with_numpy(lines, limits):
    """The compiled cap loop against the numpy arrays it mirrors, for limits with and without
    force, power and drive acceleration: the same caps to rounding."""
    machine = load_machine()
    lim = machine.limits.replace(**limits)
    if load_kernel() is None:
        pytest.skip("no C compiler: the numpy caps are the only ones")
    p0, p1, v, low, sign = lines
    low = np.where(np.arange(len(low)) % 3 == 0, 0.0, low)  # rest and moving speeds both
    base = encode._LineLoads(machine, lim, p0, p1)
    for loads in (base.at(v), base.at(v, low, sign)):
        compiled, reference = loads.largest(), loads.largest(kernel=False)
        np.testing.assert_allclose(compiled, reference, rtol=1e-12)
        assert (compiled == reference).mean() > 0.99


def test_compiled_check_agrees_with_numpy(lines):
    """Whether an acceleration holds, by the compiled caps and by testing it (numpy): the same
    answer on random lines and accelerations around their caps (the caps' answer can only be
    the stricter one: they stop at the first limit crossing)."""
    machine = load_machine()
    if load_kernel() is None:
        pytest.skip("no C compiler: the numpy check is the only one")
    p0, p1, v, low, sign = lines
    loads = encode._LineLoads(machine, machine.limits, p0, p1).at(v, low, sign)
    accel = loads.caps() * np.random.default_rng(2).uniform(0.9, 1.1, len(p0))
    compiled, reference = loads.holds(accel), loads.holds(accel, kernel=False)
    assert not (compiled & ~reference).any()
    assert (compiled == reference).mean() > 0.99 and 0.2 < compiled.mean() < 0.8


def _random_lines(rng: np.random.Generator, n: int):
    """Lines as in ``lines`` with some of no length, rest and moving low speeds, all signs."""
    p0 = np.array([0.0, 0.0, 0.05, 0.0]) + rng.uniform(-0.04, 0.04, (n, 4)) * [1, 1, 0.5, 0]
    d = rng.normal(size=(n, 4)) * [1, 1, 0.3, 0]
    d /= np.linalg.norm(d[:, :3], axis=1)[:, None]
    p1 = p0 + d * rng.choice([0.0, 1e-4, 1e-3, 5e-3, 2e-2], n)[:, None]
    v = rng.uniform(0.0, 1.5, n)
    low = v * rng.uniform(0, 1, n) * (rng.random(n) > 0.3)
    return p0, p1, v, low, rng.choice([-1.0, 0.0, 1.0], n)


@pytest.mark.parametrize("limits", [{}, {"power": math.inf}, {"force": math.inf}, {"acceleration": math.inf}])
def test_compiled_line_caps_and_checks_are_the_point_loops(limits):
    """Both caps of a cut in one compiled pass, and whether accelerations hold on chosen lines in
    one pass over their points: the same floats and verdicts as the point-by-point loop (the
    compiled passes answer in most cases; where cruising breaks a limit they hand back)."""
    if load_kernel() is None:
        pytest.skip("no C compiler: the numpy caps are the only ones")
    machine = load_machine()
    lim = machine.limits.replace(**limits)
    rng = np.random.default_rng(11)
    answered = 0
    for _ in range(12):
        p0, p1, v, low, sign = _random_lines(rng, int(rng.integers(1, 200)))
        loads = encode._LineLoads(machine, lim, p0, p1)
        rest, ranged = loads.caps_two(v, low, sign)
        assert rest.tobytes() == loads.at(v).caps().tobytes()
        assert ranged.tobytes() == loads.at(v, low, sign).caps().tobytes()
        idx = rng.integers(0, len(p0), 150)
        accel = ranged[idx] * rng.uniform(0.9, 1.1, len(idx))
        held = loads.holds_lines(idx, v[idx], low[idx], sign[idx], accel)
        np.testing.assert_array_equal(held, loads.lines(idx).at(v[idx], low[idx], sign[idx]).holds(accel))
        lib = load_kernel()
        n = loads.n
        line = np.concatenate([np.arange(n), np.arange(n), loads.extra])
        answered += lib.line_caps_two(n, loads.m, line, loads.table, low, v, sign, loads.length,
                                      *loads._limit_args(), np.empty(n), np.empty(n)) == 0
    assert answered >= 3


def _caps_both_widths(lib, n, m, line, table, low, high, sign, length, limits, x):
    """line_caps_two, and line_holds of the accelerations x on every point, by the scalar code and
    by the AVX2 vectors: (rest, range, broken, good, odd) of each."""
    out = []
    point = np.arange(m, dtype=np.intp)
    try:
        for want in (False, True):
            caps_vectors(lib, want)
            rest, ranged, good = np.full(n, 7.0), np.full(n, 7.0), np.full(n, 7, np.uint8)
            broken = lib.line_caps_two(n, m, line, table, low, high, sign, length, *limits, rest, ranged)
            odd = lib.line_holds(n, m, point, line, table, low, high, sign, x, length, *limits, good)
            out.append((rest.tobytes(), ranged.tobytes(), broken, good.tobytes(), odd))
    finally:
        caps_vectors(lib)
    return out


@pytest.mark.parametrize("limits", [{}, {"power": math.inf}, {"force": math.inf}, {"acceleration": math.inf}])
def test_vector_line_caps_are_the_scalar_code(limits):
    """line_caps_two and line_holds with the four drives as AVX2 lanes equal the scalar code bit for bit: on the
    loads of random lines (rest, moving low speeds, all signs), and on random tables and speeds
    with NaN, infinities, zeros of both signs and tiny and huge values in every place."""
    lib = load_kernel()
    if lib is None:
        pytest.skip("no C compiler: the numpy caps are the only ones")
    if not caps_vectors(lib, True):
        caps_vectors(lib)
        pytest.skip("the processor has no AVX2: the scalar code is the only one")
    caps_vectors(lib)
    machine = load_machine()
    lim = machine.limits.replace(**limits)
    rng = np.random.default_rng(5)
    for _ in range(8):
        p0, p1, v, low, sign = _random_lines(rng, int(rng.integers(1, 200)))
        loads = encode._LineLoads(machine, lim, p0, p1)
        n = loads.n
        line = np.concatenate([np.arange(n), np.arange(n), loads.extra])
        low[rng.random(n) < 0.1] = -0.0
        x = loads.caps_two(v, low, sign)[1] * rng.choice([0.5, 0.99, 1.0, 1.01, 2.0, 1e4], n)
        scalar, vector = _caps_both_widths(lib, n, loads.m, line, loads.table, low, v, sign, loads.length,
                                           loads._limit_args(), x)
        assert scalar == vector
        assert 0 < np.frombuffer(scalar[3], np.uint8).mean() < 1
    odd = np.array([np.nan, np.inf, -np.inf, 0.0, -0.0, 1e-300, -1e-300, 1e300, 5e-324, 1.0, -1.0])
    base = loads._limit_args()
    for trial in range(60):
        n = int(rng.integers(1, 40))
        per = rng.integers(1, 4, n)
        line = np.repeat(np.arange(n), per).astype(np.intp)
        m = len(line)
        table = rng.normal(size=(m, 11, 4)) * 10.0 ** rng.integers(-3, 3, (m, 11, 4))
        spots = rng.random(table.shape) < 0.05 * (trial % 3)
        table[spots] = rng.choice(odd, spots.sum())
        table[rng.random(table.shape) < 0.1] = 0.0
        high = rng.uniform(0, 2, n)
        low = high * rng.uniform(0, 1, n) * (rng.random(n) > 0.3)
        sign = rng.choice([-1.0, 0.0, 1.0, -0.0], n)
        for arr in (low, high, sign):
            spots = rng.random(n) < 0.04 * (trial % 3)
            arr[spots] = rng.choice(odd, spots.sum())
        length = rng.choice([0.0, 1e-3, np.nan], n, p=[0.1, 0.85, 0.05])
        limits = list(base)
        if trial % 4 == 1:
            limits[:3] = rng.choice([-1.0, 0.0, np.inf, 1e-3, 50.0], 3)
        if trial % 4 == 2:
            limits[3:7] = rng.choice([0.0, -0.0, 1e-4, 0.3, 2.0, np.inf], 4)
        x = rng.choice([0.0, -0.0, 0.05, 0.3, 1.0, 5.0, 400.0, 600.0, np.nan, np.inf], n)
        scalar, vector = _caps_both_widths(lib, n, m, line, np.ascontiguousarray(table), low, high, sign, length,
                                           limits, x)
        assert scalar == vector, trial


def test_flat_tanh_is_the_c_librarys():
    """Where the kernel takes the friction's tanh as +-1 without the call (from 22 on, after its
    check of the C library), the C library's tanh is +-1 there: at random points up to the
    largest double (math.tanh is the C library's)."""
    lib = load_kernel()
    if lib is None:
        pytest.skip("no C compiler: the numpy caps are the only ones")
    if not lib.line_tanh_flat():
        pytest.skip("this C library's tanh is not +-1 from 22 on: the kernel calls it")
    rng = np.random.default_rng(9)
    x = np.concatenate([22.0 + rng.uniform(0, 10, 2000), 10.0 ** rng.uniform(1.35, 308, 2000),
                        [22.0, np.nextafter(22.0, 23.0), np.finfo(float).max, np.inf]])
    assert all(math.tanh(v) == 1.0 and math.tanh(-v) == -1.0 for v in x.tolist())


def test_picked_lines_are_the_joined_lines():
    """Lines picked from several loads (repeats, lines with inner points, a part taken whole) in
    one gather: the loads that joining the picked parts gives, the same bytes."""
    machine = load_machine()
    rng = np.random.default_rng(3)
    sources = [encode._LineLoads(machine, machine.limits, *_random_lines(rng, k)[:2]) for k in (40, 25, 7)]
    for _ in range(5):
        picks = [(s, rng.integers(0, s.n, int(rng.integers(1, 30)))) for s in sources[:2]] + [(sources[2], None)]
        got = encode._LineLoads.picked(picks, machine, machine.limits)
        want = encode._LineLoads.joined([s if i is None else s.lines(i) for s, i in picks], machine, machine.limits)
        assert (got.n, got.m) == (want.n, want.m) and (got.extra > 0).any()
        for key in ("table", "extra", "length", "sign", "low", "high"):
            a, b = getattr(got, key), getattr(want, key)
            assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes(), key


def test_compiled_table_is_einsums():
    """The loads' table (path coefficients and the normal vectors' dot products) by the compiled
    loop and by einsum: the same bytes (zeros of both signs, magnitudes far apart)."""
    if load_kernel() is None:
        pytest.skip("no C compiler: einsum is the only one")
    assert encode.compiled_table_exact()
    rng = np.random.default_rng(5)
    for _ in range(50):
        m = int(rng.integers(1, 400))
        cols = [rng.normal(size=(m, 4)) for _ in range(5)]
        cols += [rng.normal(size=(m, 12)) * rng.choice([1e-20, 1.0, 1e20], (m, 12)) for _ in range(3)]
        for x in cols[5:]:
            x[rng.random(x.shape) < 0.2] = 0.0
            x[rng.random(x.shape) < 0.1] = -0.0
        assert encode._LineLoads._table(*cols).tobytes() == encode._LineLoads._table(*cols, kernel=False).tobytes()


def test_compiled_points_are_numpys():
    """The points the loads are evaluated at (ends, inner points of longer lines, directions, lines
    without length among them) by the compiled loop and by numpy: the same bytes."""
    if load_kernel() is None:
        pytest.skip("no C compiler: numpy is the only one")
    rng = np.random.default_rng(9)
    loads = object.__new__(encode._LineLoads)
    for _ in range(100):
        n = int(rng.integers(1, 150))
        p0 = rng.normal(size=(n, 4)) * 0.05
        p1 = p0 + rng.normal(size=(n, 4)) * rng.choice([0.0, 1e-4, 1e-3, 5e-3, 2e-2, 0.1], (n, 1))
        compiled = loads._points(p0, p1)
        length, extra = loads.length.copy(), loads.extra.copy()
        reference = loads._points_numpy(p0, p1)
        assert all(a.tobytes() == b.tobytes() for a, b in zip(compiled, reference, strict=True))
        assert length.tobytes() == loads.length.tobytes() and extra.tobytes() == loads.extra.tobytes()
