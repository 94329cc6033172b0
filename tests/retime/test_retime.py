"""Re-timing real slicer G-code: output, extrusion, geometry, limits, CLI, errors."""

from __future__ import annotations

import math
import os
import re
import shutil
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from generic import GEN, retime_gcode

from speedopt import reference_machine
from speedopt import retime as _retime
from speedopt.gcode import Move, Passthrough, chains, parse_gcode, read_gcode
from speedopt.paths.blend import blend_corners, line_path
from speedopt.paths.geometry import segment_distance
from speedopt.paths.subpath import SubPath
from speedopt.retime import RetimeReport, UnreachableError, read_lines
from speedopt.timing import default_limits
from speedopt.timing.check import check_trajectory
from speedopt.timing.topp import topp_profile
from speedopt.timing.travel import RuckigLaw, plan_travel, rest_time, travel_limits
from speedopt.timing.windows import WindowedTiming, WindowSettings

DATA = Path(__file__).parents[1] / "data"
TOL = 0.02e-3
# Prefixes keep the test fast and still cover every kind of move: skirt, perimeters, solid and
# sparse infill, the vase's first spiral turns, travels, Z hops and retractions.
PREFIX = {"paper-cylinder-vase.gcode": 1400, "box-20mm.gcode": 1100}


def _retimed(name: str):
    lines = read_lines(DATA / name)[:PREFIX[name]]
    out, report = retime_gcode(lines, file=name, keep_trajectories=True)
    return lines, out, report


@pytest.fixture(scope="module", params=sorted(PREFIX))
def retimed(request):
    return (request.param, *_retimed(request.param))


def _moves(lines) -> list[Move]:
    return [m for m in parse_gcode(lines) if isinstance(m, Move)]


def test_output_parses_and_keeps_extrusion(retimed):
    name, lines, out, report = retimed
    before, after = _moves(lines), _moves(out)
    assert len(after) >= len(before)
    assert after[-1].end == pytest.approx(before[-1].end, abs=1e-9)
    pos = [sum(m.e_delta for m in ms if m.e_delta > 0) for ms in (before, after)]
    assert pos[1] == pytest.approx(pos[0], abs=1e-4)
    layers = sorted({m.layer for m in before})
    for layer in layers:  # the net E (final E) and the positive E of every layer
        net = [sum(m.e_delta for m in ms if m.layer == layer) for ms in (before, after)]
        extruded = [sum(m.e_delta for m in ms if m.layer == layer and m.e_delta > 0) for ms in (before, after)]
        assert net[1] == pytest.approx(net[0], abs=1e-4) and extruded[1] == pytest.approx(extruded[0], abs=1e-4)
    # Passthrough lines (comments, temperatures, G92...) kept in order, after our header.
    assert [p.text for p in parse_gcode(out) if isinstance(p, Passthrough)][3:] == \
        [p.text for p in parse_gcode(lines) if isinstance(p, Passthrough)][1:]
    assert "speedopt estimated printing time" in out[2]
    # Every re-timed move got a feed; the feeds are plausible (mm/min).
    feeds = np.array([m.feed for m in after if m.feed is not None])
    assert feeds.min() > 0 and np.isfinite(feeds).all()


_WORD = re.compile(r"([A-Z])\s*([-+]?(?:\d+\.?\d*|\.\d+))")


def _tip_points_mm(lines: list[str]) -> np.ndarray:
    """The tip's position (mm) after every G0/G1 that moves it, read straight from the G-code text: a
    deliberately small reader, independent of speedopt's, for the subset the fixtures use (absolute XYZ
    from the origin, G92 on E only, no arcs, no inches), which it checks."""
    pos, points = [0.0, 0.0, 0.0], []
    for text in lines:
        code = text.split(";", 1)[0].strip().upper()
        if not code:
            continue
        command, words = code.split()[0], dict(_WORD.findall(code))
        assert command not in ("G2", "G3", "G02", "G03", "G91", "G20"), text
        assert not (command == "G92" and {"X", "Y", "Z"} & words.keys()), text
        if command in ("G0", "G1", "G00", "G01"):
            new = [float(words.get(axis, p)) for axis, p in zip("XYZ", pos, strict=True)]
            if new != pos:
                pos = new
                points.append(pos)
    return np.array(points)


def test_output_points_on_original_moves(retimed):
    """Every point the re-timed file moves the tip to lies on the original tool path, in the original
    order, and every original corner is still visited: the output is the input polyline, subdivided. Both
    are read from the G-code text by the small reader above; 'on' means within the writer's rounding of
    each coordinate to 0.001 mm (<= 0.87 um), far inside the 0.02 mm blend tolerance."""
    _, lines, out, _ = retimed
    original, written = _tip_points_mm(lines), _tip_points_mm(out)
    rounding = 0.5e-3 * math.sqrt(3) * (1 + 1e-9)
    assert len(written) >= len(original) > 100
    k = 0  # the original segment (original[k], original[k + 1]) the walk is on
    for point in written:
        while segment_distance(point, original[k], original[k + 1]) > rounding:
            k += 1
            assert k + 1 < len(original), f"output point {point} mm is on no remaining original move"
    assert k == len(original) - 2 and np.linalg.norm(written[-1] - original[-1]) <= rounding
    j = 0  # every original corner is among the written points, in order
    for corner in original:
        while np.linalg.norm(written[j] - corner) > rounding:
            j += 1
            assert j < len(written), f"original point {corner} mm is never reached"


def test_motion_within_blend_tolerance(retimed):
    _, _, _, report = retimed
    assert 0 < report.max_blend_deviation_mm <= TOL * 1e3 * (1 + 1e-6)
    worst = 0.0
    for kind, _, traj in report.trajectories:
        if kind != "print":
            continue
        sub = traj.path
        parent = sub.parent
        samples = traj.sample(np.linspace(0.0, traj.duration, 40))
        tips = samples.tip[:, :3]
        owner = [parent.moves.index(parent.move_at(sub.s0 + x)) for x in samples.s]
        starts = np.array([m.start for m in parent.moves])
        ends = np.array([m.end for m in parent.moves])
        best = np.full(len(tips), np.inf)
        for shift in (-2, -1, 0, 1, 2):
            k = np.clip(np.array(owner) + shift, 0, len(parent.moves) - 1)
            best = np.minimum(best, segment_distance(tips, starts[k], ends[k]))
        worst = max(worst, best.max())
    assert worst <= TOL * (1 + 1e-3)


def test_every_limit_holds_on_dense_recheck(retimed):
    _, _, _, report = retimed
    machine = reference_machine()
    limits = default_limits(machine)
    kinds = set()
    for kind, t0, traj in report.trajectories:
        kinds.add(kind)
        if kind == "print":
            check = check_trajectory(traj, limits, n_samples=6 * len(traj.law.s))
        else:  # travels also hold the machine's drive jerk limit
            check = check_trajectory(traj, travel_limits(machine, limits), n_samples=400, check_jerk=True)
        assert check.ok, f"{kind} at t = {t0:.3f} s: {check.violations[0]}"
    assert kinds == {"print", "travel"}
    assert max(report.peak_force_N) <= limits.force * 1.005
    assert max(report.peak_power_W) <= limits.power * 1.005
    assert max(report.peak_force_N) > 0.95 * limits.force  # the result really uses the drives


def test_report_and_durations(retimed):
    name, lines, out, report = retimed
    assert isinstance(report, RetimeReport)
    js = report.as_json()
    for key in ("moves", "duration_s", "peak_force_N", "peak_power_W", "max_blend_deviation_mm", "by_feature"):
        assert key in js
    assert js["moves"] == len(_moves(lines))
    assert js["duration_s"] > 0
    assert sum(js["by_feature"].values()) == pytest.approx(js["duration_s"], rel=1e-9)
    assert "travel" in js["by_feature"] and "retract" in js["by_feature"]
    # The slicer's nominal time for the same moves (length / F, no acceleration at all) is a lower
    # bound of its own estimate; the re-timed print is faster still.
    nominal = sum(math.dist(m.start, m.end) * 1e3 / m.feed * 60 for m in _moves(lines)
                  if m.feed and not m.is_zero_length)
    nominal += sum(abs(m.e_delta) / m.feed * 60 for m in _moves(lines) if m.kind == "retract" and m.feed)
    assert report.duration_s < nominal
    # The output's own feeds reproduce the estimate (F per piece = piece length / piece time).
    after = _moves(out)
    again = sum(math.dist(m.start, m.end) * 1e3 / m.feed * 60 for m in after if m.feed and not m.is_zero_length)
    # E-only moves take the reference machine's [extruder] trapezoid (tests/retime/test_extruder.py)
    again += sum(rest_time(m.e_delta, m.feed, reference_machine().extruder) for m in after if m.kind == "retract")
    assert again == pytest.approx(report.duration_s, rel=2e-3)


def test_slicer_estimate_in_report():
    lines = read_lines(DATA / "paper-cylinder-vase.gcode")
    head = lines[:300] + [line for line in lines if line.startswith("; estimated printing time")]
    _, report = retime_gcode(head, file="vase")
    assert report.slicer_estimate_s == 8 * 60 + 28
    assert 0 < report.duration_s < report.slicer_estimate_s


def _cli(*args: str, ok: bool = True) -> subprocess.CompletedProcess:
    exe = os.path.join(os.path.dirname(sys.executable), "speedopt")
    exe = exe if os.path.exists(exe) else shutil.which("speedopt")
    res = subprocess.run([exe, *args], capture_output=True, text=True, timeout=600)
    if ok:
        assert res.returncode == 0, res.stderr
    return res


@pytest.mark.slow
def test_cli_in_place_like_a_slicer_and_same_as_library(tmp_path):
    lines = read_lines(DATA / "box-20mm.gcode")[:400]
    target = tmp_path / "box.gcode"
    target.write_text("\n".join(lines) + "\n")
    report = tmp_path / "r.json"
    # PrusaSlicer runs "<command> <path>" with SLIC3R_* settings in the environment.
    env_res = subprocess.run([os.path.join(os.path.dirname(sys.executable), "speedopt"), "retime", *GEN, "--report",
                              str(report), str(target)], capture_output=True, text=True, timeout=600,
                             env={**os.environ, "SLIC3R_PP_OUTPUT_NAME": str(tmp_path / "final.gcode")})
    assert env_res.returncode == 0, env_res.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["box.gcode", "r.json"]  # no temp files left
    written = target.read_text().splitlines()
    assert written != lines and "re-timed by speedopt" in written[1]
    expected, _ = retime_gcode(lines, file=str(target))
    assert written == expected
    import json

    data = json.loads(report.read_text())
    assert data["moves"] == len(_moves(lines)) and data["duration_s"] > 0


def test_out_of_region_names_the_line_and_leaves_input_untouched(tmp_path):
    lines = read_lines(DATA / "box-20mm.gcode")[:200]
    bad_line = 150
    lines[bad_line - 1] = "G1 X95 Y0 E9.5"  # beyond the 90 mm printable radius
    target = tmp_path / "bad.gcode"
    target.write_bytes(("\n".join(lines) + "\n").encode())
    before = target.read_bytes()
    res = _cli("retime", str(target), ok=False)
    assert res.returncode == 2
    assert f"bad.gcode:{bad_line}:" in res.stderr and "printable region" in res.stderr
    assert "Traceback" not in res.stderr and len(res.stderr.strip().splitlines()) == 1
    assert target.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.gcode"]
    with pytest.raises(UnreachableError) as info:
        retime_gcode(lines, file="bad.gcode")
    assert info.value.line == bad_line


def test_pose_rejected_by_kinematics_names_the_line():
    m = reference_machine()
    strict = m.with_values(workspace=replace(m.workspace, max_condition=1.01))
    lines = ["G21", "G90", "M82", "G92 E0", "G1 Z0.3 F600", "G1 X10 Y5 E1", "G1 X12 Y5 E1.5"]
    with pytest.raises(UnreachableError) as info:
        retime_gcode(lines, strict, file="k.gcode")
    assert info.value.line == 5 and "condition" in str(info.value) and str(info.value).startswith("k.gcode:5:")


def test_offset_moves_the_machine_coordinates():
    lines = ["G21", "G90", "M82", "G92 E0", "G1 Z0.3 F600", "G1 X80 Y0 E1", "G1 X80 Y10 E2"]
    with pytest.raises(UnreachableError):
        retime_gcode(lines, file="o.gcode", offset=(0.02, 0.0, 0.0))
    out, report = retime_gcode(lines, file="o.gcode", offset=(-0.02, 0.0, 0.0))
    assert report.duration_s > 0 and len(out) >= len(lines)


def test_travel_is_jerk_limited_rest_to_rest_and_at_the_limits():
    machine = reference_machine()
    limits = default_limits(machine)
    path = line_path((0.03, 0.0, 0.01), (-0.04, 0.02, 0.012))
    res = plan_travel(path, machine, limits)
    law = res.law
    assert isinstance(law, RuckigLaw) and res.duration > 0
    s, sd, sdd = res.sample(np.array([0.0, res.duration]))
    assert s == pytest.approx([0.0, path.length], abs=1e-12) and sd == pytest.approx([0, 0], abs=1e-9)
    t = np.linspace(0.0, res.duration, 57)
    exact = np.array([law.at_time(x) for x in t])
    assert np.allclose(np.column_stack(law.state(t)), exact, atol=1e-9)
    check = check_trajectory(res.trajectory, travel_limits(machine, limits), n_samples=2000, check_jerk=True)
    assert check.ok
    assert max(check.utilisation.values()) > 0.97  # the bisection pushed one limit to the bound
    assert law.time_at(path.length / 2) == pytest.approx(res.duration / 2, rel=1e-6)  # symmetric profile
    # Retractions: the time their F implies.
    assert rest_time(-2.0, 2400.0) == pytest.approx(0.05)


def test_windows_match_single_shot_topp_and_join_continuously():
    machine = reference_machine()
    limits = default_limits(machine)
    chain = max((obj for kind, obj in chains(read_gcode(DATA / "box-20mm.gcode")) if kind == "print"
                 and 0.3 < sum(math.dist(m.start, m.end) for m in obj) < 0.5), key=len)
    path = blend_corners(chain, TOL)
    settings = WindowSettings(window=0.05, lookahead=0.02)
    wins = [w for _, w in WindowedTiming(path, machine, limits, settings, path.intervals).spans(path.cusps)]
    assert len(wins) >= 4
    for a, b in zip(wins, wins[1:]):
        assert b.s0 == a.s1 and b.sd[0] == a.sd[-1] and b.t_start == pytest.approx(a.t_start + a.duration)
    assert all(w.check.ok for w in wins)
    windowed = sum(w.duration for w in wins)
    grid, x, _ = topp_profile(path, machine, replace(limits, force=limits.force * 0.99, power=limits.power * 0.99,
                                                     velocity=limits.velocity * 0.99,
                                                     acceleration=limits.acceleration * 0.99),
                              grid_points=4000, max_rounds=1)
    from speedopt.timing.laws import GridLaw

    single = GridLaw(grid.s, np.sqrt(np.maximum(x, 0)), "topp").duration
    assert windowed == pytest.approx(single, rel=0.05)


def test_subpath_view():
    chain = next(obj for kind, obj in chains(read_gcode(DATA / "box-20mm.gcode")) if kind == "print")
    path = blend_corners(chain, TOL, file="box.gcode")
    sub = SubPath(path, 0.01, 0.03)
    s = np.linspace(0, sub.length, 11)
    for order in range(3):
        assert np.allclose(sub.evaluate(s, order), path.evaluate(s + 0.01, order))
    assert sub.source(0.0) == path.source(0.01)
    bp = sub.breakpoints()
    assert bp[0] == 0.0 and bp[-1] == pytest.approx(0.02) and np.all(np.diff(bp) > 0)
    with pytest.raises(ValueError):
        SubPath(path, 0.02, 0.01)


def test_cura_script_keeps_the_chunk_structure():
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "cura_speedopt", Path(__file__).parents[2] / "docs" / "examples" / "cura_speedopt.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    script = module.cura_speedopt()
    assert script.getSettingValueByKey("tolerance") == 0.02
    lines = read_lines(DATA / "box-20mm.gcode")[:500]
    # Cura's chunks: a header, then one string per layer, each ending with a newline.
    cuts = [0, 12] + [i for i, line in enumerate(lines) if line == ";LAYER_CHANGE"] + [len(lines)]
    data = ["\n".join(lines[a:b]) + "\n" for a, b in zip(cuts, cuts[1:]) if b > a]
    out = script.execute(data)
    assert len(out) == len(data) and all(chunk.endswith("\n") for chunk in out)
    expected, _ = _retime.retime_gcode("".join(data).split("\n"), file="Cura G-code", progress=False)  # Klipper's
    assert "".join(out).rstrip("\n").split("\n") == expected
    for before, after in zip(data, out):  # each layer's comments stay in their chunk
        assert [x for x in before.split("\n") if x.startswith(";")] == \
            [x for x in after.split("\n") if x.startswith(";") and "speedopt" not in x]


def test_csv_trajectory_is_decimated_and_continuous(tmp_path):
    import csv as csvmod

    from speedopt.timing.trajectory import CSV_COLUMNS

    lines = read_lines(DATA / "box-20mm.gcode")[:300]
    target = tmp_path / "traj.csv"
    _, report = retime_gcode(lines, file="box", csv=target, csv_rows=400)
    rows = list(csvmod.reader(target.open()))
    assert rows[0] == CSV_COLUMNS
    t = np.array([float(r[0]) for r in rows[1:]])
    assert 100 < len(t) <= 400 and np.all(np.diff(t) > 0) and t[-1] <= report.duration_s
    dt = np.diff(t)
    assert np.allclose(dt[dt < 2 * dt.min()], dt.min())  # one global time step (gaps: retractions)


def test_arcs_keep_one_piece_and_full_circles_are_timed():
    text = ("G21\nG90\nM83\nG1 Z0.3 F600\nG1 X10 Y0 F1200\nG3 X0 Y10 I-10 J0 E1\nG2 X-10 Y0 I0 J-10 E1\n"
            "G0 X5 Y5\nG3 X5 Y5 I2 J0\nG2 X5 Y5 I-2 J0 E0.5\n")
    out, report = retime_gcode(text.splitlines(), file="arcs.gcode")
    arcs = [line for line in out if line.split()[0] in ("G2", "G3")]
    assert [a.split()[0] for a in arcs] == ["G3", "G2", "G3", "G2"] and all(" F" in a for a in arcs)
    moves = _moves(out)
    full = [m for m in moves if m.arc is not None and m.start == m.end]
    assert len(full) == 2 and all(m.feed > 1200 for m in full)  # re-timed, not left at the slicer's F
    assert report.chains == 2 and report.retractions == 0
    assert sum(m.e_delta for m in moves) == pytest.approx(2.5, abs=1e-9)


def test_short_chains_timed_together_stop_at_every_joint(machine):
    # Short chains are batched into one ConcatPath timing with forced stops at the joints; the
    # positions jump there, so the speed must be zero at each joint and the exact re-check of the
    # whole batch must hold (also just before each joint, on the previous chain's geometry).
    from speedopt.paths.concat import ConcatPath

    parts = [line_path((0.0, 0.0, 0.05), (0.03, 0.0, 0.05)), line_path((0.0, 0.01, 0.05), (0.0, 0.05, 0.05)),
             line_path((0.02, 0.02, 0.05), (-0.01, 0.0, 0.05))]
    path = ConcatPath(parts)
    assert np.allclose(path.evaluate(path.joints), [p.evaluate(np.array([0.0]))[0] for p in parts[1:]])
    assert np.allclose(path.evaluate(path.joints - 1e-10), [p.evaluate(np.array([p.length]))[0] for p in parts[:-1]])
    wt = WindowedTiming(path, machine, default_limits(machine))
    wt.joints = path.joints
    wins = [w for _, w in wt.spans(None)]
    assert len(wins) == 1 and wins[0].check.ok and wt.windows_solved == 1
    w = wins[0]
    assert np.interp(path.joints, w.s, w.sd) == pytest.approx(0.0, abs=1e-9)
    assert w.sd.max() > 0.05
    # Timed together, the chains take about as long as timed one by one (same rest-to-rest model).
    alone = [WindowedTiming(p, machine, default_limits(machine)) for p in parts]
    total = sum(x.duration for t in alone for _, x in t.spans(None))
    assert w.duration == pytest.approx(total, rel=0.05)
