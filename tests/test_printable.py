"""Printable by default (issue 15): the hot end's flow, the slicer's own limits, and the times a
printer displays (M73, the estimate comment) follow the re-timed moves."""

from __future__ import annotations

import tomllib
from importlib import resources

import pytest

from speedopt import MachineError, reference_machine
from speedopt.machine import machine_from_dict


def _reference_dict() -> dict:
    return tomllib.loads(resources.files("speedopt.machines").joinpath("reference.toml").read_text("utf-8"))


# --- [hotend] in the machine file -----------------------------------------------------------------

def test_reference_hotend_in_si():
    hot = reference_machine().hotend
    assert hot is not None
    assert hot.max_flow == pytest.approx(15e-9) and hot.filament_diameter == pytest.approx(1.75e-3)


def test_hotend_section_is_optional_and_checked():
    d = _reference_dict()
    del d["hotend"]
    assert machine_from_dict(d, "m.toml").hotend is None
    for edit, words in ((lambda t: t.__setitem__("max_flow_mm3_s", 0), "[hotend] max_flow_mm3_s: must be > 0"),
                        (lambda t: t.pop("filament_diameter_mm"), "[hotend] filament_diameter_mm: missing key"),
                        (lambda t: t.__setitem__("max_flow", 15), "did you mean 'max_flow_mm3_s'")):
        d = _reference_dict()
        edit(d["hotend"])
        with pytest.raises(MachineError) as err:
            machine_from_dict(d, "m.toml")
        assert str(err.value).startswith("m.toml: ") and words in str(err.value), str(err.value)
