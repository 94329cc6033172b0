"""The re-check's peaks between samples (speedopt.timing.check.interval_peaks) against dense sampling."""

from __future__ import annotations

import numpy as np
import pytest

from speedopt import Limits
from speedopt.paths import HelixPath
from speedopt.timing.check import check_samples, check_trajectory, interval_peaks
from speedopt.timing.laws import GridLaw
from speedopt.timing.trajectory import Trajectory


@pytest.fixture(scope="module")
def coarse(machine):
    """A grid law on one helix turn with 100 intervals (3.6 degrees each) whose speed rises and
    falls, so forces change along every interval and between one interval's sdd and the next's."""
    path = HelixPath(radius=0.05, turns=1, height=0.001, name="test-helix")
    n = 100
    sd = 0.15 + 0.1 * np.sin(np.linspace(0.0, 3 * np.pi, n + 1))
    sd[0] = sd[-1] = 0.02
    law = GridLaw(np.linspace(0.0, path.length, n + 1), sd, "test")
    return Trajectory(path, machine, law), n


def _per_interval_max(values: np.ndarray, n: int, per: int) -> np.ndarray:
    return np.abs(values[:-1]).reshape(n, per, 4).max(axis=1)


def test_interval_peaks_find_what_the_samples_miss(coarse):
    traj, n = coarse
    law = traj.law
    times = law.check_times(3 * n)
    samples = traj.sample_drives(times)
    between = interval_peaks(traj, samples, np.arange(len(times)), law.check_fractions(3 * n))
    dense = traj.sample_drives(law.check_times(400 * n))  # 400 per interval, each at its own sdd
    for name, values, dense_values in (("force", samples.f, dense.f), ("power", samples.power, dense.power),
                                       ("velocity", samples.qd, dense.qd), ("acceleration", samples.qdd, dense.qdd)):
        truth = _per_interval_max(dense_values, n, 400)
        sampled = _per_interval_max(values, n, 3)
        model = between.values[name]
        smooth = model > 0
        assert smooth.mean() > 0.9  # only intervals where a drive is near rest are left to the samples
        scale = np.abs(dense_values).max()
        miss_samples = (truth - sampled)[smooth].max() / scale
        miss_model = np.abs(truth - np.maximum(sampled, model))[smooth].max() / scale
        assert miss_samples > 3e-3, name  # the samples alone miss a visible share here
        assert miss_model < 0.1 * miss_samples, name
        assert miss_model < 1e-3, name


def test_a_peak_between_samples_is_a_violation(coarse):
    """A force limit between the sampled peak and the true one: the samples alone pass, the
    re-check names the limit and the drive."""
    traj, n = coarse
    law = traj.law
    dense = traj.sample_drives(law.check_times(400 * n))
    times = law.check_times(3 * n)
    sampled = np.abs(traj.sample_drives(times).f).max(axis=0)
    true = np.abs(dense.f).max(axis=0)
    drive = int(np.argmax(true / sampled))
    assert true[drive] > 1.01 * sampled[drive]  # the case is what it claims to be
    force = float(0.5 * (true[drive] + sampled[drive]))
    limits = Limits(force=force, power=None, velocity=None, acceleration=None, jerk=None)
    alone = check_samples(traj, traj.sample_drives(times), limits, tolerance=0.0)
    assert all(v.drive != drive + 1 for v in alone.violations)
    check = check_trajectory(traj, limits, n_samples=3 * n, tolerance=0.0)
    hit = [v for v in check.violations if v.drive == drive + 1]
    assert hit and hit[0].limit == "force" and hit[0].value > force
    assert check.between["force"] > 0
    assert check.peaks["force"][drive] == pytest.approx(true[drive], rel=1e-3)


def test_the_solve_grid_serves_the_recheck_bit_for_bit(machine):
    """A re-check given the solve's own evaluation of the grid (the windows do) takes its poses
    at the grid points and evaluates the path only between them: the same check to the last bit;
    a grid of other points is not used."""
    from speedopt.paths import paper_helix
    from speedopt.timing.check import _grid_states
    from speedopt.timing.topp import topp_profile

    path = paper_helix()
    limits = Limits(force=20.0, power=10.0, velocity=1.5, acceleration=50.0, jerk=None)
    grid, x, _ = topp_profile(path, machine, limits, 400, max_rounds=1)
    law = GridLaw(grid.s, np.sqrt(np.maximum(x, 0.0)), "topp")
    traj = Trajectory(path, machine, law)
    n = 3 * (grid.n - 1)
    plain, reused = check_trajectory(traj, limits, n), check_trajectory(traj, limits, n, grid=grid)
    for name in plain.peaks:
        assert np.array_equal(plain.peaks[name], reused.peaks[name]), name
    assert plain.between == reused.between and plain.energy_j == reused.energy_j
    regular = law.check_times(n)
    assert _grid_states(grid, law, regular, regular, law.check_fractions(n)) is not None
    other = GridLaw(grid.s * 0.999, law.sd, "other")
    assert _grid_states(grid, other, regular, regular, other.check_fractions(n)) is None
