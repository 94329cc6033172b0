"""printer.cfg: the look-ahead's settings read as Klipper reads them, and bad files named."""

from __future__ import annotations

import pytest

import speedopt.cli as cli
from speedopt.firmware.klipper import KlipperSettings
from speedopt.firmware.printer_cfg import PrinterConfigError, read_printer_cfg


def run_cli(capsys, argv: list) -> tuple[int, str, list[str]]:
    capsys.readouterr()
    code = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err.splitlines()

PRINTER = """\
[include macros.cfg]
[stepper_x]
max_velocity: 99   # not the toolhead's
[printer]
kinematics: none
max_velocity: 1500
max_accel = 20000  ; a comment
square_corner_velocity: 8
[extruder]
instant_corner_velocity: 2
max_extrude_only_velocity: 120
#*# <---------------------- SAVE_CONFIG ---------------------->
#*# DO NOT EDIT THIS BLOCK OR BELOW. The contents are auto-generated.
#*#
#*# [printer]
#*# max_accel = 25000
"""


def test_reads_printer_and_extruder_with_includes_and_saved_config(tmp_path):
    (tmp_path / "macros.cfg").write_text("[gcode_macro X]\ngcode:\n  G28\n[printer]\nminimum_cruise_ratio: 0.25\n")
    cfg = tmp_path / "printer.cfg"
    cfg.write_text(PRINTER)
    s = read_printer_cfg(str(cfg))
    assert (s.max_velocity, s.max_accel, s.square_corner_velocity) == (1500.0, 25000.0, 8.0)  # SAVE_CONFIG wins
    assert s.minimum_cruise_ratio == 0.25  # from the include
    assert (s.instant_corner_velocity, s.max_extrude_only_velocity) == (2.0, 120.0)
    assert s.max_extrude_only_accel is None and s.filament_diameter == KlipperSettings().filament_diameter


def test_old_accel_to_decel_is_converted_as_klipper_does(tmp_path):
    cfg = tmp_path / "printer.cfg"
    cfg.write_text("[printer]\nmax_accel: 4000\nmax_accel_to_decel: 1000\n")
    assert read_printer_cfg(str(cfg)).minimum_cruise_ratio == pytest.approx(0.75)


@pytest.mark.parametrize("text, where", [
    ("[printer]\nmax_velocity: fast\n", "[printer] max_velocity: 'fast' is not a number"),
    ("[printer]\nmax_accel: -5\n", "[printer] max_accel: '-5' must be a positive number"),
    ("max_accel: 5\n", "not a printer config"),
    ("[include missing.cfg]\n", "no such file"),
])
def test_bad_files_are_named(tmp_path, text, where):
    cfg = tmp_path / "printer.cfg"
    cfg.write_text(text)
    with pytest.raises(PrinterConfigError, match=where.replace("[", r"\[").replace("]", r"\]")):
        read_printer_cfg(str(cfg))


def test_cli_reads_the_printer_cfg_and_reports_a_broken_one(tmp_path, capsys):
    gcode = tmp_path / "a.gcode"
    gcode.write_text("G90\nG1 X0 Y0 Z0.3 F60000\nG1 X40 Y0 F60000\n")
    slow, fast = tmp_path / "slow.cfg", tmp_path / "fast.cfg"
    slow.write_text("[printer]\nmax_velocity: 50\nmax_accel: 20000\n")
    fast.write_text("[printer]\nmax_velocity: 800\nmax_accel: 20000\n")
    times = []
    for cfg in (slow, fast):
        code, out, err = run_cli(capsys, ["replay", gcode, "--printer-cfg", cfg, "--json"])
        assert code == 0, err
        times.append(float(out.split('"motion_time_s":')[1].split(",")[0]))
    assert times[0] > 5 * times[1]  # 40 mm at 50 mm/s against at up to 800 mm/s
    broken = tmp_path / "broken.cfg"
    broken.write_text("[printer]\nmax_velocity: x\n")
    code, _, err = run_cli(capsys, ["retime", gcode, "--firmware", "klipper", "--printer-cfg", broken,
                                    "-o", tmp_path / "o.gcode"])
    assert code == 2 and len(err) == 1 and "broken.cfg: [printer] max_velocity" in err[0], err
    assert not (tmp_path / "o.gcode").exists()
