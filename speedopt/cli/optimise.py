"""``speedopt optimise-duration``: the shortest traversal time of a path under drive limits."""

from __future__ import annotations

import argparse
import sys

from tqdm import tqdm

from ..paths import load_path
from ..report import rounded, write_csv
from ..timing import METHODS, default_limits, optimise_methods
from ..timing.laws import LAWS
from ..timing.trajectory import CSV_COLUMNS
from .common import (
    acceleration_limit,
    add_machine_option,
    force_limit,
    grid_size,
    jerk_limit,
    machine_from,
    or_none,
    plot_file,
    power_limit,
    print_json,
    velocity_limit,
)


def method_list(text: str) -> list[str]:
    methods = [m.strip() for m in text.split(",") if m.strip()]
    bad = [m for m in methods if m not in METHODS]
    if bad or not methods:
        raise argparse.ArgumentTypeError(
            f"unknown method(s) {', '.join(bad) or text!r}; choose from {', '.join(METHODS)}")
    return methods


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "optimise-duration", aliases=["optimize-duration"],
        help="shortest traversal time of a path under drive force/power/velocity/acceleration limits",
        description="Find the shortest time to traverse a path such that every drive stays within its limits. "
                    "Methods: uniform = the paper's method (a fixed time law, shortest duration by bisection); "
                    "topp = time-optimal path parameterisation (toppra) on the CasADi inverse dynamics; "
                    "nlp = CasADi + IPOPT with the exact friction model, the power limit and an optional jerk limit. "
                    "Every result is re-checked with the full inverse dynamics. SI units.")
    p.add_argument("--path", default="paper-helix",
                   help="paper-helix (default: Table 1's cylinder as a 20-turn helix), FILE.csv (columns x,y,z[,theta] "
                        "in m, rad) or FILE.gcode (its longest printing chain, corners blended)")
    add_machine_option(p)
    p.add_argument("--force-limit", type=or_none(force_limit), metavar="N",
                   help="|f_i| bound, or 'none' for no limit (default: the machine's)")
    p.add_argument("--power-limit", type=or_none(power_limit), metavar="W",
                   help="|f_i qd_i| bound, or 'none' for no limit (default: the machine's)")
    p.add_argument("--velocity-limit", type=or_none(velocity_limit), metavar="M_S",
                   help="|qd_i| bound, or 'none' for no limit (default: the machine's)")
    p.add_argument("--acceleration-limit", type=or_none(acceleration_limit), metavar="M_S2",
                   help="|qdd_i| bound, or 'none' for no limit (default: the machine's)")
    p.add_argument("--jerk-limit", type=or_none(jerk_limit), metavar="M_S3",
                   help="|qddd_i| bound; only nlp and uniform model jerk (default: none)")
    p.add_argument("--method", type=method_list, default=list(METHODS),
                   help="comma-separated subset of uniform,topp,nlp (default: all three)")
    p.add_argument("--law", choices=LAWS, default="constant", help="time law of the uniform method (default constant)")
    p.add_argument("--grid", type=grid_size, metavar="N", help="grid points for topp and nlp (default 2000)")
    p.add_argument("--json", action="store_true", help="print the results as JSON")
    p.add_argument("--csv", metavar="FILE", help="write the fastest trajectory found (columns of speedopt trajectory)")
    p.add_argument("--plot", type=plot_file, metavar="FILE",
                   help="PNG: speed along the path, drive forces and powers per method")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    machine = machine_from(args)
    path = load_path(args.path)
    limits = default_limits(machine, force=args.force_limit, power=args.power_limit, velocity=args.velocity_limit,
                            acceleration=args.acceleration_limit, jerk=args.jerk_limit)  # 'none' (inf): off
    results = []
    bar = tqdm(total=len(args.method), desc="optimising", unit="method", file=sys.stderr,
               disable=not sys.stderr.isatty())
    for res in optimise_methods(path, machine, limits, args.method, args.grid, args.law):
        results.append(res)
        bar.set_postfix_str(f"{res.method} {res.duration:.3f} s")
        bar.update()
    bar.close()
    best = min(results, key=lambda r: r.duration)
    if args.csv:
        write_csv(args.csv, CSV_COLUMNS, best.trajectory.sample(best.trajectory.law.check_times(4000)).table())
    if args.plot:
        from ..plots.timing import plot_timing_results

        plot_timing_results(results, args.plot)
    if args.json:
        print_json(rounded({"path": path.name, "machine": machine.name, "limits": limits.as_dict(),
                            "results": {r.method: r.summary() for r in results}}))
        return 0
    print(f"path: {path.name} ({path.length * 1e3:.1f} mm)   machine: {machine.name}")
    print("limits: " + ", ".join(f"{k} {v:g}" for k, v in limits.as_dict().items() if v is not None)
          + "  (N, W, m/s, m/s^2, m/s^3)")
    print(f"{'method':18} {'duration':>10} {'saved':>10}  {'binding':12} {'peak |f| per drive [N]':>28} "
          f"{'peak |P| per drive [W]':>26} {'solve':>7}")
    ref = next((r.duration for r in results if r.method == "uniform"), None)
    for r in results:
        gain = f"{(1 - r.duration / ref) * 100:.1f} %" if ref and r.method != "uniform" else ""  # vs uniform
        label = r.method + (f" ({r.trajectory.law.name})" if r.method == "uniform" else "")
        note = " (fell back to topp)" if r.info.get("fallback") else ""
        print(f"{label:18} {r.duration:9.3f}s {gain:>10}  {r.check.binding:12} "
              f"{' '.join(f'{v:6.2f}' for v in r.check.peaks['force']):>28} "
              f"{' '.join(f'{v:5.2f}' for v in r.check.peaks['power']):>26} {r.solve_time_s:6.1f}s{note}")
    print(f"fastest: {best.method}, {best.duration:.3f} s; every result re-checked with the exact inverse dynamics")
    return 0
