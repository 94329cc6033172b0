"""Turning a path and drive limits into a time law: uniform (the paper's), topp, nlp.

Every method returns a :class:`TimingResult` whose trajectory has been re-checked against the
exact limits with the full inverse dynamics.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import replace

from ..errors import SpeedoptError
from ..machine import Limits, Machine, reference_machine
from ..paths import ToolPath, load_path
from .nlp import optimise_nlp
from .result import TimingResult
from .topp import optimise_topp
from .uniform import shortest_uniform_duration

METHODS = ("uniform", "topp", "nlp")
DEFAULT_GRID = {"topp": 2000, "nlp": 2000}

__all__ = ["METHODS", "TimingResult", "default_limits", "optimise_duration", "optimise_methods"]


def default_limits(machine: Machine, **overrides: float | None) -> Limits:
    """The machine's own limits with ``overrides``; jerk only if given (only ``nlp`` models it)."""
    return replace(machine.limits, jerk=None).replace(**overrides)


def optimise_duration(path: ToolPath | str | None = None, machine: Machine | None = None,
                      limits: Limits | None = None, method: str = "topp", grid: int | None = None,
                      law: str = "constant", sd_start: float = 0.0, sd_end: float = 0.0) -> TimingResult:
    """Shortest traversal of ``path`` (default: the paper's helix) within ``limits``.

    ``method``: "uniform" (fixed time law ``law``, shortest duration by bisection), "topp" (toppra
    on the CasADi dynamics) or "nlp" (CasADi + IPOPT, exact friction, power and jerk).
    ``sd_start``/``sd_end`` are path speeds at the ends (m/s; ``uniform`` is rest to rest).
    Raises :class:`speedopt.errors.InfeasibleError` naming limit, drive and place if impossible.
    """
    return next(optimise_methods(path, machine, limits, [method], grid, law, sd_start, sd_end))


def optimise_methods(path: ToolPath | str | None, machine: Machine | None, limits: Limits | None,
                     methods: Iterable[str], grid: int | None = None, law: str = "constant",
                     sd_start: float = 0.0, sd_end: float = 0.0) -> Iterator[TimingResult]:
    """Run several methods in turn (``nlp`` warm-starts from ``topp`` when both run)."""
    machine = machine or reference_machine()
    path = load_path(path)
    limits = limits or default_limits(machine)
    methods = list(methods)
    for m in methods:
        if m not in METHODS:
            raise SpeedoptError(f"unknown method {m!r}; choose from {', '.join(METHODS)}")
    topp_result = None
    for m in methods:
        if m == "uniform":
            if sd_start or sd_end:
                raise SpeedoptError("the uniform method is rest to rest; start and end speeds need topp or nlp")
            yield shortest_uniform_duration(path, machine, limits, law)
        elif m == "topp":
            topp_result = optimise_topp(path, machine, limits, grid or DEFAULT_GRID["topp"], sd_start, sd_end)
            yield topp_result
        else:
            yield optimise_nlp(path, machine, limits, grid or DEFAULT_GRID["nlp"], sd_start, sd_end,
                               warm_start=topp_result)
