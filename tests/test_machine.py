import math
import re
import tomllib
from importlib import resources
from pathlib import Path

import pytest

from speedopt import MachineError, load_machine, reference_machine
from speedopt.machine import machine_from_dict


def reference_dict():
    text = resources.files("speedopt.machines").joinpath("reference.toml").read_text("utf-8")
    return tomllib.loads(text)


def test_reference_machine_values():
    m = reference_machine()
    assert m.link_length == 0.40 and m.slider_mass == 0.30 and len(m.pods) == 4
    assert m.moving_mass == pytest.approx(4 * 0.30 + 8 * 0.020 + 2 * 0.015 + 0.25)
    assert m.limits.force == 20.0 and m.limits.power == 10.0
    assert [p.body for p in m.pods] == ["connector", "platform", "connector", "platform"]




@pytest.mark.parametrize(
    "edit, key, words",
    [
        (lambda d: d["links"].pop("length"), "[links] length", "missing key"),
        (lambda d: d["links"].__setitem__("lenght", 0.4), "[links] lenght", "did you mean 'length'"),
        (lambda d: d["slider"].__setitem__("mass", -0.3), "[slider] mass", "must not be negative"),
        (lambda d: d["platform"].__setitem__("mass", "heavy"), "[platform] mass", "must be a number"),
        (lambda d: d["links"].__setitem__("length", 0.2), "[links] length", "too short"),
        (lambda d: d["pods"][0].__setitem__("attachment", [-0.04, 0.01, 0.0]), "[[pods]] #1 attachment",
         "rotation axis"),
        (lambda d: d["pods"].pop(), "[[pods]]", "exactly 4"),
        (lambda d: d["pods"][2].__setitem__("body", "frame"), "[[pods]] #3 body", "'platform' or 'connector'"),
        (lambda d: d["workspace"].__setitem__("z_max", -1.0), "[workspace] z_max", "must exceed"),
        (lambda d: d["pods"][1].__setitem__("rail_direction", [0, 0, 0]), "[[pods]] #2 rail_direction", "zero"),
        (lambda d: d.pop("friction"), "[friction]", "missing section"),
        (lambda d: d["limits"].__setitem__("force", float("nan")), "[limits] force", "finite"),
    ],
)
def test_bad_machine_names_key_and_file(edit, key, words):
    d = reference_dict()
    edit(d)
    with pytest.raises(MachineError) as err:
        machine_from_dict(d, "bad.toml")
    msg = str(err.value)
    assert msg.startswith("bad.toml: ") and key in msg and words in msg, msg


def test_file_errors(tmp_path):
    with pytest.raises(MachineError, match="not found"):
        load_machine(tmp_path / "nope.toml")
    f = tmp_path / "broken.toml"
    f.write_text("[links\nlength = 0.4\n")
    with pytest.raises(MachineError, match="broken.toml: TOML syntax"):
        load_machine(f)


def test_machine_file_round_trip(tmp_path):
    text = resources.files("speedopt.machines").joinpath("reference.toml").read_text("utf-8")
    f = tmp_path / "copy.toml"
    f.write_text(text.replace("mass = 0.25", "mass = 0.35"))
    m = load_machine(f)
    assert m.platform_mass == 0.35 and m.source == str(f)
    assert m != reference_machine()


def test_singular_geometry_inside_region_names_workspace(tmp_path):
    """Pods 2 and 4 on the rotation axis leave theta uncontrolled: singular everywhere."""
    d = reference_dict()
    d["pods"][1]["attachment"] = [-0.04, 0.0, 0.0]
    d["pods"][3]["attachment"] = [0.04, 0.0, 0.0]
    f = tmp_path / "singular.toml"
    import speedopt

    f.write_text(_to_toml(d))
    with pytest.raises(MachineError) as err:
        speedopt.load_machine(f)
    msg = str(err.value)
    assert msg.startswith(f"{f}: [workspace]:") and "singular pose" in msg and "pod" in msg


def test_near_singular_geometry_inside_region_is_rejected(tmp_path):
    d = reference_dict()
    d["pods"][1]["attachment"] = [-0.04, -0.004, 0.0]
    d["pods"][3]["attachment"] = [0.04, 0.004, 0.0]
    f = tmp_path / "weak.toml"
    f.write_text(_to_toml(d))
    import speedopt

    with pytest.raises(MachineError, match=r"\[workspace\]: .*condition number"):
        speedopt.load_machine(f)


def test_a_machine_that_passed_the_region_check_is_not_checked_again(tmp_path, monkeypatch):
    """The check's pass is kept per machine (and code) for later processes; a failing machine is
    checked, and named, every time."""
    import uuid

    from speedopt import kinematics

    calls = []
    real = kinematics.check_region
    monkeypatch.setattr(kinematics, "check_region", lambda m: (calls.append(m.source), real(m)))
    d = reference_dict()
    d["machine"]["description"] = f"region check {uuid.uuid4()}"  # (a machine no earlier run has seen)
    good = tmp_path / "good.toml"
    good.write_text(_to_toml(d))
    d["pods"][1]["attachment"] = [-0.04, 0.0, 0.0]  # (singular: see above)
    d["pods"][3]["attachment"] = [0.04, 0.0, 0.0]
    bad = tmp_path / "bad.toml"
    bad.write_text(_to_toml(d))
    assert kinematics.load_checked_machine(good) == kinematics.load_checked_machine(good)
    assert calls == [str(good)]
    for _ in range(2):
        with pytest.raises(MachineError, match=r"\[workspace\]: .*singular pose"):
            kinematics.load_checked_machine(bad)
    assert calls == [str(good), str(bad), str(bad)]


def _first_out_of_reach(machine):
    """The corner and pod the reach check names, corner by corner and pod by pod (its reference)."""
    import numpy as np

    from speedopt.machine import rotation_x

    ws = machine.workspace
    th = math.radians(ws.theta_max_deg)
    for ang in np.linspace(0, 2 * np.pi, 16, endpoint=False):
        for z in (ws.z_min, ws.z_max):
            for theta in (-th, 0.0, th):
                tip = np.array([ws.radius * math.cos(ang), ws.radius * math.sin(ang), z])
                rot = np.array(rotation_x(math.cos(theta), math.sin(theta)))
                origin = tip - rot @ np.array(machine.nozzle)
                for i, pod in enumerate(machine.pods, start=1):
                    att = np.array(pod.attachment)
                    d = origin + (rot @ att if pod.body == "platform" else att) - np.array(pod.rail_point)
                    k = np.array(pod.rail_direction)
                    if np.linalg.norm(d - (d @ k) * k) >= machine.link_length:
                        return f"pod {i} cannot reach tip ({tip[0]:.3f}, {tip[1]:.3f}, {tip[2]:.3f}) m at theta = " \
                               f"{math.degrees(theta):.0f} deg"
    return None


def test_the_reach_check_names_the_first_corner_out_of_reach():
    from dataclasses import replace

    from speedopt.machine import _check_reach

    named = set()
    for length in [0.25 + 0.0005 * k for k in range(301)]:
        machine = replace(reference_machine(), link_length=length)
        expected = _first_out_of_reach(machine)
        if expected is None:
            _check_reach(machine, "m.toml")
            continue
        with pytest.raises(MachineError, match="m.toml: \\[links\\] length: ") as err:
            _check_reach(machine, "m.toml")
        assert expected in str(err.value)
        named.add(expected)
    assert len(named) >= 5  # (several corners, at several angles)


def _to_toml(d) -> str:
    """Minimal TOML writer for the machine schema (tables, arrays of tables, numbers, strings, lists)."""
    def val(v):
        if isinstance(v, str):
            return '"' + v + '"'
        if isinstance(v, list):
            return "[" + ", ".join(val(x) for x in v) + "]"
        return repr(v)

    out = []
    for section, table in d.items():
        if isinstance(table, list):
            for item in table:
                out.append(f"[[{section}]]")
                out += [f"{k} = {val(v)}" for k, v in item.items()]
        else:
            out.append(f"[{section}]")
            out += [f"{k} = {val(v)}" for k, v in table.items()]
    return "\n".join(out) + "\n"


def _numeric_keys(d):
    """(section, pod index or None, key, value) for every number, or vector with a non-zero entry, in d."""
    for section, table in d.items():
        for index, keys in (enumerate(table) if isinstance(table, list) else [(None, table)]):
            for key, value in keys.items():
                if isinstance(value, float | int) or (isinstance(value, list) and any(value)):
                    yield section, index, key, value


def test_every_key_of_a_machine_file_reaches_the_machine(tmp_path):
    """A machine file is read key by key: the unchanged file gives the reference machine, and nudging any
    single number (the largest entry of a vector; a rail direction is tilted) gives a different machine,
    the same one the dict route builds, so no key is silently ignored or mixed up with another."""
    f = tmp_path / "ref.toml"
    f.write_text(_to_toml(reference_dict()))
    assert load_machine(f) == reference_machine()
    nudged = 0
    for section, index, key, value in _numeric_keys(reference_dict()):
        d = reference_dict()
        table = d[section][index] if index is not None else d[section]
        if key == "rail_direction":  # read as a unit vector: tilt it (a longer one is the same direction)
            table[key] = [value[0] + 0.01, *value[1:]]
        elif isinstance(value, list):
            i = max(range(len(value)), key=lambda j: abs(value[j]))
            table[key] = [*value[:i], value[i] * 1.01, *value[i + 1:]]
        else:
            table[key] = value * 1.01 if value else 0.001  # a zero (z_min) moves by 1 mm
        f.write_text(_to_toml(d))
        m = load_machine(f)
        assert m != reference_machine(), f"[{section}] {key} changed nothing"
        assert m == machine_from_dict(d, str(f))
        nudged += 1
    assert nudged >= 35


def test_with_values_validates_fields():
    m = reference_machine()
    assert m.with_values(platform_mass=0.4).platform_mass == 0.4
    with pytest.raises(MachineError, match="slider_mass: must not be negative"):
        m.with_values(slider_mass=-0.1)
    with pytest.raises(MachineError, match="link_length: must be > 0"):
        m.with_values(link_length=0.0)
    with pytest.raises(MachineError, match=r"\[links\] length: .* too short"):
        m.with_values(link_length=0.2)


_DOC_NUMBER = re.compile(r"(?<![\w^.])[-+]?\d+(?:\.\d+)?(?:e[-+]?\d+)?")


def _documented_values(text: str) -> dict[str, list[float]]:
    """Numbers in the value column of docs/reference-machine.md's tables, by the `[section] key` they name."""
    out: dict[str, list[float]] = {}
    for row in text.splitlines():
        cells = [c.strip() for c in re.split(r"(?<!\\)\|", row.strip().strip("|"))] if row.startswith("|") else []
        keyed = [i for i, c in enumerate(cells) if re.match(r"`\[\[?\w+\]?\]", c)]
        if not keyed or keyed[0] + 1 >= len(cells):
            continue
        i = keyed[0]
        section = re.match(r"`(\[\[?\w+\]?\](?: #\d)?)", cells[i]).group(1)
        numbers = [float(x) for x in _DOC_NUMBER.findall(cells[i + 1])]
        for key in re.findall(r"(\w+)`", cells[i]):
            out[f"{section} {key}"] = numbers
    return out


def test_reference_machine_document_matches_the_file():
    """Every number of reference.toml's [section] key appears in docs/reference-machine.md's row for that key
    (zeros of vectors may be left out, e.g. a rail's z), and no section or pod of the file is undocumented."""
    doc = (Path(__file__).parent.parent / "docs" / "reference-machine.md").read_text("utf-8")
    documented = _documented_values(doc)
    checked = 0
    for section, table in reference_dict().items():
        if section == "machine":
            continue
        items = [(f"[[pods]] #{i}", pod) for i, pod in enumerate(table, 1)] if section == "pods" \
            else [(f"[{section}]", table)]
        for where, keys in items:
            for key, value in keys.items():
                numbers = value if isinstance(value, list) else [value]
                if isinstance(value, str):
                    assert f'body = "{value}"' in doc or value in documented.get(f"{where} {key}", []), key
                    continue
                row = documented.get(f"{where} {key}", documented.get(f"[[pods]] {key}"))
                assert row is not None, f"{where} {key} is not documented"
                for x in numbers:
                    assert x == 0 or any(math.isclose(abs(x), abs(y), rel_tol=1e-12) for y in row), \
                        f"{where} {key} = {value} but the document says {row}"
                checked += 1
    assert checked >= 35
