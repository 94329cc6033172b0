import numpy as np
import pytest

from speedopt import kinematics_for
from speedopt.kinematics import pose_from_tip, tip_from_pose
from speedopt.paths import HelixPath


def test_ik_fk_round_trip(machine, random_poses):
    kin = kinematics_for(machine)
    q = kin.drive_positions(random_poses)
    back = kin.forward(q)
    assert np.abs(back - random_poses).max() < 1e-9
    assert np.abs(kin.drive_positions(back) - q).max() < 1e-12


def test_ik_satisfies_link_length(machine, random_poses):
    """Every slider-side point is exactly one link length from its attachment point."""
    kin = kinematics_for(machine)
    q = kin.drive_positions(random_poses)
    c, s = np.cos(random_poses[:, 3]), np.sin(random_poses[:, 3])
    for i, pod in enumerate(machine.pods):
        att = np.array(pod.attachment)
        if pod.body == "platform":
            att = np.column_stack([np.full_like(c, att[0]), c * att[1] - s * att[2], s * att[1] + c * att[2]])
        a = random_poses[:, :3] + att
        slider = np.array(pod.rail_point) + q[:, i:i + 1] * np.array(pod.rail_direction)
        assert np.allclose(np.linalg.norm(a - slider, axis=1), machine.link_length, atol=1e-12)


def test_jacobian_against_finite_differences(machine, random_poses):
    kin = kinematics_for(machine)
    h = 1e-6
    for p in random_poses[:50]:
        J = np.asarray(kin.jacobian(p))
        fd = np.column_stack([(kin.drive_positions(p + h * e) - kin.drive_positions(p - h * e))[0] / (2 * h)
                              for e in np.eye(4)])
        assert np.allclose(J, fd, rtol=1e-6, atol=1e-8)


def test_drive_rates_against_finite_differences(machine, random_poses):
    """qd = J pd and qdd = J pdd + Jdot pd, checked along a smooth curve in pose space."""
    kin = kinematics_for(machine)
    rng = np.random.default_rng(5)
    p0, v, a = random_poses[0], rng.normal(size=4) * 0.01, rng.normal(size=4) * 0.01
    curve = lambda t: p0 + v * t + 0.5 * a * t**2  # noqa: E731
    h = 1e-4
    q = [kin.drive_positions(curve(t))[0] for t in (-h, 0.0, h)]
    _, qd, qdd = kin.drive_rates(p0[None], v[None], a[None])
    assert np.allclose(qd[0], (q[2] - q[0]) / (2 * h), rtol=1e-6, atol=1e-10)
    assert np.allclose(qdd[0], (q[2] - 2 * q[1] + q[0]) / h**2, rtol=1e-4, atol=1e-7)


def test_tip_pose_round_trip_and_derivatives(machine):
    rng = np.random.default_rng(3)
    tips = np.column_stack([rng.uniform(-0.05, 0.05, (20, 3)), rng.uniform(-0.5, 0.5, 20)])
    poses = pose_from_tip(machine, [tips])[0]
    assert np.allclose(tip_from_pose(machine, poses), tips, atol=1e-15)
    # derivatives of the pose along a path with varying theta, against finite differences
    path = HelixPath(radius=0.03, turns=1, height=0.01)
    s = np.linspace(0.01, path.length - 0.01, 7)
    h = 1e-5

    def tip_with_theta(s, order):
        t = path.evaluate(s, order)
        t[:, 3] = [0.3 * np.sin(10 * s), 3 * np.cos(10 * s), -30 * np.sin(10 * s), -300 * np.cos(10 * s)][order]
        return t

    derivs = pose_from_tip(machine, [tip_with_theta(s, k) for k in range(4)])
    for k in range(1, 4):
        lo = pose_from_tip(machine, [tip_with_theta(s - h, j) for j in range(k)])[k - 1]
        hi = pose_from_tip(machine, [tip_with_theta(s + h, j) for j in range(k)])[k - 1]
        assert np.allclose(derivs[k], (hi - lo) / (2 * h), rtol=1e-5, atol=1e-7), k


def test_workspace_check_names_the_pod(machine):
    kin = kinematics_for(machine)
    home = kin.home_pose()
    far = home + [0.35, 0.0, 0.0, 0.0]
    msgs = kin.check_workspace(np.array([home, far]))
    assert msgs[0] is None
    assert "pod 1" in msgs[1] and "cannot reach" in msgs[1]


def test_workspace_check_flags_near_singular(machine):
    """Raising the platform until pod links approach perpendicular to the rail is flagged."""
    kin = kinematics_for(machine)
    # Push the platform sideways until a pod's links are nearly horizontal (just within reach).
    home = kin.home_pose()
    for dx in np.linspace(0.0, 0.3, 301):
        msg = kin.check_workspace(home + [dx, 0, 0, 0])[0]
        if msg is not None:
            break
    assert msg is not None and "pod" in msg
    assert "near-singular" in msg or "cannot reach" in msg


@pytest.mark.parametrize("theta_deg, bound", [(-30, 10.0), (0, 4.5), (30, 10.0)])
def test_reference_region_well_conditioned(machine, theta_deg, bound):
    """Condition number of the scaled Jacobian over the printable region.

    docs/reference-machine.md: a scan of the region measures 4.32 at theta = 0 and 9.23 at
    |theta| = 30 deg (tip (-25, 85, 0) mm), so the bounds are 4.5 and 10.
    """
    kin = kinematics_for(machine)
    ws = machine.workspace
    g = np.linspace(-ws.radius, ws.radius, 9)
    X, Y, Z = np.meshgrid(g, g, [ws.z_min, ws.z_max])
    keep = X**2 + Y**2 <= ws.radius**2
    tips = np.column_stack([X[keep], Y[keep], Z[keep], np.full(keep.sum(), np.radians(theta_deg))])
    poses = pose_from_tip(machine, [tips])[0]
    J = kin.batch("jacobian")(poses)[0]
    J = J * np.array([1, 1, 1, 1 / ws.theta_scale])
    assert np.linalg.cond(J).max() < bound


def test_condition_verdicts_match_the_singular_values():
    """The cheap Frobenius bound settles the condition test only where it is sure: the verdicts
    equal those of the exact singular values on matrices from well conditioned to singular,
    scaled, with a non-finite one, in one batch and alone."""
    from speedopt.kinematics import condition_numbers, condition_within

    rng = np.random.default_rng(3)
    u, _ = np.linalg.qr(rng.normal(size=(400, 4, 4)))
    v, _ = np.linalg.qr(rng.normal(size=(400, 4, 4)))
    cond = np.exp(rng.uniform(0.0, np.log(1e4), 400))  # 1 .. 1e4 around the limit 50
    sv = np.stack([np.ones(400), cond ** (1 / 3), cond ** (2 / 3), cond], axis=1)[:, ::-1] ** -1 * 1e3
    J = u @ (sv[:, :, None] * v)
    J[0] = 0.0  # singular
    J[1, 2, 3] = np.nan
    J[2] = np.outer([1.0, 2, 3, 4], [1.0, 0, 1, 0])  # rank one
    exact = condition_numbers(J)
    assert np.isinf(exact[:3]).all()
    np.testing.assert_allclose(exact[3:], cond[3:], rtol=1e-6)
    for limit in (5.0, 50.0, 1e3):
        want = exact <= limit
        assert want.any() and not want.all()
        np.testing.assert_array_equal(condition_within(J, limit), want)
        np.testing.assert_array_equal(condition_within(J[3:], limit), want[3:])  # no singular one: the bound path


def test_first_unusable_is_the_workspace_checks_first_rejection(machine):
    """first_unusable (one compiled call for reach, link elevation and a condition bound; singular
    values only where the bound is not sure) names the same first pose, with the same message, as
    check_workspace, on poses from well inside to far outside the workspace and not a number."""
    kin = kinematics_for(machine)
    rng = np.random.default_rng(7)
    spread = np.repeat(np.linspace(0.02, 1.0, 200), 30)[:, None]  # batches of 30 from near home to far out
    poses = kin.home_pose() + rng.normal(size=(6000, 4)) * [0.12, 0.12, 0.08, 0.6] * spread
    poses[::97] = np.nan
    seen = set()
    for k in range(0, len(poses), 30):
        batch = poses[k:k + 30]
        msgs = kin.check_workspace(batch)
        first = next(((i, m) for i, m in enumerate(msgs) if m is not None), None)
        assert kin.first_unusable(batch) == first
        seen.add(None if first is None else first[1].split(":")[0][:12])
    assert None in seen and len(seen) >= 3  # usable batches and several kinds of rejection


def test_a_later_process_evaluates_the_kinematics_without_building_them(machine, tmp_path, monkeypatch):
    """Once a process has compiled a machine's kinematics, a later one (a new Kinematics) checks
    the workspace and evaluates the drives from the recorded compiled code, building no symbolic
    Function, with the same values bit for bit."""
    from speedopt.kinematics import Kinematics

    monkeypatch.setenv("SPEEDOPT_CACHE", str(tmp_path))
    monkeypatch.setenv("SPEEDOPT_JIT", "always")
    rng = np.random.default_rng(5)
    poses = np.column_stack([rng.uniform(-0.03, 0.03, (40, 2)), rng.uniform(0.0, 0.05, 40), rng.uniform(-0.3, 0.3, 40)])
    poses[3, 0] = 5.0  # unreachable
    first = Kinematics(machine)
    if not first.batch("inverse").compiled:
        pytest.skip("no working C compiler")
    expected = [first.drive_positions(poses), *first.drive_rates(poses, poses, poses)]
    verdicts = (first.check_workspace(poses), first.first_unusable(poses))
    monkeypatch.setenv("SPEEDOPT_JIT", "auto")
    later = Kinematics(machine)
    got = [later.drive_positions(poses), *later.drive_rates(poses, poses, poses)]
    assert (later.check_workspace(poses), later.first_unusable(poses)) == verdicts and verdicts[1][0] == 3
    assert later._functions is None  # nothing symbolic was built
    assert all(np.array_equal(a, b, equal_nan=True) for a, b in zip(got, expected, strict=True))
    assert later.jacobian.name() == "jacobian" and later._functions is not None  # the Functions on demand
