"""Sweep throughput with 1 and 2 jobs, measured in one run (issue 8)."""

from __future__ import annotations

from speedopt.studies.sweep import sweep_throughput

from .common import table


def run(quick: bool = False) -> dict:
    rows, data = [], {}
    for kind, points in (("duration", 16 if quick else 40), ("limits", 6 if quick else 16)):
        for jobs in (1, 2):
            r = sweep_throughput(jobs=jobs, points=points, kind=kind)
            data[f"{kind}_{jobs}"] = r
        one, two = data[f"{kind}_1"], data[f"{kind}_2"]
        rows.append([kind, points, f"{one['points_per_s']:.2f}", f"{two['points_per_s']:.2f}",
                     f"{two['points_per_s'] / one['points_per_s']:.2f}x"])
    md = ("Paper helix, reference machine. `duration`: the constant law over 4-40 s, each point sampled and "
          "re-checked with the exact dynamics; `limits`: shortest time by topp (300 grid points) over force "
          "limits 10-30 N. Pool start-up (worker processes rebuilding the CasADi functions) is included.\n\n"
          + table(["sweep", "points", "1 job [points/s]", "2 jobs [points/s]", "2 jobs / 1 job"], rows)
          + "\n\nWith two cores, two jobs only pay where each point outweighs the pool's start-up (about 1.5 s) and "
            "the machine has an idle core; the results are identical either way (a test checks it).")
    return {"title": "Sweep throughput", "markdown": md, "data": data}
