"""The slicer's own time estimate, read from G-code comments (speedopt.gcode.estimate)."""

from __future__ import annotations

from pathlib import Path

import pytest

from speedopt.gcode.estimate import SlicerEstimate, is_estimate_line, slicer_estimate

DATA = Path(__file__).parents[1] / "data"


def test_cura_placeholder_gives_the_last_time_elapsed():
    """CuraEngine on the command line leaves ";TIME:6666"; the real estimate is the last layer's."""
    lines = [";FLAVOR:Marlin\n", ";TIME:6666\n", ";LAYER:0\n", "G1 X1 E1\n", ";TIME_ELAPSED:12.5\n",
             ";LAYER:1\n", "G1 X2 E2\n", ";TIME_ELAPSED:431.25\n", "M84\n"]
    assert slicer_estimate(lines) == 431.25


def test_cura_placeholder_without_elapsed_is_no_estimate():
    assert slicer_estimate([";FLAVOR:Marlin", ";TIME:6666", "G1 X1"]) is None


def test_cura_front_end_time_wins_over_elapsed():
    assert slicer_estimate([";TIME:1234", ";TIME_ELAPSED:1200.1", ";TIME_ELAPSED:1230.9"]) == 1234


def test_elapsed_only():
    assert slicer_estimate([";TIME_ELAPSED:5", ";TIME_ELAPSED:bad", ";TIME_ELAPSED:7.5"]) == 7.5


@pytest.mark.parametrize("lines, seconds", [
    (["; estimated printing time (silent mode) = 9m", "; estimated printing time (normal mode) = 1d 2h 3m 4s"], 93784),
    (["; model printing time: 22m 27s; total estimated time: 28m 39s"], 28 * 60 + 39),
    (["; estimated printing time = 2h"], 7200),
    (["G1 X1", "; nothing here"], None),
    ([";TIME:nan", ";TIME:-3"], None),
])
def test_other_slicers(lines, seconds):
    assert slicer_estimate(lines) == seconds


def test_streaming_form_and_prefilter_agree_with_the_function():
    src = DATA / "box-20mm.gcode"
    with open(src) as f:
        lines = f.readlines()
    acc = SlicerEstimate()
    for line in lines:
        if is_estimate_line(line):
            acc.add(line)
    assert acc.value == slicer_estimate(lines) == 19 * 60 + 8
    assert is_estimate_line(";TIME_ELAPSED:3.2") and is_estimate_line(";TIME:6666")
    assert not is_estimate_line("G1 X1 ; time: 3")
