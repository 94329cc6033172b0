"""Turning a path and drive limits into a time law: uniform (the paper's), topp, nlp.

Every method returns a :class:`TimingResult` whose trajectory has been re-checked against the
exact limits with the full inverse dynamics.

Naming note (for the whole project).  Quantities are SI inside (m, s, rad, N, W, kg); mm, mm/min
and degrees appear only at the G-code boundary, and a name says its unit with a suffix where it
is not SI or leaves the program: ``_mm``, ``_mm_min`` (a feed), ``_deg``, ``_s``, ``_m``,
``_m_s``, ``_m_s2``, ``_N``, ``_W``, ``_J`` (report and JSON keys: ``duration_s``,
``peak_force_N``, ``max_blend_deviation_mm``).  Along a path:

=========  ==============================================================================
``s``      arc length along the path (m; in the scaled space of :mod:`speedopt.paths.blend`)
``sd``     path speed ds/dt (m/s); ``sdd`` path acceleration d^2s/dt^2 (m/s^2)
``x``      sd^2, and ``u`` = sdd: the variables of topp and the NLP (x_k on grid points, u_k
           on the interval after them, x_{k+1} = x_k + 2 ds_k u_k)
``p``      pose (x, y, z, theta) of the platform; ``pd``, ``pdd`` its time derivatives;
           ``dp``, ``ddp`` its derivatives in s
``tip``    nozzle tip (x, y, z, theta); ``theta`` the platform angle about x (rad)
``q``      drive (slider) positions; ``qd``, ``qdd`` their velocities and accelerations
``k``      dq/ds and ``k2`` d^2q/ds^2, so that qd = k sd and qdd = k sdd + k2 sd^2
``f``      drive forces; ``a``, ``b``, ``c`` their coefficients f = a sdd + b sd^2 + c
``lam``    a travel's time-scaling factor (velocity lam, acceleration lam^2, jerk lam^3)
=========  ==============================================================================

One meaning per word:

* *move*: one G0/G1/G2/G3 line; a *travel* is a move that does not print.
* *piece*: a stretch of one move written with one F (a move whose best speed varies is split
  into several pieces).
* *chain*: consecutive printing moves with no stop between them (one blended path).
* *part*: a bounded portion of a long chain, timed in turn with the speed carried across the
  cut (:class:`~speedopt.timing.windows.Carry`).
* *window*: a stretch of a chain solved by one topp run (a kept length plus a look-ahead).
* *span*: a rest-to-rest stretch of one path between stops (cusps, forced stops), timed as
  consecutive windows (:meth:`~speedopt.timing.windows.WindowedTiming.spans`).
* *segment*: a stretch of the file between rest points, timed independently (in this process
  or a worker process).  The geometric line and arc elements of a path between breakpoints
  are *elements* (their class is still :class:`~speedopt.paths.blend.SegmentPath`).
* *breakpoint*/*join*: a place where the path is only C0/C1 (a *cusp* is a join the timing
  passes at rest); a *rest point* is a travel with length or an E-only move, after which the
  machine is at rest between chains.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import replace

from ..errors import SpeedoptError
from ..machine import Limits, Machine, reference_machine
from ..paths import ToolPath, load_path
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
            from .nlp import optimise_nlp  # (CasADi's NLP: imported by the one method that needs it)

            yield optimise_nlp(path, machine, limits, grid or DEFAULT_GRID["nlp"], sd_start, sd_end,
                               warm_start=topp_result)
