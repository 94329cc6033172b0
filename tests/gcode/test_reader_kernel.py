"""The reader's compiled scan (reader_kernel.c) against Python reading every line: the same items
(every field), the same errors after the same items, on the fixtures and random lines."""

from __future__ import annotations

import random
from pathlib import Path

import pytest

from speedopt.gcode import Move, parse_gcode
from speedopt.gcode.files import read_lines
from speedopt.gcode.reader import SCAN_LINES, reader_kernel

DATA = Path(__file__).parents[1] / "data"
SWITCH = "SPEEDOPT_READER_KERNEL"
FIXTURES = ["box-20mm.gcode", "paper-cylinder-solid.gcode", "paper-cylinder-vase.gcode"]

needs_kernel = pytest.mark.skipif(reader_kernel() is None, reason="no C compiler: the reader kernel is not built")

NUMBERS = ["10.5", "-3", ".3", "1.25", "1800", "-.8", "+1.", "0001234.5", "-0", "0", "0.000001", "999999.9",
           "-1000000", "1e2", "0." + "0" * 70 + "1", "\u0663", "7", "12345.678901234567891", "0.1", "0.3",
           "0.0000000000000000000000015", "900719925474099.3", "-0.000", "2.675"]
BAD_WORDS = ["X1000000.5", "I1", "F-5", "E.", "X", "Y1..2"]  # (each an error of the reader's)
HEADS = ["G1", "G1", "G0", "G1", " G1", "\tG0", "G01", "g1"]
OTHER = ["M83", "M82", "G91", "G90", "G20", "G21", "G92 X5 Y5", "G92 E0", "M204 S3000", "; c", ";TYPE:Perimeter",
         ";LAYER_CHANGE", ";Z:0.4", "", "   ", "G28", "G4 P10", "T1", "M117 h\u00e9", "G17", "N5 G1 X1 *7",
         "G1X1Y2", "G1 X 10", "G10 X1"]


def random_line(rng: random.Random) -> str:
    if rng.random() < 0.2:
        return rng.choice(OTHER)
    letters = rng.sample("XYZEF", rng.randint(0, 5))
    if rng.random() < 0.5:
        letters = sorted(letters, key="XYZEF".index)  # (the commonest order)
    numbers = NUMBERS if rng.random() < 0.1 else NUMBERS[:12]
    words = [(a.lower() if rng.random() < 0.01 else a) + rng.choice(numbers).lstrip("-" if a == "F" else "")
             for a in letters]
    if rng.random() < 0.01:
        words.append("A5")
    sep = rng.choice([" ", " ", "  ", "\t"])
    return rng.choice(HEADS) + "".join(sep + w for w in words) + rng.choice(["", "", " ", "\t", " ; c", ";", "\r",
                                                                               "\r\n"])


def bad_line(rng: random.Random) -> str:
    """A line the reader rejects: a bad word, a word given twice (in any order), a NUL byte."""
    roll = rng.random()
    if roll < 0.4:
        return f"G1 Z1 {rng.choice(BAD_WORDS)}"
    if roll < 0.8:
        return rng.choice(["G1 X1 Y2 X3", "G1 E1 X2 E1", "G0 F100 F200", "G1 Z1 Z1"])
    return "G1 X1\x00 Y2"


def items_and_error(lines, switch: str, monkeypatch) -> tuple[str, object]:
    """repr of the items parsed (every field) and the error that ended them (type and text)."""
    got, error = [], None
    with monkeypatch.context() as m:
        m.setenv(SWITCH, switch)
        try:
            for item in parse_gcode(lines, "t.gcode"):
                got.append(item)
        except Exception as exc:  # noqa: BLE001 - compared: the same error either way
            error = (type(exc), str(exc))
    return repr(got) + repr([type(i) for i in got]), error


@needs_kernel
@pytest.mark.parametrize("name", FIXTURES)
def test_scan_reads_the_fixtures_as_python_does(name, monkeypatch):
    lines = read_lines(DATA / name)
    assert items_and_error(lines, "1", monkeypatch) == items_and_error(lines, "0", monkeypatch)
    scanned = [m for m in parse_gcode(lines, name) if isinstance(m, Move) and m.words is None]
    assert len(scanned) > len(lines) // 2  # (the scan read most moves: they carry no regex match)


@needs_kernel
def test_scan_reads_random_lines_as_python_does(monkeypatch):
    rng = random.Random(2)
    for trial in range(60):
        lines = [random_line(rng) for _ in range(rng.randint(1, 3 * SCAN_LINES))]
        if rng.random() < 0.5:  # an error somewhere: the same items before it, then the same error
            lines.insert(rng.randrange(len(lines) + 1), bad_line(rng))
        if rng.random() < 0.3:
            lines[0] = "\ufeff" + lines[0]
        assert items_and_error(lines, "1", monkeypatch) == items_and_error(lines, "0", monkeypatch), trial


def test_an_error_of_the_lines_comes_after_the_items_before_it(monkeypatch):
    """The lines are read in blocks: an error raised by their source (a bad byte, at some line)
    still comes after the items of every line before it, as one line at a time gives them."""
    def source():
        for k in range(SCAN_LINES + 40):
            yield f"G1 X{k} Y1 E{k}"
        raise ValueError("bad line")

    for switch in ("1", "0"):
        items, error = [], None
        with monkeypatch.context() as m:
            m.setenv(SWITCH, switch)
            try:
                items.extend(parse_gcode(source(), "t.gcode"))
            except ValueError as exc:
                error = str(exc)
        assert len(items) == SCAN_LINES + 40 and error == "bad line"
