"""Inverse-dynamics throughput: mapped evaluation against a per-state Python loop (issue 2)."""

from __future__ import annotations

import time

import casadi as ca
import numpy as np

from speedopt import kinematics_for, reference_machine
from speedopt.dynamics import Dynamics

from .common import best_time, table


def run(quick: bool = False) -> dict:
    machine = reference_machine()
    n = 20000 if quick else 100000
    n_loop = 2000 if quick else 5000
    rng = np.random.default_rng(0)
    home = kinematics_for(machine).home_pose()
    p = (home + rng.normal(size=(n, 4)) * [0.02, 0.02, 0.02, 0.2]).T.copy()
    pd, pdd = rng.normal(size=(4, n)), rng.normal(size=(4, n)) * 20
    rows, data = [], {}
    t_build = time.perf_counter()
    vm = Dynamics(machine)
    t_build_vm = time.perf_counter() - t_build
    t_build = time.perf_counter()
    jit = Dynamics(machine, jit=True)
    t_build_jit = time.perf_counter() - t_build
    for label, dyn in (("virtual machine", vm), ("JIT (gcc -O2)", jit)):
        f = dyn.inverse_dynamics
        mapped = f.map(n)
        threaded = f.map(n, "thread", 2)
        mapped(p, pd, pdd)  # warm
        t_map = best_time(lambda mapped=mapped: mapped(p, pd, pdd))
        t_thr = best_time(lambda threaded=threaded: threaded(p, pd, pdd))

        def loop(f=f):
            for i in range(n_loop):
                f(p[:, i], pd[:, i], pdd[:, i])

        t_loop = best_time(loop, repeat=2) / n_loop
        rate_map, rate_thr, rate_loop = n / t_map, n / t_thr, 1 / t_loop
        data[label] = {"mapped_states_per_s": rate_map, "mapped_2_threads_states_per_s": rate_thr,
                       "loop_states_per_s": rate_loop, "mapped_over_loop": rate_map / rate_loop}
        rows.append([label, f"{rate_map:,.0f}", f"{rate_thr:,.0f}", f"{rate_loop:,.0f}",
                     f"{rate_map / rate_loop:.0f}x"])
    # What converting numpy to DM costs next to the evaluation itself.
    t_conv = best_time(lambda: (ca.DM(p), ca.DM(pd), ca.DM(pdd)))
    t_eval = n / data["JIT (gcc -O2)"]["mapped_states_per_s"]
    data["numpy_to_DM_s"] = t_conv
    data["build_s"] = {"virtual_machine": t_build_vm, "jit": t_build_jit}
    data["instructions"] = vm.inverse_dynamics.n_instructions()
    md = (f"Inverse dynamics (Newton-Euler with friction, {data['instructions']} SX instructions) on {n:,} random "
          f"states, one core unless stated; best of 3.\n\n"
          + table(["evaluation", "mapped [states/s]", "mapped, 2 threads [states/s]", "Python loop [states/s]",
                   "mapped / loop"], rows)
          + f"\n\nConverting the three 4 x {n:,} numpy inputs to DM takes {t_conv * 1e3:.1f} ms, against "
            f"{t_eval * 1e3:.1f} ms for the JIT-compiled evaluation itself: at this speed the conversion is a "
            f"large share of the cost. Building the Functions: {t_build_vm:.2f} s (VM), {t_build_jit:.2f} s "
            f"(with JIT compilation). speedopt uses the VM by default (no compiler needed); `SPEEDOPT_JIT=1` "
            f"switches to the compiled one.")
    return {"title": "Inverse-dynamics throughput", "markdown": md, "data": data}
