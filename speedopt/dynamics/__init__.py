"""Inverse dynamics of a machine as CasADi Functions, built once per machine and cached.

``dynamics_for(machine)`` gives a :class:`Dynamics` with

* ``inverse_dynamics``: Function (p, pd, pdd) -> f, the four drive forces (N), friction included;
* ``newton_euler``: the same with every output (rigid-body forces, rail normal reactions, q, qd, qdd);
* ``drive_states``: the outputs a limit check reads (f, q, qd, qdd), the same expressions as
  ``newton_euler``'s, so bit-identical values, at about three quarters of its cost per state
  (fewer outputs to write and scatter);
* ``three_rates``: the rigid-body forces, normal reactions and drive rates of one pose under three
  sets of pose rates at once (what a time-scaled travel profile reads, :meth:`Dynamics.at_three_rates`),
  the same expressions as ``newton_euler``'s with the pose's own terms computed once (common
  subexpressions merged), so bit-identical values at about a third of three evaluations' cost;
* ``path_coefficients``: Function (p, dp, ddp) -> the coefficients of the drive forces along a
  path, f_rigid(s) = a sdd + b sd^2 + c, the normal reactions likewise, and the drive rates
  qd = k sd, qdd = k sdd + k2 sd^2.  Derived symbolically from the Newton-Euler expressions;
* ``evaluate(fn, *arrays)``: numeric evaluation of N states at once (arrays of shape (N, n)),
  mapped, copy-free and compiled once it pays (:mod:`speedopt.numeric`).

The Functions themselves stay symbolic, each built on first use (building all five takes about
0.15 s).  Their numeric evaluation needs none of them where an earlier process compiled them for
the same machine and the same code: :class:`~speedopt.numeric.FunctionRecords` keeps which compiled code belongs
to which Function, and :meth:`Dynamics.evaluator` loads it directly.  Everything is SI.  The
dynamics know nothing of paths or solvers.
"""

from __future__ import annotations

import importlib
from collections.abc import Sequence
from functools import lru_cache
from typing import TYPE_CHECKING

import numpy as np

from ..machine import Machine, machine_memo
from ..numeric import BatchEvaluator, FunctionRecords, jit_mode, recorded_evaluator

if TYPE_CHECKING:  # (CasADi and the symbolic builders are imported where a Function is built:
    # a process whose Functions are recorded evaluates their compiled code without them)
    import casadi as ca

    from .newton_euler import build_newton_euler
    from .virtual_work import build_virtual_work

DRIVE_STATES = ("f", "q", "qd", "qdd")  # what a limit check reads: forces, drive positions and rates
# What at_three_rates gives of each rate set: all four of the first, fewer of the others.
THREE_RATES = (("f_rigid", "normal", "qd", "qdd"), ("f_rigid", "normal"), ("normal",))

FUNCTIONS = ("newton_euler", "drive_states", "inverse_dynamics", "path_coefficients", "three_rates")

__all__ = ["Dynamics", "dynamics_for", "build_newton_euler", "build_virtual_work"]
_BUILDERS = {"build_newton_euler": ".newton_euler", "build_virtual_work": ".virtual_work"}


def __getattr__(name: str) -> object:  # (PEP 562: the symbolic builders, imported on first use)
    if name not in _BUILDERS:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(_BUILDERS[name], __name__), name)
    globals()[name] = value
    return value


class Dynamics:
    """Symbolic inverse dynamics of one machine; get it through :func:`dynamics_for`.

    ``jit``: ``auto`` compiles a Function after enough evaluations, ``always`` before the first,
    ``never`` keeps CasADi's virtual machine (see :mod:`speedopt.numeric`); results are the same.
    """

    def __init__(self, machine: Machine, jit: str = "auto"):
        self.machine = machine
        self.jit = jit
        self._evaluators: dict[str, BatchEvaluator] = {}
        self._functions: dict[str, ca.Function] = {}
        self._records = FunctionRecords("dynamics", repr(machine))

    # The symbolic Functions, each built on first use (the numeric evaluation of a process that
    # finds their compiled code recorded does not need them: see evaluator).
    @property
    def newton_euler(self) -> ca.Function:
        return self._function("newton_euler")

    @property
    def inverse_dynamics(self) -> ca.Function:
        return self._function("inverse_dynamics")

    @property
    def drive_states(self) -> ca.Function:
        return self._function("drive_states")

    @property
    def path_coefficients(self) -> ca.Function:
        return self._function("path_coefficients")

    @property
    def three_rates(self) -> ca.Function:
        return self._function("three_rates")

    def _function(self, name: str) -> ca.Function:
        fn = self._functions.get(name)
        if fn is None:
            fn = self._functions[name] = self._build(name)
            if self.jit != "never":
                self._records.note(name, fn)
        return fn

    def _build(self, name: str) -> ca.Function:
        import casadi as ca

        if name == "newton_euler":
            from .newton_euler import build_newton_euler

            return build_newton_euler(self.machine)
        ne = self.newton_euler
        if name == "path_coefficients":
            return _build_path_coefficients(ne)
        if name == "three_rates":
            return _build_three_rates(ne)
        p, pd, pdd = (ca.SX.sym(n, 4) for n in ("p", "pd", "pdd"))
        if name == "inverse_dynamics":
            return ca.Function("inverse_dynamics", [p, pd, pdd], [ne(p, pd, pdd)[0]], ["p", "pd", "pdd"], ["f"])
        if name == "drive_states":
            out = dict(zip(ne.name_out(), ne(p, pd, pdd)))
            return ca.Function("drive_states", [p, pd, pdd], [out[k] for k in DRIVE_STATES], ["p", "pd", "pdd"],
                               list(DRIVE_STATES))
        raise KeyError(name)

    def evaluator(self, fn: ca.Function | str) -> BatchEvaluator:
        """The (cached) :class:`~speedopt.numeric.BatchEvaluator` of one of this machine's
        Functions (or its name): from its compiled code alone where an earlier process recorded
        it for this machine and this code (:class:`~speedopt.numeric.FunctionRecords`), else from
        the Function."""
        name = fn if isinstance(fn, str) else fn.name()
        ev = self._evaluators.get(name)
        if ev is None:
            known = self._records.get(name) if name not in self._functions and self.jit != "never" else None
            ev = recorded_evaluator(*known, self.jit) if known is not None else None
            if ev is None:
                ev = BatchEvaluator(self._function(name) if isinstance(fn, str) else fn, self.jit)
            self._evaluators[name] = ev
        return ev

    def compile(self) -> bool:
        """Compile the numeric evaluation of every Function now (for work known to be long, e.g.
        a worker process of a big re-timing); False if no compiler works (the VM is used)."""
        if self.jit == "never":
            return False
        evs = [self.evaluator(name) for name in FUNCTIONS]
        for ev in evs:
            ev.compile_now()
        return all(ev.compiled for ev in evs)

    def evaluate(self, fn: ca.Function | str, *arrays: np.ndarray) -> list[np.ndarray]:
        """Evaluate ``fn`` (a Function of this machine's, or its name) on N states given as (N, n_i)
        arrays; returns (N, r) arrays, or (N, r, c) for matrix outputs."""
        return self.evaluator(fn)(*arrays)

    def forces(self, p: np.ndarray, pd: np.ndarray, pdd: np.ndarray) -> np.ndarray:
        """Drive forces (N, 4) for N states (each (N, 4))."""
        return self.evaluate("inverse_dynamics", p, pd, pdd)[0]

    def drives(self, p: np.ndarray, pd: np.ndarray, pdd: np.ndarray) -> dict[str, np.ndarray]:
        """Drive forces, positions, velocities and accelerations (f, q, qd, qdd) for N states, by
        name: the values of :meth:`full` without the rigid-body forces and normal reactions."""
        return dict(zip(DRIVE_STATES, self.evaluate("drive_states", p, pd, pdd)))

    def at_three_rates(self, p: np.ndarray,
                       rates: Sequence[tuple[np.ndarray, np.ndarray]]) -> list[dict[str, np.ndarray]]:
        """For N poses p and three (pd, pdd) rate sets (each array (N, 4)): per rate set the
        outputs of :meth:`full` named in THREE_RATES (f_rigid, normal, qd, qdd of the first;
        f_rigid, normal of the second; normal of the third), the same values to the last bit."""
        out = iter(self.evaluate("three_rates", p, *(x for pair in rates for x in pair)))
        return [{name: next(out) for name in names} for names in THREE_RATES]

    def full(self, p: np.ndarray, pd: np.ndarray, pdd: np.ndarray) -> dict[str, np.ndarray]:
        """All Newton-Euler outputs for N states, by name."""
        ev = self.evaluator("newton_euler")
        return dict(zip(ev.layout.names_out, ev(p, pd, pdd)))


def _build_path_coefficients(ne: ca.Function) -> ca.Function:
    """Along a path p(s): pd = dp sd, pdd = dp sdd + ddp sd^2, so every rigid-body quantity is
    a sdd + b sd^2 + c exactly; take a, b, c by symbolic differentiation in (sd, sdd)."""
    import casadi as ca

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


def _build_three_rates(ne: ca.Function) -> ca.Function:
    """(p, pd_1, pdd_1, pd_2, pdd_2, pd_3, pdd_3) -> THREE_RATES of each rate set: ``ne`` three
    times at the same pose, its terms of the pose alone merged into one (CasADi's ``cse``: the
    same operations on the same operands, so the same values; without it, three copies)."""
    import casadi as ca

    p = ca.SX.sym("p", 4)
    rates = [(ca.SX.sym(f"pd_{i}", 4), ca.SX.sym(f"pdd_{i}", 4)) for i in (1, 2, 3)]
    names_out = ne.name_out()
    outs, names = [], []
    for i, ((pd, pdd), wanted) in enumerate(zip(rates, THREE_RATES, strict=True), start=1):
        out = dict(zip(names_out, ne(p, pd, pdd)))
        outs += [out[k] for k in wanted]
        names += [f"{k}_{i}" for k in wanted]
    cse = getattr(ca, "cse", None)  # CasADi 3.6 and later
    return ca.Function("three_rates", [p, *(x for pair in rates for x in pair)], cse(outs) if cse else outs,
                       ["p", *(n for i in (1, 2, 3) for n in (f"pd_{i}", f"pdd_{i}"))], names)


def dynamics_for(machine: Machine, jit: bool | str | None = None) -> Dynamics:
    """The (cached) :class:`Dynamics` of ``machine``.

    ``jit``: True compiles the numeric evaluation with the system C compiler before first use,
    False never does, None (default) follows SPEEDOPT_JIT (``auto``: compile once a Function has
    evaluated enough states to pay for it).
    """
    mode = jit_mode() if jit is None else {True: "always", False: "never"}.get(jit, jit)
    return _cached_dynamics(machine, str(mode))


@machine_memo
@lru_cache(maxsize=32)
def _cached_dynamics(machine: Machine, jit: str) -> Dynamics:
    return Dynamics(machine, jit)
