"""``speedopt validate``: compare speedopt's drive forces with an independent MuJoCo multibody model."""

from __future__ import annotations

import argparse
import sys

from ..timing.laws import LAWS
from .common import add_machine_option, duration_s, machine_from, plot_file, print_json


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "validate", help="validate the inverse dynamics against a MuJoCo multibody model (paper Fig. 14)",
        description="Build a MuJoCo model of the machine (sliders, both links of every parallelogram, connectors, "
                    "platform, loop closures), drive it along the paper's helix and compare its drive forces with "
                    "speedopt's: by inverse dynamics on speedopt's exact state (friction off) and by forward "
                    "simulation with stiff slider servos (friction off, and Coulomb + viscous friction on). "
                    "Needs the optional extra: pip install 'speedopt[validate]'. SI units (s, m, N).")
    p.add_argument("--duration", type=duration_s, default=10.0, help="traversal time in s (default 10)")
    p.add_argument("--law", choices=LAWS, default="constant",
                   help="constant nozzle speed with smooth start and stop, or quintic rest to rest (default constant)")
    add_machine_option(p)
    p.add_argument("--plot", type=plot_file, metavar="FILE", default=None,
                   help="write the force comparison (PNG) to FILE")
    p.add_argument("--json", action="store_true", help="print the figures as JSON instead of a table")
    p.set_defaults(func=run)


def _table(res) -> str:
    lines = [f"speedopt validate: {res.machine} machine, paper helix in {res.duration_s:g} s, {res.law} law, "
             f"engine MuJoCo, {len(res.inverse.t)} samples",
             ""]
    for comp in (res.inverse, res.forward, res.forward_friction):
        lines.append(comp.label + (" (speedopt at normal_coefficient = 0)" if comp is res.forward_friction else ""))
        lines.append(f"  {'drive':>5}  {'rms force (N)':>13}  {'rms error (N)':>13}  {'max error (N)':>13}  "
                     f"{'relative rms':>12}")
        rms_f = (comp.speedopt**2).mean(axis=0) ** 0.5
        for i in range(4):
            lines.append(f"  {i + 1:>5}  {rms_f[i]:13.4f}  {comp.rms_error[i]:13.3e}  {comp.max_error[i]:13.3e}  "
                         f"{100 * comp.relative_rms[i]:11.3g}%")
        lines.append("")
    lines.append(f"max loop-closure violation: {res.violation_forward_m:.2e} m (forward runs), "
                 f"{res.violation_inverse_m:.2e} m (inverse states)")
    lines.append(f"max servo tracking error: {res.tracking_error_m:.2e} m; least-squares residual "
                 f"{res.inverse_residual_N:.1e} N; runtime {res.runtime_s:.1f} s")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from ..validate import INSTALL_HINT, mujoco_available

    if not mujoco_available():
        print(f"speedopt validate: {INSTALL_HINT}", file=sys.stderr)
        return 2
    from ..validate import plot, validate

    machine = machine_from(args)
    res = validate(machine, duration=args.duration, law=args.law)
    if args.plot:
        plot(res, args.plot)
    if args.json:
        data = res.to_json()
        if args.plot:
            data["plot"] = args.plot
        print_json(data)
    else:
        print(_table(res))
        if args.plot:
            print(f"plot written to {args.plot}")
    return 0
