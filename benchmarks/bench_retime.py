"""Re-timing G-code against slicing it, and moves per CPU second (issues 9 and 16).

1. PrusaSlicer slices a model (a cylinder written here as STL, centred on the machine origin) and
   ``speedopt retime --jobs 1`` re-times the G-code it wrote, one after the other in the same run;
   each is a child process and its CPU time (user + system) comes from ``getrusage`` of the
   children, so other load on the shared machine does not count (each child the best of
   :data:`REPEATS` runs: the load still slows a run down).  The children import speedopt from
   bytecode written by a warm-up run, as a pip-installed package does (see ``_child_env``).
   Reported: both CPU times and their ratio (issue 16's target: re-timing at most 3x the
   slicing).  Without ``prusa-slicer`` (``apt-get install prusa-slicer``) the benchmark says so
   and measures only part 2.
2. Every fixture re-timed by ``speedopt retime`` in a child process, with one process
   (``--jobs 1``) and with all cores (``--jobs`` = the core count): moves per CPU second (CPU of
   the whole process tree) and per wall second.  The output is identical either way (tested).
3. Where the time goes: each fixture re-timed once more (``--jobs 1``) with every stage's CPU
   time taken in the same child (:data:`STAGES`).
"""

from __future__ import annotations

import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from .common import table

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT / "tests" / "data"
FIXTURES = ("paper-cylinder-vase.gcode", "box-20mm.gcode", "paper-cylinder-solid.gcode")
CYLINDER = {"radius_mm": 15.0, "height_mm": 15.0}  # about 27 000 moves with PrusaSlicer's defaults
QUICK_CYLINDER = {"radius_mm": 10.0, "height_mm": 4.0}
SLICER_OPTIONS = ["--layer-height", "0.2"]


def _child_env(pycache: Path, env: dict | None) -> dict:
    """The environment of a child: this checkout first on the path, and bytecode kept in
    ``pycache`` (written by the warm-up run), as an installed package has it from pip: with
    PYTHONDONTWRITEBYTECODE set (some shells and containers do) every process would compile
    speedopt's sources again, some 0.2 CPU s no user pays."""
    out = {**os.environ, "PYTHONPATH": str(ROOT), "PYTHONPYCACHEPREFIX": str(pycache), **(env or {})}
    out.pop("PYTHONDONTWRITEBYTECODE", None)
    return out


REPEATS = 2  # every child is run this many times and its lowest CPU time kept (the machines are shared)
SLICE_ROUNDS = 3  # slicing and re-timing the cylinder alternate this many times (their ratio is the figure)


def _child(cmd: list[str], env: dict | None = None, repeats: int = REPEATS) -> dict:
    """Run ``cmd`` to completion ``repeats`` times; the run of least CPU time (user + system, s,
    its own children included): its CPU and wall time."""
    best = None
    for _ in range(repeats):
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        wall = time.perf_counter()
        r = subprocess.run(cmd, capture_output=True, text=True, env=env)
        wall = time.perf_counter() - wall
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
        if r.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd[:4])} ... exit {r.returncode}: {r.stderr.strip()[-300:]}")
        if best is None or cpu < best["cpu_s"]:
            best = {"cpu_s": cpu, "wall_s": wall}
    return best


def _retime(gcode: Path, out_dir: Path, jobs: int, env: dict | None = None, repeats: int = REPEATS) -> dict:
    out, report = out_dir / f"{gcode.stem}.j{jobs}.gcode", out_dir / f"{gcode.stem}.j{jobs}.json"
    res = _child([sys.executable, "-m", "speedopt", "retime", str(gcode), "-o", str(out), "--report", str(report),
                  "--jobs", str(jobs)], _child_env(out_dir / "pycache", env), repeats)
    moves = json.loads(report.read_text())["moves"]
    return {**res, "file": gcode.name, "jobs": jobs, "moves": moves, "moves_per_cpu_s": moves / res["cpu_s"],
            "moves_per_wall_s": moves / res["wall_s"]}


# Where a re-timing's CPU time goes: (stage, module, attribute, generator?) patched with a timer in
# a child process (``--stages``).  The stages do not nest in one another (a stage's function called
# from within the same stage, as batch_lines calls item_lines, is not timed twice); "other" is the
# rest (the stream's glue, feeds, reading lines, the report).  The timers add about a microsecond per call.
STAGES = [
    ("parsing", "speedopt.retime.run", "parse_gcode", True),
    ("blending", "speedopt.retime.chain", "blend_corners", False),
    ("blending", "speedopt.retime.batch", "blend_corners", False),
    ("window solve (topp)", "speedopt.timing.windows", "WindowedTiming._solve", False),
    ("window re-check", "speedopt.timing.windows", "WindowedTiming._kept", False),
    ("Klipper encoding", "speedopt.firmware.encode", "ChainEncoder.release", False),
    ("travels", "speedopt.retime.travels", "TravelQueue.plan", False),
    ("writing", "speedopt.gcode.writer", "RetimedWriter.batch_lines", False),
    ("writing", "speedopt.gcode.writer", "RetimedWriter.item_lines", False),
    ("realised replay", "speedopt.retime.run", "add_realised", False),
]


def _stage_timer(fn, stage: str, spent: dict, generator: bool, inside: set | None = None):
    """``fn`` with its CPU time added to ``spent[stage]`` (a generator's: each step's); a call made
    while ``stage`` is already being timed (``inside``: the stages being timed) is not added again."""
    clock = time.process_time
    inside = set() if inside is None else inside
    if generator:
        def timed(*args, **kwargs):
            it = iter(fn(*args, **kwargs))
            while True:
                t = clock()
                try:
                    item = next(it)
                except StopIteration:
                    spent[stage] += clock() - t
                    return
                spent[stage] += clock() - t
                yield item
    else:
        def timed(*args, **kwargs):
            if stage in inside:
                return fn(*args, **kwargs)
            inside.add(stage)
            t = clock()
            try:
                return fn(*args, **kwargs)
            finally:
                spent[stage] += clock() - t
                inside.discard(stage)
    return timed


def _stages_child(gcode: str, out: str, report: str) -> None:
    """In a child: ``speedopt retime --jobs 1`` in-process with every stage timed; prints JSON."""
    import importlib

    from speedopt.cli import collect_for_one_job, main, one_blas_thread

    one_blas_thread()  # as the speedopt program runs (before the stages' modules import numpy)
    spent, inside = {stage: 0.0 for stage, *_ in STAGES}, set()
    for stage, module, attribute, generator in STAGES:
        owner = importlib.import_module(module)
        *path, name = attribute.split(".")
        for part in path:
            owner = getattr(owner, part)
        setattr(owner, name, _stage_timer(getattr(owner, name), stage, spent, generator, inside))
    collect_for_one_job()  # as the speedopt program runs
    start = time.process_time()  # interpreter start-up and imports up to here
    if main(["retime", gcode, "-o", out, "--report", report, "--jobs", "1"]) != 0:
        raise SystemExit("speedopt retime failed")
    total = time.process_time()
    print(json.dumps({"total_s": total, "start_up_s": start, **spent,
                      "other": total - start - sum(spent.values())}))


def _stages(gcode: Path, out_dir: Path) -> dict:
    out, report = out_dir / f"{gcode.stem}.stages.gcode", out_dir / f"{gcode.stem}.stages.json"
    r = subprocess.run([sys.executable, "-m", "benchmarks.bench_retime", "--stages", str(gcode), str(out),
                        str(report)], capture_output=True, text=True, cwd=ROOT,
                       env=_child_env(out_dir / "pycache", None))
    if r.returncode != 0:
        raise RuntimeError(f"stage profile of {gcode.name}: exit {r.returncode}: {r.stderr.strip()[-300:]}")
    data = json.loads(r.stdout.strip().splitlines()[-1])
    return {"file": gcode.name, "moves": json.loads(report.read_text())["moves"], **data}


def _slice(work: Path, quick: bool, repeats: int = REPEATS) -> tuple[Path | None, dict]:
    """The sliced cylinder's G-code and the slicer's figures, or (None, why not)."""
    if shutil.which("prusa-slicer") is None:
        return None, {"skipped": "prusa-slicer not found (apt-get install -y prusa-slicer)"}
    from .corpus import BED, PRUSA_COMMON, _circle, _facets_prism, _write_stl

    shape = QUICK_CYLINDER if quick else CYLINDER
    stl = _write_stl(work / "cylinder.stl", _facets_prism(_circle(shape["radius_mm"], 96), 0.0, shape["height_mm"]))
    gcode = work / "cylinder.gcode"
    res = _child(["prusa-slicer", "--export-gcode", "--center", "0,0", f"--bed-shape={BED}", *PRUSA_COMMON,
                  *SLICER_OPTIONS, "-o", str(gcode), str(stl)], repeats=repeats)
    return gcode, {**res, **shape}


def _slice_and_retime(work: Path, quick: bool) -> tuple[Path | None, dict, dict | None]:
    """The cylinder sliced and re-timed in turn, SLICE_ROUNDS times: the best CPU time of each.
    Alternating them lets both see the same machine (PrusaSlicer's threads make its CPU time vary
    with the load, 0.9-1.2 s here); the same G-code every round."""
    gcode, sliced = _slice(work, quick, repeats=1)
    if gcode is None:
        return None, sliced, None
    retimed = None
    for n in range(SLICE_ROUNDS):
        if n:
            again = _slice(work, quick, repeats=1)[1]
            if again["cpu_s"] < sliced["cpu_s"]:
                sliced = again
        r = _retime(gcode, work, 1, repeats=1)
        if retimed is None or r["cpu_s"] < retimed["cpu_s"]:
            retimed = r
    return gcode, sliced, retimed


def run(quick: bool = False) -> dict:
    jobs_all = os.cpu_count() or 1
    with tempfile.TemporaryDirectory(prefix="speedopt-bench-retime-") as tmp:
        work = Path(tmp)
        # warm the on-disk caches (compiled dynamics, kernels, bytecode)
        _retime(DATA / "box-20mm.gcode", work, 1, repeats=1)
        gcode, sliced, retimed = _slice_and_retime(work, quick)
        # the same with toppra instead of the compiled TOPP-RA kernel (same output)
        with_toppra = _retime(gcode, work, 1, {"SPEEDOPT_TOPP_KERNEL": "0"}) if gcode is not None else None
        fixtures = [_retime(DATA / name, work, jobs) for name in (FIXTURES[:2] if quick else FIXTURES)
                    for jobs in (1, jobs_all)]
        stages = [_stages(DATA / name, work) for name in (FIXTURES[:2] if quick else FIXTURES)]
    if retimed is not None:
        ratio = retimed["cpu_s"] / sliced["cpu_s"]
        md = (f"PrusaSlicer slices a cylinder (radius {sliced['radius_mm']:g} mm, {sliced['height_mm']:g} mm high, "
              f"`{' '.join(SLICER_OPTIONS)}`, otherwise its defaults) in **{sliced['cpu_s']:.2f} CPU s**; "
              f"`speedopt retime --jobs 1` re-times its {retimed['moves']:,} moves in **{retimed['cpu_s']:.2f} CPU s**"
              f" ({retimed['moves_per_cpu_s']:,.0f} moves per CPU s): **{ratio:.1f}x the slicing** (target of "
              "issue 16: at most 3x; then no slower than slicing). With toppra in place of the compiled TOPP-RA "
              f"kernel (`SPEEDOPT_TOPP_KERNEL=0`) the re-timing takes {with_toppra['cpu_s']:.2f} CPU s "
              f"({with_toppra['cpu_s'] / sliced['cpu_s']:.1f}x the slicing). All are child processes measured by "
              f"getrusage in the same run: the slicing and the re-timing alternated {SLICE_ROUNDS} times, the best "
              f"of each; the others each the best of {REPEATS} runs.\n\n")
    else:
        ratio = None
        md = f"Slicing comparison skipped: {sliced['skipped']}.\n\n"
    rows = [[r["file"], f"{r['jobs']}", f"{r['moves']:,}", f"{r['cpu_s']:.2f}", f"{r['wall_s']:.2f}",
             f"{r['moves_per_cpu_s']:,.0f}", f"{r['moves_per_wall_s']:,.0f}"] for r in fixtures]
    md += ("`speedopt retime` on the PrusaSlicer fixtures (reference machine, tolerance 0.02 mm) in a child process, "
           f"one process (`--jobs 1`) and all {jobs_all} cores (`--jobs {jobs_all}`: segments of about 1000 moves "
           "cut at travels and retractions timed in worker processes; CPU time of the whole process tree). "
           "Start-up (imports from bytecode, as installed; loading the cached compiled code) is included, and so is "
           "the default run's replay of "
           "the written Klipper output through Klipper's look-ahead (the report's `realised` block; "
           "`--no-realised` skips it). Target of issue 16: at least "
           "5000 moves per CPU s on every fixture in one process.\n\n"
           + table(["file", "jobs", "moves", "CPU [s]", "wall [s]", "moves per CPU s", "moves per wall s"], rows))
    names = ["start_up_s"] + list(dict.fromkeys(stage for stage, *_ in STAGES)) + ["other"]
    labels = ["start-up"] + names[1:-1] + ["other"]
    md += ("\n\nWhere the CPU time goes, one process (`--jobs 1`, the Klipper output, realised replay included), "
           "each stage timed in the same child (`python -m benchmarks.bench_retime --stages FILE OUT REPORT`); "
           "CPU s and share of the total:\n\n"
           + table(["stage", *[f"{st['file']} ({st['moves']:,} moves)" for st in stages]],
                   [[label, *[f"{st[name]:.2f} ({st[name] / st['total_s']:.0%})" for st in stages]]
                    for label, name in zip(labels, names, strict=True)]
                   + [["total", *[f"{st['total_s']:.2f}" for st in stages]]]))
    return {"title": "Re-timing G-code against slicing it; moves per CPU second", "markdown": md,
            "data": {"slice": sliced, "retime_sliced": retimed, "retime_sliced_toppra": with_toppra,
                     "ratio_retime_to_slice_cpu": ratio,
                     "fixtures": fixtures, "stages": stages}}


if __name__ == "__main__":
    if len(sys.argv) == 5 and sys.argv[1] == "--stages":
        _stages_child(*sys.argv[2:])
    else:
        raise SystemExit("usage: python -m benchmarks.bench_retime --stages FILE.gcode OUT.gcode REPORT.json")
