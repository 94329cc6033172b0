"""WrittenTimes.items (a segment watched at once) and write_items against item one at a time."""

from __future__ import annotations

import random
from pathlib import Path

from speedopt.firmware.encode import PolylineEntry
from speedopt.gcode import Passthrough, RetimedWriter, read_gcode
from speedopt.retime.caps import SpeedCaps
from speedopt.retime.written import WrittenTimes, write_items

DATA = Path(__file__).parents[1] / "data"


def random_pieces(rng: random.Random, item):
    if isinstance(item, Passthrough):
        return None
    roll = rng.random()
    if roll < 0.15:
        return None
    if roll < 0.3:  # feed pieces, as the generic firmware writes
        return [(f, rng.choice([600.0, 1800.0, 9000.0])) for f in (0.5, 1.0)[rng.randrange(2):]]
    end = tuple(v * 1e3 for v in item.end)
    points = tuple((f, *end, 0.0, rng.choice([600.0, 1800.0, 3000.0, 9000.0, 60000.0]), 3000.0)
                   for f in (0.25, 0.5, 1.0)[rng.randrange(3):])
    return PolylineEntry(points if rng.random() < 0.95 else (), rng.random())


def state(w: WrittenTimes):
    return (repr(w.t), w.lines, repr(w.time_lines), repr(list(w.slicer_by_feature.items())),
            list(w.capped.items()), [(k, list(v.items())) for k, v in w.capped_by_feature.items()])


def test_items_watch_as_item_does():
    items = list(read_gcode(DATA / "box-20mm.gcode"))[:6000]
    items += [Passthrough(10**6, "M73 P50 R3", "M73"), Passthrough(10**6 + 1, "; estimated printing time = 3m", None)]
    rng = random.Random(3)
    for caps in (SpeedCaps(), SpeedCaps(max_flow=4e-9), SpeedCaps(max_flow=8e-9, keep_slicer_speeds=("Perimeter",)),
                 SpeedCaps(max_speed=0.05, max_flow=2e-9)):
        pieces = [random_pieces(rng, item) for item in items]
        one, batch = WrittenTimes(caps), WrittenTimes(caps)
        k = 0
        while k < len(items):
            n = rng.randint(1, 700)
            part, part_pieces = items[k:k + n], pieces[k:k + n]
            for item, p in zip(part, part_pieces, strict=True):
                one.item(item, p)
                one.lines += 2  # (as if each item wrote two lines)
            marks = batch.items(part, part_pieces)
            batch.place([2 * j for j in marks])
            batch.lines += 2 * len(part)
            assert state(batch) == state(one)
            k += n
        assert (bool(one.capped) == caps.active) and one.time_lines


def test_write_items_emits_what_one_item_at_a_time_does():
    items = list(read_gcode(DATA / "box-20mm.gcode"))[:3000]
    items.insert(1500, Passthrough(10**6, "M73 P50 R3", "M73"))
    rng = random.Random(4)
    pieces = [random_pieces(rng, item) for item in items]
    timing = {item.line: p for item, p in zip(items, pieces, strict=True) if p is not None}
    runs = []
    for batch in (False, True):
        out: list[str] = []
        written = WrittenTimes(SpeedCaps(max_flow=4e-9))
        emit = written.counting(out.append)
        writer = RetimedWriter(["; prologue"], ["; end"], default_accel=3000.0)
        if batch:
            for k in range(0, len(items), 400):
                write_items(items[k:k + 400], timing.get, writer, written, emit)
        else:
            for item in items:
                p = None if isinstance(item, Passthrough) else timing.get(item.line)
                written.item(item, p)
                for line in writer.item_lines(item, p):
                    emit(line)
        runs.append((out, state(written)))
    assert runs[0] == runs[1]
    assert runs[0][1][2] != "[]"  # (a time line was placed)
