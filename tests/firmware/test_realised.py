"""``retime --report``'s ``realised`` block: the written file replayed through Klipper's look-ahead."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from speedopt.cli import main
from speedopt.firmware import replay_lines
from speedopt.firmware.printer_cfg import read_printer_cfg
from speedopt.gcode.files import iter_lines
from speedopt.machine import reference_machine
from speedopt.retime import RetimeOptions, RetimeReport, retime_file
from speedopt.retime.realised import add_realised

DATA = Path(__file__).parents[1] / "data"


@pytest.fixture(scope="module")
def box_head(tmp_path_factory) -> Path:
    """The first 300 lines of the box fixture (PrusaSlicer): a skirt and part of the first layer."""
    path = tmp_path_factory.mktemp("realised") / "box-head.gcode"
    path.write_text("\n".join((DATA / "box-20mm.gcode").read_text().splitlines()[:300]) + "\n")
    return path


def test_retime_report_has_the_replay_of_the_written_file(box_head, tmp_path, capsys):
    out, rep = tmp_path / "out.gcode", tmp_path / "r.json"
    assert main(["retime", str(box_head), "--firmware", "klipper", "-o", str(out), "--report", str(rep),
                 "--jobs", "1"]) == 0
    assert "Klipper's look-ahead realises" in capsys.readouterr().out
    report = json.loads(rep.read_text())
    real = report["realised"]
    # The same replay of the file on disk, done separately (the printer.cfg defaults the output was
    # written for, its own prologue honoured): the block is that replay (the JSON rounds to 6
    # significant digits: up to 5e-6 relative; the library test below compares to 1e-9).
    direct = replay_lines(iter_lines(out), RetimeOptions().printer, reference_machine(), file=str(out))
    assert real["motion_time_s"] == pytest.approx(direct.motion_time_s, rel=6e-6)
    assert real["duration_s"] == pytest.approx(direct.duration_s, rel=6e-6)
    estimate = report["duration_s"] - report["by_feature"].get("retract", 0.0)
    assert real["estimate_motion_s"] == pytest.approx(estimate, rel=6e-6)
    assert 0.9 <= real["ratio_to_estimate"] <= 1.1
    assert real["peak_ratio"]["force"] <= 1.005
    assert set(real["time_above_s"]) == {"force", "power", "velocity", "acceleration"}
    assert all(v == 0.0 for v in real["time_above_s"].values())
    assert 0 < real["max_corner_jump_m_s"] < 1.0
    # printer.cfg's default max_velocity (500 mm/s) against the written F: counted, not hidden
    assert real["peak_feed_m_s"] > 0
    assert (real["moves_capped_by_max_velocity"] > 0) == (real["peak_feed_m_s"] > 0.5)
    # The printer the output is written for (--printer-cfg) is the printer replayed.
    cfg = tmp_path / "printer.cfg"
    cfg.write_text("[printer]\nkinematics: cartesian\nmax_velocity: 1500\nmax_accel: 4000\n")
    assert main(["retime", str(box_head), "--firmware", "klipper", "-o", str(out), "--report", str(rep),
                 "--jobs", "1", "--printer-cfg", str(cfg)]) == 0
    real = json.loads(rep.read_text())["realised"]
    direct = replay_lines(iter_lines(out), read_printer_cfg(cfg), reference_machine(), file=str(out))
    assert real["printer"]["max_velocity_m_s"] == 1.5 and real["printer"]["max_accel_m_s2"] == 4.0
    assert real["motion_time_s"] == pytest.approx(direct.motion_time_s, rel=6e-6)
    assert real["moves_capped_by_max_velocity"] == 0
    # Skipped on request; generic output gets no block by default.
    assert main(["retime", str(box_head), "--firmware", "klipper", "-o", str(out), "--report", str(rep),
                 "--jobs", "1", "--no-realised"]) == 0
    assert "realised" not in json.loads(rep.read_text())
    assert main(["retime", str(box_head), "--firmware", "generic", "-o", str(out), "--report", str(rep),
                 "--jobs", "1"]) == 0
    assert "realised" not in json.loads(rep.read_text())


def test_library_block_is_the_replay_of_the_output_file(box_head, tmp_path):
    out = tmp_path / "out.gcode"
    opts = RetimeOptions(firmware="klipper", jobs=1, progress=False)
    report = retime_file(box_head, out, options=opts)
    direct = replay_lines(iter_lines(out), opts.printer, opts.machine, file=str(out))
    assert math.isclose(report.realised["motion_time_s"], direct.motion_time_s, rel_tol=0, abs_tol=1e-9)
    assert math.isclose(report.realised["extrude_only_time_s"], direct.extrude_only_time_s, abs_tol=1e-9)
    assert report.as_json()["realised"]["ratio_to_estimate"] == pytest.approx(
        direct.motion_time_s / (report.duration_s - report.by_feature["retract"]), rel=1e-12)


def test_failed_replay_is_a_warning_not_an_error(tmp_path, capsys):
    # A written file whose motion leaves the machine's reach: the replay's drive states are not finite.
    far = tmp_path / "far.gcode"
    far.write_text("G1 X0 Y0 Z1 F6000\nG1 X5000 Y0\n")
    opts = RetimeOptions(firmware="klipper")
    report = RetimeReport.empty(opts)
    report.duration_s = 1.0
    assert not add_realised(report, far, opts)
    assert report.realised is None and "realised" not in report.as_json()
    assert "leaves the machine's reach" in report.warnings[-1]
    # Output that cannot be read back (a device): the command still succeeds, with a warning.
    rep = tmp_path / "r.json"
    src = tmp_path / "square.gcode"
    src.write_text("G21\nG90\nM83\nG1 X-10 Y-10 Z0.3 F6000\nG1 X10 Y-10 E1 F1800\nG1 X10 Y10 E1\n")
    assert main(["retime", str(src), "--firmware", "klipper", "-o", "/dev/null", "--report", str(rep)]) == 0
    report_json = json.loads(rep.read_text())
    assert "realised" not in report_json and any("realised" in w for w in report_json["warnings"])
    assert "warning" in capsys.readouterr().err
