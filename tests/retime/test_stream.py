"""A stream without a sink keeps the pieces of each move itself (as time_segment takes them): the
same as a sink recording them, with the same timing."""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path

import pytest

from speedopt.gcode import Move, parse_gcode
from speedopt.retime.options import RetimeOptions, StreamSettings
from speedopt.retime.report import RetimeReport
from speedopt.retime.stream import Stream
from speedopt.retime.timeline import Timeline

DATA = Path(__file__).resolve().parents[1] / "data"


class _Bar:
    def update(self, n: int = 1) -> None:
        pass


@pytest.mark.parametrize("stream", [StreamSettings(), StreamSettings(max_buffered=5, chain_part_moves=7)])
def test_a_stream_without_a_sink_keeps_what_a_sink_would_record(stream):
    lines = ["M107", "; start"] + (DATA / "box-20mm.gcode").read_text().splitlines()[:500] + ["M84", "; end"]
    items = list(parse_gcode(lines, "box"))
    options = RetimeOptions(file="box", stream=stream, firmware="generic").printable(None)
    runs = []
    for with_sink in (True, False):
        timeline = Timeline(RetimeReport.empty(options), options.pieces, _Bar())
        seen: list[int] = []
        recorded: dict = {}

        def sink(item, pieces, seen=seen, recorded=recorded):
            seen.append(item.line)
            if pieces is not None:
                recorded[item.line] = pieces

        s = Stream(options, timeline, sink if with_sink else None)
        s.run(items)
        runs.append((recorded if with_sink else s.timing, timeline, seen))
    (kept_by_sink, a, seen), (kept, b, unseen) = runs
    assert seen == [item.line for item in items] and not unseen
    assert kept == kept_by_sink and set(kept) <= {item.line for item in items if isinstance(item, Move)}
    assert len(kept) > 100
    assert a.report.as_json() == b.report.as_json() and asdict(a.report.stats) == asdict(b.report.stats)
