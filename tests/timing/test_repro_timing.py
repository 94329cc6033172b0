"""The reproducers of issue 17 in tests/data/repro/ (near-reversals, tiny moves, forced stops, a
ruckig border case): each re-times, keeps its geometry and extrusion, and holds every limit on a
dense exact re-check; and the join and grid rules are continuous (no band of angles or lengths
where the timing fails or jumps)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from speedopt import reference_machine
from speedopt.errors import TimingError
from speedopt.gcode import Move, chains, parse_gcode
from speedopt.paths.blend import MIN_RADIUS, blend_corners
from speedopt.paths.subpath import SubPath
from speedopt.retime import read_lines, retime_gcode
from speedopt.timing import default_limits
from speedopt.timing.check import check_trajectory
from speedopt.timing.travel import travel_limits

REPRO = Path(__file__).parents[1] / "data" / "repro"
GCODE = sorted(p.name for p in REPRO.glob("*.gcode"))


def _moves(lines) -> list[Move]:
    return [m for m in parse_gcode(lines) if isinstance(m, Move)]


def _retime(lines: list[str], name: str = "test.gcode"):
    # The drive timing is under test: without the hot end's flow cap (a tiny move with E would
    # otherwise be slowed by its flow, not by the geometry).
    return retime_gcode(lines, file=name, keep_trajectories=True, flow_limit=False)


@pytest.mark.parametrize("name", GCODE)
def test_reproducer_retimes_within_the_limits(name):
    lines = read_lines(REPRO / name)
    out, report = _retime(lines, name)
    before, after = _moves(lines), _moves(out)
    assert after[-1].end == pytest.approx(before[-1].end, abs=1e-9)
    extruded = [sum(m.e_delta for m in ms if m.e_delta > 0) for ms in (before, after)]
    assert extruded[1] == pytest.approx(extruded[0], abs=1e-5)
    assert math.isfinite(report.duration_s) and report.duration_s > 0
    machine = reference_machine()
    limits = default_limits(machine)
    for kind, t0, traj in report.trajectories:
        if kind == "print":
            check = check_trajectory(traj, limits, n_samples=8 * len(traj.law.s))
        else:
            check = check_trajectory(traj, travel_limits(machine, limits), n_samples=400, check_jerk=True)
        assert check.ok, f"{name}: {kind} at t = {t0:.3f} s: {check.violations[0]}"
    feeds = [m.feed for m in after if m.feed is not None]
    assert min(feeds) > 0


def _out_and_back(dy_mm: float, x_mm: float = 20.0) -> list[str]:
    return ["G90", "M82", "G92 E0", "G1 Z0.3 F3000", "G1 X10 Y10 F3000", f"G1 X{x_mm:.6f} Y10 E1",
            f"G1 X10 Y{10 + dy_mm:.9f} E2"]


def test_near_reversal_durations_are_continuous_down_to_the_exact_reversal():
    """179.94 to 180 degrees (0.01 mm to 0 mm sideways over 10 mm): all re-time, each within 1 %
    of the exact reversal (they were 100x slower or falsely infeasible), and a wider turn is never
    much slower than a tighter one."""
    exact = _retime(_out_and_back(0.0))[1].duration_s
    durations = []
    for dy in (1e-9, 1e-7, 1e-5, 1e-4, 1e-3, 3e-3, 1e-2):
        durations.append(_retime(_out_and_back(dy))[1].duration_s)
        assert durations[-1] == pytest.approx(exact, rel=0.01), dy
    wide = _retime(_out_and_back(1.0))[1].duration_s
    assert wide <= 1.005 * max(durations)


def test_tiny_moves_take_about_no_time():
    """A move of 1e-9 to 1e-3 mm at the end of a chain costs at most what stopping and starting
    over it can cost (a few ms), and nothing fails along the way."""
    base = ["G90", "M82", "G92 E0", "G1 Z0.3 F3000", "G1 X10 Y0 F3000", "G1 X12 Y0 E1"]
    t0 = _retime(base)[1].duration_s
    for length_mm in (1e-9, 1e-7, 1e-5, 1e-3):
        t = _retime(base + [f"G1 X{12 + length_mm:.10f} Y0 E1.1"])[1].duration_s
        assert t0 - 1e-4 <= t <= t0 + 5e-3, length_mm
    for a_deg in (1e-7, 1e-5, 1e-3):  # an A-only move
        t = _retime(base + [f"G1 A{a_deg:g} E1.1"])[1].duration_s
        assert t0 - 1e-4 <= t <= t0 + 5e-3, a_deg


def test_ruckig_border_length_is_timed_like_its_neighbours():
    def travel(dz_mm):
        lines = ["G90", "M82", "G1 X1 Y0 Z0.3 F1200", "G1 X10 Y0 E1", f"G1 Z{0.3 + dz_mm:.4f}"]
        return _retime(lines)[1].by_feature["travel"]

    lo, mid, hi = travel(9.99), travel(10.0), travel(10.01)
    assert lo < mid < hi


def _line_moves(points, file="t.gcode"):
    text = ["G90", "M82", "G92 E0", f"G1 X{points[0][0]} Y{points[0][1]} Z0.3 F3000"]
    text += [f"G1 X{x} Y{y} E{k + 1}" for k, (x, y) in enumerate(points[1:])]
    return [m for kind, obj in chains(parse_gcode(text, file)) if kind == "print" for m in obj]


@pytest.mark.parametrize("turn_deg", [90.0, 170.0, 175.0, 179.0, 179.9, 179.94, 179.99, 179.9999, 180.0])
def test_join_rule_blends_no_tighter_than_min_radius_else_cusp(turn_deg):
    a = math.radians(turn_deg)
    pts = [(10.0, 0.0), (20.0, 0.0), (20.0 + 10 * math.cos(a), 10 * math.sin(a))]
    path = blend_corners(_line_moves(pts), 0.02e-3)
    arcs = path.kind == 1
    if len(path.cusps):
        assert not arcs.any()
        assert path.cusps == pytest.approx([0.01], abs=1e-12)  # the corner itself: length kept
    else:
        assert arcs.any() and path._r[arcs].min() >= MIN_RADIUS
    assert path.max_deviation_m <= 0.02e-3 * (1 + 1e-9)


def test_small_arc_between_lines_is_blended_c1():
    lines = ["G90", "G1 Z0.3 F3000", "G1 X10 Y0 F3000", "G1 X20 Y0 E1", "G2 X20.02 Y0 I1e-2 J0 E2", "G1 X30 Y5 E3"]
    moves = [m for kind, obj in chains(parse_gcode(lines)) if kind == "print" for m in obj]
    path = blend_corners(moves, 0.02e-3)
    assert len(path.cusps) == 0 and path.max_deviation_m <= 0.02e-3
    joins = path.breakpoints()[1:-1]
    left = path.evaluate(joins - 1e-12, 1)[:, :3]
    right = path.evaluate(joins, 1)[:, :3]
    assert np.abs(left - right).max() < 1e-3  # tangent continuous at every join


def test_subpath_ending_at_a_cusp_keeps_the_incoming_tangent():
    moves = _line_moves([(10.0, 0.0), (20.0, 0.0), (10.0, 0.0)])
    path = blend_corners(moves, 0.02e-3)
    (cusp,) = path.cusps
    sub = SubPath(path, 0.0, float(cusp))
    assert sub.evaluate(np.array([sub.length]), 1)[0, :3] == pytest.approx([1.0, 0.0, 0.0])
    assert sub.evaluate(np.array([sub.length]))[0, :3] == pytest.approx([0.02, 0.0, 0.3e-3], abs=1e-12)
    after = SubPath(path, float(cusp), path.length)
    assert after.evaluate(np.array([0.0]), 1)[0, :3] == pytest.approx([-1.0, 0.0, 0.0])


def test_toppra_failure_at_a_forced_stop_is_reported_not_timed_as_zeros(monkeypatch):
    """With a stop bounded by exactly 0 (as before), toppra's backward pass returns the empty set
    [2e-16, 0] at a stop of this batch and NaN from there on: topp_profile raises TimingError
    (which the retimer falls back from) instead of turning NaN into a standstill."""
    import speedopt.timing.topp as topp
    import speedopt.timing.windows as windows

    monkeypatch.setattr(topp, "X_STOP", 0.0)
    raised = []
    real = windows.topp_profile

    def spy(*args, **kwargs):
        try:
            return real(*args, **kwargs)
        except TimingError as exc:
            raised.append(exc)
            raise

    monkeypatch.setattr(windows, "topp_profile", spy)
    lines = read_lines(REPRO / "zero-speed.gcode")
    _, report = _retime(lines, "zero-speed.gcode")
    assert raised and "NaN" in str(raised[0]) and raised[0].place
    assert math.isfinite(report.duration_s)


def _cli_json(*args: str) -> dict:
    import json
    import subprocess
    import sys

    res = subprocess.run([sys.executable, "-m", "speedopt", *args], capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr
    return json.loads(res.stdout)


def test_a_limit_can_be_switched_off_and_a_huge_one_is_no_limit():
    """--power-limit none switches the limit off; 1e9 W gives the same timing (it was falsely
    infeasible: power rows ~ P / x0^1.5 broke the LP's conditioning); so do 1e9 N and 'none'."""
    common = ("optimise-duration", "--method", "topp", "--grid", "1000", "--json")
    off = _cli_json(*common, "--power-limit", "none")
    huge = _cli_json(*common, "--power-limit", "1e9")
    assert off["limits"]["power"] is None and huge["limits"]["power"] == 1e9
    assert huge["results"]["topp"]["duration_s"] == pytest.approx(off["results"]["topp"]["duration_s"], rel=1e-9)
    both_off = _cli_json(*common, "--power-limit", "none", "--force-limit", "NONE")
    both_huge = _cli_json(*common, "--power-limit", "1e9", "--force-limit", "1e9")
    assert both_huge["results"]["topp"]["duration_s"] == pytest.approx(both_off["results"]["topp"]["duration_s"],
                                                                       rel=1e-9)
    assert both_off["results"]["topp"]["duration_s"] < off["results"]["topp"]["duration_s"]


def test_limit_option_rejects_what_is_neither_a_number_nor_none(capsys):
    from speedopt.cli import main as cli_main

    with pytest.raises(SystemExit) as exc:
        cli_main(["optimise-duration", "--power-limit", "off"])
    assert exc.value.code == 2 and "--power-limit" in capsys.readouterr().err


def test_unlimited_power_in_the_machine_file_is_no_power_limit():
    from dataclasses import replace

    from speedopt.kinematics import load_checked_machine

    machine = load_checked_machine(REPRO / "machine-power-3e5.toml")
    lines = read_lines(REPRO / "box-excerpt-power-3e5.gcode")
    _, huge = retime_gcode(lines, machine, file="excerpt.gcode")
    _, off = retime_gcode(lines, machine, file="excerpt.gcode", limits=replace(default_limits(machine), power=None))
    assert huge.duration_s == pytest.approx(off.duration_s, rel=1e-9)


# --- random valid streams: the geometry classes that broke the re-timing -----------------------

@st.composite
def _awkward_stream(draw) -> list[str]:
    """A valid print inside the region made of what broke the re-timing: corners of every angle
    (with a share of 179.9-180 degrees), segments from 1e-6 mm to 100 mm, arcs, A moves, a G91 block."""
    lines = ["G21", "G90", "M83", "G1 Z0.3 F3000", "G1 X0 Y0 F3000"]
    x, y, heading = 0.0, 0.0, draw(st.floats(0, 2 * math.pi))
    for _ in range(draw(st.integers(2, 9))):
        kind = draw(st.sampled_from(["line", "line", "line", "reverse", "arc", "a", "relative"]))
        if kind == "reverse":  # a near or exact reversal
            heading += math.pi - math.radians(draw(st.floats(0.0, 0.1)))
        else:
            heading += draw(st.floats(-math.pi, math.pi))
        length = 10 ** draw(st.floats(-6, 2))  # mm
        nx, ny = x + length * math.cos(heading), y + length * math.sin(heading)
        if math.hypot(nx, ny) > 60:  # stay well inside the 90 mm region: turn back to the centre
            heading = math.atan2(-y, -x)
            nx, ny = x + min(length, 30) * math.cos(heading), y + min(length, 30) * math.sin(heading)
        e = 0.05 * math.hypot(nx - x, ny - y) + 1e-5
        if kind == "arc" and length > 1e-3:
            # a half circle on the chord to the new point (centre at the chord's middle)
            lines.append(f"G2 X{nx:.6f} Y{ny:.6f} I{(nx - x) / 2:.6f} J{(ny - y) / 2:.6f} E{e:.6f}")
        elif kind == "a":
            lines.append(f"G1 X{nx:.6f} Y{ny:.6f} A{draw(st.floats(-5, 5)):.6f} E{e:.6f}")
        elif kind == "relative":
            lines += ["G91", f"G1 X{nx - x:.6f} Y{ny - y:.6f} E{e:.6f}", "G90"]
        else:
            lines.append(f"G1 X{nx:.6f} Y{ny:.6f} E{e:.6f}")
        x, y = nx, ny
    return lines


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(_awkward_stream())
def test_random_awkward_streams_retime(lines):
    """Every such valid stream re-times (no exception, so exit 0 on the command line), keeps its
    extrusion and ends where it ends."""
    out, report = retime_gcode(lines, file="awkward.gcode", flow_limit=False)
    assert report.duration_s > 0 and math.isfinite(report.duration_s)
    before = [m for m in parse_gcode(lines) if isinstance(m, Move)]
    after = [m for m in parse_gcode(out) if isinstance(m, Move)]
    assert sum(m.e_delta for m in after) == pytest.approx(sum(m.e_delta for m in before), abs=1e-4)
    assert after[-1].end == pytest.approx(before[-1].end, abs=2e-6)
