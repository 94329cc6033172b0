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

from ..firmware.klipper import KlipperSettings
from ..firmware.printer_cfg import read_printer_cfg
from ..gcode.slicer_config import settings_from_environment
from ..report import rounded, write_json
from ..retime import RetimeOptions, RetimeReport, SpeedCaps, retime_file, retime_stream_to
from ..retime.caps import FlowLimit, feature_key
from ..retime.realised import wants_realised
from .common import (
    add_machine_option,
    available_cpus,
    filament_diameter_mm,
    flow_mm3_s,
    jobs_count,
    machine_from,
    print_json,
    speed_mm_s,
    tolerance_mm,
)
from .signals import raise_if_terminated

DEFAULT_MAX_JOBS = 8  # each worker holds its own ~150 MB (Python, CasADi, toppra): cap the default


def offset_mm(text: str) -> tuple[float, float, float]:
    try:
        parts = [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected X,Y,Z in mm, got {text!r}") from None
    if len(parts) != 3 or not all(abs(v) < 1e6 for v in parts):
        raise argparse.ArgumentTypeError(f"expected three finite numbers X,Y,Z in mm, got {text!r}")
    return parts[0] * 1e-3, parts[1] * 1e-3, parts[2] * 1e-3


def feature_list(text: str) -> tuple[str, ...]:
    names = tuple(name.strip() for name in text.split(",") if name.strip())
    if not names:
        raise argparse.ArgumentTypeError(f"expected feature names separated by commas, got {text!r}")
    return names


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
    p.add_argument("--tolerance", type=tolerance_mm, default=0.02, metavar="MM",
                   help="corner-blend tolerance in mm (default 0.02)")
    p.add_argument("--offset", type=offset_mm, default=(0.0, 0.0, 0.0), metavar="X,Y,Z",
                   help="machine position of the G-code origin in mm (default 0,0,0; a negative first value needs "
                        "the = form, --offset=-10,0,0, as for any option value starting with '-')")
    p.add_argument("--jobs", type=jobs_count, default=None, metavar="N",
                   help="worker processes timing the file's segments (cut at travels) in parallel; the output is "
                        "the same for any N (default: all cores, at most 8, each process taking ~150 MB; 1 = in this "
                        "process; a file of one segment (under about 1000 moves), a spiral vase and --csv run in "
                        "this process)")
    p.add_argument("--max-speed", type=speed_mm_s, default=None, metavar="MM/S",
                   help="cap the tool speed of every move, travels included (default: the drive limits only)")
    p.add_argument("--max-flow", type=flow_mm3_s, default=None, metavar="MM3/S",
                   help="cap each extruding move at the speed where it melts this much filament per second "
                        "(its E per length sets the speed); by default the hot end's flow ([hotend] of the machine "
                        "file) and the slicer's own limits (filament_max_volumetric_speed, max_volumetric_speed, "
                        "from the file's configuration or SLIC3R_* variables) cap it already: the strictest applies")
    p.add_argument("--no-flow-limit", action="store_true",
                   help="drive-only timing: ignore the hot end's and the slicer's flow limits (--max-flow and "
                        "--max-speed still apply)")
    p.add_argument("--filament-diameter", type=filament_diameter_mm, default=None, metavar="MM",
                   help="filament diameter for the flow caps (default: the slicer's filament_diameter, else the "
                        "machine file's [hotend], else 1.75)")
    p.add_argument("--keep-slicer-speeds", type=feature_list, default=(), metavar="FEATURES",
                   help="comma-separated features (as in the file's ;TYPE: comments, case and spaces ignored, e.g. "
                        "ExternalPerimeter,OverhangPerimeter,BridgeInfill) whose extruding moves keep the slicer's "
                        "F as a cap")
    p.add_argument("--firmware", choices=["klipper", "generic"], default="klipper",
                   help="encoding of the output: klipper = what Klipper's look-ahead follows as planned (blends as "
                        "chords, F = peak speed, M204 S per line, checked against Klipper's planner; see speedopt "
                        "replay); generic = one F per piece (its average speed), for firmwares that take F as the "
                        "speed to keep (default klipper)")
    p.add_argument("--printer-cfg", metavar="printer.cfg", default=None,
                   help="the printer's Klipper config: its [printer] max_velocity caps the speed the output plans "
                        "for (and the estimate), its square_corner_velocity, max_accel and minimum_cruise_ratio are "
                        "restored at the end of the file, its [extruder] instant_corner_velocity limits junctions "
                        "(default: Klipper's defaults, max_velocity 500 mm/s)")
    p.add_argument("--no-realised", action="store_true",
                   help="skip the replay of the written file through Klipper's look-ahead (the report's 'realised' "
                        "block: what the printer will do with the file, with the printer.cfg values the output is "
                        "written for (--printer-cfg); done for --firmware klipper output written to a file, a few "
                        "seconds per 10 000 lines)")
    add_machine_option(p)
    p.add_argument("--json", action="store_true", help="print the report as JSON on standard output")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    machine = machine_from(args)
    caps = SpeedCaps(max_speed=None if args.max_speed is None else args.max_speed * 1e-3,
                     flow_limits=() if args.max_flow is None else (FlowLimit(args.max_flow * 1e-9, "command line",
                                                                             "--max-flow"),),
                     filament_diameter=None if args.filament_diameter is None else args.filament_diameter * 1e-3,
                     diameter_from="command line", keep_slicer_speeds=args.keep_slicer_speeds)
    # Run as a PrusaSlicer/OrcaSlicer post-processing script, the settings are in SLIC3R_* too.
    environment = settings_from_environment()
    options = RetimeOptions(machine=machine, tolerance=args.tolerance * 1e-3, file=args.input, offset=args.offset,
                            jobs=args.jobs or min(available_cpus(), DEFAULT_MAX_JOBS), caps=caps,
                            flow_limit=not args.no_flow_limit, firmware=args.firmware,
                            printer=KlipperSettings() if args.printer_cfg is None
                            else read_printer_cfg(args.printer_cfg),
                            slicer=() if environment is None else (environment,))
    # Streaming, memory bounded by one print chain: in place / -o through a temporary file renamed
    # over the target when complete (input untouched on any error), '-' to standard output.  The
    # JSON report is written before the G-code replaces its target: if it cannot be, nothing changes.
    def write_report(report: RetimeReport) -> None:
        raise_if_terminated()  # a SIGTERM or SIGHUP must never be followed by replacing the file
        unmatched = [f for f in args.keep_slicer_speeds if not any(
            feature_key(f) == feature_key(name) for name in report.slicer_by_feature)]
        if unmatched:
            report.warn(f"--keep-slicer-speeds: no move of feature {', '.join(unmatched)} in {args.input} (its "
                        f"features: {', '.join(sorted(report.slicer_by_feature))})")
        if args.report:
            write_json(args.report, rounded(report.as_json()))

    if args.output == "-":
        report = retime_stream_to(args.input, sys.stdout, options=options, csv=args.csv)
        write_report(report)
    else:
        report = retime_file(args.input, args.output, options=options, csv=args.csv, before_replace=write_report,
                             realised=False if args.no_realised else None)
        if args.report and wants_realised(options, report, False if args.no_realised else None):
            # the replay reads the file after it has replaced its target: the report written before
            # the replace (so that an unwritable report changes nothing) gets the block now
            write_json(args.report, rounded(report.as_json()))
    if report.warnings:
        more = f" ({len(report.warnings) - 1} more in the report's warnings)" if len(report.warnings) > 1 else ""
        print(f"speedopt retime: warning: {report.warnings[0]}{more}", file=sys.stderr)
    if args.json:
        print_json(rounded(report.as_json()))
    elif report.already_retimed:
        print(f"{os.path.basename(args.input)}: already re-timed by speedopt (estimated {report.duration_s:.1f} s); "
              "left unchanged")
    elif args.output != "-":
        est = report.slicer_estimate_s
        slicer = f" (slicer estimate {est:.0f} s)" if est is not None else ""
        flow = report.speed_caps.get("max_flow_mm3_s")
        capped = (f"; flow capped at {flow:g} mm^3/s ({report.speed_caps['max_flow_from']})" if flow is not None
                  else "; no flow cap")
        target = args.output or f"{args.input} (in place)"
        print(f"{os.path.basename(args.input)}: {report.moves} moves re-timed, estimated {report.duration_s:.1f} s"
              f"{slicer}{capped}; peak |f| {max(report.peak_force_N):.2f} N, "
              f"peak |P| {max(report.peak_power_W):.2f} W; written to {target}")
        real = report.realised
        if real is not None and real["ratio_to_estimate"] is not None:
            print(f"Klipper's look-ahead realises {real['motion_time_s']:.1f} s of motion "
                  f"({real['ratio_to_estimate']:.3f}x speedopt's {real['estimate_motion_s']:.1f} s), peak |f| "
                  f"{real['peak_ratio'].get('force', float('nan')):.3f}x its limit, "
                  f"{100 * max(real['time_above_share'].values(), default=0.0):.2f} % of the time above a limit")
    return 0
