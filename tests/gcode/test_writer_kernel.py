"""The compiled writer (writer_kernel.c) against RetimedWriter.item_lines, its reference: the same
lines, line starts and writer state, item for item, on random batches and a fixture."""

from __future__ import annotations

import random
from pathlib import Path

import pytest

from speedopt.firmware.encode import PolylineEntry
from speedopt.gcode import Move, Passthrough, RetimedWriter, parse_gcode
from speedopt.gcode.writer import writer_kernel

DATA = Path(__file__).parents[1] / "data"
SWITCH = "SPEEDOPT_WRITER_KERNEL"

needs_kernel = pytest.mark.skipif(writer_kernel() is None, reason="no C compiler: the writer kernel is not built")

# Lines of every form the kernel writes or declines: plain X Y Z E F moves (tabs, signs, a bare
# point, comments with and without text, non-ASCII), a 7-digit number, an A word, a checksum,
# lower case, relative coordinates, inches, relative E, G92 shifts and time lines between them.
MOVE_LINES = [
    "G1 X10.5 Y-3 E1.25 ; c", "G1 X0 Y0 Z0.2 E2", "G0 X1 Y2", "G1 X18.502 Y0 F7800", "G1 X6.25 Y7 E3 F1200",
    "G1 X1 Y1 E.5", "G1 X2.0005 Y-0.0004 E.25 ; tie", "G1\tX+1.\tY-.5  E0.0 ; \u00fc comment \u2192", "G1 Z.3",
    "G1 E-.8", "G1 X1 Y2 ;", "  G1 X3 Y4 E5 F1800  ", "G1 X0001234.5 Y1", "G1 X1 Y2 A5", "G1 X5 Y5 E1*57",
    "g1 x2 y3", "G1 X1.0000000000000000000000000000000000000000000000000000000000000000001 Y2",
    "G1 X123.4564999 Y-0.0005 Z0.0625 E0.00001 F0.09", "G1 Z0.502 X-31.541 Y38.433 E1588.61289",
    "G1 F1800 E.5 Y2 X1 ; reordered", "G0 F7800 Z.6",
]
OTHER_LINES = ["M83", "M82", "G92 X5 Y5", "G92 E0", "M204 S3000", "; plain comment", "M73 P10 R5",
               "; estimated printing time (normal mode) = 1m 2s", "", "G91", "G90", "G20", "G21", "M117 h\u00e9"]
VALUES = [0.0, -0.0, 0.0005, -0.0004, 1.0005, 2.0015, 10.5, -3.0, 0.2, 7.0, 18.502, 123.4564999, 5.0, -5.0,
          0.0625, 1e-9, -1e-9, 4503599627370.4965, 9.1e12, -1e300, 0.00049999999999999999]


def random_items(rng: random.Random, n: int) -> list:
    lines = [rng.choice(MOVE_LINES) if rng.random() < 0.75 else rng.choice(OTHER_LINES) for _ in range(n)]
    return list(parse_gcode(lines, "random.gcode"))


def random_pieces(rng: random.Random, item) -> object:
    if isinstance(item, Passthrough):
        return None
    roll = rng.random()
    if roll < 0.1:
        return None  # written verbatim
    if roll < 0.15:
        return [(1.0, rng.choice([1800.0, 0.05, 2400.55]))]  # feed pieces (generic firmware)
    if roll < 0.17:
        return PolylineEntry(())
    origin = [v * 1e3 for v in item.origin]
    points = []
    n = rng.randint(1, 5)
    fractions = sorted(rng.random() for _ in range(n - 1)) + [rng.choice([1.0, 1.0, 0.999])]
    for f in fractions:
        at_end = f == 1.0 and rng.random() < 0.5
        xyz = [item.end[i] * 1e3 if at_end else origin[i] + rng.choice(VALUES) for i in range(3)]
        feed = rng.choice([1800.0, 1800.04, 2400.55, 7800.0, 0.1, 1e20] * 3 + [0.05])
        accel = rng.choice([3000.0, 1500.0, 2999.5, 2.5, 1e300] * 4 + [0.0, -0.0, -1.0])
        points.append((f, *xyz, 0.0, feed, accel))
    if rng.random() < 0.05:  # a repeated point: nowhere to go at 3 decimals
        points.append(points[-1])
    if rng.random() < 0.01:  # non-finite values (Python writes "nan", or raises on a feed)
        k = rng.randrange(len(points))
        points[k] = tuple(rng.choice([v, float("nan"), float("inf")]) for v in points[k])
    return PolylineEntry(tuple(points), 1.0)


def random_state(rng: random.Random, writer: RetimedWriter) -> None:
    writer.feed_now = rng.choice([None, 1800.0, 2400.6, 7800.0])
    writer.accel_now = rng.choice([None, 3000.0, 1500.0])
    writer.e_carry = rng.choice([0.0, 0.0, 0.125, -0.00001])
    writer.pos = [rng.choice([None, "10.500", "0.000", "\u0663", "9" * 600]) for _ in range(3)] + [None]
    writer.prologue = ["; prologue"] if rng.random() < 0.1 else []


def outcome(monkeypatch, switch: str, state_seed: int, items, pieces, marks, by_python: list | None = None):
    writer = RetimedWriter(epilogue=["; end"], default_accel=rng_default(state_seed))
    random_state(random.Random(state_seed), writer)
    if by_python is not None:  # (count the items Python writes)
        reference = writer.item_lines
        writer.item_lines = lambda *a: by_python.append(1) or reference(*a)
    with monkeypatch.context() as m:
        m.setenv(SWITCH, switch)
        try:
            lines, starts = writer.batch_lines(items, pieces, marks)
        except Exception as exc:  # noqa: BLE001 - compared: the same error either way
            return type(exc), str(exc)
    return lines, starts, writer.feed_now, writer.accel_now, writer.e_carry, writer.pos, writer.prologue


def rng_default(seed: int) -> float | None:
    return None if seed % 3 == 0 else 3000.0


@needs_kernel
def test_compiled_writer_writes_the_reference_lines(monkeypatch):
    rng = random.Random(11)
    by_python, total = [], 0
    for trial in range(1000):
        items = random_items(rng, rng.randint(1, 40))
        pieces = [random_pieces(rng, item) for item in items]
        marks = sorted(rng.sample(range(len(items)), min(len(items), rng.randint(0, 3)))) if items else []
        compiled = outcome(monkeypatch, "1", trial, items, pieces, marks, by_python)
        reference = outcome(monkeypatch, "0", trial, items, pieces, marks)
        assert repr(compiled) == repr(reference), trial  # (repr: NaN states compare too)
        total += len(items)
    assert len(by_python) < 0.65 * total  # (the kernel wrote the others: over a third of them)


@needs_kernel
def test_compiled_writer_writes_polylines_itself(monkeypatch):
    """The kernel does write the commonest items (a test of the comparison above that could not
    fail if it declined them all)."""
    items = [m for m in parse_gcode(["G1 X1 Y2 E0.5 F1800 ; a", "; b", "G1 X2 Y3 E1"], "t.gcode")]
    pieces = [None if isinstance(m, Passthrough) else
              PolylineEntry(((1.0, *(v * 1e3 for v in m.end), 0.0, 1800.0, 3000.0),), 1.0) for m in items]
    writer = RetimedWriter()
    monkeypatch.setattr(writer, "item_lines", lambda *a: pytest.fail("written by Python"))
    lines, _ = writer.batch_lines(items, pieces)
    assert lines == ["M204 S3000", "G1 X1 Y2 Z0.000 E0.5 F1800.0 ; a", "; b", "G1 X2 Y3 E1"]


def test_reference_batch_is_item_lines_one_after_the_other(monkeypatch):
    monkeypatch.setenv(SWITCH, "0")
    rng = random.Random(5)
    items = random_items(rng, 200)
    pieces = [random_pieces(rng, item) for item in items]
    pieces = [None if p is not None and getattr(p, "points", ()) and any(
        x != x or abs(x) == float("inf") for pt in p.points for x in pt) else p for p in pieces]
    one, other = RetimedWriter(), RetimedWriter()
    lines, starts = one.batch_lines(items, pieces, [0, 7, 100])
    want, want_starts = [], []
    for k, (item, p) in enumerate(zip(items, pieces, strict=True)):
        if k in (0, 7, 100):
            want_starts.append(len(want))
        want += other.item_lines(item, p)
    assert (lines, starts) == (want, want_starts)


@needs_kernel
@pytest.mark.parametrize("firmware", ["klipper", "generic"])
def test_retimed_fixture_is_the_same_with_the_kernel_off(monkeypatch, firmware):
    from speedopt.retime import retime_gcode

    lines = (DATA / "box-20mm.gcode").read_text().splitlines()[:2500]
    got = retime_gcode(lines, firmware=firmware, jobs=1, progress=False)
    monkeypatch.setenv(SWITCH, "0")
    want = retime_gcode(lines, firmware=firmware, jobs=1, progress=False)
    assert got[0] == want[0]
    assert got[1].as_json() == want[1].as_json()
    assert any(isinstance(m, Move) for m in parse_gcode(lines))


@needs_kernel
def test_a_batch_the_kernel_mostly_declines_is_written_as_python_writes_it(monkeypatch):
    """Lines of a form the kernel does not read (a checksum), most of a batch: Python writes the
    rest of it (the same lines), with the kernel's items before and between them."""
    lines = []
    for k in range(300):
        lines.append(f"G1 X{k % 100}.5 Y{k % 37} E{k * 0.01:.5f}" + ("*1" if k % 5 else ""))
        if k % 7 == 0:
            lines.append("; between")
    items = list(parse_gcode(lines, "t.gcode"))
    pieces = [None if isinstance(m, Passthrough) else
              PolylineEntry(((1.0, *(v * 1e3 for v in m.end), 0.0, 1800.0 + m.line % 3, 3000.0),), 1.0)
              for m in items]
    marks = [5, 150, 400]
    assert outcome(monkeypatch, "1", 1, items, pieces, marks) == outcome(monkeypatch, "0", 1, items, pieces, marks)


def test_points_that_are_not_numbers_fail_as_python_fails(monkeypatch):
    """A point with a value that is no number, or not of seven values: the same error either way."""
    items = list(parse_gcode([f"G1 X{k} Y1 E{k}" for k in range(40)], "t.gcode"))
    for bad in ((1.0, None, 2.0, 0.2, 0.0, 1800.0, 3000.0), (1.0, 1.0, 2.0, 0.2, 0.0, 1800.0)):
        pieces = [PolylineEntry(((1.0, *(v * 1e3 for v in m.end), 0.0, 1800.0, 3000.0),), 1.0) for m in items]
        pieces[25] = PolylineEntry((bad,), 1.0)
        got = outcome(monkeypatch, "1", 3, items, pieces, [])
        assert got == outcome(monkeypatch, "0", 3, items, pieces, []) and got[0] in (TypeError, ValueError)
