"""``speedopt trajectory``: drive positions, velocities, accelerations, forces and powers as CSV."""

from __future__ import annotations

import argparse

from ..paths import load_path
from ..report import write_csv
from ..timing.laws import LAWS, make_law
from ..timing.trajectory import CSV_COLUMNS, Trajectory
from .common import add_machine_option, machine_from, positive_float, sample_count


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "trajectory", help="write the drive trajectory of a path at a given duration as CSV",
        description="Traverse a path (default: the paper's helix, Table 1) in a given time under a time law and "
                    "write t, pose, drive positions/velocities/accelerations, drive forces and powers as CSV "
                    "(SI units: s, m, rad, N, W). Columns: " + ",".join(CSV_COLUMNS))
    p.add_argument("--duration", type=positive_float, default=10.0, help="traversal time in s (default 10)")
    p.add_argument("--law", choices=LAWS, default="constant",
                   help="constant nozzle speed with smooth start and stop, or quintic rest to rest (default constant)")
    p.add_argument("--path", default="paper-helix", help="paper-helix (default), FILE.csv or FILE.gcode")
    add_machine_option(p)
    p.add_argument("--samples", type=sample_count, default=1001, help="number of samples evenly in time (default 1001)")
    p.add_argument("--csv", metavar="FILE", default=None, help="output file (default: standard output)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    machine = machine_from(args)
    path = load_path(args.path)
    traj = Trajectory(path, machine, make_law(args.law, path.length, args.duration), method=args.law)
    samples = traj.sample_uniform(args.samples)
    write_csv(args.csv, CSV_COLUMNS, samples.table())
    return 0
