"""Inverse-dynamics throughput: speedopt's batched evaluation against plain CasADi calls (issue 2).

Rows, all on the same random states and one core:

* ``BatchEvaluator``, virtual machine and compiled (speedopt.numeric: mapped, buffers bound once);
* a mapped Function called with numpy arrays (CasADi converts them to and from DM each call);
* a per-state Python loop of plain calls.
"""

from __future__ import annotations

import time

import numpy as np

from speedopt import kinematics_for, reference_machine
from speedopt.dynamics import Dynamics
from speedopt.numeric import JIT_AFTER, BatchEvaluator

from .common import best_time, table


def run(quick: bool = False) -> dict:
    machine = reference_machine()
    n = 20000 if quick else 100000
    n_loop = 2000 if quick else 5000
    rng = np.random.default_rng(0)
    home = kinematics_for(machine).home_pose()
    p = home + rng.normal(size=(n, 4)) * [0.02, 0.02, 0.02, 0.2]
    pd, pdd = rng.normal(size=(n, 4)), rng.normal(size=(n, 4)) * 20
    dyn = Dynamics(machine, jit="never")
    data, rows = {}, []
    for name in ("inverse_dynamics", "path_coefficients"):
        fn = getattr(dyn, name)
        vm = BatchEvaluator(fn, "never")
        t0 = time.perf_counter()
        compiled = BatchEvaluator(fn, "always")
        t_compile = time.perf_counter() - t0
        mapped = fn.map(n)
        for ev in (vm, compiled):
            ev(p[:64], pd[:64], pdd[:64])  # bind the buffers
        t_vm = best_time(lambda vm=vm: vm(p, pd, pdd))
        t_c = best_time(lambda c=compiled: c(p, pd, pdd))
        t_dm = best_time(lambda m=mapped: [np.asarray(r) for r in _tuple(m(p.T, pd.T, pdd.T))])

        def loop(f=fn):
            for i in range(n_loop):
                f(p[i], pd[i], pdd[i])

        t_loop = best_time(loop, repeat=2) / n_loop
        r = {"batch_vm": n / t_vm, "batch_compiled": n / t_c, "mapped_dm": n / t_dm, "loop": 1 / t_loop,
             "compiled": compiled.compiled, "compile_or_cache_s": t_compile, "instructions": fn.n_instructions()}
        data[name] = r
        rows.append([f"`{name}` ({r['instructions']} SX instr.)", f"{r['batch_compiled']:,.0f}" if r["compiled"]
                     else "no compiler", f"{r['batch_vm']:,.0f}", f"{r['mapped_dm']:,.0f}", f"{r['loop']:,.0f}",
                     f"{r['batch_compiled'] / r['mapped_dm']:.1f}x" if r["compiled"] else "-"])
    md = (f"Newton-Euler with friction on {n:,} random states (states/s, one core, best of 3). speedopt evaluates "
          f"through `speedopt.numeric.BatchEvaluator`: mapped chunks with inputs and outputs bound once to numpy "
          f"buffers, compiled with the system C compiler once a Function has evaluated "
          f"{JIT_AFTER:,} states (bit-identical results, the "
          f"shared library cached on disk).\n\n"
          + table(["function", "BatchEvaluator, compiled", "BatchEvaluator, VM", "mapped Function, numpy in/out",
                   "Python loop", "compiled batch / mapped numpy"], rows)
          + f"\n\nCompiling (or loading from the cache): {data['inverse_dynamics']['compile_or_cache_s']:.2f} s and "
            f"{data['path_coefficients']['compile_or_cache_s']:.2f} s. The wide `path_coefficients` output "
            f"(48 values per state) is where DM conversion costs most.")
    return {"title": "Inverse-dynamics throughput", "markdown": md, "data": data}


def _tuple(r):
    return r if isinstance(r, tuple) else (r,)
