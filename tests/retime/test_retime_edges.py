"""Re-timing at the edges: its own output, absurd feeds and tolerances, and the safe fallback."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from speedopt.errors import SpeedoptError
from speedopt.gcode import GcodeError
from speedopt.retime import retime_file, retime_gcode

DATA = Path(__file__).parents[1] / "data"
SQUARE = ["G21", "G90", "M83", "G1 Z0.3 F3000", "G1 X-10 Y-10 F3000", "G1 X10 Y-10 E1", "G1 X10 Y10 E1",
          "G1 X-10 Y10 E1", "G1 X-10 Y-10 E1"]


def test_own_output_is_recognised_and_left_unchanged(tmp_path):
    once, first = retime_gcode(SQUARE, file="sq.gcode")
    twice, second = retime_gcode(once, file="sq.gcode")
    assert twice == once and second.already_retimed and not first.already_retimed
    assert second.duration_s == pytest.approx(first.duration_s, abs=0.05)  # read back from the header
    assert "already re-timed" in second.warnings[0] and second.as_json()["already_retimed"] is True
    src = tmp_path / "sq.gcode"
    src.write_text("\n".join(once) + "\n")
    before = src.read_bytes()
    report = retime_file(src, progress=False)  # in place, as a post-processing script run twice
    assert report.already_retimed and src.read_bytes() == before
    retime_file(src, tmp_path / "copy.gcode", progress=False)
    assert (tmp_path / "copy.gcode").read_bytes() == before


def test_a_feed_too_small_to_be_one_is_refused_with_its_line():
    with pytest.raises(GcodeError) as info:
        retime_gcode(SQUARE + ["G1 E-1 F1e-300"], file="f.gcode")
    assert info.value.line == len(SQUARE) + 1 and "too small" in str(info.value)
    # a tiny F on a tiny move is fine (speedopt writes such feeds itself for short pieces)
    retime_gcode(SQUARE + ["G1 X-9.99999 Y-10 E0.00001 F0.0001"], file="f.gcode")


@pytest.mark.parametrize("tolerance", [1e-20, 1e-9, 0.5e-6])
def test_a_tolerance_the_written_file_cannot_honour_is_refused(tolerance):
    with pytest.raises(SpeedoptError, match="blend tolerance must be between"):
        retime_gcode(SQUARE, tolerance=tolerance)


def test_a_chain_topp_cannot_time_gets_the_safe_profile_and_a_warning(monkeypatch):
    """When the time-optimal route fails on a valid chain (here a numerical failure injected into
    the windowed timing), the chain is timed with the safe profile: exit 0, geometry and E kept,
    every move rest to rest within the limits, and the warning names the chain's lines."""
    import speedopt.retime.chain as chain

    optimal, fast = retime_gcode(SQUARE, file="sq.gcode", keep_trajectories=True)

    def broken(self, *args, **kwargs):
        raise FloatingPointError("injected numerical failure")
        yield  # a generator, like the real one

    monkeypatch.setattr(chain.WindowedTiming, "spans", broken)
    out, report = retime_gcode(SQUARE, file="sq.gcode", keep_trajectories=True)
    assert report.safe_fallbacks == 1 and report.warnings == [
        "lines 6-9: timed with the safe profile (a stop at every vertex) because the time-optimal timing failed: "
        "injected numerical failure"]
    assert report.as_json()["safe_fallbacks"] == 1
    prints = [traj for kind, _, traj in report.trajectories if kind == "print"]
    assert len(prints) == 4  # one rest-to-rest motion per move
    for traj in prints:
        s, sd, _ = traj.law.state([0.0, traj.duration])
        assert sd[0] == 0.0 and sd[1] == pytest.approx(0.0, abs=1e-12)
    assert max(report.peak_force_N) <= 20.0 and fast.duration_s < report.duration_s < 10 * fast.duration_s
    moves_in = [line for line in SQUARE if line.startswith("G1")]
    assert sum(line.startswith("G1") for line in out) >= len(moves_in)
    e_out = sum(float(w[1:]) for line in out if line.startswith("G1") for w in line.split() if w.startswith("E"))
    assert e_out == pytest.approx(4.0, abs=1e-4)


# --- random input to the command: exit 0 or 2, at most one line on stderr -------------------

_WORDS = st.sampled_from(["G0", "G1", "G2", "G3", "G4", "G28", "G90", "G91", "G92", "M82", "M83", "M84", "M104",
                          "M204", "T0", "T1e400", "G1e400", "PRINT_START", "SET_VELOCITY_LIMIT", ";", "(", "*",
                          "N10", "X", "Y", "Z", "E", "F", "I", "J", "R", "A", "S", "P", "ACCEL=", "=", "\t"])
_NUMBERS = st.one_of(st.floats(min_value=-200, max_value=200, allow_nan=False), st.sampled_from(
    [0.0, 1e-9, 1e-6, 1e6, 1e300, float("nan"), float("inf")]))


@st.composite
def _gcode_like(draw) -> bytes:
    lines = []
    for _ in range(draw(st.integers(0, 12))):
        parts = []
        for _ in range(draw(st.integers(1, 5))):
            word = draw(_WORDS)
            parts.append(word + (f"{draw(_NUMBERS):g}" if word.isalpha() and len(word) == 1 else ""))
        lines.append(" ".join(parts))
    return ("\n".join(lines) + "\n").encode()


def _run_retime(tmp_path: Path, data: bytes) -> tuple[int, list[str]]:
    import contextlib
    import io
    import warnings

    from speedopt.cli import main as cli_main

    src = tmp_path / "in.gcode"
    src.write_bytes(data)
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()), warnings.catch_warnings():
        warnings.simplefilter("error")  # a Python warning would be a second line on a user's terminal
        code = cli_main(["retime", str(src), "-o", str(tmp_path / "out.gcode"), "--jobs", "1"])
    return code, [line for line in err.getvalue().splitlines() if line.strip()]


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.one_of(st.binary(max_size=300), _gcode_like()))
def test_random_input_exits_0_or_2_with_at_most_one_line(tmp_path, data):
    code, err = _run_retime(tmp_path, data)
    assert code in (0, 2) and len(err) <= 1 and not any("Traceback" in line for line in err), (data, code, err)


def test_a_wipe_while_retracting_keeps_the_slicers_filament_rate():
    """PrusaSlicer's wipe: a travel that also retracts (G1 X Y E-). Re-timed as a fast travel, its
    retraction would run far faster than the slicer's retraction speed; its F caps its speed, so
    the filament rate written (|E| over the piece's time) never exceeds the slicer's."""
    lines = SQUARE + ["G1 X0 Y-10 E-0.8 F2400", "G1 Z1 F3000"]
    out, _ = retime_gcode(lines, file="wipe.gcode", flow_limit=False)
    wipe = [line for line in out if line.startswith("G1") and "E-" in line]
    assert wipe, out
    slicer_rate = 0.8 / (10.0 / 2400 * 60)  # mm of filament per s at the slicer's F over 10 mm
    x0, y0 = -10.0, -10.0
    for line in wipe:
        words = {w[0]: float(w[1:]) for w in line.split() if w[0] in "XYEF"}
        x1, y1 = words.get("X", x0), words.get("Y", y0)
        seconds = math.hypot(x1 - x0, y1 - y0) / (words["F"] / 60)
        assert words["F"] <= 2400 + 1e-6 and abs(words["E"]) / seconds <= slicer_rate * (1 + 1e-3)
        x0, y0 = x1, y1


def test_progress_bar_counts_every_move_and_costs_nothing_when_hidden(capsys):
    """Shown, the bar ends at the number of moves re-timed; hidden, the output is the same and
    tqdm is not even imported (a slicer plugin's run pays nothing for it)."""
    import os
    import subprocess
    import sys

    shown, report = retime_gcode(SQUARE, file="sq.gcode", progress=True)
    err = capsys.readouterr().err
    assert f"{report.moves}/{report.moves}" in err.splitlines()[-1] and "re-timing" in err
    hidden, _ = retime_gcode(SQUARE, file="sq.gcode", progress=False)
    assert hidden == shown and capsys.readouterr().err == ""
    code = ("import sys; from speedopt.retime import retime_gcode; "
            f"retime_gcode({SQUARE!r}, file='sq.gcode', progress=False); print('tqdm' in sys.modules)")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                         env={**os.environ, "PYTHONPATH": str(Path(__file__).parents[2])})
    assert res.returncode == 0 and res.stdout.strip() == "False", res.stderr
