"""Print chains (speedopt.gcode.chains) against the grouping written plainly, on real files and on
commands, zero-length travels and retractions in every place."""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from pathlib import Path

import pytest

from speedopt.gcode import CHAIN_SAFE_COMMANDS, Move, Passthrough, chain_parts, parse_gcode

DATA = Path(__file__).resolve().parents[1] / "data"


def _reference(items: Iterable, part: int | None = None) -> Iterator[tuple]:
    """chain_parts as first written, with its close as a nested generator."""
    chain: list[Move] = []
    last: Move | None = None
    pending: list[Move] = []

    def close():
        nonlocal chain, last, pending
        if last is not None:
            yield "print", chain, False
        for m in pending:
            yield "travel", m, False
        chain, last, pending = [], None, []

    for item in items:
        if isinstance(item, Passthrough):
            if item.command is not None and item.command not in CHAIN_SAFE_COMMANDS:
                yield from close()
            continue
        if item.kind == "extrude":
            if last is not None and item.start == last.end and item.theta_start == last.theta_end:
                chain.extend(pending)
                pending = []
                chain.append(item)
            else:
                yield from close()
                chain = [item]
            last = item
            if part is not None and len(chain) >= part:
                yield "print", chain, True
                chain = []
        elif item.kind == "travel" and item.is_zero_length and last is not None:
            pending.append(item)
        else:
            yield from close()
            yield item.kind, item, False
    yield from close()


def _key(groups: Iterable[tuple]) -> list[tuple]:
    return [(kind, [m.line for m in obj] if kind == "print" else obj.line, more) for kind, obj, more in groups]


ODD = ["G1 F1800", "G1 X1 Y0 E1", "G1 F1200", "G1 F900", "G1 X2 Y0 E1", "M106 S10", "G1 X3 Y0 E1", "G92 E0",
       "G1 X4 Y0 E1", "G1 F100", "G0 X5 Y5", "G1 F200", "G1 X6 Y5 E1", "G1 E-1", "G1 X7 Y5 E1", "G4 P0",
       "G1 F300", "G1 X7 Y6 E1", "G1 X7 Y6 A10", "G1 X8 Y6 E1", "G1 F300", "; end", "M107", "G1 X9 Y6 E1",
       "G1 F50", "G1 F60"]


@pytest.mark.parametrize("part", [None, 1, 2, 3, 7, 2000])
@pytest.mark.parametrize("name", ["box-20mm.gcode", "paper-cylinder-vase.gcode", "paper-cylinder-solid.gcode", None])
def test_chains_are_grouped_as_written_plainly(name, part):
    lines = ODD if name is None else (DATA / name).read_text().splitlines()[:6000]
    items = list(parse_gcode(lines, name))
    groups = _key(chain_parts(iter(items), part))
    assert groups == _key(_reference(items, part))
    assert sum(k == "print" for k, _, _ in groups) >= 3 and any(k == "travel" for k, _, _ in groups)
