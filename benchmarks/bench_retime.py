"""Re-timing G-code: moves per second, with one and two processes, and how the cost grows (issue 9).

Each measurement re-times a fixture repeated 1x, 2x and 4x (its print body, in order).  One
process (``jobs=1``): CPU time next to wall time, since these machines are shared.  Two processes
(``jobs=2``, segments timed in worker processes): wall time, measured in the same run, and the
ratio to one process.  The output is identical either way (tested).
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


def _measure(name: str, reps: int, jobs: int) -> dict:
    lines = _repeated(read_lines(DATA / name), reps)
    wall, cpu = time.perf_counter(), time.process_time()
    _, report = retime_gcode(lines, file=name, progress=False, jobs=jobs)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    return {"file": name, "reps": reps, "jobs": jobs, "moves": report.moves, "cpu_s": cpu, "wall_s": wall,
            "moves_per_cpu_s": report.moves / cpu, "moves_per_wall_s": report.moves / wall,
            "duration_s": report.duration_s, "slicer_estimate_s": report.slicer_estimate_s}


def run(quick: bool = False) -> dict:
    fixtures = FIXTURES[:2] if quick else FIXTURES
    scales = (1, 2) if quick else (1, 2, 4)
    _measure("box-20mm.gcode", 1, 1)  # warm the CasADi and solver caches (and compile the dynamics)
    rows, data = [], []
    for name in fixtures:
        base = None
        for reps in scales:
            one = _measure(name, reps, 1)
            two = _measure(name, reps, 2)
            data += [one, two]
            base = base or one
            growth = one["cpu_s"] / base["cpu_s"]
            est = one["slicer_estimate_s"]
            rows.append([name, f"{reps}x", f"{one['moves']:,}", f"{one['cpu_s']:.1f}", f"{one['wall_s']:.1f}",
                         f"{one['moves_per_cpu_s']:,.0f}", f"{growth:.2f}x for {reps}x", f"{two['wall_s']:.1f}",
                         f"{two['moves_per_wall_s']:,.0f}", f"{one['wall_s'] / two['wall_s']:.2f}x",
                         f"{one['duration_s']:.1f}" + (f" (slicer: {est * reps:.0f})" if est and reps == 1 else "")])
    md = ("`retime_gcode` on the PrusaSlicer fixtures (reference machine, tolerance 0.02 mm), each fixture's body "
          "repeated 1x, 2x, 4x. Cost should grow linearly: the 'CPU growth' column is the CPU time relative to 1x. "
          "With two jobs the file's segments (about 1000 moves each, cut at travels and retractions) are timed "
          "in two worker processes, forked once the file has a third segment (their start is included), and "
          "the last segment in this process; the output is identical. A spiral-vase chain cannot be split: the "
          "1x vase is one long segment and a short one, both timed in this process.\n\n"
          + table(["file", "length", "moves", "CPU [s]", "wall [s]", "moves per CPU s", "CPU growth",
                   "2 jobs: wall [s]", "2 jobs: moves per s", "2 jobs: speed-up", "estimated print time [s]"], rows)
          + "\n\nThe estimated print time is what the drive limits allow; it ignores the file's F (speedopt does "
            "not cap speed by the slicer's feed rates), hence far below the slicer's estimate.")
    return {"title": "Re-timing G-code: throughput and scaling", "markdown": md, "data": {"runs": data}}
