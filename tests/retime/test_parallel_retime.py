"""Re-timing in independent segments, in this process or in worker processes (``jobs``).

The output must not depend on ``jobs``, and errors must come in file order as in one pass.
"""

from __future__ import annotations

import warnings
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

import numpy as np
import pytest
from generic import GEN, retime_file, retime_gcode

from speedopt.gcode import GcodeError, Move, parse_gcode
from speedopt.parallel import start_context
from speedopt.retime import RetimeReport, StreamSettings, UnreachableError, read_lines

DATA = Path(__file__).parents[1] / "data"
LINES = read_lines(DATA / "box-20mm.gcode")[:3200]  # about 2500 moves: three segments


@pytest.fixture(scope="module")
def serial():
    return retime_gcode(LINES, file="box.gcode")


def _bad(lines: list[str], *numbers: int) -> list[str]:
    out = list(lines)
    for n in numbers:
        assert out[n - 1].startswith("G1 X") and " E" in out[n - 1]
        out[n - 1] = "G1 X95 Y0 E9.5"  # beyond the 90 mm printable radius
    return out


@pytest.mark.slow
def test_segments_are_cut_only_where_the_tip_is_at_rest(serial):
    """The file spans three segments; wherever they are cut, no print chain is broken: on the time line, two
    consecutive print timings with nothing but comments between them in the G-code (one chain, timed in
    windows, which may meet inside a move) join at the same non-zero speed, so the tip never stops inside
    a chain. A cut inside a chain would time its two halves rest to rest. Rests between print timings come
    only where the G-code has something between them (a travel, a retraction, another command)."""
    assert sum(isinstance(i, Move) for i in parse_gcode(LINES)) > 2 * StreamSettings().segment_moves
    out, report = retime_gcode(LINES, file="box.gcode", keep_trajectories=True)
    assert report.stats.segments >= 3
    assert out == serial[0]  # keeping the trajectories changes nothing written
    timeline = sorted(report.trajectories, key=lambda item: item[1])
    prints = [traj for kind, _, traj in timeline if kind == "print"]
    joins = 0
    for a, b in zip(prints, prints[1:]):
        last, first = a.path.source(a.path.length).line, b.path.source(0.0).line
        assert last <= first  # in file order (a window may end inside a move, the next one starting there)
        if all(not line.split(";", 1)[0].strip() for line in LINES[last:first - 1]):
            end_speed, start_speed = a.law.state([a.duration])[1][0], b.law.state([0.0])[1][0]
            assert end_speed > 1e-3 and end_speed == pytest.approx(start_speed, rel=1e-9), (last, first)
            joins += 1
    assert joins >= 2 and len(prints) > 50
    # and the segments' time lines follow one another without overlap (retractions take time between them)
    starts = np.array([t0 for _, t0, _ in timeline])
    ends = starts + np.array([traj.duration for _, _, traj in timeline])
    assert np.all(starts[1:] >= ends[:-1] - 1e-6) and ends[-1] <= report.duration_s + 1e-6  # s


@pytest.mark.slow
def test_worker_processes_give_the_same_output(serial):
    out, report = retime_gcode(LINES, file="box.gcode", jobs=2)
    assert out == serial[0]
    assert report.as_json() == serial[1].as_json()


@pytest.mark.slow
def test_file_route_with_workers(serial, tmp_path):
    src = tmp_path / "box.gcode"
    src.write_text("\n".join(LINES) + "\n")
    report = retime_file(src, tmp_path / "out.gcode", file="box.gcode", jobs=2)
    assert (tmp_path / "out.gcode").read_text().splitlines() == serial[0]
    assert report.duration_s == serial[1].duration_s


@pytest.mark.slow
@pytest.mark.parametrize("jobs", [1, 2])
def test_error_in_a_late_segment_names_its_line(jobs):
    with pytest.raises(UnreachableError) as info:
        retime_gcode(_bad(LINES, 2503), file="bad.gcode", jobs=jobs)
    assert info.value.line == 2503


def test_the_earliest_error_wins_across_segments():
    with pytest.raises(UnreachableError) as info:
        retime_gcode(_bad(LINES, 201, 2503), file="bad.gcode", jobs=2)
    assert info.value.line == 201


@pytest.mark.slow
def test_malformed_line_after_segments_comes_after_their_errors():
    tail = ["G1 X10 YNaN E1"]
    with pytest.raises(UnreachableError) as info:  # an earlier segment's error comes first
        retime_gcode(_bad(LINES, 201) + tail, file="bad.gcode", jobs=2)
    assert info.value.line == 201
    with pytest.raises(GcodeError) as parse:
        retime_gcode(LINES + tail, file="bad.gcode", jobs=2)
    assert parse.value.line == len(LINES) + 1


@pytest.mark.slow
def test_workers_that_cannot_start_fall_back_to_this_process(serial):
    class Broken:
        def __init__(self, *args, **kwargs):
            pass

        def submit(self, *args, **kwargs):
            raise BrokenProcessPool("cannot start")

        def shutdown(self, **kwargs):
            pass

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        out, report = retime_gcode(LINES, file="box.gcode", jobs=2, stream=StreamSettings(pool_factory=Broken))
    assert out == serial[0] and report.duration_s == serial[1].duration_s
    assert any("worker processes failed" in str(w.message) for w in caught)


def test_report_merge_adds_and_takes_maxima():
    a = RetimeReport(file="f", machine="m", moves=2, duration_s=1.5, peak_force_N=[1, 5, 0, 0],
                     by_feature={"perimeter": 1.0, "travel": 0.5}, max_blend_deviation_mm=0.01, windows=3)
    b = RetimeReport(file="f", machine="m", moves=3, duration_s=2.0, peak_force_N=[2, 1, 0, 0],
                     by_feature={"travel": 2.0}, max_blend_deviation_mm=0.02, windows=1)
    a.merge(b)
    assert (a.moves, a.duration_s, a.windows) == (5, 3.5, 4)
    assert a.peak_force_N == [2, 5, 0, 0] and a.max_blend_deviation_mm == 0.02
    assert a.by_feature == {"perimeter": 1.0, "travel": 2.5}


def test_report_add_check_takes_numpys_maxima():
    """A trajectory's peaks raise the report's as np.maximum does: NaN kept, signed zeros."""
    from types import SimpleNamespace

    values = [0.0, -0.0, 1.0, 2.5, float("nan"), float("inf"), -1.0]
    for a in values:
        for b in values:
            report = RetimeReport(file="f", machine="m", peak_force_N=[a, b, a, 1.0], peak_power_W=[b, a, 0.0, -0.0])
            before_f, before_p = list(report.peak_force_N), list(report.peak_power_W)
            check = SimpleNamespace(peaks={"force": np.array([b, a, -0.0, 1.0]), "power": np.array([a, b, b, a])})
            report.add_check(check)
            for got, old, new in ((report.peak_force_N, before_f, "force"), (report.peak_power_W, before_p, "power")):
                ref = np.maximum(old, check.peaks[new])
                assert np.array_equal(got, ref, equal_nan=True) and (np.signbit(got) == np.signbit(ref)).all()


@pytest.mark.slow
def test_long_chain_streamed_here_between_segments():
    """A stretch with no rest point within max_segment_items items (the vase's spiral) is streamed
    in this process up to the next rest point; segments resume after it; same output for any jobs."""
    lines = read_lines(DATA / "paper-cylinder-vase.gcode")[:1400]
    small = StreamSettings(segment_moves=5, max_segment_items=300)
    one, r1 = retime_gcode(lines, file="vase.gcode", jobs=1, stream=small)
    assert r1.stats.streamed >= 1 and r1.stats.segments >= 2
    two, r2 = retime_gcode(lines, file="vase.gcode", jobs=2, stream=small)
    assert one == two and r1.as_json() == r2.as_json()
    whole, _ = retime_gcode(lines, file="vase.gcode")  # the default segmentation: same motion
    assert len(whole) == len(one)


def test_workers_are_forked_only_from_a_single_threaded_process():
    import threading

    if threading.active_count() == 1 and "fork" in __import__("multiprocessing").get_all_start_methods():
        assert start_context().get_start_method() == "fork"
    stop = threading.Event()
    other = threading.Thread(target=stop.wait)
    other.start()
    try:
        assert start_context().get_start_method() != "fork"  # forking with threads may deadlock
    finally:
        stop.set()
        other.join()


@pytest.mark.slow
def test_cli_jobs(serial, tmp_path):
    import os
    import subprocess
    import sys

    exe = os.path.join(os.path.dirname(sys.executable), "speedopt")
    src = tmp_path / "box.gcode"
    src.write_text("\n".join(LINES) + "\n")
    res = subprocess.run([exe, "retime", *GEN, str(src), "-o", str(tmp_path / "out.gcode"), "--jobs", "2"],
                         capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr
    assert (tmp_path / "out.gcode").read_text().splitlines() == serial[0]
    bad = subprocess.run([exe, "retime", *GEN, str(src), "--jobs", "0"], capture_output=True, text=True, timeout=600)
    assert bad.returncode == 2 and "--jobs" in bad.stderr
    bad = subprocess.run([exe, "retime", str(src), "--max-flow", "-3"], capture_output=True, text=True, timeout=600)
    assert bad.returncode == 2 and "--max-flow" in bad.stderr


# --- speed caps (a top speed, a hot end's flow) -------------------------------------------------

CAP_LINES = LINES[:1100]


def _feeds(out: list[str]) -> list[Move]:
    return [m for m in parse_gcode(out) if isinstance(m, Move) and not m.is_zero_length and m.kind != "retract"]


def test_max_speed_caps_every_written_feed():
    from speedopt.retime import SpeedCaps

    # About the speed cap alone: drive-only timing (no hot-end or slicer flow limit) against it.
    _, free = retime_gcode(CAP_LINES, file="box.gcode", flow_limit=False)
    out, report = retime_gcode(CAP_LINES, file="box.gcode", caps=SpeedCaps(max_speed=0.1), flow_limit=False)
    feeds = [m.feed for m in _feeds(out)]
    assert max(feeds) <= 0.1 * 60e3 + 0.05  # mm/min, written with one decimal
    assert report.duration_s > free.duration_s
    assert report.as_json()["speed_caps"] == {"max_speed_mm_s": 100.0}
    assert max(report.peak_force_N) <= 20.0 * 1.005  # the drive limits still hold


def test_max_flow_caps_each_extruding_move():
    from speedopt.retime import SpeedCaps

    flow, diameter = 4.0, 1.75  # mm^3/s, mm
    out, _ = retime_gcode(CAP_LINES, file="box.gcode", caps=SpeedCaps(max_flow=flow * 1e-9,
                                                                      filament_diameter=diameter * 1e-3))
    area = 3.141592653589793 * diameter**2 / 4
    rates = []
    for m in _feeds(out):
        if m.kind == "extrude":
            length = ((m.end[0] - m.start[0]) ** 2 + (m.end[1] - m.start[1]) ** 2
                      + (m.end[2] - m.start[2]) ** 2) ** 0.5 * 1e3
            rates.append(m.feed / 60 * m.e_delta / length * area)
    assert max(rates) <= flow * 1.002 and max(rates) > 0.8 * flow  # the cap binds, and holds


@pytest.mark.slow
def test_a_cap_above_every_speed_changes_nothing(serial):
    from speedopt.retime import SpeedCaps

    out, report = retime_gcode(LINES, file="box.gcode", caps=SpeedCaps(max_speed=50.0))
    assert out == serial[0] and report.duration_s == serial[1].duration_s


def test_bad_caps_are_refused():
    from speedopt.retime import SpeedCaps

    with pytest.raises(ValueError, match="max_flow"):
        SpeedCaps(max_flow=0.0)


def test_cli_caps_in_the_report(tmp_path):
    import json
    import os
    import subprocess
    import sys

    exe = os.path.join(os.path.dirname(sys.executable), "speedopt")
    src = tmp_path / "box.gcode"
    src.write_text("\n".join(CAP_LINES[:400]) + "\n")
    res = subprocess.run([exe, "retime", *GEN, str(src), "-o", str(tmp_path / "o.gcode"), "--max-speed", "80",
                          "--max-flow", "6", "--json"], capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr
    caps = json.loads(res.stdout)["speed_caps"]
    # The command line's flow limit is stricter than the machine's hot end (15 mm^3/s): it applies.
    assert caps["max_speed_mm_s"] == 80.0 and caps["max_flow_mm3_s"] == 6.0 and caps["max_flow_from"] == "command line"
    assert caps["filament_diameter_mm"] == 1.75 and caps["filament_diameter_from"] == "machine file"
    assert {(f["from"], f["mm3_s"]) for f in caps["flow_limits"]} == {("command line", 6.0), ("machine file", 15.0)}
    assert max(m.feed for m in _feeds((tmp_path / "o.gcode").read_text().splitlines())) <= 80 * 60 + 0.05


def test_a_segment_measures_only_the_blends_that_can_raise_the_known_deviation(monkeypatch):
    """time_segment given the largest blend deviation of the segments before measures only the
    paths that may exceed it, and reports max(known, its own): the file's maximum is the same."""
    import speedopt.paths.blend as blend
    from speedopt.retime import RetimeOptions
    from speedopt.retime.segments import _NoBar, time_segment

    path = Path(__file__).resolve().parent.parent / "data" / "box-20mm.gcode"
    items = list(parse_gcode(path.read_text().splitlines()[:900], path.name))
    options = RetimeOptions(jobs=1)
    measured = []
    original = blend._largest_deviation
    monkeypatch.setattr(blend, "_largest_deviation", lambda *a: measured.append(1) or original(*a))
    timing, report, _ = time_segment(options, items, _NoBar())
    own, alone = report.max_blend_deviation_mm, len(measured)
    assert own > 0 and alone >= 1
    for known in (0.5 * own, own, 10.0 * own):  # (10x: beyond any blend's bound at this tolerance)
        measured.clear()
        again, seeded, _ = time_segment(options, items, _NoBar(), deviation_known_mm=known)
        assert seeded.max_blend_deviation_mm == max(known, own) and again == timing
        assert len(measured) <= alone and (known < 10.0 * own or not measured)
