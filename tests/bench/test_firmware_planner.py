"""The firmware-style baseline planner of the benchmarks keeps its own rules (so the baseline is fair)."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # benchmarks/ is not installed with the package

from benchmarks.planners.firmware import (
    FirmwareSettings,
    MoveList,
    firmware_law,
    junction_v2,
    moves_of_blended,
    moves_of_smooth,
    plan,
)
from speedopt.gcode import chains, parse_gcode, read_gcode
from speedopt.paths import paper_helix
from speedopt.paths.blend import blend_corners

BOX = Path(__file__).parents[1] / "data" / "box-20mm.gcode"


def _square(side_mm: float = 20.0, feed: float = 6000.0) -> str:
    return "\n".join([f"G1 X0 Y0 Z1 F{feed}", "G1 X0 Y0 E0.1", f"G1 X{side_mm} Y0 E1", f"G1 X{side_mm} Y{side_mm} E2",
                      f"G1 X0 Y{side_mm} E3", "G1 X0 Y0 E4", f"G1 X{side_mm / 2} Y{side_mm / 2} E5"])


def _path(text: str):
    moves = next(c for kind, c in chains(parse_gcode(text.splitlines())) if kind == "print")
    return blend_corners(moves)


def test_square_corner_speed_is_scv():
    # Klipper's definition: a 90-degree corner is taken at exactly the square-corner velocity.
    s = FirmwareSettings(accel=3.0, scv=0.005)
    d1, d2 = np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]])
    v2 = junction_v2(d1, d2, np.array([1.0]), np.array([1.0]), s)
    assert math.sqrt(v2[0]) == pytest.approx(0.005, rel=1e-12)
    # Straight on is unlimited, a reversal stops, a gentle bend is faster than a square corner.
    ahead = junction_v2(d1, d1, np.array([1.0]), np.array([1.0]), s)
    back = junction_v2(d1, -d1, np.array([1.0]), np.array([1.0]), s)
    bend = junction_v2(d1, np.array([[math.cos(0.3), math.sin(0.3), 0]]), np.array([1.0]), np.array([1.0]), s)
    assert np.isinf(ahead[0]) and back[0] == pytest.approx(0.0, abs=1e-15) and bend[0] > v2[0]


def test_centripetal_rule_on_a_segmented_circle():
    # Klipper's "approximated centripetal velocity": on short chords of a circle v^2 -> accel * r.
    r, a = 0.05, 2.0
    s = FirmwareSettings(accel=a, scv=1.0)  # large scv: the centripetal cap binds
    dphi = 1e-3 / r
    d1 = np.array([[0.0, 1.0, 0]])
    d2 = np.array([[-math.sin(dphi), math.cos(dphi), 0]])
    chord = 2 * r * math.sin(dphi / 2)
    v2 = junction_v2(d1, d2, np.array([chord]), np.array([chord]), s)
    assert v2[0] == pytest.approx(a * r, rel=1e-3)


def _check_plan(p, moves: MoveList):
    a = p.settings.accel
    # Each move: entry, cruise and exit speeds consistent with constant +-accel and its length.
    d_acc = (p.v_cruise**2 - p.v_entry**2) / (2 * a)
    d_dec = (p.v_cruise**2 - p.v_exit**2) / (2 * a)
    assert np.all(d_acc + d_dec <= moves.length * (1 + 1e-9) + 1e-15)
    assert np.all(p.v_cruise <= np.minimum(moves.cap, p.settings.max_velocity or np.inf) * (1 + 1e-12))
    # Junction speeds: continuous, within the junction rule, rest at both ends.
    assert p.v_entry[0] == 0 and p.v_exit[-1] == 0
    np.testing.assert_allclose(p.v_exit[:-1], p.v_entry[1:], rtol=0, atol=1e-15)
    assert np.all(p.v_entry**2 <= p.junction_limit_v2[:-1] * (1 + 1e-9) + 1e-18)


def test_plan_on_a_square_keeps_its_rules_and_covers_the_path():
    path = _path(_square())
    moves = moves_of_blended(path)
    st = FirmwareSettings(accel=3.0, scv=0.005)
    p = plan(moves, st)
    _check_plan(p, moves)
    assert np.allclose(p.v_entry[1:4], 0.005)  # the three square corners
    assert p.v_cruise.max() == pytest.approx(0.1)  # F6000 = 100 mm/s reached on 20 mm sides
    law = firmware_law(path, st)
    t = law.check_times(2000)
    s, sd, sdd = law.state(t)
    assert law.duration == pytest.approx(p.duration, rel=1e-12)
    assert s[0] == 0 and s[-1] == pytest.approx(path.length, rel=1e-12)
    assert np.all(np.diff(s) >= -1e-15) and np.all(sd >= -1e-15)
    assert np.abs(sdd).max() == pytest.approx(st.accel)
    # s(t) integrates sd(t): the law covers the path in the time it claims.
    assert np.trapezoid(sd, t) == pytest.approx(path.length, rel=1e-4)
    # time_at inverts state.
    np.testing.assert_allclose(law.state(law.time_at(s))[0], s, atol=1e-12)


def test_triangle_profile_on_a_short_move():
    moves = MoveList(np.array([1e-3]), np.array([[1.0, 0, 0]]), np.array([[1.0, 0, 0]]), np.array([1.0]),
                     np.array([0.0]))
    p = plan(moves, FirmwareSettings(accel=2.0))
    # Peak of a rest-to-rest triangle: v = sqrt(a L), time 2 sqrt(L / a).
    assert p.v_cruise[0] == pytest.approx(math.sqrt(2.0 * 1e-3))
    assert p.duration == pytest.approx(2 * math.sqrt(1e-3 / 2.0))


def test_box_chains_and_helix_plans_are_consistent():
    box = [c for kind, c in chains(read_gcode(BOX)) if kind == "print"][:6]
    for st in (FirmwareSettings(accel=3.0, scv=0.005), FirmwareSettings(accel=0.5, scv=0.002)):
        for c in box:
            path = blend_corners(c)
            moves = moves_of_blended(path)
            _check_plan(plan(moves, st), moves)
    helix = paper_helix()
    moves = moves_of_smooth(helix, 1e-3)
    st = FirmwareSettings(accel=2.0, scv=0.005, max_velocity=5.0)
    p = plan(moves, st)
    _check_plan(p, moves)
    # Away from the ends the helix junctions are at the centripetal speed sqrt(accel * r) (r = 50 mm);
    # between them a 1 mm piece speeds up by at most v^2 + accel * length.
    mid = len(p.v_entry) // 2
    assert p.v_entry[mid] == pytest.approx(math.sqrt(2.0 * 0.05), rel=1e-3)
    assert p.v_cruise[mid] ** 2 <= p.v_entry[mid] ** 2 + 2.0 * moves.length[mid] * (1 + 1e-9)
