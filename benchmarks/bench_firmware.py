"""What Klipper makes of re-timed G-code, and the real gain over the slicer's file (issue 14).

Every fixture (``tests/data/*.gcode``; quick: the head of the box fixture) is re-timed in this
process, drive-only (``flow_limit=False``: the drives bind, as in docs/slicer-integration.md),
with ``--firmware klipper`` and with ``--firmware generic``; each written file is read back and
replayed through Klipper's look-ahead (:mod:`speedopt.firmware`) with the documented printer.cfg
(``max_velocity`` 5000 mm/s, otherwise Klipper's defaults; the Klipper output's own prologue sets
its acceleration per line, its square corner velocity and minimum cruise ratio).  Reported side by
side: speedopt's estimate of the motion (retractions left out), the realised motion time and
their ratio, the peak of each drive quantity over its limit, the time above each limit, the output
size over the input's, the moves per second of print the firmware host must process (written
G0-G3 lines / realised duration), and the re-timing throughput (moves per CPU second of this
process, ``time.process_time``, one process; the replay not included).

The real gain: the slicer's original file replayed with the highest single acceleration whose
drive loads stay within the limits, found by geometric bisection on ``max_accel`` (square corner
velocity 10 mm/s, Klipper's default minimum cruise ratio 0.5, ``max_velocity`` 5000 mm/s), once
with its F ignored (every move may reach ``max_velocity``) and once with its F kept; "within the
limits" is taken both as peak force only and as every limit (force, power, drive velocity and
acceleration), since the re-timed output keeps all of them.
"""

from __future__ import annotations

import math
import sys
import tempfile
import time
from pathlib import Path

from speedopt.firmware import KlipperSettings, replay_items
from speedopt.gcode import parse_gcode
from speedopt.gcode.files import iter_lines
from speedopt.retime import RetimeOptions, retime_file
from speedopt.retime.realised import realised_block

from .common import table

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT / "tests" / "data"
PRINTER = KlipperSettings(max_velocity=5000.0)  # docs/slicer-integration.md, "Output for Klipper"
BASELINE_SCV = 10.0  # mm/s
ACCEL_RANGE = (1000.0, 300000.0)  # mm/s^2, bisected geometrically
QUICK_LINES = 2000
LIMITS = ("force", "power", "velocity", "acceleration")


def _fixtures(quick: bool, work: Path) -> list[Path]:
    files = sorted(DATA.glob("*.gcode"))
    if not quick:
        return files
    head = work / "box-20mm-head.gcode"
    head.write_text("\n".join((DATA / "box-20mm.gcode").read_text().splitlines()[:QUICK_LINES]) + "\n")
    return [head]


def _written_moves(path: Path) -> int:
    n = 0
    with open(path, encoding="utf-8") as fh:
        for line in fh:
            head = line.lstrip()[:3].upper()
            if head[:2] in ("G0", "G1", "G2", "G3") and (len(head) < 3 or not head[2].isdigit()):
                n += 1
    return n


def _encoded(src: Path, work: Path, firmware: str) -> dict:
    """Re-time ``src`` for ``firmware``, replay the written file, and the figures of both."""
    out = work / f"{src.stem}.{firmware}.gcode"
    opts = RetimeOptions(firmware=firmware, jobs=1, progress=False, flow_limit=False, printer=PRINTER,
                         file=str(src))
    cpu = time.process_time()
    report = retime_file(src, out, options=opts, realised=False)
    cpu = time.process_time() - cpu
    real = realised_block(out, opts, report)
    written = _written_moves(out)
    return {"firmware": firmware, "moves": report.moves, "retime_cpu_s": cpu, "moves_per_cpu_s": report.moves / cpu,
            "estimate_s": report.duration_s, "output_bytes": out.stat().st_size,
            "size_ratio": out.stat().st_size / src.stat().st_size, "written_moves": written,
            "firmware_moves_per_s": written / real["duration_s"], "realised": real}


def _best_accel(items: list, use_feed: bool, limits: tuple[str, ...], steps: int) -> dict:
    """The highest max_accel (mm/s^2, to a factor ``(hi/lo)^(1/2^steps)``) whose replay keeps the
    peaks of ``limits`` within the machine's, and that replay's figures."""

    def replay(accel: float):
        s = KlipperSettings(max_velocity=PRINTER.max_velocity, max_accel=accel,
                            square_corner_velocity=BASELINE_SCV)
        return replay_items(items, s, ignore_feed=not use_feed)

    def ok(r) -> bool:
        return all(r.peak_ratio.get(k, 0.0) <= 1.0 for k in limits)

    lo, hi = ACCEL_RANGE
    best = replay(lo)
    if not ok(best):
        return _baseline(lo, best, use_feed, limits, note="even the lowest acceleration tried exceeds a limit")
    top = replay(hi)
    if ok(top):
        return _baseline(hi, top, use_feed, limits, note="the highest acceleration tried is within the limits")
    for _ in range(steps):
        mid = math.sqrt(lo * hi)
        r = replay(mid)
        if ok(r):
            lo, best = mid, r
        else:
            hi = mid
    return _baseline(lo, best, use_feed, limits)


def _baseline(accel: float, r, use_feed: bool, limits: tuple[str, ...], note: str = "") -> dict:
    return {"use_feed": use_feed, "limits": list(limits), "max_accel_mm_s2": accel, "motion_time_s": r.motion_time_s,
            "duration_s": r.duration_s, "peak_ratio": dict(r.peak_ratio), "note": note}


def _fixture(src: Path, work: Path, steps: int) -> dict:
    print(f"  {src.name}: klipper", file=sys.stderr, flush=True)
    klipper = _encoded(src, work, "klipper")
    print(f"  {src.name}: generic", file=sys.stderr, flush=True)
    generic = _encoded(src, work, "generic")
    print(f"  {src.name}: baselines", file=sys.stderr, flush=True)
    items = list(parse_gcode(iter_lines(src), str(src)))
    baselines = [_best_accel(items, use_feed, limits, steps) for use_feed in (False, True)
                 for limits in (("force",), LIMITS)]
    return {"file": src.name, "input_bytes": src.stat().st_size, "klipper": klipper, "generic": generic,
            "baselines": baselines}


def _pct(x: float) -> str:
    return f"{100 * x:.2f} %" if x else "0"


def _markdown(results: list[dict]) -> str:
    rows = []
    for res in results:
        for enc in (res["klipper"], res["generic"]):
            real = enc["realised"]
            above = ", ".join(f"{k} {_pct(v)}" for k, v in real["time_above_share"].items() if v) or "none"
            rows.append([res["file"], enc["firmware"], f"{real['estimate_motion_s']:.1f}",
                         f"{real['motion_time_s']:.1f}", f"**{real['ratio_to_estimate']:.3f}**",
                         f"{real['peak_ratio']['force']:.4f}", f"{real['peak_ratio']['power']:.3f}", above,
                         f"{real['max_corner_jump_m_s'] * 1e3:.1f}", f"{enc['size_ratio']:.1f}x",
                         f"{enc['firmware_moves_per_s']:,.0f}", f"{enc['moves_per_cpu_s']:,.0f}"])
    md = ("Each written file replayed through Klipper's look-ahead (`speedopt replay OUT --max-velocity 5000`; the "
          "Klipper output's prologue sets its own acceleration per line, square corner velocity and minimum cruise "
          "ratio 0; the generic output runs at printer.cfg defaults 3000 mm/s², 5 mm/s, 0.5). Re-timed drive-only "
          "(`--no-flow-limit`), one process. Times in s; 'peak' is the highest drive value over its limit; 'above' "
          "the share of the motion time during which any drive is above that limit; 'corner jump' the largest "
          "instantaneous velocity change at a junction (mm/s); 'firmware moves/s' the written G0-G3 lines per "
          "second of the realised print; 'retime moves/CPU s' the input moves per CPU second of the re-timing "
          "(the replay not counted). Issue 14's targets: ratio at most 1.05, peak force at most 1.005, no time "
          "above a limit, size at most 10x, throughput not below 2000 moves/s with two processes.\n\n")
    md += table(["file", "output", "estimate", "realised", "ratio", "peak force", "peak power", "above",
                 "corner jump", "size", "firmware moves/s", "retime moves/CPU s"], rows)
    rows = []
    for res in results:
        k = res["klipper"]["realised"]["motion_time_s"]
        for b in res["baselines"]:
            binding = max(b["peak_ratio"], key=lambda name: b["peak_ratio"][name] if name in b["limits"] else -1)
            rows.append([res["file"], "kept" if b["use_feed"] else "ignored",
                         "force" if b["limits"] == ["force"] else "all", f"{b['max_accel_mm_s2']:,.0f}", binding,
                         f"{b['motion_time_s']:.1f}", f"{k:.1f}", f"**{b['motion_time_s'] / k:.2f}x**",
                         b["note"] or ""])
    md += ("\n\nThe real gain: the slicer's original file at the highest single acceleration within the limits "
           f"(bisection on max_accel, square corner velocity {BASELINE_SCV:g} mm/s, minimum cruise ratio 0.5, "
           "max_velocity 5000 mm/s; 'within' = peak force only, or every limit), against the Klipper output's "
           "realised motion time (both without extrude-only moves).\n\n")
    md += table(["file", "slicer F", "limits", "best max_accel [mm/s²]", "binding", "original realised [s]",
                 "Klipper output realised [s]", "gain", "note"], rows)
    return md


def run(quick: bool = False) -> dict:
    steps = 6 if quick else 8
    with tempfile.TemporaryDirectory(prefix="speedopt-bench-firmware-") as tmp:
        work = Path(tmp)
        warm = work / "warm.gcode"  # load the cached compiled dynamics and kernels before timing
        warm.write_text("\n".join((DATA / "box-20mm.gcode").read_text().splitlines()[:300]) + "\n")
        for firmware in ("klipper", "generic"):
            retime_file(warm, work / "warm.out.gcode", options=RetimeOptions(firmware=firmware, jobs=1,
                                                                              progress=False), realised=False)
        results = [_fixture(src, work, steps) for src in _fixtures(quick, work)]
    return {"title": "What Klipper makes of re-timed G-code; the real gain over the slicer's file",
            "markdown": _markdown(results), "data": {"printer": {"max_velocity_mm_s": PRINTER.max_velocity},
                                                      "fixtures": results}}
