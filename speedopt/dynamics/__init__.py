"""Inverse dynamics of a machine as CasADi Functions, built once per machine and cached.

``dynamics_for(machine)`` gives a :class:`Dynamics` with

* ``inverse_dynamics``: Function (p, pd, pdd) -> f, the four drive forces (N), friction included;
* ``newton_euler``: the same with every output (rigid-body forces, rail normal reactions, q, qd, qdd);
* ``path_coefficients``: Function (p, dp, ddp) -> the coefficients of the drive forces along a
  path, f_rigid(s) = a sdd + b sd^2 + c, the normal reactions likewise, and the drive rates
  qd = k sd, qdd = k sdd + k2 sd^2.  Derived symbolically from the Newton-Euler expressions;
* ``evaluate(fn, *arrays)``: mapped evaluation of N states at once (arrays of shape (N, n)).

Numbers go in and out as numpy arrays converted once per call; CasADi's ``Function.buffer``
(copy-free) would avoid the conversion, but its ``set_arg`` accepts no numpy or memoryview object
in the CasADi 3.8 Python bindings, so it is not used.

Everything is SI.  The dynamics know nothing of paths or solvers.
"""

from __future__ import annotations

import os
import warnings
from functools import lru_cache

import casadi as ca
import numpy as np

from ..machine import Machine
from .newton_euler import build_newton_euler
from .virtual_work import build_virtual_work

__all__ = ["Dynamics", "dynamics_for", "build_newton_euler", "build_virtual_work"]

MAP_CHUNK = 4096  # largest mapped size built; longer inputs are evaluated chunk by chunk
JIT_OPTIONS = {"jit": True, "compiler": "shell", "jit_options": {"flags": ["-O2"], "verbose": False}}


def _jitted(fn: ca.Function) -> ca.Function:
    """The same Function compiled to machine code with the system C compiler (CasADi's JIT)."""
    args = [ca.SX.sym(fn.name_in(i), fn.sparsity_in(i)) for i in range(fn.n_in())]
    return ca.Function(fn.name(), args, fn.call(args), fn.name_in(), fn.name_out(), JIT_OPTIONS)


class Dynamics:
    """Symbolic inverse dynamics of one machine; get it through :func:`dynamics_for`."""

    def __init__(self, machine: Machine, jit: bool = False):
        self.machine = machine
        ne = build_newton_euler(machine)
        p, pd, pdd = (ca.SX.sym(n, 4) for n in ("p", "pd", "pdd"))
        functions = [ne, ca.Function("inverse_dynamics", [p, pd, pdd], [ne(p, pd, pdd)[0]], ["p", "pd", "pdd"], ["f"]),
                     _build_path_coefficients(ne)]
        self.jit = False
        if jit:
            try:
                functions = [_jitted(f) for f in functions]
                self.jit = True
            except RuntimeError as exc:  # no working C compiler: the virtual machine is as exact
                warnings.warn(f"CasADi JIT unavailable, evaluating without it: {exc}", RuntimeWarning, stacklevel=2)
        self.newton_euler, self.inverse_dynamics, self.path_coefficients = functions
        self._maps: dict[tuple[str, int], ca.Function] = {}

    def mapped(self, fn: ca.Function, n: int) -> ca.Function:
        """``fn.map(n)``, built once per (function, n)."""
        key = (fn.name(), n)
        if key not in self._maps:
            self._maps[key] = fn.map(n)
        return self._maps[key]

    def inverse_dynamics_mapped(self, n: int) -> ca.Function:
        """``inverse_dynamics`` mapped over n states (columns)."""
        return self.mapped(self.inverse_dynamics, n)

    def evaluate(self, fn: ca.Function, *arrays: np.ndarray) -> list[np.ndarray]:
        """Evaluate ``fn`` on N states given as (N, n_i) arrays; returns (N, ...) arrays.

        Matrix outputs (r x c) come back as (N, r, c).  Sizes are padded to powers of two
        (at most MAP_CHUNK) so only a handful of mapped Functions are ever built.
        """
        n = len(arrays[0])
        if n == 0:
            return [np.zeros((0, *fn.size_out(i))) for i in range(fn.n_out())]
        size = min(MAP_CHUNK, 1 << max(0, (n - 1).bit_length()))
        mf = self.mapped(fn, size)
        parts: list[list[np.ndarray]] = [[] for _ in range(fn.n_out())]
        for start in range(0, n, size):
            chunk = [np.asarray(a[start:start + size], dtype=float) for a in arrays]
            m = len(chunk[0])
            if m < size:  # pad with the last state
                chunk = [np.vstack([c, np.repeat(c[-1:], size - m, axis=0)]) for c in chunk]
            res = mf(*(c.T for c in chunk))
            res = res if isinstance(res, tuple) else (res,)
            for i, r in enumerate(res):
                rows, cols = fn.size_out(i)
                # A mapped r x c output is r x (c * size), state after state.
                arr = np.asarray(r).reshape(rows, size, cols).transpose(1, 0, 2) if cols > 1 else np.asarray(r).T
                parts[i].append(arr[:m])
        return [np.concatenate(pl) for pl in parts]

    def forces(self, p: np.ndarray, pd: np.ndarray, pdd: np.ndarray) -> np.ndarray:
        """Drive forces (N, 4) for N states (each (N, 4))."""
        return self.evaluate(self.inverse_dynamics, p, pd, pdd)[0]

    def full(self, p: np.ndarray, pd: np.ndarray, pdd: np.ndarray) -> dict[str, np.ndarray]:
        """All Newton-Euler outputs for N states, by name."""
        out = self.evaluate(self.newton_euler, p, pd, pdd)
        return dict(zip(self.newton_euler.name_out(), out))


def _build_path_coefficients(ne: ca.Function) -> ca.Function:
    """Along a path p(s): pd = dp sd, pdd = dp sdd + ddp sd^2, so every rigid-body quantity is
    a sdd + b sd^2 + c exactly; take a, b, c by symbolic differentiation in (sd, sdd)."""
    p, dp, ddp = (ca.SX.sym(n, 4) for n in ("p", "dp", "ddp"))
    sd, sdd = ca.SX.sym("sd"), ca.SX.sym("sdd")
    out = ne(p, dp * sd, dp * sdd + ddp * sd**2)
    names = ne.name_out()
    f_rigid, normal_vec, qd, qdd = (out[names.index(n)] for n in ("f_rigid", "normal_vec", "qd", "qdd"))
    normal_flat = ca.vec(normal_vec)  # 12: slider 1 (x, y, z), slider 2, ...
    rest = {sd: 0, sdd: 0}

    def at_rest(e: ca.SX) -> ca.SX:
        return ca.substitute(e, ca.vertcat(*rest), ca.DM.zeros(2))

    def split(e: ca.SX) -> tuple[ca.SX, ca.SX, ca.SX]:
        a = at_rest(ca.jacobian(e, sdd))
        b = at_rest(0.5 * ca.jacobian(ca.jacobian(e, sd), sd))
        return a, b, at_rest(e)

    fa, fb, fc = split(f_rigid)
    na, nb, nc = split(normal_flat)
    k = at_rest(ca.jacobian(qd, sd))
    k2 = at_rest(0.5 * ca.jacobian(ca.jacobian(qdd, sd), sd))
    return ca.Function("path_coefficients", [p, dp, ddp], [fa, fb, fc, na, nb, nc, k, k2],
                       ["p", "dp", "ddp"], ["a", "b", "c", "normal_a", "normal_b", "normal_c", "k", "k2"])


def dynamics_for(machine: Machine, jit: bool | None = None) -> Dynamics:
    """The (cached) :class:`Dynamics` of ``machine``.

    ``jit`` compiles the Functions with the system C compiler (about 2x faster evaluation, about
    a second to build); None reads the environment variable SPEEDOPT_JIT (default off).
    """
    if jit is None:
        jit = os.environ.get("SPEEDOPT_JIT", "").lower() in ("1", "true", "yes")
    return _cached_dynamics(machine, bool(jit))


@lru_cache(maxsize=32)
def _cached_dynamics(machine: Machine, jit: bool) -> Dynamics:
    return Dynamics(machine, jit)
