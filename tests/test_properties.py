"""Property-based tests (hypothesis): random inputs, invariants that must always hold."""

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from speedopt import Limits, dynamics_for, reference_machine
from speedopt.errors import InfeasibleError
from speedopt.gcode import GcodeError, parse_gcode
from speedopt.paths import HelixPath, SplinePath
from speedopt.timing import optimise_duration
from speedopt.timing.trajectory import Trajectory
from speedopt.timing.uniform import shortest_uniform_duration

MACHINE = reference_machine()
LIMITS = Limits(force=20.0, power=10.0, velocity=1.5, acceleration=50.0, jerk=None)
SLOW = settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.too_slow])
TOLERANCE = 0.005  # the public tolerance of a limit (topp accepts its own result within 0.004)


def _drive_rates(machine, pose, pd, pdd):
    """q, qd, qdd of every drive from poses and their time derivatives (N, 4), written out from the
    closed-form inverse kinematics q_i = A_z + sqrt(L^2 - dx^2 - dy^2) of a machine with vertical rails
    (docs/reference-machine.md), independently of speedopt's CasADi kinematics."""
    L = machine.link_length
    c, s = np.cos(pose[:, 3]), np.sin(pose[:, 3])
    th_d, th_dd = pd[:, 3], pdd[:, 3]
    q, qd, qdd = (np.empty((len(pose), 4)) for _ in range(3))
    for i, pod in enumerate(machine.pods):
        assert pod.rail_direction == (0.0, 0.0, 1.0)
        a = np.array(pod.attachment)
        if pod.body == "platform":  # A = O + Rx(theta) a, differentiated twice in time
            ra = np.column_stack([np.full_like(c, a[0]), c * a[1] - s * a[2], s * a[1] + c * a[2]])
            dra = np.column_stack([np.zeros_like(c), -s * a[1] - c * a[2], c * a[1] - s * a[2]])
            A = pose[:, :3] + ra
            Ad = pd[:, :3] + th_d[:, None] * dra
            Add = pdd[:, :3] + th_dd[:, None] * dra - th_d[:, None] ** 2 * (ra - [a[0], 0.0, 0.0])
        else:  # the connector does not rotate
            A, Ad, Add = pose[:, :3] + a, pd[:, :3], pdd[:, :3]
        u = A[:, :2] - np.array(pod.rail_point[:2])
        r = np.sqrt(L**2 - np.sum(u**2, axis=1))
        n = np.sum(u * Ad[:, :2], axis=1)
        q[:, i] = A[:, 2] + r
        qd[:, i] = Ad[:, 2] - n / r
        qdd[:, i] = Add[:, 2] - (np.sum(Ad[:, :2] ** 2 + u * Add[:, :2], axis=1)) / r - n**2 / r**3
    return q, qd, qdd


def assert_within_limits(traj: Trajectory, limits: Limits, n: int = 20000) -> None:
    """An independent sampler (not the timing/check.py checker topp accepts its result with): the law
    sampled at n times evenly spread in time plus every grid point of the law and the middle of every
    grid interval; forces by the CasADi inverse dynamics, drive rates from the closed-form kinematics."""
    law = traj.law
    t = np.linspace(0.0, traj.duration, n)
    if hasattr(law, "t"):
        t = np.union1d(t, np.union1d(law.t, 0.5 * (law.t[1:] + law.t[:-1])))
    smp = traj.sample(t)
    q, qd, qdd = _drive_rates(traj.machine, smp.pose, smp.pd, smp.pdd)
    assert np.allclose(q, smp.q, atol=1e-12)  # the same machine as the one timed
    f = dynamics_for(traj.machine).forces(smp.pose, smp.pd, smp.pdd)
    values = {"force": f, "power": f * qd, "velocity": qd, "acceleration": qdd}
    for name, v in values.items():
        bound = getattr(limits, name)
        if bound is not None:
            worst = np.abs(v).max()
            assert worst <= bound * (1 + TOLERANCE), f"{name} peaks at {worst:.5g} > {bound:.5g}"


@st.composite
def helix_in_region(draw):
    ws = MACHINE.workspace
    radius = draw(st.floats(0.005, 0.04))
    # |centre| + radius <= sqrt(2) 0.03 + 0.04 = 82 mm: inside the 90 mm region (at +-0.04 a
    # corner centre put the helix outside it)
    cx = draw(st.floats(-0.03, 0.03))
    cy = draw(st.floats(-0.03, 0.03))
    z0 = draw(st.floats(ws.z_min, ws.z_max - 0.02))
    return HelixPath(radius=radius, turns=draw(st.floats(0.3, 3.0)), height=draw(st.floats(0.0, 0.02)),
                     centre=(cx, cy), z0=z0, start_angle=draw(st.floats(0, 6.3)),
                     theta=draw(st.floats(-0.5, 0.5)))


@st.composite
def spline_in_region(draw):
    n = draw(st.integers(3, 7))
    ws = MACHINE.workspace
    r = draw(st.lists(st.floats(0.0, ws.radius * 0.9), min_size=n, max_size=n))
    a = draw(st.lists(st.floats(0, 2 * np.pi), min_size=n, max_size=n))
    z = draw(st.lists(st.floats(0.0, 0.1), min_size=n, max_size=n))
    th = draw(st.lists(st.floats(-0.4, 0.4), min_size=n, max_size=n))
    pts = np.column_stack([np.array(r) * np.cos(a), np.array(r) * np.sin(a), z, th])
    step = np.linalg.norm(np.diff(pts[:, :3], axis=0), axis=1)
    if step.min() < 0.01:  # well-separated waypoints keep the spline from looping tightly
        pts = pts[np.concatenate([[True], step >= 0.01])]
    return pts


@SLOW
@given(helix_in_region())
def test_topp_on_random_helices_respects_every_limit(path):
    res = optimise_duration(path, MACHINE, LIMITS, "topp", grid=400)
    assert res.duration > 0
    assert_within_limits(res.trajectory, LIMITS)


@SLOW
@given(spline_in_region())
def test_topp_on_random_splines_respects_every_limit_or_says_why(points):
    if len(points) < 2:
        return
    path = SplinePath(points, name="random spline")
    tips = path.evaluate(np.union1d(np.linspace(0, path.length, 2000), path.breakpoints()))  # as the method samples
    if not MACHINE.workspace.contains_tip(tips[:, :3], tips[:, 3]).all():
        return  # the spline overshoots the region between waypoints: not a valid input
    try:
        res = optimise_duration(path, MACHINE, LIMITS, "topp", grid=400)
    except InfeasibleError as exc:  # allowed, but it must say where
        assert exc.place and exc.limit
        return
    assert_within_limits(res.trajectory, LIMITS)


@settings(max_examples=3, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(helix_in_region())
def test_topp_is_never_slower_than_the_best_uniform_law(path):
    """topp's time law is optimal over all laws; the paper's uniform laws (constant speed with smooth ends,
    quintic) are two particular ones, each at its own shortest feasible duration. topp's linear bounds
    are conservative (never looser than the true limits), so it may lose a little to an exact bound, but
    never more than 0.1 %."""
    topp = optimise_duration(path, MACHINE, LIMITS, "topp", grid=400)
    best_uniform = min(shortest_uniform_duration(path, MACHINE, LIMITS, law).duration
                       for law in ("constant", "quintic"))
    assert topp.duration <= best_uniform * 1.001, (topp.duration, best_uniform)


@settings(max_examples=300, deadline=None)
@given(st.lists(st.text(max_size=60), max_size=30))
def test_gcode_reader_raises_only_its_own_error_on_arbitrary_text(lines):
    try:
        for _ in parse_gcode(lines, file="fuzz.gcode"):
            pass
    except GcodeError as exc:
        assert exc.file == "fuzz.gcode" and exc.line >= 1


WORDS = st.sampled_from(["G0", "G1", "G2", "G3", "G90", "G91", "G92", "M82", "M83", "G20", "G21", "G28"])
NUMBERS = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-10**9, 10**9))


@st.composite
def gcode_like_line(draw):
    words = [draw(WORDS)]
    for axis in draw(st.lists(st.sampled_from("XYZEFIJRA"), max_size=5)):
        words.append(f"{axis}{draw(NUMBERS)}")
    return " ".join(words)


@settings(max_examples=300, deadline=None)
@given(st.lists(gcode_like_line(), max_size=25))
def test_gcode_reader_on_gcode_like_noise(lines):
    try:
        for item in parse_gcode(lines, file="noise.gcode"):
            for v in (getattr(item, "start", None), getattr(item, "end", None)):
                if v is not None:
                    assert np.all(np.isfinite(v))
    except GcodeError as exc:
        assert 1 <= exc.line <= len(lines)
