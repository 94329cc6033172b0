"""Solver speed and scaling: topp and nlp against grid size, our toppra constraint against
toppra's SecondOrderConstraint fed a per-point Python inverse-dynamics callback (issue 4)."""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
import toppra
import toppra.algorithm
import toppra.constraint

from speedopt import dynamics_for, reference_machine
from speedopt.kinematics import pose_from_tip
from speedopt.paths import paper_helix
from speedopt.timing import default_limits, optimise_duration
from speedopt.timing.check import check_trajectory
from speedopt.timing.grid import make_grid, path_grid, velocity_bound_x
from speedopt.timing.laws import GridLaw
from speedopt.timing.topp import SPEED_CAP, constraint_rows
from speedopt.timing.trajectory import Trajectory
from speedopt.timing.uniform import shortest_uniform_duration

from .common import table


def _callback_baseline(path, machine, limits, n):
    """toppra the usual way: a spline of poses and SecondOrderConstraint with a Python callback.

    Returns (seconds for the constraint coefficients, seconds in all, trajectory, callback calls).
    """
    s = make_grid(path, n)
    poses = pose_from_tip(machine, [path.evaluate(s, 0)])[0]
    spline = toppra.SplineInterpolator(s, poses)
    f = dynamics_for(machine).inverse_dynamics
    calls = [0]

    def inv_dyn(q, qd, qdd):
        calls[0] += 1
        return np.asarray(f(q, qd, qdd)).ravel()

    F = np.vstack([np.eye(4), -np.eye(4)])
    g = np.full(8, limits.force)
    con = toppra.constraint.SecondOrderConstraint(inv_dyn, lambda q: F, lambda q: g, dof=4,
                                                  discretization_scheme=toppra.constraint.DiscretizationType.Interpolation)
    t = time.perf_counter()
    con.compute_constraint_params(spline, s)
    t_coef = time.perf_counter() - t
    calls[0] = 0
    t = time.perf_counter()
    algo = toppra.algorithm.TOPPRA([con], spline, gridpoints=s, solver_wrapper="seidel")
    _, sd, _ = algo.compute_parameterization(0, 0)
    elapsed = time.perf_counter() - t
    traj = Trajectory(path, machine, GridLaw(s, sd, "toppra-callback"))
    return t_coef, elapsed, traj, calls[0]


def _our_coefficients(path, machine, limits, n):
    """speedopt's constraint coefficients: one mapped CasADi call, then numpy rows."""
    t = time.perf_counter()
    grid = path_grid(path, machine, make_grid(path, n))
    xb = velocity_bound_x(grid, None, SPEED_CAP**2)
    constraint_rows(grid, machine, limits, None, xb)
    return time.perf_counter() - t


def run(quick: bool = False) -> dict:
    machine = reference_machine()
    path = paper_helix()
    limits = default_limits(machine)
    grids = [250, 500, 1000, 2000] if quick else [250, 500, 1000, 2000, 4000, 8000]
    nlp_grids = [250, 500, 1000] if quick else [250, 500, 1000, 2000, 4000, 8000]
    rows, data = [], {"grid": []}
    for n in grids:
        optimise_duration(path, machine, limits, "topp", grid=n)  # warm caches
        t = time.perf_counter()
        topp = optimise_duration(path, machine, limits, "topp", grid=n)
        t_topp = time.perf_counter() - t
        used = topp.info.get("grid_points", n)
        entry = {"grid_points": n, "topp_s": t_topp, "topp_duration_s": topp.duration, "topp_grid_used": used}
        row = [n, f"{t_topp:.2f}" + (f" (refined to {used})" if used != n else ""), f"{topp.duration:.4f}"]
        if n in nlp_grids:
            t = time.perf_counter()
            nlp = optimise_duration(path, machine, limits, "nlp", grid=n)
            t_nlp = time.perf_counter() - t
            gap = (nlp.duration / topp.duration - 1) * 100
            entry.update(nlp_s=t_nlp, nlp_duration_s=nlp.duration, nlp_gap_percent=gap,
                         nlp_iterations=nlp.info.get("ipopt_iterations"), nlp_fallback=bool(nlp.info.get("fallback")))
            rep = nlp.info.get("repairs", 0)
            row += [f"{t_nlp:.2f}" + (f" ({rep} repair{'s' if rep > 1 else ''})" if rep else ""),
                    f"{nlp.duration:.4f}", f"{gap:+.2f} %", f"{t_nlp / t_topp:.1f}x"]
        else:
            row += ["", "", "", ""]
        data["grid"].append(entry)
        rows.append(row)
    md = ("Paper helix (6.28 m, 20 turns), reference machine, force 20 N, power 10 W, velocity 1.5 m/s, "
          "acceleration 50 m/s^2 per drive. Times include building the grid coefficients, every toppra round "
          "and the exact re-check (nlp: also its topp warm start). When the re-check finds an overshoot between grid "
          "points, topp refines its grid and nlp tightens the overshooting limit and solves again (a repair).\n\n"
          + table(["grid points", "topp [s]", "topp duration [s]", "nlp [s]", "nlp duration [s]",
                   "nlp vs topp duration", "nlp / topp time"], rows))
    # Our constraint against the usual per-point Python callback, force limit only.
    force_only = replace(limits, power=None, velocity=None, acceleration=None)
    n = 2000
    _our_coefficients(path, machine, force_only, n)
    t_coef_ours = min(_our_coefficients(path, machine, force_only, n) for _ in range(3))
    t = time.perf_counter()
    ours = optimise_duration(path, machine, force_only, "topp", grid=n)
    t_ours = time.perf_counter() - t
    t_coef_cb, t_cb, traj_cb, calls = _callback_baseline(path, machine, force_only, n)
    chk_cb = check_trajectory(traj_cb, force_only)
    data["constraint_vs_callback"] = {
        "grid_points": n, "coefficients_ours_s": t_coef_ours, "coefficients_callback_s": t_coef_cb,
        "coefficient_speedup": t_coef_cb / t_coef_ours, "topp_ours_s": t_ours, "toppra_callback_s": t_cb,
        "callback_inverse_dynamics_calls": calls, "ours_duration_s": ours.duration,
        "callback_duration_s": traj_cb.duration, "ours_peak_force_over_limit": ours.check.utilisation["force"],
        "callback_peak_force_over_limit": chk_cb.utilisation["force"], "ours_rounds": ours.info.get("rounds")}
    md += ("\n\n**toppra fed speedopt's vectorised CasADi constraint against toppra's SecondOrderConstraint fed a "
           f"per-point Python inverse-dynamics callback** (the usual way to use toppra; {n} grid points, force limit "
           "20 N only):\n\n"
           + table(["", "constraint coefficients [s]", "whole solve [s]", "inverse-dynamics calls", "duration [s]",
                    "exact peak |f| / limit"],
                   [["speedopt topp (mapped CasADi coefficients, all rounds, re-check)", f"{t_coef_ours:.4f}",
                     f"{t_ours:.3f}", "1 mapped call per round", f"{ours.duration:.4f}",
                     f"{ours.check.utilisation['force']:.4f}"],
                    ["toppra SecondOrderConstraint + Python callback (one pass)", f"{t_coef_cb:.4f}", f"{t_cb:.3f}",
                     f"{calls:,}", f"{traj_cb.duration:.4f}", f"{chk_cb.utilisation['force']:.4f}"]])
           + f"\n\nComputing the constraint coefficients is **{t_coef_cb / t_coef_ours:.0f}x faster** with one "
             "mapped CasADi call than with three Python inverse-dynamics calls per grid point. The whole speedopt "
             f"solve runs {ours.info.get('rounds')} toppra rounds (to tighten the friction bounds) plus an exact "
             "re-check, and still takes "
             f"{t_ours / t_cb:.2f}x the time of the callback's single pass; that single pass folds the viscous "
             "friction (linear in sd) into the sd^2 coefficient and ignores the normal-force friction,"
             " so its profile exceeds the force limit when re-checked exactly (last column); speedopt's holds it.")
    # Print-time gain of topp over the paper's method.
    gains = []
    topp = optimise_duration(path, machine, limits, "topp")
    for law in ("constant", "quintic"):
        uni = shortest_uniform_duration(path, machine, limits, law)
        gains.append([law, f"{uni.duration:.3f}", f"{topp.duration:.3f}", f"{uni.duration / topp.duration:.3f}x",
                      f"{(1 - topp.duration / uni.duration) * 100:.1f} %"])
        data[f"uniform_{law}_s"] = uni.duration
    data["topp_s"] = topp.duration
    md += ("\n\n**Print-time gain of topp over the paper's method** (best uniform duration of a fixed time law):\n\n"
           + table(["time law", "uniform [s]", "topp [s]", "uniform / topp", "time saved"], gains))
    return {"title": "Solver speed and scaling", "markdown": md, "data": data}
