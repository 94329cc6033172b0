import numpy as np
import pytest

from speedopt import dynamics_for, kinematics_for
from speedopt.dynamics import build_virtual_work
from speedopt.paths import HelixPath
from speedopt.timing.laws import QuinticLaw
from speedopt.timing.trajectory import Trajectory


def random_states(poses, rng, speed=0.5, accel=20.0):
    n = len(poses)
    pd = rng.normal(size=(n, 4)) * [speed, speed, speed, speed * 10]
    pdd = rng.normal(size=(n, 4)) * [accel, accel, accel, accel * 10]
    return poses, pd, pdd


def test_static_equilibrium(machine, random_poses):
    """At rest without friction the drive forces carry the whole moving weight."""
    dyn = dynamics_for(machine.without_friction())
    z = np.zeros_like(random_poses)
    f = dyn.forces(random_poses, z, z)
    assert np.allclose(f.sum(axis=1), machine.moving_mass * 9.81, rtol=1e-12)


def test_static_forces_are_a_few_newtons(machine):
    kin, dyn = kinematics_for(machine), dynamics_for(machine)
    home = kin.home_pose()[None]
    f = dyn.forces(home, 0 * home, 0 * home)
    assert np.all((f > 3) & (f < 5))  # docs/reference-machine.md: about 4 N each


def test_newton_euler_matches_virtual_work(machine, random_poses):
    """Two independent derivations agree to 1e-8 (relative) without friction."""
    frictionless = machine.without_friction()
    dyn = dynamics_for(frictionless)
    vw = build_virtual_work(frictionless)
    p, pd, pdd = random_states(random_poses, np.random.default_rng(7))
    f_ne = dyn.forces(p, pd, pdd)
    f_vw = dyn.evaluate(vw, p, pd, pdd)[0]
    scale = np.abs(f_ne).max(axis=1, keepdims=True)
    assert np.abs(f_ne - f_vw).max() / 1 < 1e-6
    assert (np.abs(f_ne - f_vw) / scale).max() < 1e-8


def test_newton_euler_matches_virtual_work_other_geometry(machine, random_poses):
    """The same on a machine with heavier links and a shifted platform centre of mass."""
    other = machine.without_friction().with_values(link_mass=0.1, platform_com=(0.01, -0.005, -0.03),
                                                   platform_inertia=(5e-4, 4e-4, 3e-4))
    p, pd, pdd = random_states(random_poses[:200], np.random.default_rng(8))
    dyn = dynamics_for(other)
    f_ne = dyn.forces(p, pd, pdd)
    f_vw = dyn.evaluate(build_virtual_work(other), p, pd, pdd)[0]
    assert (np.abs(f_ne - f_vw) / np.abs(f_ne).max(axis=1, keepdims=True)).max() < 1e-8


def test_energy_balance_rest_to_rest(machine):
    """Without friction, the drives' work over a rest-to-rest motion equals the potential energy gained."""
    frictionless = machine.without_friction()
    path = HelixPath(radius=0.05, turns=2, height=0.04)
    traj = Trajectory(path, frictionless, QuinticLaw(path.length, 1.5))
    t = np.linspace(0, traj.duration, 20001)
    smp = traj.sample(t)
    work = np.trapezoid((smp.f * smp.qd).sum(axis=1), t)
    # Potential energy change: every body rises by the same height here (theta = 0 throughout).
    dz = path.evaluate(np.array([path.length]))[0, 2] - path.evaluate(np.array([0.0]))[0, 2]
    q0, q1 = smp.q[0], smp.q[-1]
    m = frictionless
    platform_side = (m.platform_mass + 2 * m.connector_mass) * dz
    slider_and_links = m.slider_mass * (q1 - q0).sum() + 2 * m.link_mass * (0.5 * (q1 - q0).sum() + 4 * 0.5 * dz)
    delta_pe = 9.81 * (platform_side + slider_and_links)
    assert work == pytest.approx(delta_pe, rel=1e-3)
    assert abs(work) > 0.1  # the test is not trivially 0 = 0


def test_friction_only_dissipates(machine, random_poses):
    dyn = dynamics_for(machine)
    p, pd, pdd = random_states(random_poses, np.random.default_rng(9))
    out = dyn.full(p, pd, pdd)
    friction_power = (out["f"] - out["f_rigid"]) * out["qd"]
    assert np.all(friction_power >= -1e-12)
    moving = np.abs(out["qd"]) > 0.01
    assert np.all(friction_power[moving] > 0)


def test_path_coefficients_reproduce_forces(machine):
    """f_rigid = a sdd + b sd^2 + c along a path, and qd = k sd, qdd = k sdd + k2 sd^2."""
    from speedopt.kinematics import pose_from_tip

    dyn = dynamics_for(machine)
    path = HelixPath(radius=0.04, turns=1, height=0.01)
    s = np.linspace(0, path.length, 50)
    p, dp, ddp = pose_from_tip(machine, [path.evaluate(s, k) for k in range(3)])
    a, b, c, na, nb, nc, k, k2 = dyn.evaluate(dyn.path_coefficients, p, dp, ddp)
    rng = np.random.default_rng(2)
    sd, sdd = rng.uniform(0, 1, (50, 1)), rng.normal(0, 10, (50, 1))
    out = dyn.full(p, dp * sd, dp * sdd + ddp * sd**2)
    assert np.allclose(a * sdd + b * sd**2 + c, out["f_rigid"], atol=1e-10)
    assert np.allclose(k * sd, out["qd"], atol=1e-12)
    assert np.allclose(k * sdd + k2 * sd**2, out["qdd"], atol=1e-10)
    normal = (na * sdd + nb * sd**2 + nc).reshape(50, 4, 3)
    assert np.allclose(np.linalg.norm(normal, axis=2), out["normal"], atol=1e-10)


def test_mapped_evaluation_matches_single_calls(machine, random_poses):
    dyn = dynamics_for(machine)
    p, pd, pdd = random_states(random_poses[:5000 % 997], np.random.default_rng(4))
    mapped = dyn.forces(p, pd, pdd)
    single = np.array([np.asarray(dyn.inverse_dynamics(*x)).ravel() for x in zip(p, pd, pdd)])
    assert np.allclose(mapped, single, rtol=1e-14, atol=1e-13)


def test_mapped_matrix_outputs_keep_states_apart(machine, random_poses):
    """normal_vec (3 x 4 per state) through the mapped evaluation matches single calls."""
    dyn = dynamics_for(machine)
    p, pd, pdd = random_states(random_poses[:37], np.random.default_rng(11))
    out = dyn.full(p, pd, pdd)
    single = np.array([np.asarray(dyn.newton_euler(*x)[2]) for x in zip(p, pd, pdd)])
    assert out["normal_vec"].shape == (37, 3, 4)
    assert np.allclose(out["normal_vec"], single, atol=1e-12)
    assert np.allclose(np.linalg.norm(out["normal_vec"], axis=1), out["normal"], atol=1e-12)
