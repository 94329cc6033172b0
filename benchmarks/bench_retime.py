"""Re-timing G-code: moves per second and how the cost grows with the file (issue 9).

Each measurement re-times a fixture repeated 1x, 2x and 4x (its print body, in order) in this
process; CPU time is reported next to wall time, since these machines are shared.
"""

from __future__ import annotations

import time
from pathlib import Path

from speedopt.retime import read_lines, retime_gcode

from .common import table

DATA = Path(__file__).resolve().parent.parent / "tests" / "data"
FIXTURES = ("paper-cylinder-vase.gcode", "box-20mm.gcode", "paper-cylinder-solid.gcode")


def _repeated(lines: list[str], reps: int) -> list[str]:
    estimate = [ln for ln in lines if "estimated printing time" in ln]
    body = [ln for ln in lines if "estimated printing time" not in ln]
    return body * reps + estimate


def _measure(name: str, reps: int) -> dict:
    lines = _repeated(read_lines(DATA / name), reps)
    wall, cpu = time.perf_counter(), time.process_time()
    _, report = retime_gcode(lines, file=name, progress=False)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    return {"file": name, "reps": reps, "moves": report.moves, "cpu_s": cpu, "wall_s": wall,
            "moves_per_cpu_s": report.moves / cpu, "duration_s": report.duration_s,
            "slicer_estimate_s": report.slicer_estimate_s}


def run(quick: bool = False) -> dict:
    fixtures = FIXTURES[:2] if quick else FIXTURES
    scales = (1, 2) if quick else (1, 2, 4)
    _measure("box-20mm.gcode", 1)  # warm the CasADi and solver caches
    rows, data = [], []
    for name in fixtures:
        base = None
        for reps in scales:
            m = _measure(name, reps)
            data.append(m)
            base = base or m
            growth = m["cpu_s"] / base["cpu_s"]
            est = m["slicer_estimate_s"]
            rows.append([name, f"{reps}x", f"{m['moves']:,}", f"{m['cpu_s']:.1f}", f"{m['wall_s']:.1f}",
                         f"{m['moves_per_cpu_s']:,.0f}", f"{growth:.2f}x for {reps}x",
                         f"{m['duration_s']:.1f}" + (f" (slicer: {est * reps:.0f})" if est and reps == 1 else "")])
    md = ("`retime_gcode` on the PrusaSlicer fixtures (reference machine, tolerance 0.02 mm), each fixture's body "
          "repeated 1x, 2x, 4x. Cost should grow linearly: the 'CPU growth' column is the CPU time relative to 1x.\n\n"
          + table(["file", "length", "moves", "CPU [s]", "wall [s]", "moves per CPU s", "CPU growth",
                   "estimated print time [s]"], rows)
          + "\n\nThe estimated print time is what the drive limits allow; it ignores the file's F (speedopt does "
            "not cap speed by the slicer's feed rates), hence far below the slicer's estimate.")
    return {"title": "Re-timing G-code: throughput and scaling", "markdown": md, "data": {"runs": data}}
