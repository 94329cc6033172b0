"""G-code reader and writer: fixtures, modes, arcs, errors, re-timed round trip."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest

from speedopt.gcode import (
    GcodeError,
    Move,
    Passthrough,
    RetimedWriter,
    atomic_write_lines,
    parse_gcode,
    read_gcode,
    slicer_estimate,
)

DATA = Path(__file__).parents[1] / "data"
FIXTURES = ["box-20mm.gcode", "paper-cylinder-solid.gcode", "paper-cylinder-vase.gcode"]



def write_retimed(items, timing, header=()):
    """The parsed stream re-emitted by one RetimedWriter, ``timing[line]`` = feed pieces."""
    yield from header
    writer = RetimedWriter()
    for item in items:
        yield from writer.lines(item, None if isinstance(item, Passthrough) else timing.get(item.line))

def moves_of(text: str, file: str | None = "t.gcode") -> list[Move]:
    return [m for m in parse_gcode(text.splitlines(), file) if isinstance(m, Move)]


def simple_positive_e(path: Path) -> float:
    """Independent sum of positive E increments: absolute E (M82) with G92 E resets only."""
    e, total = 0.0, 0.0
    for line in path.read_text().splitlines():
        code = line.split(";", 1)[0]
        m = re.search(r"\bE([-+]?[\d.]+)", code)
        if code.startswith("G92") and m:
            e = float(m.group(1))
        elif code.startswith(("G1 ", "G0 ")) and m:
            new = float(m.group(1))
            total += max(new - e, 0.0)
            e = new
    return total


@pytest.mark.parametrize("name", FIXTURES)
def test_fixture_parses_and_e_matches(name):
    path = DATA / name
    items = list(read_gcode(path))
    assert len(items) == len(path.read_text().splitlines())
    assert [it.line for it in items] == list(range(1, len(items) + 1))
    moves = [m for m in items if isinstance(m, Move)]
    e_pos = sum(m.e_delta for m in moves if m.e_delta > 0)
    assert e_pos == pytest.approx(simple_positive_e(path), abs=1e-6)
    assert {m.kind for m in moves} == {"extrude", "travel", "retract"}
    for it in items:
        if isinstance(it, Passthrough):
            continue
        assert (it.kind == "retract") == (it.is_zero_length and it.e_delta != 0)


def test_box_spot_checks():
    items = list(read_gcode(DATA / "box-20mm.gcode"))
    retract = items[28 - 1]
    assert isinstance(retract, Move) and retract.line == 28 and retract.text == "G1 E-2 F2400"
    assert retract.kind == "retract" and retract.e_delta == pytest.approx(-2.0) and retract.feed == 2400
    m = items[80 - 1]
    assert m.text == "G1 X9.65 Y-9.65 E16.41985" and m.kind == "extrude"
    assert m.feature == "External perimeter" and m.feed == 1800
    assert m.start == pytest.approx((-9.65e-3, -9.65e-3, 0.35e-3))
    assert m.end == pytest.approx((9.65e-3, -9.65e-3, 0.35e-3))
    assert m.layer == 1 and m.layer_z == pytest.approx(0.35e-3)
    features = {it.feature for it in items if isinstance(it, Move)}
    assert {"Skirt/Brim", "Perimeter", "External perimeter", "Internal infill", "Solid infill",
            "Top solid infill", "Bridge infill", "Custom"} == features
    passthrough = [it for it in items if isinstance(it, Passthrough)]
    assert any(p.command == "G28" for p in passthrough) and any(p.command == "M104" for p in passthrough)


@pytest.mark.parametrize("name,seconds", [("paper-cylinder-vase.gcode", 8 * 60 + 28),
                                          ("box-20mm.gcode", 19 * 60 + 8),
                                          ("paper-cylinder-solid.gcode", 3600 + 26 * 60 + 16)])
def test_slicer_estimate(name, seconds):
    with open(DATA / name) as f:
        assert slicer_estimate(f) == seconds


def test_slicer_estimate_other_slicers():
    assert slicer_estimate([";FLAVOR:Marlin", ";TIME:1234", "G1 X1"]) == 1234
    assert slicer_estimate(["; model printing time: 22m 27s; total estimated time: 28m 39s"]) == 28 * 60 + 39
    assert slicer_estimate(["; estimated printing time (normal mode) = 1d 2h 3m 4s"]) == 93784
    assert slicer_estimate(["G1 X1"]) is None


def test_inches_and_modal_feed():
    ms = moves_of("G20\nG1 X1 Y2 Z0.5 F10\nG21\nG1 X10\n")
    assert ms[0].end == pytest.approx((0.0254, 0.0508, 0.0127))
    assert ms[0].feed == pytest.approx(254.0) and ms[0].inches
    assert ms[1].end == pytest.approx((0.010, 0.0508, 0.0127))
    assert ms[1].feed == pytest.approx(254.0)  # F persists (in mm/min)


def test_relative_absolute_switching():
    ms = moves_of("G92 X1 Y1 Z1 E0\nG91\nG1 X1 E1\nG1 X1 E1\nM82\nG1 X1 E5\nG90\nG1 X0 E6\nM83\nG1 X1 E0.5\n"
                  "G91\nG1 Y1 E2\n")
    # G92 X1 Y1 Z1 at the machine origin: file coordinates are the machine's plus 1 mm
    ends = [tuple(round(v * 1e3, 9) for v in m.end) for m in ms]
    assert ends == [(1, 0, 0), (2, 0, 0), (3, 0, 0), (-1, 0, 0), (0, 0, 0), (0, 1, 0)]
    assert [m.e_delta for m in ms] == pytest.approx([1, 1, 3, 1, 0.5, 2])
    assert [m.relative_e for m in ms] == [True, True, False, False, True, True]
    assert ms[0].start == pytest.approx((0.0, 0.0, 0.0)) and ms[0].origin == pytest.approx((-1e-3, -1e-3, -1e-3))


def test_origin_and_g92_and_a_axis():
    ms = moves_of("G1 X5 F600\nG92 X0 A0\nG1 X1 A90 E1\nG1 A180\n")
    assert ms[0].start == (0.0, 0.0, 0.0)
    # G92 X0 at x = 5 mm: the machine does not move, X1 is then 6 mm (Marlin and Klipper)
    assert ms[1].start[0] == pytest.approx(5e-3) and ms[1].end[0] == pytest.approx(6e-3)
    assert ms[1].theta_end == pytest.approx(math.pi / 2) and ms[1].kind == "extrude"
    assert ms[2].kind == "travel" and not ms[2].is_zero_length and ms[2].theta_end == pytest.approx(math.pi)


def test_zero_length_moves():
    ms = moves_of("G1 X1 F600\nG1 F1800\nG1 E-1\nG1 E1\n")
    assert ms[1].is_zero_length and ms[1].kind == "travel" and ms[1].feed == 1800
    assert ms[2].kind == "retract" and ms[3].kind == "retract"


def _arc_xy(m: Move, f: float) -> np.ndarray:
    from speedopt.gcode.writer import _position
    return np.array(_position(m, f)[:2])


@pytest.mark.parametrize("text,center,cw", [
    ("G1 X10 Y0\nG3 X0 Y10 I-10 J0 E1", (0, 0), False),
    ("G1 X10 Y0\nG2 X0 Y-10 I-10 J0 E1", (0, 0), True),
    ("G1 X10 Y0\nG3 X0 Y10 R10 E1", (0, 0), False),
    ("G1 X10 Y0\nG3 X0 Y10 R-10 E1", (10, 10), False),
    ("G1 X10 Y0\nG2 X0 Y10 R10 E1", (10, 10), True),
    ("G1 X10 Y0\nG2 X0 Y10 R-10 E1", (0, 0), True),
])
def test_arcs(text, center, cw):
    m = moves_of(text)[1]
    assert m.arc is not None and m.arc[1] == cw
    assert m.arc[0] == pytest.approx((center[0] * 1e-3, center[1] * 1e-3), abs=1e-12)
    assert m.end == pytest.approx((0.0, (-10e-3 if "Y-10" in text else 10e-3), 0.0))


def test_full_circle_and_helix():
    from speedopt.gcode.reader import arc_sweep
    m = moves_of("G1 X10 Y0 Z1\nG2 X10 Y0 Z3 I-10 J0 E2")[1]
    assert arc_sweep(m.start, m.end, m.arc[0], m.arc[1]) == pytest.approx(-2 * math.pi)
    assert m.start[2] == pytest.approx(1e-3) and m.end[2] == pytest.approx(3e-3) and m.e_delta == 2
    half = moves_of("G1 X10 Y0 Z0\nG3 X-10 Y0 Z2 I-10 J0")[1]
    from speedopt.gcode.writer import _position
    x, y, z, _ = _position(half, 0.5)
    assert (x, y, z) == pytest.approx((0.0, 10.0, 1.0), abs=1e-9)


@pytest.mark.parametrize("text,line,fragment", [
    ("G1 X1\nG1 Xnan Y0\n", 2, "X value 'nan' is not a finite number"),
    ("G1 X1\n\nG1 Y-inf\n", 3, "not a finite number"),
    ("G1 X1e308\n", 1, "out of range"),
    ("G1 X2000000\n", 1, "out of range"),
    ("G1 X1.2.3\n", 1, "not a number"),
    ("G1 X\n", 1, "no number"),
    ("G1 X1 Y2\nG1 X\x00\x01\x02\n", 2, "NUL"),
    ("G1 X1\x07\x1b[\n", 1, "binary junk"),
    ("G1 X10 Y0\nG3 X0 Y11 I-10 J0\n", 2, "radius inconsistent"),
    ("G1 X10 Y0\nG3 X0 Y40 R10\n", 2, "radius inconsistent"),
    ("G1 X10 Y0\nG3 X0 Y10\n", 2, "needs I/J or R"),
])
def test_errors(text, line, fragment):
    with pytest.raises(GcodeError) as info:
        list(parse_gcode(text.splitlines(), "bad.gcode"))
    err = info.value
    assert err.line == line and err.file == "bad.gcode"
    assert str(err).startswith(f"bad.gcode:{line}: ") and fragment in str(err)
    assert isinstance(err, ValueError)


def test_comments_are_fine():
    items = list(parse_gcode(["; just a comment", "", "   ", "(paren comment)", "G1 X1 (inline) Y2 ; tail"]))
    assert [type(i).__name__ for i in items] == ["Passthrough"] * 4 + ["Move"]
    assert items[-1].end == pytest.approx((1e-3, 2e-3, 0.0))


def test_read_gcode_bad_utf8(tmp_path):
    p = tmp_path / "junk.gcode"
    p.write_bytes(b"G1 X1\n; ok\nG1 X2 \xff\xfe\n")
    with pytest.raises(GcodeError) as info:
        list(read_gcode(p))
    assert info.value.line == 3 and "junk.gcode" in str(info.value)


def _position_sequence(items) -> list[tuple]:
    return [tuple(round(v * 1e6) for v in m.end) for m in items if isinstance(m, Move)]


def test_round_trip_retimed():
    src = DATA / "box-20mm.gcode"
    items = list(read_gcode(src))
    moves = [m for m in items if isinstance(m, Move)]
    timing = {}
    for k, m in enumerate(moves):
        if k % 3 == 0:
            timing[m.line] = [(1 / 3, 1000.0 + k), (2 / 3, 1500.5), (1.0, 1200.0)]
        elif k % 3 == 1:
            timing[m.line] = [(1.0, 900.0)]
    out = list(write_retimed(items, timing, ["; re-timed by speedopt"]))
    assert out[0] == "; re-timed by speedopt"
    again = list(parse_gcode(out[1:], "out.gcode"))
    new_moves = [m for m in again if isinstance(m, Move)]
    assert new_moves[-1].end == moves[-1].end
    e_old = sum(m.e_delta for m in moves if m.e_delta > 0)
    e_new = sum(m.e_delta for m in new_moves if m.e_delta > 0)
    assert e_new == pytest.approx(e_old, abs=1e-4)
    # Every original move end is reached, in order.
    ends_new = iter(_position_sequence(again))
    assert all(any(p == q for q in ends_new) for p in _position_sequence(items))
    # Passthrough lines are kept verbatim and in order.
    assert [p.text for p in again if isinstance(p, Passthrough)] == \
        [p.text for p in items if isinstance(p, Passthrough)]
    # Feeds as given; untouched moves keep their own modal feed.
    by_text = iter(new_moves)
    for m in moves:
        if m.line in timing:
            for _, feed in timing[m.line]:
                assert next(by_text).feed == pytest.approx(feed)
        else:
            assert next(by_text).feed == pytest.approx(m.feed)


def test_round_trip_relative_arcs_and_comments():
    text = ("G21\nG91\nM83\nG1 X10 Y0 E1 F600 ; go\nG3 X-10 Y10 I-10 J0 E2 ; arc\nG90\nM82\nG92 E0\n"
            "G1 X5 E0.33333 ; abs\nG1 A30 E0.5\n")
    items = list(parse_gcode(text.splitlines(), "r.gcode"))
    moves = [m for m in items if isinstance(m, Move)]
    timing = {m.line: [(0.25, 100.0), (0.5, 200.0), (1.0, 300.0)] for m in moves}
    out = list(write_retimed(items, timing, []))
    assert sum(1 for line in out if line.startswith("G1")) == 12
    assert "; go" in out[3] and "; arc" in out[6]
    assert "G3" not in "\n".join(out)
    new = [m for m in parse_gcode(out) if isinstance(m, Move)]
    for k, m in enumerate(moves):
        assert new[3 * k + 2].end == pytest.approx(m.end, abs=1e-9)
        assert new[3 * k + 2].theta_end == pytest.approx(m.theta_end, abs=1e-6)
        assert sum(n.e_delta for n in new[3 * k:3 * k + 3]) == pytest.approx(m.e_delta, abs=1e-5)
    arc_pts = [n.end for n in new[3:6]]
    for p in arc_pts:  # pieces of the arc are on its circle, centre (0, 0) mm
        assert math.hypot(p[0], p[1]) == pytest.approx(10e-3, abs=1e-6)
    assert out[-1].split()[-2] == "E0.5"  # absolute E: last piece keeps the original string


def test_verbatim_move_gets_modal_feed_back():
    text = "G1 X1 F600\nG1 X2\nG1 X3\n"
    items = list(parse_gcode(text.splitlines()))
    out = list(write_retimed(items, {2: [(1.0, 1234.0)]}))
    assert out == ["G1 X1 F600", "G1 X2 F1234.0", "G1 X3 F600.0"]


def test_atomic_write_lines(tmp_path):
    target = tmp_path / "out.gcode"
    target.write_text("original\n")

    def broken():
        yield "G1 X1"
        raise RuntimeError("midway")

    with pytest.raises(RuntimeError):
        atomic_write_lines(target, broken())
    assert target.read_text() == "original\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.gcode"]
    atomic_write_lines(target, ["G1 X1", "G1 X2"])
    assert target.read_text() == "G1 X1\nG1 X2\n"


def test_line_numbers_checksums_and_passthrough_commands():
    items = list(parse_gcode(["N10 G1 X1 Y2 F600*71", "M117 Hello: world (1)", "T0", "G4 P100", "G90 G21"]))
    assert isinstance(items[0], Move) and items[0].end == pytest.approx((1e-3, 2e-3, 0.0))
    assert [p.command for p in items[1:]] == ["M117", "T0", "G4", "G90"]


def test_inch_round_trip():
    items = list(parse_gcode(["G20", "M83", "G1 X1 Y1 F10", "G1 X2 Y1.5 E0.1"]))
    timing = {4: [(0.5, 254.0), (1.0, 508.0)]}
    out = list(write_retimed(items, timing))
    assert out[-2:] == ["G1 X1.5000 Y1.2500 E0.05000 F10.00", "G1 X2 Y1.5 E0.05000 F20.00"]
    new = [m for m in parse_gcode(out) if isinstance(m, Move)]
    assert new[-1].end == pytest.approx((2 * 0.0254, 1.5 * 0.0254, 0.0))
    assert [m.feed for m in new[-2:]] == pytest.approx([254.0, 508.0])


def test_full_circle_arc_is_a_move():
    """G2/G3 ending where it starts is a full circle: it prints, it is not an E-only retraction."""
    items = list(parse_gcode(["G21", "G90", "M82", "G92 E0", "G1 X10 Y0 Z0.2 F1200", "G2 X10 Y0 I-10 J0 E5"],
                             "circle.gcode"))
    circle = [i for i in items if isinstance(i, Move)][-1]
    assert circle.kind == "extrude" and not circle.is_zero_length


# --- commands the reader does not interpret pass through byte for byte -------------------------

UNPARSED = [
    ("M204 P1000 R1000 T1500", "M204"),
    ("M205 S0 T0", "M205"),
    ("M104 S210 T1", "M104"),
    ("M84 X Y E ;Disable all steppers but Z", "M84"),
    ("G28 X Y", "G28"),
    ("N3 M84 X Y E*99", "M84"),
    ("G29.1 Z", "G29.1"),
    ("PRINT_START BED=60 EXTRUDER=200", "PRINT_START"),
    ("SET_PRESSURE_ADVANCE ADVANCE=0.04", "SET_PRESSURE_ADVANCE"),
    ("EXCLUDE_OBJECT_DEFINE NAME='Shape Box id:0' CENTER=10,10 POLYGON=[[0,0],[20,0],[20,20]]",
     "EXCLUDE_OBJECT_DEFINE"),
    ("exclude_object_start NAME=box", "EXCLUDE_OBJECT_START"),
    ('RESPOND MSG="hello world"', "RESPOND"),
    ("PAUSE", "PAUSE"),
]


@pytest.mark.parametrize("line, command", UNPARSED)
def test_unparsed_commands_pass_through(line, command):
    """Not a motion command: no word of it is read, it keeps its bytes and names its command (so
    that a chain ends at it unless the command is known to be harmless)."""
    items = list(parse_gcode(["G1 X1 Y1 F600", line, "G1 X2 Y1"], "p.gcode"))
    assert isinstance(items[1], Passthrough) and items[1].text == line and items[1].command == command
    assert items[2].start == pytest.approx((1e-3, 1e-3, 0.0))  # the position is untouched
    out = list(write_retimed(items, {1: [(0.5, 900.0), (1.0, 1200.0)], 3: [(1.0, 1500.0)]}))
    assert out[2] == line


def test_checksummed_moves_are_parsed_and_rewritten_without_a_stale_checksum():
    items = list(parse_gcode(["N1 G1 X1 Y2 F600*71", "N2 G1 X3*40", "N3 G1 X4*41"]))
    assert [m.end[0] for m in items] == pytest.approx([1e-3, 3e-3, 4e-3])
    out = list(write_retimed(items, {2: [(1.0, 1200.0)]}))
    assert out[0] == "N1 G1 X1 Y2 F600*71"  # verbatim
    assert "*" not in out[1] and "*" not in out[2] and out[2].endswith("F600.0")  # F added: no stale checksum
    assert [m.end[0] for m in parse_gcode(out)] == pytest.approx([1e-3, 3e-3, 4e-3])


@pytest.mark.parametrize("text, fragment", [
    ("hello world", "not a number"),  # not NAME KEY=VALUE: still junk
    ("X10 Y10", "without a G, M or T command"),
    ("G1 X", "no number"),
    ("G1 G28 X1", "more than one command"),
])
def test_junk_is_still_an_error(text, fragment):
    with pytest.raises(GcodeError, match=fragment):
        list(parse_gcode([text], "bad.gcode"))


@pytest.mark.parametrize("name", ["m204-travel-accel", "m84-bare-axes", "klipper-macro"])
def test_pass_through_reproducers_retime(tmp_path, name):
    """The issue-17 reproducers: re-timed (exit 0), every non-move line kept byte for byte."""
    from speedopt.cli import main as cli_main

    src = DATA / "repro" / f"{name}.gcode"
    out = tmp_path / "out.gcode"
    assert cli_main(["retime", str(src), "-o", str(out), "--jobs", "1"]) == 0
    kept = [line for line in src.read_text().splitlines() if not line.startswith("G1 ")]
    written = out.read_text().splitlines()
    assert all(line in written for line in kept)
    e_in = sum(m.e_delta for m in read_gcode(src) if isinstance(m, Move))
    e_out = sum(m.e_delta for m in read_gcode(out) if isinstance(m, Move))
    assert e_out == pytest.approx(e_in, abs=1e-9)


def test_g92_renames_the_position_without_moving_the_machine():
    """Marlin/Klipper G92: the machine stays put and later coordinates count from the new origin,
    so ``G1 X50; G92 X0; G1 X30`` ends at machine x = 80 mm; the writer writes file coordinates."""
    lines = ["G21", "G90", "M83", "G1 X50 Y5 F3000", "G92 X0 Y0", "G1 X30 E1", "G1 X30 Y10 E1"]
    moves = [m for m in parse_gcode(lines) if isinstance(m, Move)]
    assert moves[1].start == pytest.approx((0.050, 0.005, 0.0)) and moves[1].end == pytest.approx((0.080, 0.005, 0.0))
    assert moves[2].end == pytest.approx((0.080, 0.015, 0.0))
    out = list(write_retimed(parse_gcode(lines), {6: [(0.5, 1000.0), (1.0, 2000.0)]}))
    assert out[5].startswith("G1 X15.000 E0.50000") and out[6].startswith("G1 X30 E0.50000")
    again = [m for m in parse_gcode(out) if isinstance(m, Move)]
    assert again[2].end == pytest.approx(moves[1].end) and again[-1].end == pytest.approx(moves[2].end)


def test_split_relative_moves_keep_every_digit():
    """A G91 move written in pieces: the last piece is the exact remainder, so the end position
    and the extrusion of a long relative file do not drift (here moves with 5 decimals)."""
    lines = ["G21", "G91", "M83"] + [f"G1 X{2.00049 if k % 2 == 0 else -1.99951} Y0.00049 E0.123456"
                                     for k in range(80)]
    moves = [m for m in parse_gcode(lines) if isinstance(m, Move)]
    timing = {m.line: [(0.3, 1000.0), (0.7, 1200.0), (1.0, 900.0)] for m in moves}
    again = [m for m in parse_gcode(list(write_retimed(parse_gcode(lines), timing))) if isinstance(m, Move)]
    assert len(again) == 3 * len(moves)
    assert again[-1].end == pytest.approx(moves[-1].end, abs=1e-12)
    assert sum(m.e_delta for m in again) == pytest.approx(sum(m.e_delta for m in moves), abs=1e-9)


@pytest.mark.parametrize("line, fragment", [
    ("G1 X" + "0" * 3000 + "1.5 Q1", "unsupported word Q"),
    ("G1 X" + "1" * 3000 + " Q1", "out of range|not a finite number"),
    ("G1" + " X1.5" * 500 + " X", "word X has no number"),
    ("G1 X" + "9" * 400 + ".5", "out of range|not a finite number"),
])
def test_nearly_plain_moves_take_the_general_parser(line, fragment):
    """A line that starts like a plain move but is not one (a bad last word, a huge number) gets
    the general parser's error (the plain-move pattern rejects it at once, long numbers and all)."""
    with pytest.raises(GcodeError, match=fragment):
        list(parse_gcode([line], "near.gcode"))


def _general_form(line: str) -> str:
    """The same line in lower case: the fast paths (plain G0/G1, passed-through M/G/T) take only
    upper case, so this form goes through the word tokenizer and the general move arithmetic."""
    code, comment = line.split(";", 1) if ";" in line else (line, None)
    return code.lower() + ("" if comment is None else ";" + comment)


@pytest.mark.parametrize("text", [
    "G21\nG90\nM82\nG1 X10 Y-3.5 Z.3 E1.25 F1800\nG1 X12.125 E1.5\nG0 Z5 F9000\nG1 E0.5 F2100\nG1 F600\n"
    "G92 E0\nG1 X-0.000 Y0 E.02\nG92 X5 Y5 Z1\nG1 X6 Y7 E1 ; comment\nG1 X6 Y7\nM204 S3000\nT0\nG1 X999999.5",
    "G91\nG1 X1 Y1 E.1 F1200\nM83\nG1 Z.2 X-1 Y2 E.05\nG90\nM82\nG1 Y3 X4 F1500 E2\nG92 E0 X0\nG1 E-1\nG1 X1",
    "G20\nG1 X1 Y.5 E.01 F60\nG91\nG1 X.1 E.002\nG90\nG21\nG1 X10 Y10 E1 F1200\nG1 X123456.75 Y0001234\nG1 A10 X1",
    "G1 X10 Y0 F3000\nG2 X0 Y10 I-10 J0 E1\nG1 X5 Y5 E2\nG3 X0 Y10 R7.5 E3\nG92 X0 Y0\nG1 X1 Y1 E4",
])
def test_fast_paths_read_what_the_general_parser_reads(text):
    """Plain G0/G1 lines (any word order, each number and mode) and passed-through commands read
    by the fast paths give exactly the items the general parser gives for the same lines."""
    lines = text.splitlines()
    fast = list(parse_gcode(lines, "f.gcode"))
    general = list(parse_gcode([_general_form(x) for x in lines], "f.gcode"))
    assert len(fast) == len(general)
    for a, b in zip(fast, general, strict=True):
        assert type(a) is type(b)
        if isinstance(a, Move):
            assert {k: getattr(a, k) for k in a.__dataclass_fields__ if k not in ("text", "words")} == \
                {k: getattr(b, k) for k in b.__dataclass_fields__ if k not in ("text", "words")}
        else:
            assert (a.line, a.command) == (b.line, b.command)


@pytest.mark.parametrize("line, fragment", [
    ("G1 X1 F-5", "F value -5 is negative"),
    ("G1 X1000001", "out of range"),
    ("M204\x01 S1", "control or undecodable"),
    ("G1 X1 X2", "word X given twice"),
])
def test_fast_paths_keep_the_general_errors(line, fragment):
    for form in (line, _general_form(line)):
        with pytest.raises(GcodeError, match=fragment):
            list(parse_gcode([form], "e.gcode"))


def test_writer_reads_plain_moves_as_the_tokenizer_does():
    """The writer's words of a plain move (read by the plain-move pattern) are the tokenizer's, in order."""
    from speedopt.gcode.reader import tokenize
    from speedopt.gcode.writer import _words

    text = "G1 Z.3 X10 Y-3.5 E1.25 F1800 ; c\nG0 X1\nG1 E-.8\nG1 X1 Y2*57\nG1 A5 X1\ng1 x2\nG1 X1e2"
    for move in moves_of(text):
        code, comment = move.text.split(";", 1) if ";" in move.text else (move.text, "")
        words, tail = _words(move)
        assert list(words.items()) == list(dict(tokenize(code)).items())
        assert tail == (";" + comment if comment else "")


def test_writer_reads_a_changed_line_again():
    """The reader's match kept on a move (Move.words) is used only for the line it was made from."""
    from dataclasses import replace

    from speedopt.gcode.writer import _words

    move = moves_of("G1 X10.5 Y-3 E1.25 ; c")[0]
    assert move.words is not None and _words(move) == ({"G": "1", "X": "10.5", "Y": "-3", "E": "1.25"}, "; c")
    assert _words(replace(move, text="G1 X7 Z.2 E2")) == ({"G": "1", "X": "7", "Z": ".2", "E": "2"}, "")
    assert moves_of("G1 X1 A5")[0].words is None  # (not the commonest kind of line)


def test_polyline_fast_path_writes_the_general_lines():
    """RetimedWriter.lines writes an absolute polyline without A by _polyline_xyz (unrolled, with
    number texts memoised by value): the same lines and writer state as the general _polyline, on
    random polylines whose values sit on rounding ties, round to -0.000, repeat, end on the move's
    own digits or have feeds below 0.1."""
    import random

    text = ("G1 X10.5 Y-3 E1.25 ; c\nG1 X0 Y0 Z0.2 E2\nG0 X1 Y2\nG1 X18.502 Y0 F7800\nG92 X5 Y5\n"
            "G1 X6.25 Y7 E3 F1200\nM83\nG1 X1 Y1 E.5\nG1 X2.0005 Y-0.0004 E.25 ; tie")
    moves = moves_of(text)
    rng = random.Random(7)
    values = [0.0, -0.0, 0.0005, -0.0004, 1.0005, 2.0015, 10.5, -3.0, 0.2, 7.0, 18.502, 123.4564999, 5.0,
              -5.0, 0.0625, 1e-9, -1e-9]
    fast, general = RetimedWriter(), RetimedWriter()
    for _ in range(3000):
        move = rng.choice(moves)
        n = rng.randint(1, 6)
        fractions = sorted(rng.random() for _ in range(n - 1)) + [rng.choice([1.0, 1.0, 0.999])]
        origin = [v * 1e3 for v in move.origin]
        points = []
        for f in fractions:
            at_end = f == 1.0 and rng.random() < 0.5
            xyz = [move.end[i] * 1e3 if at_end else origin[i] + rng.choice(values) for i in range(3)]
            points.append((f, *xyz, 0.0, rng.choice([1800.0, 1800.04, 0.05, 2400.55, 7800.0, 0.1]),
                           rng.choice([3000.0, 1500.0, 2999.5])))
        if rng.random() < 0.05:
            points = points[:-1] + [points[-2] if len(points) > 1 else points[-1]]
        got = list(fast.lines(move, _Points(tuple(points))))
        want = list(general._polyline(move, tuple(points)))
        assert got == want
        assert (fast.pos, fast.accel_now, fast.feed_now, fast.e_carry) == \
            (general.pos, general.accel_now, general.feed_now, general.e_carry)
        if rng.random() < 0.1:  # a G92 or a move written verbatim between polylines
            for w in (fast, general):
                w.pos = [None, None, None, None]


class _Points:
    """A polyline entry as RetimedWriter.lines takes it (an object with ``points``)."""

    def __init__(self, points):
        self.points = points


def test_moves_pickle_as_their_values_without_the_line_match():
    """Moves go to worker processes pickled as the constructor's arguments: the same moves (every
    field but the writer's line match, which stays behind), copies too."""
    import copy
    import pickle

    items = list(read_gcode(DATA / "box-20mm.gcode"))[:3000]
    back = pickle.loads(pickle.dumps(items, protocol=pickle.HIGHEST_PROTOCOL))
    assert back == items and [type(a) for a in back] == [type(b) for b in items]
    moves = [m for m in back if isinstance(m, Move)]
    assert moves and all(m.words is None for m in moves)
    assert any(m.words is not None for m in items if isinstance(m, Move))
    move = next(m for m in items if isinstance(m, Move) and m.arc is None and m.kind == "extrude")
    assert copy.copy(move) == move and copy.deepcopy(move) == move
    passed = [p for p in items if isinstance(p, Passthrough)]
    assert passed and pickle.loads(pickle.dumps(passed)) == passed and copy.copy(passed[0]) == passed[0]
