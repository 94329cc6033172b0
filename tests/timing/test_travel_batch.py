"""Travels planned in batches (vectorised over the lines of a batch) against one travel at a time.

The batched planner promises the same floating-point results as planning each line alone with
the one-travel building blocks (path.evaluate, law.state / check_times, one inverse-dynamics
call per travel, _ScaledProfile's bisection, check_samples): the same lam, the same ruckig
laws and times, the same re-check peaks.  The reference below is that one-at-a-time planner.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from conftest import random_tips

from speedopt.dynamics import dynamics_for
from speedopt.errors import InfeasibleError
from speedopt.kinematics import kinematics_for, pose_from_tip
from speedopt.paths.base import ToolPath
from speedopt.paths.blend import line_path
from speedopt.retime.travels import MovePath
from speedopt.timing import default_limits
from speedopt.timing.check import check_samples
from speedopt.timing.grid import SPEED_CAP
from speedopt.timing.trajectory import Trajectory, path_states
from speedopt.timing.travel import (
    ACCEL_CAP,
    BACKOFF,
    BACKOFFS,
    JERK_CAP,
    N_CHECK,
    N_PROBE,
    N_SAMPLES,
    LineTable,
    StackedLaws,
    _checks,
    _law_states,
    _samples,
    _ScaledProfile,
    _ScaledProfiles,
    plan_travel,
    plan_travels,
    ruckig_law,
    travel_limits,
)


def _triple(path, machine, limits, cap):
    tips = path.evaluate(np.linspace(0.0, path.length, N_PROBE))
    q = kinematics_for(machine).drive_positions(pose_from_tip(machine, [tips])[0])
    k = np.abs(np.diff(q, axis=0)).max() / max(path.length / (N_PROBE - 1), 1e-15)
    k = max(float(k), 1e-9) if np.isfinite(k) else 1.0
    v = SPEED_CAP if limits.velocity is None else min(SPEED_CAP, limits.velocity / k)
    if cap is not None:
        v = min(v, cap)
    a = ACCEL_CAP if limits.acceleration is None else min(ACCEL_CAP, limits.acceleration / k)
    j = JERK_CAP if limits.jerk is None else min(JERK_CAP, limits.jerk / k)
    return v, a, j


def _sample(path, machine, law, t):
    s, sd, sdd = law.state(t)
    tip, p, pd, pdd = path_states(machine, path, s, sd, sdd)
    return (s, sd, sdd, tip, p, pd, pdd), dynamics_for(machine).full(p, pd, pdd)


def _one_at_a_time(path, machine, limits, cap=None):
    """(lam, law, check) of one line, planned alone with the one-travel building blocks."""
    limits = travel_limits(machine, limits)
    check_limits = limits if limits.jerk is not None else replace(limits, jerk=None)
    v0, a0, j0 = _triple(path, machine, limits, cap)
    base = ruckig_law(path.length, v0, a0, j0)
    t = base.check_times(N_SAMPLES)
    (*_, p, pd, pdd), _ = _sample(path, machine, base, t)
    dyn = dynamics_for(machine)
    outs = [dyn.full(p, pd, pdd), dyn.full(p, 0 * pd, 0 * pdd), dyn.full(p, pd * math.sqrt(0.5), pdd * 0.5)]
    lam0 = _ScaledProfile(machine, t, *outs).largest_scale(limits, str(path.source(0.0)))
    for attempt in range(BACKOFFS):
        lam = lam0 * BACKOFF**attempt
        law = ruckig_law(path.length, v0 * lam, a0 * lam**2, j0 * lam**3)
        traj = Trajectory(path, machine, law, method="travel")
        tc = law.check_times(N_CHECK)
        st, out = _sample(path, machine, law, tc)
        samples = _samples(tc, st, out)
        check = check_samples(traj, samples, check_limits, jerk_samples=samples if limits.jerk is not None else None)
        if check.ok:
            return lam, law, check
    raise check.error("travel")


def _lines(machine, rng):
    """Random lines in the printable region, and the awkward ones: near-vertical, very short,
    across the whole region, pure tilts and a zero-length one."""
    a, b = random_tips(machine, 24, rng), random_tips(machine, 24, rng)
    out = [line_path(p[:3], q[:3], p[3], q[3]) for p, q in zip(a, b, strict=True)]
    ws = machine.workspace
    zm = 0.5 * (ws.z_min + ws.z_max)
    out += [line_path((0.01, 0.0, ws.z_min + 1e-3), (0.01 + 1e-6, 0.0, ws.z_max - 1e-3)),  # near-vertical
            line_path((0.0, 0.01, zm), (0.0, 0.01, zm + 0.2e-3)),  # a short Z hop
            line_path((0.0, 0.0, zm), (1e-4, 0.0, zm)),  # 0.1 mm
            line_path((0.0, 0.0, zm), (2e-6, 1e-6, zm)),  # a couple of microns
            line_path((-0.9 * ws.radius, 0.0, zm), (0.9 * ws.radius, 0.0, zm)),  # across the region
            line_path((0.0, -0.9 * ws.radius, zm), (0.0, 0.9 * ws.radius, zm)),
            line_path((0.01, 0.01, zm), (0.01, 0.01, zm), 0.0, 0.05),  # a tilt alone
            line_path((0.02, 0.0, zm), (0.02, 0.0, zm))]  # no motion at all (one check sample), last
    return out


class _PlainLine(ToolPath):
    """A straight line that is no SegmentPath: a batch holding it evaluates its paths one by one."""

    def __init__(self, start, end):
        self.start, self.end = np.asarray(start, dtype=float), np.asarray(end, dtype=float)
        self._length = float(np.linalg.norm(self.end[:3] - self.start[:3]))

    @property
    def length(self) -> float:
        return self._length

    def evaluate(self, s, order=0):
        s = np.clip(np.asarray(s, dtype=float).reshape(-1), 0.0, self._length)[:, None]
        step = (self.end - self.start) / self._length
        if order == 0:
            return self.start + s * step
        return np.broadcast_to(step if order == 1 else 0.0 * step, (len(s), 4)).copy()


@pytest.fixture(scope="module")
def lines(machine):
    return _lines(machine, np.random.default_rng(16))


@pytest.mark.parametrize("jerk,caps", [(None, None), (2000.0, "some")])
def test_batched_travels_equal_one_at_a_time(machine, lines, jerk, caps):
    limits = default_limits(machine, jerk=jerk)
    cap = [0.05 if i % 3 == 0 else None for i in range(len(lines))] if caps else [None] * len(lines)
    batch = plan_travels(lines, machine, limits, max_speed=cap)
    for path, res, c in zip(lines, batch, cap, strict=True):
        lam, law, check = _one_at_a_time(path, machine, limits, c)
        assert res.scale == lam
        assert res.duration == law.duration
        assert np.array_equal(res.law._t, law._t) and np.array_equal(res.law._pvaj[0], law._pvaj[0])
        for name, peak in check.peaks.items():
            assert np.array_equal(res.check.peaks[name], peak), name
        assert res.check.utilisation == check.utilisation
        assert res.check.energy_j == check.energy_j and res.check.net_work_j == check.net_work_j
    # and the single-line entry point is the batch of one (line 1 has no speed cap)
    one = plan_travel(lines[1], machine, limits)
    assert one.scale == batch[1].scale and one.duration == batch[1].duration


def test_force_limited_travels_bisect_like_one_at_a_time(machine, lines):
    # Tight force and power limits: most lines stop at a lam below 1, found by the bisection.
    limits = default_limits(machine, force=0.6 * machine.limits.force, power=0.3 * machine.limits.power)
    batch = plan_travels(lines, machine, limits)
    scales = [res.scale for res in batch]
    assert sum(s < 1.0 for s in scales) >= len(lines) // 2
    for path, res in zip(lines, batch, strict=True):
        lam, law, _ = _one_at_a_time(path, machine, limits)
        assert res.scale == lam and res.duration == law.duration
        assert res.check.ok and res.check.utilisation["force"] <= 1.005


def test_vectorised_states_and_lines_are_the_one_travel_values(machine, lines):
    laws = [ruckig_law(p.length, *_triple(p, machine, default_limits(machine), None)) for p in lines]
    table = StackedLaws.of(laws)
    assert table is not None
    t, edges = table.check_times(37)
    g = np.repeat(np.arange(len(laws)), np.diff(edges))
    s, sd, sdd = table.state(g, t)
    for i, (law, path) in enumerate(zip(laws, lines, strict=True)):
        a, b = edges[i], edges[i + 1]
        assert np.array_equal(t[a:b], law.check_times(37))
        for mine, theirs in zip((s[a:b], sd[a:b], sdd[a:b]), law.state(law.check_times(37)), strict=True):
            assert np.array_equal(mine, theirs)
        for order in range(3):
            mine, theirs = LineTable.of(lines).evaluate(g[a:b], s[a:b], order), path.evaluate(s[a:b], order)
            assert np.array_equal(mine, theirs) and np.array_equal(np.signbit(mine), np.signbit(theirs))


def test_batched_recheck_matches_check_samples_also_when_it_fails(machine, lines):
    # Laws at the full drive-limit triple under limits they overshoot: violations (checked alone)
    # next to lines within the limits (checked in the batch), each equal to check_samples.
    limits = travel_limits(machine, default_limits(machine, force=0.5 * machine.limits.force))
    laws = [ruckig_law(p.length, *_triple(p, machine, limits, None)) for p in lines]
    trajs = [Trajectory(p, machine, law, method="travel") for p, law in zip(lines, laws, strict=True)]
    t, edges, states = _law_states(machine, lines, laws, N_CHECK)
    checks = _checks(trajs, t, edges, states, dynamics_for(machine).full(*states[4:]), limits)
    assert any(not c.ok for c in checks) and any(c.ok for c in checks)
    for i, (traj, c) in enumerate(zip(trajs, checks, strict=True)):
        tc = traj.law.check_times(N_CHECK)
        st, out = _sample(traj.path, machine, traj.law, tc)
        samples = _samples(tc, st, out)
        ref = check_samples(traj, samples, limits, jerk_samples=samples)
        assert [str(v) for v in c.violations] == [str(v) for v in ref.violations], i
        assert c.utilisation == ref.utilisation and c.energy_j == ref.energy_j
        assert all(np.array_equal(c.peaks[k], ref.peaks[k]) for k in ref.peaks)


def test_infeasible_batch_names_the_first_bad_travel_like_one_at_a_time(machine, lines):
    # A force limit below what holding the platform against gravity needs: no speed meets it.
    limits = default_limits(machine, force=1e-3)
    with pytest.raises(InfeasibleError) as batch:
        plan_travels(lines[:3], machine, limits)
    with pytest.raises(InfeasibleError) as one:
        _one_at_a_time(lines[0], machine, limits)
    assert str(batch.value) == str(one.value)
    assert batch.value.limit == "force" and batch.value.drive is not None
    assert batch.value.place == str(lines[0].source(0.0))


def test_scaled_profiles_equal_scaled_profile(machine, lines):
    limits = travel_limits(machine, default_limits(machine, force=0.7 * machine.limits.force))
    laws = [ruckig_law(p.length, *_triple(p, machine, limits, None)) for p in lines]
    t, edges, (*_, p, pd, pdd) = _law_states(machine, lines, laws, N_SAMPLES)
    dyn = dynamics_for(machine)
    outs = [dyn.full(p, pd, pdd), dyn.full(p, 0 * pd, 0 * pdd), dyn.full(p, pd * math.sqrt(0.5), pdd * 0.5)]
    many = _ScaledProfiles(machine, t, edges, *outs)
    assert 0 < len(many.kept(limits).g) < len(t)  # the bisection evaluates only the samples that may bind
    lams = many.largest_scales(limits, [str(p.source(0.0)) for p in lines])
    for i in range(len(lines)):
        assert lams[i] == many.one(i).largest_scale(limits, "here")


@pytest.mark.parametrize("force,power", [(0.7, None), (None, 0.3), (0.6, 0.3), (1.0, 1.0)])
def test_pruned_candidates_decide_like_every_sample(machine, lines, force, power):
    """ok() on only the samples that may bind (kept) gives every travel's verdict of ok() on all
    samples, also with the limit set exactly at a candidate's own peak (the verdict then hangs
    on the last bit), while it evaluates fewer samples."""
    limits = travel_limits(machine, default_limits(machine, force=force and force * machine.limits.force,
                                                   power=power and power * machine.limits.power))
    laws = [ruckig_law(p.length, *_triple(p, machine, limits, None)) for p in lines]
    t, edges, (*_, p, pd, pdd) = _law_states(machine, lines, laws, N_SAMPLES)
    dyn = dynamics_for(machine)
    zero = np.zeros_like(pd)
    outs = dyn.at_three_rates(p, [(pd, pdd), (zero, zero), (pd * math.sqrt(0.5), pdd * 0.5)])
    pruned, every = _ScaledProfiles(machine, t, edges, *outs), _ScaledProfiles(machine, t, edges, *outs, prune=False)
    assert len(every.kept(limits).g) == len(t) > len(pruned.kept(limits).g)
    rng = np.random.default_rng(7)
    n = len(lines)
    for lam in [np.ones(n), np.zeros(n), *rng.uniform(0.0, 1.0, (40, n)), rng.uniform(0.0, 1e-3, n)]:
        assert np.array_equal(pruned.ok(lam, limits), every.ok(lam, limits))
    # a limit exactly at the largest |f| of one candidate: that candidate passes, a hair lower fails
    lam = rng.uniform(0.2, 1.0, n)
    l2 = (lam * lam)[every.g][:, None]
    f_all = _peak_force(every, lam, l2)
    at = replace(limits, force=float(f_all.max()), power=None)
    assert np.array_equal(pruned.ok(lam, at), every.ok(lam, at)) and every.ok(lam, at).all()
    below = replace(at, force=float(np.nextafter(f_all.max(), 0.0)))
    assert np.array_equal(pruned.ok(lam, below), every.ok(lam, below)) and not every.ok(lam, below).all()


def _peak_force(prof, lam, l2):
    """|f| of every sample at the candidates ``lam``, as ok() computes it."""
    from speedopt.dynamics.friction import NORMAL_EPS
    from speedopt.timing.travel import _tanh
    a, b, c = prof.n2
    fr = prof.fr
    mag = np.sqrt(np.maximum(a + l2 * (b + l2 * c), 0.0) + NORMAL_EPS**2) * fr.normal_coefficient + fr.coulomb
    qd = lam[prof.g][:, None] * prof.qd1
    return np.abs(l2 * prof.rigid_step + prof.rigid0 + _tanh(qd / fr.sign_velocity_scale) * mag + fr.viscous * qd)


def test_batches_with_other_paths_and_retime_paths(machine, lines):
    limits = default_limits(machine)
    # The re-timing's per-move wrapper is a line too; a path of another kind sends the batch
    # down the path-by-path evaluation, with the same results as one at a time.
    wrapped = [MovePath(p, "f.gcode", 10 + i) for i, p in enumerate(lines[:3])]
    plain = _PlainLine((0.0, 0.0, 0.1, 0.0), (0.02, 0.01, 0.1, 0.0))
    assert LineTable.of(wrapped) is not None and LineTable.of([*lines[:2], plain]) is None
    mixed = [*wrapped, plain]
    for path, res in zip(mixed, plan_travels(mixed, machine, limits), strict=True):
        lam, law, check = _one_at_a_time(path, machine, limits)
        assert res.scale == lam and res.duration == law.duration
        assert res.check.utilisation == check.utilisation
    assert plan_travels(wrapped, machine, limits)[2].scale == plan_travels(lines[2:3], machine, limits)[0].scale


def test_tanh_shortcut_is_numpys_tanh():
    from speedopt.timing.travel import _tanh
    x = np.concatenate([np.linspace(-40.0, 40.0, 400_001), [0.0, -0.0, 1e300, -np.inf, np.inf, np.nan]])
    mine, theirs = _tanh(x), np.tanh(x)
    assert np.array_equal(mine, theirs, equal_nan=True) and np.array_equal(np.signbit(mine), np.signbit(theirs))


def test_row_reductions_are_numpys_bit_for_bit():
    """The column-by-column row sums, maxima and logical reductions of the batched re-check give
    numpy's axis=1 results to the last bit, signed zeros and NaN included."""
    from speedopt.arrays import row_all, row_any, row_max, row_sums
    rng = np.random.default_rng(5)
    x = rng.normal(size=(200_000, 4)) * 10.0 ** rng.integers(-9, 9, size=(200_000, 4))
    zeros = rng.random(x.shape) < 0.25
    x[zeros] = np.where(rng.random(zeros.sum()) < 0.5, 0.0, -0.0)
    x[rng.integers(0, len(x), 50), rng.integers(0, 4, 50)] = np.nan
    for got, ref in ((row_sums(x), x.sum(axis=1)), (row_sums(np.clip(x, 0, None)), np.clip(x, 0, None).sum(axis=1)),
                     (row_max(x), x.max(axis=1))):
        assert np.array_equal(got, ref, equal_nan=True) and np.array_equal(np.signbit(got), np.signbit(ref))
    b = x > 1.0
    assert np.array_equal(row_any(b), b.any(axis=1)) and np.array_equal(row_all(b), b.all(axis=1))


def test_a_travel_ruckig_cannot_plan_is_named():
    """The places are made only for errors: a travel ruckig cannot plan (no speed at all) is still
    named by its file and line, in the batch as alone."""
    from speedopt.errors import TimingError
    from speedopt.machine import reference_machine
    machine = reference_machine()
    paths = [MovePath(line_path((0.0, 0.0, 0.1), (0.01, 0.0, 0.1)), "f.gcode", 10 + i) for i in range(3)]
    with pytest.raises(TimingError, match=r"10\.000 mm travel at f\.gcode, line 11") as err:
        plan_travels(paths, machine, default_limits(machine), max_speed=[None, 0.0, None])
    assert err.value.place == "f.gcode, line 11"


def _travel_ends(machine, rng):
    """(start, end, theta0, theta1) of random travels, a pure tilt and a zero-length one."""
    a, b = random_tips(machine, 40, rng), random_tips(machine, 40, rng)
    ends = [(tuple(p[:3]), tuple(q[:3]), float(p[3]), float(q[3])) for p, q in zip(a, b, strict=True)]
    z = 0.5 * (machine.workspace.z_min + machine.workspace.z_max)
    return ends + [((0.01, 0.01, z), (0.01, 0.01, z), 0.0, 0.05), ((0.02, 0.0, z), (0.02, 0.0, z), 0.1, 0.1)]


def test_line_table_is_line_paths_arithmetic(machine):
    """LineTable.between gives every line's SegmentPath values (line_path's) bit for bit, and the
    re-timing's travel paths evaluate and plan through their row of it like the SegmentPath."""
    from speedopt.paths.base import ROTATION_RADIUS
    from speedopt.retime.travels import TravelPath
    ends = _travel_ends(machine, np.random.default_rng(3))
    q0 = np.array([(*a, t0) for a, _, t0, _ in ends])
    q1 = np.array([(*b, t1) for _, b, _, t1 in ends])
    q0[:, 3] *= ROTATION_RADIUS
    q1[:, 3] *= ROTATION_RADIUS
    table, paths = LineTable.between(q0, q1), [line_path(*e) for e in ends]
    reference = LineTable.of(paths)
    for name in ("c", "v", "s0", "seg_length", "length"):
        mine, theirs = getattr(table, name), getattr(reference, name)
        assert np.array_equal(mine, theirs) and np.array_equal(np.signbit(mine), np.signbit(theirs)), name
    travels = [TravelPath(*e, "f.gcode", i + 1) for i, e in enumerate(ends)]
    for i, p in enumerate(travels):
        p.line_row, p._length = (table, i), float(table.length[i])
    assert LineTable.of(travels) is table and np.array_equal(LineTable.of(travels[3:5]).c, table.c[3:5])
    alone = TravelPath(*ends[7], "f.gcode", 8)  # no row: its own line_path
    assert alone.length == paths[7].length and np.array_equal(alone.evaluate(np.array([0.0, 1e-3])),
                                                                paths[7].evaluate(np.array([0.0, 1e-3])))
    limits = default_limits(machine)
    for mine, theirs in zip(plan_travels(travels[:6], machine, limits), plan_travels(paths[:6], machine, limits),
                            strict=True):
        assert mine.scale == theirs.scale and mine.duration == theirs.duration
        assert mine.check.utilisation == theirs.check.utilisation


def test_ragged_linspaces_are_numpys():
    from speedopt.timing.travel import linspaces_ragged
    stop = np.array([0.0, 1e-3, 0.0423, 5e-324, 0.3, 1e-9])
    counts = [2, 2, 23, 3, 151, 7]
    s, g, edges = linspaces_ragged(stop, counts)
    assert np.array_equal(g, np.repeat(np.arange(len(stop)), counts)) and edges[-1] == len(s)
    for i, (x, n) in enumerate(zip(stop, counts, strict=True)):
        ref = np.linspace(0.0, x, n)
        mine = s[edges[i]:edges[i + 1]]
        assert np.array_equal(mine, ref) and np.array_equal(np.signbit(mine), np.signbit(ref))


def test_travel_queue_finds_the_first_unreachable_travel_like_its_paths(machine):
    """The queue's one evaluation of all its lines finds the travel (and its samples) that
    first_unreachable finds path by path, and none when all are reachable."""
    from speedopt.retime.options import RetimeOptions
    from speedopt.retime.travels import TravelPath, TravelQueue
    from speedopt.timing.statics import first_unreachable
    ends = _travel_ends(machine, np.random.default_rng(4))
    ws = machine.workspace
    z = 0.5 * (ws.z_min + ws.z_max)
    outside = ((0.0, 0.0, z), (2.0 * ws.radius, 0.0, z), 0.0, 0.0)
    queue = TravelQueue(RetimeOptions(machine=machine), None)
    spacing = queue.options.stream.travel_check_spacing
    for travels in (ends, ends[:5] + [outside] + ends[5:] + [outside]):
        queue.pending = [(None, TravelPath(*e, "f.gcode", i + 1)) for i, e in enumerate(travels)]
        bad, samples = queue.check()
        paths = [line_path(*e) for e in travels]
        ref_samples = [np.linspace(0.0, p.length, max(2, int(math.ceil(p.length / spacing)) + 1)) for p in paths]
        assert bad == first_unreachable(paths, machine, ref_samples)
        if bad is not None:
            assert bad == 5 and len(samples) == len(travels)
            assert all(np.array_equal(a, b) for a, b in zip(samples, ref_samples, strict=True))


def test_line_states_are_states_from_tip(machine, lines):
    """LineTable.states (the pose terms once per line of constant A) gives states_from_tip's
    values bit for bit, on batches with tilts (samples through pose_from_tip) and without."""
    from speedopt.timing.trajectory import states_from_tip
    rng = np.random.default_rng(11)
    flat = [p for p in lines if p.evaluate(np.array([0.0]), 1)[0, 3] == 0.0]
    assert 0 < len(flat) < len(lines)
    for paths in (lines, flat):
        table = LineTable.of(paths)
        g = np.repeat(np.arange(len(paths)), 30)
        s = rng.uniform(-0.01, 1.01, len(g)) * np.take(table.length, g)
        sd, sdd = rng.uniform(0.0, 0.5, len(g)), rng.uniform(-20.0, 20.0, len(g))
        mine = table.states(machine, g, s, sd, sdd)
        theirs = states_from_tip(machine, [table.evaluate(g, s, k) for k in range(3)], sd, sdd)
        for a, b in zip(mine, theirs, strict=True):
            assert np.array_equal(a, b) and np.array_equal(np.signbit(a), np.signbit(b))


@pytest.mark.parametrize("force,power", [(0.7, None), (0.25, None), (0.08, None), (None, 0.05), (0.5, 0.02),
                                         (None, 0.002)])
def test_bisection_with_narrowed_samples_is_the_one_travel_bisection(machine, lines, force, power):
    """The batched bisection, which drops the samples that cannot bind under each travel's bracket
    as it narrows (also while a travel is still halving toward small scales), finds every
    travel's lam of the one-travel bisection over all its samples."""
    limits = travel_limits(machine, default_limits(machine, force=force and force * machine.limits.force,
                                                   power=power and power * machine.limits.power))
    laws = [ruckig_law(p.length, *_triple(p, machine, limits, None)) for p in lines]
    t, edges, (*_, p, pd, pdd) = _law_states(machine, lines, laws, N_SAMPLES)
    zero = np.zeros_like(pd)
    outs = dynamics_for(machine).at_three_rates(p, [(pd, pdd), (zero, zero), (pd * math.sqrt(0.5), pdd * 0.5)])
    many = _ScaledProfiles(machine, t, edges, *outs)
    try:
        lams = many.largest_scales(limits, [str(p.source(0.0)) for p in lines])
    except InfeasibleError:
        lams = None
    ref = []
    for i in range(len(lines)):
        try:
            ref.append(many.one(i).largest_scale(limits, "here"))
        except InfeasibleError:
            ref.append(None)
    if lams is None:
        assert None in ref
    else:
        assert lams.tolist() == ref


def test_stacked_laws_are_reused_only_for_the_same_laws(machine, lines):
    laws = [ruckig_law(p.length, *_triple(p, machine, default_limits(machine), None)) for p in lines[:6]]
    table = StackedLaws.of(laws)
    assert StackedLaws.of(list(laws)) is table
    for other in (laws[1:], laws[::-1], [*laws[:5], ruckig_law(0.01, 0.1, 1.0, 100.0)]):
        fresh = StackedLaws.of(other)
        assert fresh is not table and np.array_equal(fresh.duration, [law.duration for law in other])
    assert StackedLaws.of(laws) is not table  # its laws are rows of newer tables now


@pytest.mark.parametrize("force,power,velocity,jerk", [
    (0.7, None, 1.0, 1.0), (0.25, None, 1.0, None), (0.5, 0.02, 0.5, 1.0), (None, 0.05, 1.0, 1.0),
    (None, None, 0.3, 0.2), (1e-6, None, 1.0, 1.0)])
def test_compiled_bisection_is_the_numpy_bisection(machine, lines, force, power, velocity, jerk):
    """travel_kernel.c's bisections (their own narrowing, early verdicts, numpy's tanh of the
    unsaturated arguments) find every travel's lam bit for bit and give up on the same travels at
    the same scale as the numpy bisection, also where some samples' forces are NaN or inf."""
    from speedopt.timing.travel import travel_kernel

    lib = travel_kernel()
    if lib is None:
        pytest.skip("no C compiler (or numpy's tanh does not saturate)")
    ml = machine.limits
    limits = travel_limits(machine, replace(default_limits(machine, force=force and force * ml.force,
                                                           power=power and power * ml.power),
                                            velocity=velocity * ml.velocity, jerk=jerk and jerk * ml.jerk))
    laws = [ruckig_law(p.length, *_triple(p, machine, limits, None)) for p in lines]
    t, edges, (*_, p, pd, pdd) = _law_states(machine, lines, laws, N_SAMPLES)
    zero = np.zeros_like(pd)
    outs = dynamics_for(machine).at_three_rates(p, [(pd, pdd), (zero, zero), (pd * math.sqrt(0.5), pdd * 0.5)])
    for broken in (False, True):
        if broken:  # a NaN force on one travel, an infinite one on another
            for out, row, value in ((outs[0], edges[2] + 5, np.nan), (outs[1], edges[4] + 3, np.inf)):
                out["f_rigid"] = out["f_rigid"].copy()
                out["f_rigid"][row, 1] = value
        many = _ScaledProfiles(machine, t, edges, *outs)
        compiled, gave_up = many._compiled_scales(lib, limits)
        with np.errstate(invalid="ignore"):
            ref, ref_gave_up = _ScaledProfiles(machine, t, edges, *outs)._numpy_scales(limits)
        assert compiled.tobytes() == ref.tobytes() and gave_up == ref_gave_up
        if force == 1e-6:
            assert gave_up  # nothing holds the platform up with that force: every travel gives up
        elif not broken:  # some travels bisected to a scale below 1
            assert ((compiled > 0) & (compiled < 1)).any()


@pytest.mark.parametrize("n", [2, 3, N_SAMPLES])
def test_compiled_law_states_are_the_numpy_law_states(machine, lines, n):
    """travel_kernel.c's check times, law states, tips and poses of lines of constant A (also a
    tilted constant A, a line of length 0 and a very short one) are numpy's bit for bit, signs
    of zeros included; lines that turn A go to numpy's code."""
    import speedopt.timing.travel as travel

    lib = travel.travel_kernel()
    if lib is None:
        pytest.skip("no C compiler")
    ws = machine.workspace
    zm = 0.5 * (ws.z_min + ws.z_max)
    ends = [(p.evaluate(np.zeros(1))[0], p.evaluate(np.array([p.length]))[0]) for p in lines]
    flat = [line_path(a[:3], b[:3], a[3], a[3]) for a, b in ends]  # the random lines at their first A
    flat += [line_path((0.01, -0.02, zm), (-0.03, 0.02, zm + 1e-3), 0.1, 0.1),
             line_path((0.0, 0.0, zm), (0.0, 0.0, zm))]
    assert len(flat) > 20
    laws = [ruckig_law(p.length, *_triple(p, machine, default_limits(machine), None)) for p in flat]
    table, stacked = LineTable.of(flat), StackedLaws.of(laws)
    got = travel._compiled_states(lib, machine, table, stacked, n)
    t, edges = stacked.check_times(n)
    g = travel._groups(edges)
    s, sd, sdd = stacked.state(g, t)
    ref = (t, edges, (s, sd, sdd, *table.states(machine, g, s, sd, sdd)))
    assert got is not None and got[1].tolist() == ref[1].tolist()
    for mine, theirs in zip((got[0], *got[2]), (ref[0], *ref[2]), strict=True):
        assert mine.shape == theirs.shape
        assert np.array_equal(mine, theirs) and np.array_equal(np.signbit(mine), np.signbit(theirs))
    # _law_states uses it exactly where the lines keep A
    tilted = [*flat[:3], lines[-2]]
    assert lines[-2].evaluate(np.zeros(1), 1)[0, 3] != 0.0
    for paths in (flat, tilted):
        laws = [ruckig_law(p.length, *_triple(p, machine, default_limits(machine), None)) for p in paths]
        mine = _law_states(machine, paths, laws, n)
        kernel = travel.travel_kernel
        try:
            travel.travel_kernel = lambda: None
            theirs = _law_states(machine, paths, laws, n)
        finally:
            travel.travel_kernel = kernel
        for a, b in zip((mine[0], mine[1], *mine[2]), (theirs[0], theirs[1], *theirs[2]), strict=True):
            assert np.array_equal(a, b) and np.array_equal(np.signbit(a), np.signbit(b))


def test_compiled_group_checks_are_numpys(machine, lines):
    """travel_kernel.c's per-travel peaks, jerks, energies and works (_checks, _ScaledProfiles)
    are numpy's bit for bit: groups of one sample, repeated times (no jerk there), NaN and inf
    states, and numpy's pairwise sums of every length."""
    import speedopt.timing.travel as travel

    lib = travel.travel_kernel()
    if lib is None:
        pytest.skip("no C compiler")
    rng = np.random.default_rng(5)
    for n in [*range(0, 300), 1000, 4099]:
        x = rng.normal(size=n) * 10.0 ** rng.uniform(-6, 6, size=n)
        assert lib.travel_sum(np.ascontiguousarray(x), n) == np.add.reduce(x)
    limits = travel_limits(machine, default_limits(machine))
    laws = [ruckig_law(p.length, *_triple(p, machine, limits, None)) for p in lines]
    t, edges, states = _law_states(machine, lines, laws, 24)
    t = t.copy()
    t[edges[3] + 4] = t[edges[3] + 3]  # a repeated time
    out = dict(dynamics_for(machine).drives(*states[4:]))
    out["f"] = out["f"].copy()
    out["f"][edges[5] + 2, 1], out["qdd"][edges[6] + 1, 2], out["f"][edges[7] + 2, 3] = np.nan, np.inf, -np.inf
    assert (np.diff(edges) == 1).any()  # the line of no motion: one sample
    trajs = [Trajectory(p, machine, law, method="travel") for p, law in zip(lines, laws, strict=True)]
    mine = _checks(trajs, t, edges, states, out, limits)
    kernel = travel.travel_kernel
    try:
        travel.travel_kernel = lambda: None
        with np.errstate(invalid="ignore"):
            theirs = _checks(trajs, t, edges, states, out, limits)
            moving = {"qd": out["qd"], "qdd": out["qdd"], "f_rigid": out["f"], "normal": out["f"]}
            ref = _ScaledProfiles(machine, t, edges, moving, moving, moving)
    finally:
        travel.travel_kernel = kernel
    for a, b in zip(mine, theirs, strict=True):
        assert list(a.peaks) == list(b.peaks) and repr(a.utilisation) == repr(b.utilisation)
        for name in a.peaks:
            assert np.array_equal(a.peaks[name], b.peaks[name], equal_nan=True)
        assert repr((a.energy_j, a.net_work_j)) == repr((b.energy_j, b.net_work_j))
        assert len(a.violations) == len(b.violations)
    with np.errstate(invalid="ignore"):
        got = _ScaledProfiles(machine, t, edges, moving, moving, moving)
    for name in ("jerk1", "qd_peak", "qdd_peak"):
        assert np.array_equal(getattr(got, name), getattr(ref, name), equal_nan=True)


def test_compiled_law_state_is_numpys(machine, lines):
    """travel_kernel.c's StackedLaws.state (what the Klipper encoder samples every travel's law
    with) is numpy's bit for bit: times before, at and after every phase start and the ends, NaN
    and -0.0; an index out of range goes to numpy (which raises)."""
    import speedopt.timing.travel as travel

    lib = travel.travel_kernel()
    if lib is None:
        pytest.skip("no C compiler")
    laws = [ruckig_law(p.length, *_triple(p, machine, default_limits(machine), None)) for p in lines]
    stacked = StackedLaws.of(laws)
    rng = np.random.default_rng(3)
    g = rng.integers(0, len(laws), 6000)
    t = rng.uniform(-0.1, 1.2, len(g)) * stacked.duration[g]
    starts = stacked.t0[g, rng.integers(0, 8, len(g))]
    t[::3] = starts[::3]
    t[1::7] = np.nextafter(starts[1::7], np.inf)
    t[2::11] = stacked.duration[g[2::11]]
    t[::101], t[5::103] = np.nan, -0.0
    mine = stacked.state(g, t)
    kernel = travel.travel_kernel
    try:
        travel.travel_kernel = lambda: None
        theirs = stacked.state(g, t)
        assert stacked._compiled_state(lib, np.array([0, len(laws)]), np.zeros(2)) is None
        with pytest.raises(IndexError):
            stacked.state(np.array([len(laws)]), np.zeros(1))
    finally:
        travel.travel_kernel = kernel
    for a, b in zip(mine, theirs, strict=True):
        assert a.tobytes() == b.tobytes()


def test_batched_ruckig_laws_are_ruckig_law(machine, lines):
    """_ruckig_laws (one loop for a batch) makes the laws ruckig_law makes, and a plan ruckig
    fails at first goes through ruckig_law's nudges (the rest-to-rest length 2 a^3 / j^2)."""
    from speedopt.timing.travel import _Places, _ruckig_laws

    plans = [(i, p.length, *_triple(p, machine, default_limits(machine), None)) for i, p in enumerate(lines)]
    plans.append((len(plans), 0.010, 1.0, 50.0, 5000.0))
    for law, (_, length, v, a, j) in zip(_ruckig_laws(plans, _Places(lines)), plans, strict=True):
        ref = ruckig_law(length, v, a, j)
        assert repr((law.phases, law.duration, law.length, law._vectorised)) == repr(
            (ref.phases, ref.duration, ref.length, ref._vectorised))


def test_line_table_terms_are_kept_per_machine(machine, lines):
    """A table's per-line pose terms are computed once and serve every order (the same poses as
    a fresh table's); take of all its rows in order is the table itself."""
    table = LineTable.of(lines[:-2])
    n = len(table.length)
    g, s = np.arange(n).repeat(3), np.tile([0.0, 1e-3, 2e-3], n)
    first = table.poses(machine, g, s, orders=1)
    assert table.take(range(n)) is table and table.take([0, 1]) is not table
    fresh = LineTable.of(lines[:-2])
    for mine, theirs in zip((*first, *table.poses(machine, g, s)), (*fresh.poses(machine, g, s, orders=1),
                                                                   *fresh.poses(machine, g, s)), strict=True):
        assert mine.tobytes() == theirs.tobytes()


def test_compiled_profile_terms_are_numpys(machine, lines):
    """travel_kernel.c's rigid-force steps and |N|^2 coefficients of a batch's profiles
    (_ScaledProfiles) are numpy's bit for bit, also with NaN, inf and signed zeros among them."""
    import speedopt.timing.travel as travel

    if travel.travel_kernel() is None:
        pytest.skip("no C compiler")
    limits = travel_limits(machine, default_limits(machine))
    laws = [ruckig_law(p.length, *_triple(p, machine, limits, None)) for p in lines]
    t, edges, (*_, p, pd, pdd) = _law_states(machine, lines, laws, N_SAMPLES)
    zero = np.zeros_like(pd)
    outs = dynamics_for(machine).at_three_rates(p, [(pd, pdd), (zero, zero), (pd * math.sqrt(0.5), pdd * 0.5)])
    for out, name, value in ((outs[0], "f_rigid", np.nan), (outs[1], "normal", np.inf), (outs[2], "normal", -0.0),
                             (outs[1], "f_rigid", -0.0), (outs[0], "normal", -np.inf)):
        out[name] = out[name].copy()
        out[name][7, 2] = value
    mine = _ScaledProfiles(machine, t, edges, *outs)
    kernel = travel.travel_kernel
    try:
        travel.travel_kernel = lambda: None
        with np.errstate(invalid="ignore"):
            theirs = _ScaledProfiles(machine, t, edges, *outs)
    finally:
        travel.travel_kernel = kernel
    for a, b in zip((mine.rigid_step, *mine.n2), (theirs.rigid_step, *theirs.n2), strict=True):
        assert a.tobytes() == b.tobytes()


@pytest.mark.parametrize("force,power", [(0.7, None), (None, 0.05), (0.5, 0.02), (1e-6, None)])
def test_vector_prunes_are_the_scalar_prunes(machine, lines, force, power):
    """travel_kernel.c's prune with the four drives in AVX2 lanes keeps the rows the scalar code
    keeps, with the same finite flags, at scales 1 and below, also with NaN, inf and signed zeros
    among the terms (and the bisections give the same scales either way)."""
    import speedopt.timing.travel as travel

    lib = travel.travel_kernel()
    if lib is None:
        pytest.skip("no C compiler")
    if lib.travel_vectors(1) == 0:
        lib.travel_vectors(-1)
        pytest.skip("no AVX2 on this processor")
    ml = machine.limits
    limits = travel_limits(machine, default_limits(machine, force=force and force * ml.force,
                                                   power=power and power * ml.power))
    laws = [ruckig_law(p.length, *_triple(p, machine, limits, None)) for p in lines]
    t, edges, (*_, p, pd, pdd) = _law_states(machine, lines, laws, N_SAMPLES)
    zero = np.zeros_like(pd)
    outs = dynamics_for(machine).at_three_rates(p, [(pd, pdd), (zero, zero), (pd * math.sqrt(0.5), pdd * 0.5)])
    rng = np.random.default_rng(11)
    for out, name in ((outs[0], "f_rigid"), (outs[1], "normal"), (outs[2], "normal"), (outs[1], "f_rigid")):
        out[name] = out[name].copy()
        picks = rng.integers(0, out[name].size, 12)
        out[name].flat[picks] = rng.choice([np.nan, np.inf, -np.inf, -0.0, 1e300], 12)
    prof = _ScaledProfiles(machine, t, edges, *outs)
    a, b, c = prof.n2
    samples = [np.ascontiguousarray(x, dtype=float) for x in (prof.rigid0, prof.rigid_step, a, b, c, prof.qd1)]
    e = np.ascontiguousarray(edges, dtype=np.int64)
    fr = machine.friction
    got = []
    try:
        for want in (0, 1):
            assert lib.travel_vectors(want) == want
            rows, kept, finite = np.empty(int(e[-1]), dtype=np.int64), np.empty(len(e) - 1, dtype=np.int64), \
                np.empty(len(e) - 1, dtype=np.uint8)
            which = (1 if limits.force is not None else 0) | (2 if limits.power is not None else 0)
            lib.travel_prune(len(e) - 1, *samples, e, float(fr.coulomb), float(fr.normal_coefficient),
                             float(fr.viscous), travel.NORMAL_EPS**2, limits.force or 0.0, limits.power or 0.0, which,
                             rows, kept, finite)
            kept_rows = [rows[e[i]:e[i] + kept[i]].tolist() for i in range(len(kept))]
            with np.errstate(invalid="ignore"):
                got.append((kept_rows, finite.tolist(), prof._compiled_scales(lib, limits)))
    finally:
        lib.travel_vectors(-1)
    assert got[0][:2] == got[1][:2] and sum(len(r) for r in got[0][0]) > 0
    assert got[0][2][0].tobytes() == got[1][2][0].tobytes() and got[0][2][1] == got[1][2][1]
