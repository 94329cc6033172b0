"""Re-timing throughput against the code of the day issue 14 asked for "no lower than today's".

Issue 14 (Klipper-faithful output) set the target "re-timing throughput no lower than today's
(2000 moves/s with two processes on the fixtures)".  That figure was measured on the code of
that day (commit :data:`REFERENCE`, whose ``benchmarks/RESULTS.md`` gives 2,227 / 2,706 / 3,345
moves/s on box / vase / solid) on a machine that was then quieter: these machines are shared and
their speed changes by 2x within a day, so a figure measured today is compared with the reference
code run in the same run, not with the figure written down then.

The reference is taken from this repository's history (``git archive``; skipped, saying so,
without git or without that commit, e.g. in a shallow clone).  Every variant runs in its own child
process with ``PYTHONPATH`` pointing at its code: the fixture is re-timed once to warm the on-disk
caches and the process, then timed a second time, ``--jobs 2`` (``retime_file`` in-process, as the
reference's own benchmark did: imports and the realised replay are not included).  Variants,
interleaved file by file, best of the repeats:

* reference: the code of that day, generic output, its defaults (no flow cap then);
* klipper, no flow cap: today's default encoding on the same problem as the reference;
* klipper: today's defaults (the hot end's flow cap on);
* generic, no flow cap: today's F-only output.

Moves per wall second (the issue's measure) and per CPU second (this process and its workers).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from .common import table

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT / "tests" / "data"
REFERENCE = "88c40f2ce8d62ec35e9fe4104b62e1dad204acb7"  # main when issue 14 was filed (2026-12-13)
FIXTURES = ("box-20mm.gcode", "paper-cylinder-vase.gcode", "paper-cylinder-solid.gcode")
JOBS = 2
VARIANTS = {  # name -> (code, options)
    "reference": ("reference", {}),
    "klipper, no flow cap": ("today", {"firmware": "klipper", "flow_limit": False}),
    "klipper": ("today", {"firmware": "klipper"}),
    "generic, no flow cap": ("today", {"firmware": "generic", "flow_limit": False}),
}

# Runs in the child: re-time once to warm up, then once timed (wall and CPU of the process tree).
CHILD = r"""
import json, resource, sys, time
code, path, out, jobs, options = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4]), json.loads(sys.argv[5])
from speedopt.retime import retime_file
if code == "reference":
    run = lambda: retime_file(path, out, jobs=jobs, progress=False)
else:
    from speedopt.retime import RetimeOptions
    opts = RetimeOptions(jobs=jobs, **options)
    run = lambda: retime_file(path, out, options=opts, realised=False)
run()
def cpu():
    a, b = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return a.ru_utime + a.ru_stime + b.ru_utime + b.ru_stime
c, w = cpu(), time.perf_counter()
report = run()
w, c = time.perf_counter() - w, cpu() - c
print(json.dumps({"moves": report.moves, "wall_s": w, "cpu_s": c, "estimate_s": report.duration_s}))
"""


def _reference_tree(work: Path) -> tuple[Path | None, str]:
    """The reference commit's package unpacked under ``work``, or (None, why not)."""
    if shutil.which("git") is None:
        return None, "git not found"
    ref = work / "reference"
    ref.mkdir()
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", REFERENCE, "speedopt"], capture_output=True)
    if archive.returncode != 0:
        return None, f"commit {REFERENCE[:7]} not in this clone ({archive.stderr.decode().strip()[:120]})"
    subprocess.run(["tar", "-x", "-C", str(ref)], input=archive.stdout, check=True)
    return ref, ""


def _child(code_root: Path, code: str, gcode: Path, out: Path, options: dict) -> dict:
    env = {**os.environ, "PYTHONPATH": str(code_root)}
    r = subprocess.run([sys.executable, "-c", CHILD, code, str(gcode), str(out), str(JOBS), json.dumps(options)],
                       capture_output=True, text=True, env=env, cwd=str(out.parent))
    if r.returncode != 0:
        raise RuntimeError(f"{code} {gcode.name}: exit {r.returncode}: {r.stderr.strip()[-400:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def run(quick: bool = False) -> dict:
    repeats = 1 if quick else 2
    files = FIXTURES[:1] if quick else FIXTURES
    with tempfile.TemporaryDirectory(prefix="speedopt-bench-throughput-") as tmp:
        work = Path(tmp)
        ref, why = _reference_tree(work)
        roots = {"reference": ref, "today": ROOT}
        variants = {k: v for k, v in VARIANTS.items() if roots[v[0]] is not None}
        best: dict[tuple[str, str], dict] = {}
        for _ in range(repeats):
            for name in files:
                for variant, (code, options) in variants.items():
                    res = _child(roots[code], code, DATA / name, work / f"{code}.{name}", options)
                    key = (name, variant)
                    if key not in best or res["wall_s"] < best[key]["wall_s"]:
                        best[key] = res
    rows, data = [], []
    for name in files:
        base = best.get((name, "reference"))
        for variant in variants:
            r = best[(name, variant)]
            ratio = None if base is None else base["wall_s"] / r["wall_s"]
            data.append({"file": name, "variant": variant, **r, "moves_per_wall_s": r["moves"] / r["wall_s"],
                         "moves_per_cpu_s": r["moves"] / r["cpu_s"], "speed_vs_reference": ratio})
            rows.append([name, variant, f"{r['moves']:,}", f"{r['wall_s']:.2f}", f"{r['moves'] / r['wall_s']:,.0f}",
                         f"{r['moves'] / r['cpu_s']:,.0f}", "" if ratio is None else f"{ratio:.2f}x",
                         f"{r['estimate_s']:.1f}"])
    head = (f"Moves re-timed per second with `--jobs {JOBS}` (`retime_file` in a child process after a warm-up run; "
            f"imports and the realised replay not included), today's code against the code of {REFERENCE[:7]} "
            "(main when issue 14 was filed; its own figures then: 2,227 / 2,706 / 3,345 moves/s on box / vase / "
            "solid), interleaved in one run, best of "
            f"{repeats}. Target of issue 14: the Klipper output no slower than the reference on every fixture. "
            "'speed' is the reference's wall time over the variant's.\n\n")
    if ref is None:
        head += f"**The reference was not measured: {why}.**\n\n"
    md = head + table(["file", "variant", "moves", "wall [s]", "moves per wall s", "moves per CPU s", "speed",
                       "estimate [s]"], rows)
    return {"title": "Re-timing throughput against the code of issue 14's day", "markdown": md,
            "data": {"reference": REFERENCE, "reference_skipped": why or None, "jobs": JOBS, "rows": data}}
