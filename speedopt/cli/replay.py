"""``speedopt replay``: what a firmware's planner makes of a G-code file, and what it asks of the drives."""

from __future__ import annotations

import argparse
import os

from ..firmware import KlipperSettings, replay_items
from ..firmware.printer_cfg import read_printer_cfg
from ..gcode import parse_gcode
from ..gcode.files import iter_lines
from ..report import rounded
from .common import add_machine_option, machine_from, number, print_json

# printer.cfg-like values (mm/s^2, mm/s): from a crawl to far beyond any printer
accel_mm_s2 = number(minval=1.0, maxval=1e7)
velocity_mm_s = number(minval=0.1, maxval=1e5)


ratio = number(minval=0.0, below=1.0)  # minimum_cruise_ratio
non_negative = number(minval=0.0, maxval=1e5)  # square_corner_velocity, mm/s


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "replay", help="replay G-code through a firmware's look-ahead and check the drive loads",
        description="Plan a G-code file (mm, mm/min) as the firmware does (Klipper: trapezoids at the "
                    "toolhead's acceleration, junction deviation from the square corner velocity, the minimum "
                    "cruise ratio; M204 and SET_VELOCITY_LIMIT in the file honoured per move), sample every "
                    "acceleration, cruise and deceleration phase, and load the machine with that motion through "
                    "the exact inverse dynamics: time, peak drive force and power, the share of time above each "
                    "limit and the corner velocity jumps.")
    p.add_argument("input", metavar="FILE.gcode", help="G-code file to replay")
    p.add_argument("--firmware", choices=["klipper"], default="klipper", help="planner to replay (default klipper)")
    p.add_argument("--accel", type=accel_mm_s2, default=None, metavar="MM/S2",
                   help="printer.cfg max_accel, until the file sets its own (default: --printer-cfg's, else 3000)")
    p.add_argument("--max-velocity", type=velocity_mm_s, default=None, metavar="MM/S",
                   help="printer.cfg max_velocity (default: --printer-cfg's, else 500)")
    p.add_argument("--square-corner-velocity", type=non_negative, default=None, metavar="MM/S",
                   help="printer.cfg square_corner_velocity (default: --printer-cfg's, else 5)")
    p.add_argument("--minimum-cruise-ratio", type=ratio, default=None, metavar="R",
                   help="printer.cfg minimum_cruise_ratio (default: --printer-cfg's, else 0.5)")
    p.add_argument("--accel-to-decel", type=accel_mm_s2, default=None, metavar="MM/S2",
                   help="replay an older Klipper (max_accel_to_decel, before minimum_cruise_ratio) with this value")
    p.add_argument("--printer-cfg", metavar="printer.cfg", default=None,
                   help="read the settings from the printer's Klipper config ([printer], [extruder]); the options "
                        "above override it")
    p.add_argument("--ignore-feed", action="store_true", help="ignore the file's F (every move may reach "
                                                              "max_velocity)")
    add_machine_option(p)
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.set_defaults(func=run)


def settings_from(args: argparse.Namespace) -> KlipperSettings:
    base = KlipperSettings() if args.printer_cfg is None else read_printer_cfg(args.printer_cfg)
    given = {key: value for key, value in (("max_velocity", args.max_velocity), ("max_accel", args.accel),
                                           ("square_corner_velocity", args.square_corner_velocity),
                                           ("minimum_cruise_ratio", args.minimum_cruise_ratio),
                                           ("max_accel_to_decel", args.accel_to_decel)) if value is not None}
    if args.accel_to_decel is not None:
        given["lookahead"] = "legacy"
    return base.updated(**given)


def run(args: argparse.Namespace) -> int:
    machine = machine_from(args)
    settings = settings_from(args)
    report = replay_items(parse_gcode(iter_lines(args.input), args.input), settings, machine, file=args.input,
                          ignore_feed=args.ignore_feed)
    if args.json:
        print_json(rounded(report.as_json()))
        return 0
    lim = report.limits
    above = ", ".join(f"{k} {100 * v:.1f} %" for k, v in report.time_above.items() if lim.get(k))
    print(f"{os.path.basename(args.input)}: {report.moves} moves, {report.duration_s:.1f} s "
          f"({report.motion_time_s:.1f} s motion, {report.extrude_only_time_s:.1f} s extruder only); "
          f"peak |f| {max(report.peak_force_N):.2f} N (limit {lim['force']}), "
          f"peak |P| {max(report.peak_power_W):.2f} W (limit {lim['power']}); time above the limits: {above}; "
          f"corner velocity jump max "
          f"{report.max_corner_jump_mm_s:.1f} mm/s, mean {report.mean_corner_jump_mm_s:.2f} mm/s")
    return 0
