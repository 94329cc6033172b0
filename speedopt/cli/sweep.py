"""``speedopt sweep``: trade-off curves for choosing motors and drivers (SI units).

Three kinds: over durations of a fixed time law (peak force, power, energy, friction loss, knee),
over force/power limits (the shortest time, by topp or nlp), and over machine parameters
(``--vary NAME=SPEC``, combined with either), with the Pareto set of the objectives marked.
"""

from __future__ import annotations

import argparse
import csv
import io
import sys

from ..errors import SpeedoptError
from ..fileio import atomic_output
from ..paths import load_path
from ..report import rounded
from ..studies.sweep import (
    LIMIT_METHODS,
    VARIABLE_FIELDS,
    duration_tasks,
    flat_row,
    limit_tasks,
    make_executor,
    parse_values,
    row_fields,
    run_sweep,
)
from ..timing.laws import LAWS
from .common import add_machine_option, int_at_least, jobs_count, machine_from, print_json, sample_count

DEFAULT_DURATIONS = "4:40:2"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "sweep", help="trade-off curves: duration vs peak force/power/energy, limits vs shortest time, machine params",
        description="Sweep durations of a fixed time law (peak drive force and power, work delivered by the drives, "
                    "friction loss; the knee marked), force/power limits (the shortest time, by topp or nlp; "
                    "infeasible limits are rows marked infeasible), or machine parameters (--vary, with either), "
                    "marking the Pareto set of the objectives. SPEC is start:stop:step (stop included) or a comma "
                    "list. Points run in parallel (--jobs) or on a Dask cluster (--scheduler). SI units.")
    what = p.add_argument_group("what to sweep (durations by default)")
    what.add_argument("--durations", metavar="SPEC", help=f"durations in s (default {DEFAULT_DURATIONS} when no "
                                                          "limits are swept)")
    what.add_argument("--force-limits", metavar="SPEC", help="drive force limits in N ('none' = unlimited)")
    what.add_argument("--power-limits", metavar="SPEC", help="drive power limits in W ('none' = unlimited)")
    what.add_argument("--vary", metavar="NAME=SPEC", action="append", default=[],
                      help="a machine parameter to vary (repeat for a grid): " + ", ".join(VARIABLE_FIELDS))
    p.add_argument("--method", choices=LIMIT_METHODS, default="topp",
                   help="shortest-time method for limit and machine sweeps (default topp)")
    p.add_argument("--law", choices=LAWS, default="constant",
                   help="time law of duration sweeps and of --method uniform (default constant)")
    p.add_argument("--path", default="paper-helix", help="paper-helix (default), FILE.csv or FILE.gcode")
    add_machine_option(p)
    # >= 2, not optimise-duration's grid_size (>= 50): kept as it was (issue 13 notes the difference)
    p.add_argument("--grid", type=int_at_least(2), metavar="N", help="grid points for topp and nlp (default 2000)")
    p.add_argument("--samples", type=sample_count, default=4000, metavar="N",
                   help="time samples per trajectory for peaks and energies (default 4000)")
    p.add_argument("--objectives", metavar="A,B,...",
                   help="row columns minimised for the Pareto set (default: duration_s and peak_force_max_N; "
                        "for limit sweeps duration_s and the swept limits; with --vary also energy_J)")
    p.add_argument("--jobs", type=jobs_count, default=None, metavar="N",
                   help="worker processes (default: all cores; 1 = in this process)")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="run on an existing Dask cluster, e.g. tcp://host:8786 (needs speedopt[distributed])")
    p.add_argument("--csv", metavar="FILE", help="write the rows as CSV (per-drive values as columns _1.._4)")
    p.add_argument("--plot", metavar="FILE", help="PNG of the curves")
    p.add_argument("--json", action="store_true", help="print the rows as JSON")
    p.set_defaults(func=run)


def parse_vary(items: list[str]) -> list[tuple[str, list[float]]]:
    out = []
    for item in items:
        name, sep, spec = item.partition("=")
        name = name.strip()
        if not sep or not name or not spec.strip():
            raise SpeedoptError(f"--vary {item!r}: expected NAME=SPEC, e.g. platform_mass=0.1:0.5:0.05")
        if name not in VARIABLE_FIELDS:
            import difflib

            hint = difflib.get_close_matches(name, list(VARIABLE_FIELDS), n=1)
            extra = f"did you mean '{hint[0]}'?" if hint else f"choose from {', '.join(VARIABLE_FIELDS)}"
            raise SpeedoptError(f"--vary {name}: not a machine parameter that can be varied ({extra})")
        out.append((name, [float(v) for v in parse_values(spec, f"--vary {name}")]))
    return out


def build_tasks(args: argparse.Namespace) -> list:
    machine = machine_from(args)
    vary = parse_vary(args.vary)
    load_path(args.path)  # a bad path is one error here, not one per point
    limits_swept = args.force_limits is not None or args.power_limits is not None
    if limits_swept and args.durations is not None:
        raise SpeedoptError("sweep either durations or limits, not both")
    if limits_swept or (vary and args.durations is None):
        forces = parse_values(args.force_limits, "--force-limits", allow_none=True) if args.force_limits else None
        powers = parse_values(args.power_limits, "--power-limits", allow_none=True) if args.power_limits else None
        return limit_tasks(machine, args.path, forces, powers, args.method, args.grid, args.law,
                           samples=args.samples, vary=vary)
    durations = parse_values(args.durations or DEFAULT_DURATIONS, "--durations")
    return duration_tasks(machine, args.path, durations, args.law, samples=args.samples, vary=vary)


def write_rows_csv(path: str, rows: list[dict]) -> None:
    flat = [flat_row(r) for r in rows]
    with atomic_output(path) as fh:
        w = csv.DictWriter(fh, fieldnames=row_fields(flat), lineterminator="\n")
        w.writeheader()
        for r in flat:
            w.writerow({k: (f"{v:.10g}" if isinstance(v, float) else ("" if v is None else v))
                        for k, v in r.items()})


def _cell(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else ""
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def print_table(result, out=sys.stdout) -> None:
    if result.kind == "duration":
        cols = ["duration_s", "peak_force_max_N", "peak_power_max_W", "energy_J", "friction_loss_J",
                "within_limits", "pareto"]
    else:
        cols = ["force_limit_N", "power_limit_W", "duration_s", "binding", "peak_force_max_N", "peak_power_max_W",
                "energy_J", "friction_loss_J", "pareto"]
    cols = result.varied + cols
    buf = io.StringIO()
    widths = [max(len(c), 9) for c in cols]
    buf.write("  ".join(c.rjust(w) for c, w in zip(cols, widths)) + "\n")
    for r in result.rows:
        buf.write("  ".join(_cell(r.get(c)).rjust(w) for c, w in zip(cols, widths)))
        if r.get("infeasible"):
            buf.write(f"  infeasible: {r.get('reason', '')}")
        buf.write("\n")
    if result.knee is not None:
        unit = "s" if result.kind == "duration" else "N (force limit)"
        buf.write(f"knee: {result.knee:g} {unit}\n")
    buf.write(f"Pareto set of ({', '.join(result.objectives)}): {sum(r['pareto'] for r in result.rows)} of "
              f"{len(result.rows)} rows; {len(result.rows) / result.seconds:.2f} points/s\n")
    out.write(buf.getvalue())


def run(args: argparse.Namespace) -> int:
    tasks = build_tasks(args)
    objectives = [o.strip() for o in args.objectives.split(",") if o.strip()] if args.objectives else None
    result = run_sweep(tasks, make_executor(args.jobs, args.scheduler), objectives)
    if args.csv:
        write_rows_csv(args.csv, result.rows)
    if args.plot:
        from ..plots.sweep import plot_sweep

        plot_sweep(result, args.plot)
    if args.json:
        print_json(rounded({"path": str(args.path), "machine": tasks[0].machine.name, **result.as_json()}))
    else:
        print_table(result)
    return 0
