"""The slicer's G-code flavour (PrusaSlicer/OrcaSlicer ``; gcode_flavor = ``, Cura ``;FLAVOR:``) and
the warning when it disagrees with the firmware the output is encoded for (issue 14, deliverable 1)."""

from __future__ import annotations

from pathlib import Path

import pytest

from speedopt.gcode import read_lines
from speedopt.gcode.slicer_config import (
    flavour_warning,
    gcode_flavour,
    read_file_settings,
    settings_from_environment,
    settings_from_lines,
)

DATA = Path(__file__).parents[1] / "data"


@pytest.mark.parametrize("name, flavour", [
    ("box-20mm.gcode", "reprap"),  # PrusaSlicer, configuration block at the end
    ("corpus/prusa-marlin2-limits-relative-wipe.gcode", "marlin2"),
    ("corpus/cura-star-vase.gcode", "marlin"),  # Cura's header: ;FLAVOR:Marlin
    ("corpus/cura-creality-end-gcode.gcode", "marlin"),
])
def test_flavour_of_real_files(name, flavour):
    lines = read_lines(DATA / name)
    assert gcode_flavour(lines) == flavour
    # The settings the re-timing reads anyway give the same answer, without reading the file again.
    assert gcode_flavour(read_file_settings(DATA / name)) == flavour
    assert gcode_flavour(settings_from_lines(lines)) == flavour


def test_flavour_of_synthetic_headers():
    orca = ["G1 X1 Y1 E1 F1200", "; CONFIG_BLOCK_START", "; gcode_flavor = Klipper ", "; CONFIG_BLOCK_END"]
    assert gcode_flavour(orca) == "klipper"
    prusa = ["; prusaslicer_config = begin", "; gcode_flavor = reprapfirmware", "; prusaslicer_config = end"]
    assert gcode_flavour(["G1 X1 E1"] + prusa) == "reprapfirmware"
    assert gcode_flavour([";FLAVOR:Griffin", ";TIME:100", "G1 X1 E1"]) == "griffin"
    # Outside a configuration block a "; gcode_flavor = " line is not the slicer's setting.
    assert gcode_flavour(["G1 X1 E1", "; gcode_flavor = klipper"]) is None
    assert gcode_flavour(["G1 X1 E1", ";FLAVOR:"]) is None
    assert gcode_flavour([]) is None and gcode_flavour(None) is None
    env = settings_from_environment({"SLIC3R_GCODE_FLAVOR": "marlin2"})
    assert gcode_flavour(env) == "marlin2"


def test_warning_only_when_klipper_output_meets_another_flavour():
    for flavour in ("marlin2", "reprap", "griffin", "reprapfirmware"):
        text = flavour_warning(flavour, "klipper")
        assert text is not None and f"'{flavour}'" in text and "\n" not in text
        assert "--firmware generic" in text
        assert flavour_warning(flavour, "generic") is None
    assert flavour_warning("klipper", "klipper") is None
    assert flavour_warning(None, "klipper") is None
    assert flavour_warning(gcode_flavour(read_lines(DATA / "box-20mm.gcode")), "klipper") is not None
    with pytest.raises(ValueError, match="firmware must be one of"):
        flavour_warning("marlin", "marlin")
