"""Shortest traversal time: uniform (the paper's method), topp (toppra) and nlp (IPOPT)."""

from dataclasses import replace

import numpy as np
import pytest

from speedopt import Limits
from speedopt.errors import InfeasibleError
from speedopt.kinematics import pose_from_tip
from speedopt.paths import HelixPath, paper_helix
from speedopt.timing import optimise_duration, optimise_methods
from speedopt.timing.check import check_trajectory, jerk_of
from speedopt.timing.laws import ConstantSpeedLaw, GridLaw, QuinticLaw

GRID = 600


@pytest.fixture(scope="module")
def limits(machine):
    return replace(machine.limits, jerk=None)


@pytest.fixture(scope="module")
def all_three(machine, limits):
    return {r.method: r for r in optimise_methods(paper_helix(), machine, limits, ["uniform", "topp", "nlp"], GRID)}


@pytest.mark.parametrize("law", [ConstantSpeedLaw(2.0, 3.0), QuinticLaw(2.0, 3.0)])
def test_time_laws_are_consistent(law):
    t = np.linspace(0, law.duration, 20001)
    s, sd, sdd = law.state(t)
    assert s[0] == pytest.approx(0) and s[-1] == pytest.approx(law.length)
    assert sd[0] == pytest.approx(0, abs=1e-12) and sd[-1] == pytest.approx(0, abs=1e-12)
    assert np.allclose(np.gradient(s, t), sd, atol=2e-3 * sd.max())
    assert np.allclose(np.gradient(sd, t), sdd, atol=2e-3 * np.abs(sdd).max())


def test_grid_law_is_consistent():
    s = np.linspace(0, 1, 51)
    sd = np.sin(np.pi * s) + 0.1
    law = GridLaw(s, sd, "test")
    t = np.linspace(0, law.duration, 50001)
    pos, vel, _ = law.state(t)
    assert np.allclose(np.gradient(pos, t), vel, atol=1e-3)
    assert np.allclose(law.state(law.t)[1], sd)
    assert pos[-1] == pytest.approx(1.0)


@pytest.mark.slow
def test_every_method_respects_every_limit(all_three, limits):
    for res in all_three.values():
        # An independent, denser re-check than the one each method ran.
        check = check_trajectory(res.trajectory, limits, n_samples=12000, tolerance=0.005)
        assert check.ok, (res.method, [str(v) for v in check.violations])
        assert check.binding in ("force", "power")
        assert max(check.utilisation.values()) > 0.99  # and the fastest timing uses the drives fully


@pytest.mark.slow
def test_topp_beats_the_paper_method(all_three):
    assert all_three["topp"].duration < all_three["uniform"].duration
    assert all_three["nlp"].duration < all_three["uniform"].duration


@pytest.mark.slow
def test_topp_and_nlp_agree_on_force_only_problem(machine):
    force_only = Limits(force=20.0, power=None, velocity=None, acceleration=None, jerk=None)
    topp = optimise_duration(paper_helix(), machine, force_only, "topp", grid=1000)
    nlp = optimise_duration(paper_helix(), machine, force_only, "nlp", grid=1000)
    assert not nlp.info.get("fallback")
    assert nlp.duration == pytest.approx(topp.duration, rel=0.01)
    assert nlp.duration <= topp.duration * 1.001  # exact friction model: never worse than topp's bound


def test_power_limit_never_shortens(machine):
    path = HelixPath(radius=0.05, turns=3, height=0.005)
    base = Limits(force=20.0, power=None, velocity=1.5, acceleration=50.0, jerk=None)
    times = [optimise_duration(path, machine, base.replace(power=p) if p else base, "topp", grid=GRID).duration
             for p in (None, 20.0, 10.0, 5.0)]
    assert all(a <= b * (1 + 1e-9) for a, b in zip(times, times[1:])), times
    assert times[-1] > times[0] * 1.05  # the limit does bind


def test_tighter_force_limit_never_shortens(machine):
    path = HelixPath(radius=0.05, turns=3, height=0.005)
    times = [optimise_duration(path, machine, Limits(force=f, power=None, velocity=None, acceleration=None,
                                                     jerk=None), "topp", grid=GRID).duration
             for f in (30.0, 20.0, 12.0, 8.0)]
    assert all(a < b for a, b in zip(times, times[1:])), times


def test_impossible_force_limit_names_limit_drive_and_place(machine):
    with pytest.raises(InfeasibleError) as err:
        optimise_duration(paper_helix(), machine, Limits(force=3.0), "topp", grid=GRID)
    e = err.value
    assert e.limit == "force" and e.drive in (1, 2, 3, 4) and "paper-helix at s =" in e.place
    assert f"drive {e.drive}" in str(e) and "3 N" in str(e)


@pytest.mark.slow
def test_nlp_jerk_limit_holds(machine, limits):
    path = HelixPath(radius=0.05, turns=2, height=0.005)
    jl = replace(limits, jerk=2000.0)
    res = optimise_duration(path, machine, jl, "nlp", grid=400)
    free = optimise_duration(path, machine, limits, "nlp", grid=400)
    smp = res.trajectory.sample(res.trajectory.law.jerk_times(0))
    assert np.abs(jerk_of(smp)).max() <= 2000.0 * 1.005
    assert res.duration >= free.duration * (1 - 1e-6)


def test_start_and_end_speeds(machine, limits):
    """The realised tip really moves at the asked speeds at t = 0 and t = T (measured from the tip's
    positions, not the law's own numbers), and the timing is optimal with respect to them: flying in
    or out only saves time, and the drives are used to their limits."""
    path = HelixPath(radius=0.05, turns=1, height=0.0)

    def topp(sd_start, sd_end):
        return optimise_duration(path, machine, limits, "topp", grid=GRID, sd_start=sd_start, sd_end=sd_end)

    res = topp(0.3, 0.2)
    traj, dt = res.trajectory, 1e-6
    tip = traj.sample([0.0, dt, res.duration - dt, res.duration]).tip[:, :3]
    assert np.linalg.norm(tip[1] - tip[0]) / dt == pytest.approx(0.3, rel=1e-3)
    assert np.linalg.norm(tip[3] - tip[2]) / dt == pytest.approx(0.2, rel=1e-3)
    assert np.allclose(tip[0], path.evaluate(np.array([0.0]))[0, :3]) and \
        np.allclose(tip[3], path.evaluate(np.array([path.length]))[0, :3])
    rest, fly_in, fly_out = topp(0.0, 0.0), topp(0.3, 0.0), topp(0.0, 0.2)
    assert res.duration < fly_in.duration < rest.duration and res.duration < fly_out.duration < rest.duration
    # The optimal profile is the lowest of the limit curve and the fastest acceleration from the start and
    # deceleration to the end, so faster ends raise it near the ends and leave it unchanged elsewhere: the
    # speed at every s is at least the rest-to-rest speed, and equal to it in the middle of the path.
    s = np.linspace(0.0, path.length, 2001)
    sd_fly, sd_rest = (np.interp(s, r.trajectory.law.s, r.trajectory.law.sd) for r in (res, rest))
    assert np.all(sd_fly >= sd_rest - 1e-3 * sd_rest.max())
    middle = (s > 0.4 * path.length) & (s < 0.6 * path.length)
    assert np.allclose(sd_fly[middle], sd_rest[middle], rtol=1e-3)
    check = check_trajectory(traj, limits, n_samples=6000)
    assert check.ok and max(check.utilisation.values()) > 0.99


VERTICAL_LINE = ((0.0, 0.0, 0.02), (0.0, 0.0, 0.12))  # tip path, m: 0.1 m straight up through the centre


def test_topp_matches_the_closed_form_under_an_acceleration_limit(machine):
    """Oracle: along a vertical line (theta = 0) every attachment point rises with the tip and the links
    keep their angles, so each drive's dq/dz = 1 and qdd = z'' exactly (k = 1, checked on the Jacobian).
    Under an acceleration limit alone the optimum is bang-bang: T = 2 sqrt(L k / a)."""
    from speedopt import kinematics_for
    from speedopt.paths.blend import line_path

    path = line_path(*VERTICAL_LINE)
    L, a = path.length, 50.0
    tips = path.evaluate(np.linspace(0.0, L, 5))
    poses = pose_from_tip(machine, [tips])[0]
    qd, qdd = kinematics_for(machine).drive_rates(poses, np.tile([0, 0, 1.0, 0], (5, 1)), np.zeros((5, 4)))[1:]
    assert np.allclose(qd, 1.0) and np.allclose(qdd, 0.0, atol=1e-12)  # k = 1 along the whole line
    only_acceleration = Limits(force=None, power=None, velocity=None, acceleration=a, jerk=None)
    res = optimise_duration(path, machine, only_acceleration, "topp", grid=400)
    assert res.duration == pytest.approx(2 * np.sqrt(L * 1.0 / a), rel=1e-4)


@pytest.mark.parametrize("force_limit", [8.0, 20.0])
def test_topp_matches_the_closed_form_under_a_force_limit(machine, force_limit):
    """Oracle with a force limit: on the vertical line every body translates with the tip, so without
    friction each drive force is its static share scaled by the effective gravity, f_i = f0_i (1 + z''/g)
    (checked on the dynamics). |f_i| <= F then bounds the path acceleration by a constant while rising,
    a_up = g (F / f0 - 1), and while braking, a_down = g (F / f0 + 1), with f0 the largest static share;
    the bang-bang optimum over a length L is T = sqrt(2 L (a_up + a_down) / (a_up a_down))."""
    from speedopt import dynamics_for
    from speedopt.paths.blend import line_path

    frictionless = machine.without_friction()
    path = line_path(*VERTICAL_LINE)
    L, g = path.length, 9.81
    poses = pose_from_tip(frictionless, [path.evaluate(np.linspace(0.0, L, 5))])[0]
    rest = np.zeros_like(poses)
    dyn = dynamics_for(frictionless)
    f0 = dyn.forces(poses, rest, rest)
    assert np.allclose(f0, f0[0])  # the static shares do not change along the line
    for z_acc in (-15.0, 7.0):
        pdd = np.tile([0.0, 0.0, z_acc, 0.0], (5, 1))
        assert np.allclose(dyn.forces(poses, rest, pdd), f0 * (1 + z_acc / g), rtol=1e-12)
    f0_max = f0[0].max()
    a_up, a_down = g * (force_limit / f0_max - 1), g * (force_limit / f0_max + 1)
    expected = np.sqrt(2 * L * (a_up + a_down) / (a_up * a_down))
    only_force = Limits(force=force_limit, power=None, velocity=None, acceleration=None, jerk=None)
    res = optimise_duration(path, frictionless, only_force, "topp", grid=400)
    assert res.duration == pytest.approx(expected, rel=1e-4)


def test_path_leaving_the_region_is_named(machine, limits, tmp_path):
    from speedopt.kinematics import WorkspaceError
    from speedopt.paths import read_csv_path

    f = tmp_path / "far.csv"
    f.write_text("x,y,z\n0,0,0.01\n0.05,0.075,0.01\n")
    for method in ("uniform", "topp", "nlp"):
        with pytest.raises(WorkspaceError, match=r"far.csv:3: point .* is outside the printable region"):
            optimise_duration(read_csv_path(f), machine, limits, method, grid=100)


def test_gcode_chain_with_sharp_corners(machine, limits):
    """The box's perimeter chain (90-degree corners blended within 0.02 mm): every limit holds
    inside the micron-sized blends, and the time-optimal profile beats any constant speed, which
    must crawl through the tightest blend."""
    from pathlib import Path

    from speedopt.paths import load_path

    path = load_path(str(Path(__file__).parent / "data" / "box-20mm.gcode"))
    topp = optimise_duration(path, machine, limits, "topp", grid=1000)
    uniform = optimise_duration(path, machine, limits, "uniform")
    for res in (topp, uniform):
        check = check_trajectory(res.trajectory, limits, n_samples=20000)
        assert check.ok, (res.method, [str(v) for v in check.violations])
    assert topp.info["repairs"] == 0
    assert uniform.duration > 5 * topp.duration


def test_estimated_start_is_as_good_as_a_solved_start(machine, limits):
    """topp's closed-form starting profile saves the first toppra run: with the same number of
    runs it is at least as short as the start from a solve without power and viscous terms, with
    one run fewer within 1 %, and both converge to the same timing.  The estimate itself respects
    the speed cap and the rest end conditions."""
    from speedopt.timing.grid import make_grid, path_grid, velocity_bound_x
    from speedopt.timing.topp import SPEED_CAP, _estimate, constraint_rows, topp_profile

    path = paper_helix()

    def duration(rounds, estimate):
        grid, x, _ = topp_profile(path, machine, limits, 600, max_rounds=rounds, estimate_start=estimate)
        return GridLaw(grid.s, np.sqrt(np.maximum(x, 0.0)), "topp").duration

    solved_1 = duration(1, False)  # two toppra runs
    assert duration(2, True) <= solved_1  # two toppra runs
    assert duration(1, True) == pytest.approx(solved_1, rel=1e-2)  # one run
    assert duration(8, True) == pytest.approx(duration(8, False), rel=1e-4)
    s = make_grid(path, 600)
    grid = path_grid(path, machine, s)
    xb = velocity_bound_x(grid, limits.velocity, SPEED_CAP**2)
    est = _estimate(s, constraint_rows(grid, machine, limits, None, xb), xb, 0.0, 0.0)
    assert est[0] == 0.0 and est[-1] == 0.0
    assert np.all(est <= xb + 1e-12) and est.max() > 0
