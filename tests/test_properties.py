"""Property-based tests (hypothesis): random inputs, invariants that must always hold."""

from dataclasses import replace

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from speedopt import Limits, reference_machine
from speedopt.errors import InfeasibleError
from speedopt.paths import HelixPath, SplinePath
from speedopt.paths.gcode import GcodeError, parse_gcode
from speedopt.timing import optimise_duration
from speedopt.timing.check import check_trajectory

MACHINE = reference_machine()
LIMITS = Limits(force=20.0, power=10.0, velocity=1.5, acceleration=50.0, jerk=None)
SLOW = settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.too_slow])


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
    check = check_trajectory(res.trajectory, LIMITS, n_samples=6000)
    assert check.ok, [str(v) for v in check.violations]
    assert res.duration > 0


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
    check = check_trajectory(res.trajectory, LIMITS, n_samples=6000)
    assert check.ok, [str(v) for v in check.violations]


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


LIMIT_NAMES = ("force", "power", "velocity", "acceleration")


@st.composite
def limits_and_a_raise(draw):
    base = Limits(force=draw(st.floats(7.0, 40.0)), power=draw(st.one_of(st.none(), st.floats(2.0, 40.0))),
                  velocity=draw(st.floats(0.2, 2.0)), acceleration=draw(st.floats(5.0, 100.0)), jerk=None)
    name = draw(st.sampled_from([n for n in LIMIT_NAMES if getattr(base, n) is not None]))
    factor = draw(st.one_of(st.none(), st.sampled_from([1.001, 1.1, 2.0, 1e3, 1e9])))
    raised = replace(base, **{name: None if factor is None else getattr(base, name) * factor})
    return base, raised


@SLOW
@given(helix_in_region(), limits_and_a_raise())
def test_shortest_time_is_monotone_in_every_limit(path, limits):
    """Raising a limit (up to switching it off) never makes a path infeasible or slower: a
    relaxed problem admits every timing of the tighter one.  topp stops refining its power and
    friction tangent points when a round changes the duration by less than 1e-4, hence that slack."""
    base, raised = limits
    try:
        slow = optimise_duration(path, MACHINE, base, "topp", grid=300).duration
    except InfeasibleError:
        return
    fast = optimise_duration(path, MACHINE, raised, "topp", grid=300).duration
    assert fast <= slow * (1 + 1e-4)
