"""``speedopt retime``: re-time a slicer's G-code for the machine's drive limits.

Usable as a PrusaSlicer / OrcaSlicer post-processing script: they append the G-code path as the
last argument and expect the file edited in place, which is what happens without ``-o``.  The
file is streamed (memory bounded by a print chain, not by the file) and the rewrite is atomic
(``.<name>.speedopt-<pid>-<random>.tmp`` in the same directory, fsynced, then ``os.replace``; a
temporary file left by a killed run is removed by the next run).  On bad input, an infeasible
limit or a write error (disk full) the command prints one line naming the file (and line),
exits 2 and leaves the input untouched.
"""

from __future__ import annotations

import argparse
import os
import sys

from ..report import rounded, write_json
from ..retime import RetimeOptions, SpeedCaps, retime_file, retime_stream_to
from .common import add_machine_option, available_cpus, jobs_count, machine_from, positive_float, print_json

DEFAULT_MAX_JOBS = 8  # each worker holds its own ~150 MB (Python, CasADi, toppra): cap the default


def offset_mm(text: str) -> tuple[float, float, float]:
    try:
        parts = [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected X,Y,Z in mm, got {text!r}") from None
    if len(parts) != 3 or not all(abs(v) < 1e6 for v in parts):
        raise argparse.ArgumentTypeError(f"expected three finite numbers X,Y,Z in mm, got {text!r}")
    return parts[0] * 1e-3, parts[1] * 1e-3, parts[2] * 1e-3


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "retime", help="re-time G-code so the print is as fast as the drives allow (in place by default)",
        description="Re-time a slicer's G-code (mm, mm/min; bed origin = machine origin): corners are blended "
                    "within --tolerance, print chains get time-optimal speeds under the drive force, power, "
                    "velocity and acceleration limits, travels jerk-limited rest-to-rest motions, and every move "
                    "a feed rate per piece. Every limit is re-checked with the exact inverse dynamics. Without -o "
                    "the input file is rewritten in place, atomically, so the command works as a PrusaSlicer or "
                    "OrcaSlicer post-processing script (they append the G-code path as the last argument).")
    p.add_argument("input", metavar="IN.gcode", help="G-code file to re-time")
    p.add_argument("-o", "--output", metavar="OUT.gcode",
                   help="write here instead of rewriting IN in place ('-' for standard output)")
    p.add_argument("--report", metavar="R.json", help="write the JSON report here")
    p.add_argument("--csv", metavar="FILE", help="write the drive trajectory as CSV (decimated, SI units)")
    p.add_argument("--tolerance", type=positive_float, default=0.02, metavar="MM",
                   help="corner-blend tolerance in mm (default 0.02)")
    p.add_argument("--offset", type=offset_mm, default=(0.0, 0.0, 0.0), metavar="X,Y,Z",
                   help="machine position of the G-code origin in mm (default 0,0,0)")
    p.add_argument("--jobs", type=jobs_count, default=None, metavar="N",
                   help="worker processes timing the file's segments (cut at travels) in parallel; the output is "
                        "the same for any N (default: all cores, at most 8, each process taking ~150 MB; 1 = in this "
                        "process; a file of one segment (under about 1000 moves), a spiral vase and --csv run in "
                        "this process)")
    p.add_argument("--max-speed", type=positive_float, default=None, metavar="MM/S",
                   help="cap the tool speed of every move, travels included (default: the drive limits only)")
    p.add_argument("--max-flow", type=positive_float, default=None, metavar="MM3/S",
                   help="cap each extruding move at the speed where it melts this much filament per second "
                        "(what the hot end can melt; its E per length sets the speed)")
    p.add_argument("--filament-diameter", type=positive_float, default=1.75, metavar="MM",
                   help="filament diameter for --max-flow (default 1.75)")
    p.add_argument("--firmware", choices=["generic", "klipper"], default="generic",
                   help="encoding of the output: generic = one F per piece (its average speed); klipper = what "
                        "Klipper's planner follows (blends as chords, F = peak speed, M204 S per line; experimental, "
                        "see speedopt replay) (default generic)")
    add_machine_option(p)
    p.add_argument("--json", action="store_true", help="print the report as JSON on standard output")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    machine = machine_from(args)
    options = RetimeOptions(machine=machine, tolerance=args.tolerance * 1e-3, file=args.input, offset=args.offset,
                            jobs=args.jobs or min(available_cpus(), DEFAULT_MAX_JOBS), firmware=args.firmware,
                            caps=SpeedCaps(max_speed=None if args.max_speed is None else args.max_speed * 1e-3,
                                           max_flow=None if args.max_flow is None else args.max_flow * 1e-9,
                                           filament_diameter=args.filament_diameter * 1e-3))
    # Streaming, memory bounded by one print chain: in place / -o through a temporary file renamed
    # over the target when complete (input untouched on any error), '-' to standard output.
    if args.output == "-":
        report = retime_stream_to(args.input, sys.stdout, options=options, csv=args.csv)
    else:
        report = retime_file(args.input, args.output, options=options, csv=args.csv)
    if args.report:
        write_json(args.report, rounded(report.as_json()))
    if args.json:
        print_json(rounded(report.as_json()))
    elif args.output != "-":
        est = report.slicer_estimate_s
        slicer = f" (slicer estimate {est:.0f} s)" if est is not None else ""
        target = args.output or f"{args.input} (in place)"
        print(f"{os.path.basename(args.input)}: {report.moves} moves re-timed, estimated {report.duration_s:.1f} s"
              f"{slicer}; peak |f| {max(report.peak_force_N):.2f} N, peak |P| {max(report.peak_power_W):.2f} W; "
              f"written to {target}")
    return 0
