"""The planner's table read from lines and files (moves_from_lines, moves_from_file: the realised
replay's reading of the written file) is moves_from_items of the reader's items, bit for bit, with
the same errors: on random snippets of every kind of line (the fast kinds, near misses of them,
modes, G92, arcs, bad input) and on a written file."""

from __future__ import annotations

import random

import numpy as np
import pytest

from speedopt.firmware import KlipperSettings, klipper, moves_from_items, replay
from speedopt.gcode import parse_gcode
from speedopt.gcode.files import iter_lines

COLUMNS = ("start", "end", "theta", "speed", "max_velocity", "accel", "junction_deviation", "smoothing_accel",
           "stop_before", "line")
SETTINGS = (KlipperSettings(), KlipperSettings(lookahead="legacy", square_corner_velocity=3.0))


def _number(rng: random.Random) -> str:
    kind = rng.random()
    if kind < 0.6:
        return f"{rng.uniform(-200, 200):.{rng.choice((0, 1, 3, 5))}f}"
    return rng.choice(["0", "-0", "+5", ".5", "-.25", "12.", "1234567", "123456.5", "0.000", "7", "1e3", "nan", "",
                       "99999.999", "-0.000"])


def _line(rng: random.Random) -> str:
    r = rng.random()
    if r < 0.45:
        axes = [a for a in "XYZEF" if rng.random() < 0.6]
        if rng.random() < 0.1:
            rng.shuffle(axes)
        words = " ".join(f"{a}{_number(rng) if a != 'F' else rng.choice(['1800', '3000.5', '0', '-60', '.1'])}"
                         for a in axes)
        head = rng.choice(["G1", "G1", "G1", "G0", " G1", "G1\t", "g1", "G01", "G10"])
        line = f"{head} {words}" if words else head
        if rng.random() < 0.05:
            line = line.replace(" ", "", 1)
        if rng.random() < 0.2:
            line += rng.choice([" ; a comment", ";x", "  ", " ;TYPE:Perimeter", "\r"])
        return line
    if r < 0.65:
        return rng.choice(["M204 S3000", "M204 S1500", "M204 S12345", "M204 S0", "M204 S2000.5", "M204 P800 T1200",
                           "M204 S2500 ; accel", "M204  S900", "M204 S", "M204 S007"])
    if r < 0.75:
        return rng.choice(["G92 E0", "G92 E-1.5", "G92 E12.25 ; reset", "G92 X10 Y5", "G92", "G92 E", "G92 E1234567",
                           "G92 E0 Z1"])
    if r < 0.85:
        return rng.choice([";LAYER_CHANGE", "", "   ", "; comment", "M82", "M83", "G90", "G91", "G20", "G21",
                           "SET_VELOCITY_LIMIT ACCEL=2000 SQUARE_CORNER_VELOCITY=3", "SET_VELOCITY_LIMIT VELOCITY=80",
                           "G4 P10", "M400", "M104 S200", "G28", "T1"])
    if r < 0.92:
        return rng.choice(["G2 X10 Y0 I5 J0 E1 F1200", "G3 X0 Y10 R10", "G1 X1 A30", "G1 X2 Y3 I1"])
    return rng.choice(["G1 F-100", "G1 X1 X2", "G1 Xnan", "G1 X1\x00", "G1 Q5", "junk", "G1 X1e400", "G1 X1 E1 Z2"])


def _tables(lines: list[str], settings: KlipperSettings, tmp_path, name: str) -> list:
    """[items, lines, file] tables of the lines (or the error's text)."""
    out = []
    path = tmp_path / name
    path.write_bytes("\n".join(lines).encode("utf-8") + (b"\n" if len(lines) % 2 else b""))
    runs = (lambda: moves_from_items(parse_gcode(iter_lines(path), str(path)), settings),
            lambda: klipper.moves_from_lines(iter_lines(path), settings, str(path)),
            lambda: replay.moves_from_file(path, settings))
    for run in runs:
        try:
            out.append(run())
        except Exception as exc:  # (the same error from each)
            out.append(f"{type(exc).__name__}: {exc}")
    return out


def _assert_same(tables: list) -> None:
    first = tables[0]
    for other in tables[1:]:
        if isinstance(first, str) or isinstance(other, str):
            assert other == first
            continue
        for name in COLUMNS:
            a, b = getattr(first, name), getattr(other, name)
            assert a.dtype == b.dtype and a.shape == b.shape, name
            assert a.tobytes() == b.tobytes(), name


@pytest.mark.parametrize("seed", range(4))
def test_random_lines_give_the_readers_table(tmp_path, monkeypatch, seed):
    rng = random.Random(seed)
    if seed % 2:  # small row blocks and read blocks: the scan's restarts at full rows and block ends
        monkeypatch.setattr(klipper, "ROW_BLOCK", 3)
        monkeypatch.setattr(klipper, "READ_BLOCK", 97)
    for n in range(60):
        lines = [_line(rng) for _ in range(rng.randint(1, 40))]
        if n % 7 == 0:
            lines[0] = "\ufeff" + lines[0]
        for settings in SETTINGS:
            _assert_same(_tables(lines, settings, tmp_path, f"s{n}.gcode"))


def test_bad_utf8_is_the_readers_error(tmp_path):
    path = tmp_path / "bad.gcode"
    path.write_bytes(b"G1 X1 F1800\nM204 S3000\nG1 X2 \xff\nG1 X3\n")
    with pytest.raises(Exception) as want:
        moves_from_items(parse_gcode(iter_lines(path), str(path)))
    with pytest.raises(type(want.value)) as got:
        replay.moves_from_file(path)
    assert str(got.value) == str(want.value)


def test_written_file_gives_the_readers_table(tmp_path):
    """A re-timed file (speedopt's own lines: the scan reads nearly all of it) and the same file
    with the compiled scan switched off."""
    from speedopt.retime import retime_file

    src = tmp_path / "in.gcode"
    lines = ["G21", "G90", "M82", "G92 E0", "G1 Z0.2 F3000", "G1 X0 Y0 F9000", ";TYPE:Perimeter"]
    for k in range(120):
        angle = k * 0.21
        lines.append(f"G1 X{20 * np.cos(angle):.3f} Y{20 * np.sin(angle):.3f} E{0.05 * (k + 1):.5f} F1800")
    lines += ["G1 E5.5 F2400", "G92 E0", "G1 X10 Y10 F9000", "G1 X20 Y10 E0.5 F1200", "M400"]
    src.write_text("\n".join(lines) + "\n")
    out = tmp_path / "out.gcode"
    retime_file(src, out, firmware="klipper", jobs=1)
    for settings in SETTINGS:
        tables = _tables(list(iter_lines(out)), settings, tmp_path, "w.gcode")
        assert not isinstance(tables[0], str) and len(tables[0]) > 100
        _assert_same(tables)
