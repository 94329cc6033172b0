"""Extrude-only moves (retractions) timed with the machine's ``[extruder]`` limits (issue 14,
deliverable 4): a rest-to-rest trapezoid at min(F, max_extrude_only_velocity) and
max_extrude_only_accel, as Klipper plans them; |E| / F without an ``[extruder]``."""

from __future__ import annotations

import math
import tomllib
from dataclasses import replace
from importlib import resources
from pathlib import Path

import pytest

from speedopt import MachineError, reference_machine
from speedopt.firmware.klipper import KlipperSettings, moves_from_items, plan
from speedopt.gcode import Move, parse_gcode, read_lines
from speedopt.machine import Extruder, load_machine, machine_from_dict
from speedopt.retime import retime_gcode
from speedopt.timing.travel import extrude_only_time, rest_time

DATA = Path(__file__).parents[1] / "data"
EXTRUDER = Extruder(max_velocity=0.05, max_accel=1.0)  # 50 mm/s, 1000 mm/s^2 of filament


def _reference_dict() -> dict:
    return tomllib.loads(resources.files("speedopt.machines").joinpath("reference.toml").read_text("utf-8"))


def test_triangle_when_too_short_to_reach_the_cruise():
    # 1 mm at 50 mm/s would need 2 x 1.25 mm to speed up and slow down: a triangle, 2 sqrt(d / a).
    assert extrude_only_time(-1e-3, 0.05, EXTRUDER) == pytest.approx(2 * math.sqrt(1e-3 / 1.0), rel=1e-12)
    assert rest_time(-1.0, 3000.0, EXTRUDER) == pytest.approx(0.0632455532, rel=1e-9)


def test_trapezoid_cruises_at_the_lower_of_f_and_the_extruders_speed():
    # 5 mm at F6000 (100 mm/s), capped at 50 mm/s: 0.05 s up over 1.25 mm, 2.5 mm of cruise in
    # 0.05 s, 0.05 s down over 1.25 mm: 0.15 s.
    assert rest_time(5.0, 6000.0, EXTRUDER) == pytest.approx(0.15, rel=1e-12)
    # Below the cap F rules: 5 mm at F1200 (20 mm/s): ramps of 0.02 s over 0.2 mm each, 4.6 mm at 20 mm/s.
    assert rest_time(5.0, 1200.0, EXTRUDER) == pytest.approx(0.02 + 4.6 / 20 + 0.02, rel=1e-12)
    # Triangle and trapezoid meet where the move just reaches its cruise (2.5 mm at 50 mm/s: 0.1 s).
    assert rest_time(2.5, 3000.0, EXTRUDER) == pytest.approx(0.1, rel=1e-12)
    assert rest_time(2.5 * (1 - 1e-9), 3000.0, EXTRUDER) == pytest.approx(0.1, rel=1e-8)


def test_without_an_extruder_the_time_f_implies():
    assert rest_time(5.0, 6000.0) == pytest.approx(0.05, rel=1e-12)
    assert extrude_only_time(5e-3, 0.1, None) == pytest.approx(0.05, rel=1e-12)
    assert rest_time(0.0, 6000.0, EXTRUDER) == 0.0


def test_the_rule_is_klippers_plan_of_extrude_only_moves():
    """The estimate's E-only time is what Klipper's planner (speedopt.firmware.klipper, checked against
    klippy) makes of the same moves with its default printer.cfg, which the reference [extruder] states."""
    lines = ["G90", "M83", "G1 E-0.8 F2400", "G1 E0.8 F2400", "G1 E-5 F9000", "G1 E5 F1800", "G1 E-2 F12000"]
    klipper = plan(moves_from_items(parse_gcode(lines), KlipperSettings())).duration
    ours = sum(rest_time(m.e_delta, m.feed, reference_machine().extruder)
               for m in parse_gcode(lines) if isinstance(m, Move))
    assert ours == pytest.approx(klipper, rel=1e-5)  # the file's values are Klipper's rounded to 0.01
    assert ours > 1.5 * sum(abs(e) / f * 60 for e, f in ((0.8, 2400), (0.8, 2400), (5, 9000), (5, 1800), (2, 12000)))


def test_reference_extruder_is_klippers_default_in_si():
    ext, klipper = reference_machine().extruder, KlipperSettings()
    assert ext is not None
    assert ext.max_velocity == pytest.approx(klipper.extrude_only_velocity * 1e-3, rel=1e-4)
    assert ext.max_accel == pytest.approx(klipper.extrude_only_accel * 1e-3, rel=1e-4)


def test_extruder_section_is_optional_and_checked(tmp_path):
    d = _reference_dict()
    del d["extruder"]
    assert machine_from_dict(d, "m.toml").extruder is None
    for edit, words in (
            (lambda t: t.__setitem__("max_extrude_only_accel", 0),
             "[extruder] max_extrude_only_accel: must be between 0.01 and 1e+08 mm/s^2, got 0"),
            (lambda t: t.__setitem__("max_extrude_only_velocity", -5), "[extruder] max_extrude_only_velocity: must be"),
            (lambda t: t.__setitem__("max_extrude_only_velocity", "fast"), "must be a number"),
            (lambda t: t.pop("max_extrude_only_velocity"), "[extruder] max_extrude_only_velocity: missing key"),
            (lambda t: t.__setitem__("max_extrude_only_acel", 800), "did you mean 'max_extrude_only_accel'")):
        d = _reference_dict()
        edit(d["extruder"])
        with pytest.raises(MachineError) as err:
            machine_from_dict(d, "m.toml")
        assert str(err.value).startswith("m.toml: ") and words in str(err.value), str(err.value)
    text = resources.files("speedopt.machines").joinpath("reference.toml").read_text("utf-8")
    bad = tmp_path / "mine.toml"
    bad.write_text(text.replace("max_extrude_only_accel = 798.24", "max_extrude_only_accel = 1e-300"))
    with pytest.raises(MachineError, match=r"mine\.toml: \[extruder\] max_extrude_only_accel: must be between"):
        load_machine(bad)
    bad.write_text(text.replace("[extruder]\n", "extruder = 5\n[extruder_]\n"))
    with pytest.raises(MachineError, match=r"mine\.toml: "):
        load_machine(bad)


def test_a_retimed_file_counts_its_retractions_with_the_extruder():
    """The box's first layers re-timed with and without the [extruder]: only the retract time
    changes, by the trapezoids' time over |E| / F, and the written time line follows it."""
    lines = read_lines(DATA / "box-20mm.gcode")[:1100]
    machine = reference_machine()
    out, report = retime_gcode(lines, machine, file="box.gcode")
    out0, report0 = retime_gcode(lines, replace(machine, extruder=None), file="box.gcode")
    retracts = [m for m in parse_gcode(lines) if isinstance(m, Move) and m.kind == "retract"]
    assert report.retractions == len(retracts) > 5
    ext = machine.extruder
    by_hand = 0.0
    for m in retracts:  # the rule written out once more: triangle or trapezoid, in mm and mm/s
        d, v, a = abs(m.e_delta), min(m.feed / 60, ext.max_velocity * 1e3), ext.max_accel * 1e3
        by_hand += (d / v + v / a if d * a >= v * v else 2 * math.sqrt(d / a)) - d / (m.feed / 60)
    assert by_hand > 0.01 * len(retracts)  # the acceleration costs something on every retraction
    assert report.by_feature["retract"] - report0.by_feature["retract"] == pytest.approx(by_hand, rel=1e-9)
    assert report.duration_s - report0.duration_s == pytest.approx(by_hand, rel=1e-6)
    for feature, seconds in report0.by_feature.items():
        if feature != "retract":
            assert report.by_feature[feature] == pytest.approx(seconds, rel=1e-12), feature
    # The moves are written as before (an E-only line stays as it is); only the time line differs.
    def written(lines: list[str]) -> list[tuple]:
        return [(m.start, m.end, m.feed, m.e_delta) for m in parse_gcode(lines) if isinstance(m, Move)]
    assert written(out) == written(out0)
