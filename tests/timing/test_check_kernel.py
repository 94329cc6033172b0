"""The re-check's C kernel (speedopt/timing/check_kernel.c) against its numpy reference, bit for bit."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from speedopt import Limits
from speedopt.paths import HelixPath
from speedopt.timing import check
from speedopt.timing.laws import GridLaw
from speedopt.timing.trajectory import Samples, Trajectory

DATA = Path(__file__).resolve().parents[1] / "data"

pytestmark = pytest.mark.skipif(check.KERNEL.load() is None, reason="no C compiler: the numpy reference is used")


def _same(a, b) -> bool:
    """Equal to the bit (NaN included), for arrays, floats and containers of them."""
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, (np.ndarray, float)):
        a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
        return a.shape == b.shape and a.tobytes() == b.tobytes()
    return a == b


def _same_check(a: check.LimitCheck, b: check.LimitCheck) -> bool:
    return all(_same(getattr(a, k), getattr(b, k)) for k in
               ("peaks", "utilisation", "violations", "energy_j", "net_work_j", "between"))


def _reference(monkeypatch, fn, *args, **kwargs):
    with monkeypatch.context() as m:
        m.setenv("SPEEDOPT_CHECK_KERNEL", "0")
        assert check.KERNEL.load() is None
        return fn(*args, **kwargs)


@pytest.fixture(params=["lanes", "scalar"])
def lanes(request):
    """The window verdicts' vector code (where the processor has AVX2) or its scalar code."""
    lib = check.KERNEL.load()
    on = lib.check_lanes(1 if request.param == "lanes" else 0)
    if request.param == "lanes" and not on:
        lib.check_lanes(-1)
        pytest.skip("no AVX2: the scalar code runs")
    yield request.param
    lib.check_lanes(-1)


def test_window_rechecks_of_a_print_are_bit_identical(monkeypatch, lanes):
    """Every window re-check of a re-timed print (the box's first layers and a Cura vase): the
    kernel's LimitCheck equals the numpy one field by field, violations included (the verdicts'
    vector code and its scalar code)."""
    from speedopt.retime import retime_gcode
    from speedopt.timing import windows

    original, seen = windows.check_trajectory, []

    def both(traj, limits, **kwargs):
        got = original(traj, limits, **kwargs)
        want = _reference(monkeypatch, original, traj, limits, **kwargs)
        assert _same_check(got, want)
        # a window whose limits are a little lower: violations, their values and places
        low = Limits(**{k: None if v is None else 0.9 * v * max(got.utilisation.get(k, 1.0), 1e-3)
                        for k, v in limits.as_dict().items()})
        got_low = original(traj, low, **kwargs)
        assert got_low.violations
        assert _same_check(got_low, _reference(monkeypatch, original, traj, low, **kwargs))
        seen.append(got)
        return got

    monkeypatch.setattr(windows, "check_trajectory", both)
    lines = (DATA / "box-20mm.gcode").read_text().splitlines()[:900]
    retime_gcode(lines, file="box-20mm.gcode")
    retime_gcode((DATA / "corpus" / "cura-star-vase.gcode").read_text().splitlines()[:700], file="vase")
    assert len(seen) > 10


def _random_case(machine, rng, m: int, per: int):
    """A helix grid law with m intervals, and made-up samples at ``per`` points per interval plus
    extras: signs changing, drives at rest, zero speeds, repeated times, a NaN."""
    path = HelixPath(radius=0.03, turns=0.5, height=0.002, name="kernel-helix")
    sd = rng.uniform(0.0, 0.2, m + 1)
    sd[rng.integers(0, m + 1, m // 5)] = 0.0
    sd[0] = 0.05
    for k in range(m):  # no interval with both ends at rest
        if sd[k] == 0.0 and sd[k + 1] == 0.0:
            sd[k + 1] = 0.01
    law = GridLaw(np.sort(rng.uniform(0.0, path.length, m + 1)), sd, "random")
    traj = Trajectory(path, machine, law)
    n = m * per + 1 + rng.integers(0, 3 * m)
    regular = np.sort(rng.choice(n, m * per + 1, replace=False))
    t = np.sort(rng.uniform(0.0, law.duration, n))
    t[rng.integers(1, n, n // 10)] = t[rng.integers(0, n - 1, n // 10)]
    t.sort()

    def drives(scale):
        x = rng.normal(0.0, scale, (n, 4))
        x[rng.random((n, 4)) < 0.05] = 0.0
        x[rng.random((n, 4)) < 0.02] *= -1e-6
        return x

    qd, f, qdd = drives(0.3), drives(20.0), drives(50.0)
    qd[regular[:-1:per]] = np.abs(qd[regular[:-1:per]]) + 0.5  # many intervals moving one way
    s_samples = rng.uniform(0.0, path.length, n)
    sd_samples = rng.uniform(0.0, 0.2, n)
    sd_samples[rng.random(n) < 0.05] = 0.0
    zeros = np.zeros((n, 4))
    samples = Samples(t=t, s=s_samples, sd=sd_samples, sdd=np.zeros(n), tip=zeros, pose=zeros, pd=zeros,
                      pdd=zeros, q=zeros, qd=qd, qdd=qdd, f=f)
    return traj, samples, regular


@pytest.mark.parametrize("seed", range(6))
def test_random_samples_are_bit_identical(machine, monkeypatch, seed):
    rng = np.random.default_rng(seed)
    per = (3, 4, 5, 3, 6, 3)[seed]
    traj, samples, regular = _random_case(machine, rng, m=40 + 7 * seed, per=per)
    if seed == 5:
        samples.f[rng.integers(0, len(samples.t)), 2] = np.nan
        samples.qd[rng.integers(0, len(samples.t)), 1] = np.nan
    fractions = np.arange(per) / per
    law = traj.law
    breakpoints = np.sort(np.concatenate([rng.uniform(0.0, law.length, 8), law.s[rng.integers(0, len(law.s), 5)]
                                          - law.s[0]]))
    got = check.interval_peaks(traj, samples, regular, fractions, breakpoints)
    want = _reference(monkeypatch, check.interval_peaks, traj, samples, regular, fractions, breakpoints)
    assert _same(got.values, want.values) and _same(got.fraction, want.fraction)
    assert _same(got.maxima, {k: check.column_max(v) for k, v in want.values.items()})
    assert any((v > 0).any() for v in got.values.values())  # some intervals are modelled
    back = check.interval_peaks(traj, samples, regular, fractions, breakpoints[::-1])  # (numpy's way: unsorted)
    assert _same(back.values, _reference(monkeypatch, check.interval_peaks, traj, samples, regular, fractions,
                                         breakpoints[::-1]).values)
    limits = Limits(force=10.0, power=2.0, velocity=0.4, acceleration=60.0, jerk=1e4)
    for js in (None, samples, Samples(**{**samples.__dict__, "t": samples.t[::-1].copy()})):
        a = check.check_samples(traj, samples, limits, jerk_samples=js, between=got)
        b = _reference(monkeypatch, check.check_samples, traj, samples, limits, jerk_samples=js, between=want)
        assert _same_check(a, b)
        assert a.violations


@pytest.mark.parametrize("n", [1, 2, 7, 8, 9, 129, 1000, 20001])
def test_energy_and_jerk_of_any_length_are_bit_identical(machine, monkeypatch, n):
    """numpy sums the trapezoids pairwise (blocks of 8 up to 128 terms, halves beyond): every
    branch; jerk from other samples than the limits' (more of them, or fewer)."""
    rng = np.random.default_rng(n)
    traj, samples, _ = _random_case(machine, rng, m=max(1, n // 3), per=3)
    pick = np.sort(rng.choice(len(samples.t), n, replace=False))
    one = Samples(**{k: (v[pick] if isinstance(v, np.ndarray) else v) for k, v in samples.__dict__.items()})
    limits = Limits(force=10.0, power=2.0, velocity=None, acceleration=60.0, jerk=1e4)
    for js in (None, samples, Samples(**{**one.__dict__, "t": one.t[:2].copy(), "qdd": one.qdd[:2].copy()})):
        a = check.check_samples(traj, one, limits, jerk_samples=js)
        b = _reference(monkeypatch, check.check_samples, traj, one, limits, jerk_samples=js)
        assert _same_check(a, b)
        assert (a.energy_j > 0) == (n > 1) and ("jerk" in a.peaks) == (len((js or one).t) > 1)


@pytest.mark.parametrize("seed", range(5))
def test_grid_sample_times_are_numpys(seed):
    """The re-check's sample times in C: the law's check times merged with its times at path
    positions (rests, repeated and out-of-range positions included), their indices and the law's
    state there, as numpy's union1d / searchsorted / GridLaw.state to the bit."""
    rng = np.random.default_rng(100 + seed)
    m = 20 + 30 * seed
    sd = rng.uniform(0.0, 0.3, m + 1)
    sd[rng.integers(0, m + 1, m // 4)] = 0.0
    sd[0] = 0.1
    for k in range(m):
        if sd[k] == 0.0 and sd[k + 1] == 0.0:
            sd[k + 1] = 0.02
    law = GridLaw(np.cumsum(np.concatenate([[0.5], rng.uniform(1e-4, 2e-3, m)])), sd, "random")
    at_s = np.sort(np.concatenate([rng.uniform(law.s[0] - 1e-3, law.s[-1] + 1e-3, 3 * m), law.s[::3],
                                   law.s[1::4]]))
    n_samples = (3 + seed % 3) * m
    got = check.grid_sample_times(law, n_samples, at_s)
    regular = law.check_times(n_samples)
    times = np.union1d(regular, law.times_at(at_s))
    assert got is not None
    assert _same(got[0], times) and np.array_equal(got[1], np.searchsorted(times, regular))
    assert _same(list(got[2]), list(law.state(times)))
    assert check.grid_sample_times(law, n_samples, at_s[::-1]) is None  # not a merge: numpy's way


def _blended(rng, n_points: int):
    from speedopt.gcode import Move, parse_gcode
    from speedopt.paths.blend import blend_corners

    points = np.cumsum(rng.uniform(-8.0, 8.0, (n_points, 2)), axis=0)
    text = ["G90", "G21", "G1 X0 Y0 Z20 F3000"] + [f"G1 X{x:.3f} Y{y:.3f} Z20" for x, y in points]
    return blend_corners([m for m in parse_gcode(text) if isinstance(m, Move)][1:], 0.02e-3)


@pytest.mark.parametrize("seed", range(8))
def test_grid_law_rechecks_are_bit_identical(machine, monkeypatch, seed, lanes):
    """check_trajectory of a grid law in its few kernel calls (_check_grid_window) against the
    numpy steps, field by field: blended corners and a helix, 1 to 5 samples per interval, the
    solve's grid given (its rows reused), absent or not the law's, limits met and exceeded; the
    verdicts' vector code and its scalar code."""
    from speedopt.paths.subpath import SubPath
    from speedopt.timing import default_limits
    from speedopt.timing.grid import make_grid, path_grid

    rng = np.random.default_rng(seed)
    path = _blended(rng, 6 + seed) if seed % 4 != 3 else HelixPath(radius=0.02, turns=0.3, height=0.001)
    if seed % 2:
        path = SubPath(path, 0.1 * path.length, 0.8 * path.length)
    s = make_grid(path, 40 + 20 * seed)
    sd = rng.uniform(0.01, 0.15, len(s))
    sd[0] = sd[-1] = 0.0
    law = GridLaw(s, sd, "random")
    traj = Trajectory(path, machine, law)
    grid = path_grid(path, machine, s)
    other = path_grid(path, machine, np.concatenate([s[:2], s[2:] * (1 - 1e-9)]))
    limits = default_limits(machine)
    high = Limits(**{k: None if v is None else 1e4 * v for k, v in limits.as_dict().items()})
    low = Limits(**{k: None if v is None else 0.2 * v for k, v in limits.as_dict().items()})
    met = 0
    if seed % 3 == 2:  # no room for the turns' points at first: the kernel is asked twice
        monkeypatch.setattr(check, "EXTRA_ROOM", (0, 0))
    for per in (1, 2, 3, 5):
        for g in (grid, None, other):
            for lim in (high, limits, low):
                kwargs = dict(n_samples=per * (len(s) - 1), grid=g)
                got = check.check_trajectory(traj, lim, **kwargs)
                want = _reference(monkeypatch, check.check_trajectory, traj, lim, **kwargs)
                assert _same_check(got, want), (per, g is grid, lim is low)
                met += not got.violations
    assert got.violations and met >= 12


def test_check_points_are_join_points_and_midpoints():
    """The re-check's positions before the turns in C: grid.join_points and np.union1d with the
    midpoints, to the bit (duplicates, points closer than the join offset, clipping); -1 (numpy's
    way) for breakpoints out of order or a NaN."""
    from speedopt.timing.grid import CHECK_OFFSET

    lib = check.KERNEL.load()
    rng = np.random.default_rng(3)
    for case in range(30):
        length = 0.05
        b = np.sort(rng.uniform(-0.01, 0.06, 5 + case))
        b[rng.integers(0, len(b), 3)] = b[rng.integers(0, len(b), 3)]  # repeats
        b = np.sort(np.concatenate([b, b[:4] + rng.choice([0.5, 1.0, 2.0, 3.0], 4) * CHECK_OFFSET, [0.0, length]]))
        out = np.empty(4 * len(b))
        n = lib.check_points(len(b), b, length, CHECK_OFFSET, out, np.empty(4 * len(b)))
        j = check.join_points(SimpleNamespace(length=length), b)  # (a path of that length, breakpoints b)
        want = np.union1d(j, 0.5 * (j[1:] + j[:-1])) if len(j) > 2 else j
        assert n == len(want) and out[:n].tobytes() == want.tobytes()
    for bad in (b[::-1].copy(), np.array([0.0, np.nan, length])):
        assert lib.check_points(len(bad), bad, length, CHECK_OFFSET, out, np.empty(4 * len(bad))) == -1


def test_window_rechecks_in_one_call_are_the_separate_calls(monkeypatch, lanes):
    """A window's re-check in one kernel call (window_check: the path, poses and drive states
    evaluated through the same compiled code, by address) gives the LimitCheck of the five
    separate calls and of the numpy steps, field by field, on every window of a print's first
    layers; where a limit is exceeded it declines (the separate calls find the places)."""
    from speedopt.retime import retime_gcode
    from speedopt.timing import windows

    lib = check.KERNEL.load()
    original, seen = windows.check_trajectory, []

    def both(traj, limits, n_samples, grid):
        got = check._check_window_at_once(lib, traj, limits, n_samples, check.LIMIT_TOLERANCE, grid)
        if traj.path.__dict__.get("_points") is not None:
            traj.path._points = None  # (the separate calls cut the breakpoints again: the same values)
        apart = check._check_grid_window(lib, traj, limits, n_samples, check.LIMIT_TOLERANCE, grid)
        want = _reference(monkeypatch, original, traj, limits, n_samples=n_samples, grid=grid)
        assert _same_check(apart, want)
        if got is not None:
            assert _same_check(got, want)
            seen.append(got)
        low = Limits(**{k: None if v is None else 0.9 * v * max(want.utilisation.get(k, 1.0), 1e-3)
                        for k, v in limits.as_dict().items()})
        assert check._check_window_at_once(lib, traj, low, n_samples, check.LIMIT_TOLERANCE, grid) is None
        return want

    monkeypatch.setattr(windows, "check_trajectory", both)
    lines = (DATA / "box-20mm.gcode").read_text().splitlines()[:900]
    retime_gcode(lines, file="box-20mm.gcode")
    retime_gcode(lines, file="box-20mm.gcode")  # (the drive Function compiled by now: every window in one call)
    assert len(seen) > 10


def test_kernel_acos_is_numpys_arccos_where_it_is_used():
    """The one-call re-check takes its acos (numpy's own loop, else libm's) only where it equals
    numpy's arccos on the probe values (and the probe holds the small turns most samples have)."""
    lib = check.KERNEL.load()
    x = check._acos_probe_values()
    assert (x >= -1.0).all() and (x <= 1.0).all() and (x > 1.0 - 1e-15).sum() > 10
    out = np.empty_like(x)
    lib.acos_probe(len(x), x.ctypes.data, out.ctypes.data)
    assert check._acos_exact(lib) == (out.tobytes() == np.arccos(x).tobytes())


def _numpy_law(s, sd):
    """GridLaw's tables by its numpy code (the kernel switched off)."""
    from speedopt.timing import laws

    law = object.__new__(GridLaw)
    with pytest.MonkeyPatch.context() as m:
        m.setattr(laws, "_tables", lambda law, n: False)
        GridLaw.__init__(law, s, sd, "numpy")
    return law


@pytest.mark.parametrize("seed", range(6))
def test_grid_law_tables_are_numpys(seed):
    """GridLaw's dt, t, sdd, duration and length by the kernel (grid_law) equal numpy's to the
    bit: random grids, speeds at rest, negative and signed-zero speeds (np.maximum's), a NaN;
    the same error for an interval with both speeds 0."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 400))
    s = np.cumsum(rng.uniform(0.0, 1e-3, n)) * (1.0 if seed % 2 else 1e-3)
    sd = rng.uniform(-0.02, 0.3, n)
    sd[rng.random(n) < 0.1] = -0.0
    sd[0] = 0.05
    for k in range(n - 1):
        if max(sd[k], 0.0) == 0.0 and max(sd[k + 1], 0.0) == 0.0:
            sd[k + 1] = 0.01
    if seed == 5:
        sd[n // 2] = np.nan
    got, want = GridLaw(s, sd, "kernel"), _numpy_law(s, sd)
    for name in ("s", "sd", "dt", "t", "sdd"):
        assert getattr(got, name).tobytes() == getattr(want, name).tobytes(), name
    assert _same([got.duration, got.length], [want.duration, want.length])
    stop = sd.copy()
    stop[n // 2:n // 2 + 2] = (0.0, -0.0) if n > 3 else stop[n // 2:n // 2 + 2]
    if n > 3:
        with pytest.raises(ValueError) as kernel_error:
            GridLaw(s, stop, "kernel")
        with pytest.raises(ValueError) as numpy_error:
            _numpy_law(s, stop)
        assert str(kernel_error.value) == str(numpy_error.value)


@pytest.mark.parametrize("seed", range(8))
def test_window_stretches_are_numpys(machine, seed):
    """A window's solved stretch cut by the kernel (window_points: its joins and grid points,
    the hints inside moves and at cap changes) equals _FastSubPath's numpy cut to the bit: a
    chain's moves, one to three points per move, caps, stretches starting and ending on joins,
    beyond the path's end, and hints closer than MIN_GAP to joins and to each other."""
    from speedopt.timing import default_limits, windows

    rng = np.random.default_rng(seed)
    path = _blended(rng, 8 + 3 * seed)
    bp = path.breakpoints()
    iv = np.column_stack([bp[:-1], bp[1:]])
    if seed % 3 == 1:  # hints within MIN_GAP of a join and of each other
        iv[1, 0] = iv[1, 0] - 0.5 * windows.MIN_GAP
        iv[2, 1] = iv[2, 0] + 1.5 * windows.MIN_GAP
    caps = rng.choice([0.02, 0.05, np.inf], len(iv)) if seed % 2 else None
    settings = windows.WindowSettings(min_points_per_move=1 + seed % 3)
    timing = windows.WindowedTiming(path, machine, default_limits(machine), settings, iv, move_speed_caps=caps)
    lib = check.KERNEL.load()
    cuts = 0
    for _ in range(40):
        s0 = float(rng.choice([rng.uniform(0.0, path.length), rng.choice(bp)]))
        s1 = float(min(s0 + rng.uniform(0.0, 0.5 * path.length), path.length * (1 + 1e-13)))
        if rng.random() < 0.2:
            s1 = float(rng.choice(bp[bp >= s0]))
        got = windows._FastSubPath.cut(lib, timing, s0, s1)
        want = windows._FastSubPath(path, s0, s1, timing._hints(s0, s1),
                                    bp[bp.searchsorted(s0, "right"):bp.searchsorted(s1, "left")] - s0)
        assert got is not None
        assert got.breakpoints().tobytes() == want.breakpoints().tobytes()
        assert got.joins().tobytes() == want.joins().tobytes()
        assert (got.s0, got.s1) == (want.s0, want.s1)
        cuts += len(want.breakpoints()) > len(want.joins())
    assert cuts > 10


def test_window_stretch_asks_for_room(machine):
    """window_points with too little room for the hints says how much it needs (-2) and, given
    it, cuts the stretch _FastSubPath.cut does (moves finer than the path's breakpoints)."""
    from speedopt.timing import default_limits, windows

    path = _blended(np.random.default_rng(1), 6)
    bp = path.breakpoints()
    edges = np.linspace(0.0, path.length, 60)  # many more moves than joins
    timing = windows.WindowedTiming(path, machine, default_limits(machine), None, np.column_stack([edges[:-1],
                                                                                                 edges[1:]]))
    lib = check.KERNEL.load()
    s0, s1 = 0.1 * path.length, 0.9 * path.length
    iv, nbp = timing._iv, len(bp)
    work, cut = np.empty(4 * nbp + 200), np.zeros(2, dtype=np.int64)
    a = work.ctypes.data
    assert lib.window_points(nbp, bp.ctypes.data, s0, s1, s1 - s0, len(iv), iv.ctypes.data, 1, 0, a, windows.MIN_GAP,
                             4, a, a + 8 * (nbp + 2), a + 8 * (2 * nbp + 8), cut.ctypes.data) == -2
    assert cut[0] > 40
    got = windows._FastSubPath.cut(lib, timing, s0, s1)
    want = windows._FastSubPath(path, s0, s1, timing._hints(s0, s1),
                                bp[bp.searchsorted(s0, "right"):bp.searchsorted(s1, "left")] - s0)
    assert got.breakpoints().tobytes() == want.breakpoints().tobytes() and len(want.breakpoints()) > 40
