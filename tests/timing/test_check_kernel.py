"""The re-check's C kernel (speedopt/timing/check_kernel.c) against its numpy reference, bit for bit."""

from __future__ import annotations

from pathlib import Path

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


def test_window_rechecks_of_a_print_are_bit_identical(monkeypatch):
    """Every window re-check of a re-timed print (the box's first layers and a Cura vase): the
    kernel's LimitCheck equals the numpy one field by field, violations included."""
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
