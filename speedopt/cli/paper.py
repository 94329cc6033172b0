"""``speedopt paper``: the paper's 5/10/20/40 s study, its figures and the data behind them."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path as FilePath

from tqdm import tqdm

from ..report import rounded, write_csv, write_json
from ..studies.paper import KNEE_POINTS, PAPER_DURATIONS_S, PaperStudy, paper_study
from ..timing.laws import LAWS
from ..timing.trajectory import CSV_COLUMNS
from .common import MAX_SWEEP_POINTS, add_machine_option, duration_s, machine_from, print_json

FIGURE_STEPS = 7


def duration_list(text: str) -> list[float]:
    try:
        values = [duration_s(v.strip()) for v in text.split(",") if v.strip()]
    except argparse.ArgumentTypeError as exc:
        raise argparse.ArgumentTypeError(f"durations: {exc}") from None
    if not values:
        raise argparse.ArgumentTypeError("expected comma-separated durations in s, e.g. 5,10,20,40")
    if len(values) > MAX_SWEEP_POINTS:
        raise argparse.ArgumentTypeError(f"at most {MAX_SWEEP_POINTS} durations, got {len(values)}")
    return sorted(set(values))


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "paper", help="reproduce the paper's 5/10/20/40 s study: figures (PNG), their data (CSV), key numbers",
        description="Print Table 1's cylinder (the paper helix) in 5, 10, 20 and 40 s under a time law and write the "
                    "paper's Figs. 12, 13, 15-18 and the peak-force-versus-duration curve (knee, min duration, "
                    "force limit) as PNG, with the data behind every figure as CSV (SI units), into DIR. "
                    "Reports peak force and power per drive, energy, the quasi-static force, the knee (Kneedle "
                    "on 60 durations log-spaced over 3-60 s) and the shortest duration under the machine's limits.")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory (created if missing)")
    p.add_argument("--law", choices=LAWS, default="constant",
                   help="constant nozzle speed with smooth start and stop, or quintic rest to rest (default constant)")
    add_machine_option(p)
    p.add_argument("--durations", type=duration_list, default=list(PAPER_DURATIONS_S), metavar="T1,T2,...",
                   help="print durations in s (default 5,10,20,40)")
    p.add_argument("--json", action="store_true", help="print the numbers as JSON instead of a table")
    p.set_defaults(func=run)


def write_outputs(study: PaperStudy, out: FilePath, tick=lambda: None) -> list[FilePath]:
    """Write every figure (PNG) and the data behind it (CSV, same stem), plus the study as JSON."""
    import numpy as np

    from ..plots import paper as plots

    names = plots.figure_names(study.law)
    written: list[FilePath] = []

    def emit(stem: str, columns, rows, draw) -> None:
        csv, png = out / f"{stem}.csv", out / f"{stem}.png"
        write_csv(csv, columns, rows)
        draw(png)
        written.extend([png, csv])
        tick()

    first = next(iter(study.results.values())).samples
    emit(names["path"], ["t_s", "x_m", "y_m", "z_m"], np.column_stack([first.t, first.tip[:, :3]]),
         lambda f: plots.plot_nozzle_path(study, f))
    ten = 10.0 if 10.0 in study.results else list(study.results)[len(study.results) // 2]
    stem = names["sliders"] if ten == 10.0 else names["sliders"].replace("-10s-", f"-{ten:g}s-")
    emit(stem, CSV_COLUMNS, study.results[ten].samples.table(), lambda f: plots.plot_sliders(study, ten, f))
    for q in plots.FIGURE_NUMBERS:
        columns, rows = plots.overlay_table(study, q)
        emit(names[q], columns, rows, lambda f, q=q: plots.plot_overlay(study, q, f))
    curve = study.curve_peak_force_N
    emit(names["peak"], ["duration_s", "peak_f1_N", "peak_f2_N", "peak_f3_N", "peak_f4_N", "peak_max_N"],
         np.column_stack([study.curve_durations_s, curve, curve.max(axis=1)]),
         lambda f: plots.plot_peak_force_curve(study, f))
    summary = out / f"paper-summary-{study.law}.csv"
    cols = ["duration_s", *(f"peak_f{i}_N" for i in range(1, 5)), *(f"peak_p{i}_W" for i in range(1, 5)),
            "energy_J", "within_limits"]
    write_csv(summary, cols, [[T, *r.peak_force_N, *r.peak_power_W, r.energy_J, float(r.feasible)]
                              for T, r in study.results.items()])
    data = out / f"paper-study-{study.law}.json"
    write_json(data, study.as_json())
    written.extend([summary, data])
    return written


def short_json(study: PaperStudy) -> dict:
    full = study.as_json()
    keys = ("law", "durations_s", "peak_force_N", "peak_power_W", "quasi_static_force_N", "knee_duration_s",
            "min_duration_s", "energy_J", "within_limits", "knee_range_s", "knee_feasible_duration_s",
            "min_duration_binding", "machine")
    out = {k: full[k] for k in keys}
    out["decomposition_at_peak_N"] = {T: d["at_peak_N"] for T, d in full["decomposition"].items()}
    return out


def run(args: argparse.Namespace) -> int:
    machine = machine_from(args)
    out = FilePath(args.out)
    out.mkdir(parents=True, exist_ok=True)
    total = len(args.durations) + 2 + KNEE_POINTS + FIGURE_STEPS
    bar = tqdm(total=total, desc=f"paper study ({args.law})", unit="step", file=sys.stderr,
               disable=not sys.stderr.isatty())

    def step(label: str) -> None:
        bar.set_postfix_str(label)
        bar.update()

    study = paper_study(machine, args.law, args.durations, progress=step)
    written = write_outputs(study, out, tick=lambda: step("figures"))
    bar.close()
    if args.json:
        print_json(rounded(short_json(study)))
        return 0
    print(f"paper study: Table 1 cylinder (20-turn helix), machine {study.machine_name}, time law {study.law}")
    print(f"limits: force {study.limits.force} N, power {study.limits.power} W, velocity {study.limits.velocity} m/s, "
          f"acceleration {study.limits.acceleration} m/s^2")
    print(f"{'T [s]':>6} {'peak |f| per drive [N]':>28} {'peak |f qd| per drive [W]':>27} {'energy':>8} "
          f"{'limits':>7}  {'(f - f_qs) at peak, drive with max |f|: viscous / inertia / dry friction [N]'}")
    for T, r in study.results.items():
        d = r.decomposition
        j = int(r.peak_force_N.argmax())
        inertia = d.at_peak["inertia_tangential"][j] + d.at_peak["inertia_velocity"][j]
        print(f"{T:6g} {' '.join(f'{v:6.2f}' for v in r.peak_force_N):>28} "
              f"{' '.join(f'{v:6.2f}' for v in r.peak_power_W):>27} {r.energy_J:7.2f}J "
              f"{'ok' if r.feasible else r.check.binding:>7}  drive {j + 1}: {d.at_peak['viscous'][j]:+.2f} / "
              f"{inertia:+.2f} / {d.at_peak['dry_friction'][j]:+.2f}")
    print(f"quasi-static peak |f| per drive: {' '.join(f'{v:.2f}' for v in study.quasi_static_peak_N)} N")
    knee = "none" if study.knee_s is None else f"{study.knee_s:.2f} s"
    print(f"knee of peak |f| against T (Kneedle, {study.knee_range_s[0]:g}-{study.knee_range_s[1]:g} s): {knee}")
    if study.min_duration_s is None:
        print("shortest duration within the limits: none")
    else:
        print(f"shortest duration within the limits: {study.min_duration_s:.3f} s ({study.min_duration_binding} binds)")
    for note in study.notes:
        print(f"note: {note}")
    print(f"files written ({len(written)}):")
    for f in written:
        print(f"  {f}")
    return 0
