"""Design sweeps: duration against peak force, power and energy; limits against the shortest time.

A sweep is a list of picklable *tasks* (frozen dataclasses holding a :class:`Machine`, a path
spec and the point's parameters), each turned into one JSON-friendly *row* by a pure function,
:func:`evaluate_point`.  Tasks run through an *executor*: in this process
(:class:`SerialExecutor`), in a process pool (:class:`ProcessExecutor`, started as
:func:`speedopt.parallel.start_context` decides; CasADi objects cannot be pickled, so a worker
builds its functions from the machine, or inherits them when forked, and keeps them through the
cached :func:`speedopt.dynamics.dynamics_for`), or on a Dask cluster
(:class:`DaskExecutor`; dask is imported only there).  Rows come back in task order, so a sweep
gives identical rows whatever runs it.

Kinds of point:

* ``DurationTask``: the path under a fixed time law in a given duration (s): peak |f| (N) and
  |f qd| (W) per drive, the work delivered by the drives (J, positive power only) and the
  friction loss (J) = integral of sum_i (f_i - f_rigid_i) qd_i dt;
* ``LimitTask``: the shortest duration (s) within the given limits by ``topp``, ``nlp`` or
  ``uniform``, with the same quantities along that trajectory; infeasible limits give a row with
  ``"infeasible": true`` and the reason instead of an exception.

A machine sweep is either kind over machine variants (:func:`machine_variants`).  Rows can be
marked with the non-dominated (Pareto) set of chosen objectives (:func:`mark_pareto`).
SI units throughout.
"""

from __future__ import annotations

import itertools
import math
import multiprocessing
import os
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, replace
from typing import Any, Protocol

import numpy as np

from ..blas import single_threaded_blas
from ..errors import InfeasibleError, SpeedoptError
from ..machine import Limits, Machine, MachineError, reference_machine
from ..parallel import start_context
from ..paths import ToolPath, load_path
from .knee import knee_of

__all__ = [
    "DaskExecutor", "DurationTask", "Executor", "LimitTask", "ProcessExecutor", "SerialExecutor", "SweepResult",
    "VARIABLE_FIELDS", "duration_tasks", "evaluate_point", "frange", "limit_tasks", "machine_variants",
    "make_executor", "mark_pareto", "pareto_mask", "parse_values", "run_sweep", "sweep_throughput",
]

DEFAULT_SAMPLES = 4000  # time samples per trajectory for peaks and integrals
LIMIT_METHODS = ("topp", "nlp", "uniform")
# Machine fields a design sweep may vary, and the smallest value each admits (">" or ">=").
VARIABLE_FIELDS: dict[str, str] = {
    "link_length": ">", "link_spacing": ">", "link_mass": ">=", "slider_mass": ">=", "connector_mass": ">=",
    "platform_mass": ">", "friction.coulomb": ">=", "friction.normal_coefficient": ">=",
    "friction.viscous": ">=", "friction.sign_velocity_scale": ">",
}


# --- values ----------------------------------------------------------------------------------

def frange(start: float, stop: float, step: float) -> list[float]:
    """start, start + step, ... up to and including stop (within 1e-9 of a step)."""
    if not step > 0:
        raise SpeedoptError(f"step must be > 0, got {step:g}")
    if stop < start:
        raise SpeedoptError(f"stop {stop:g} is below start {start:g}")
    n = int(math.floor((stop - start) / step + 1e-9))
    # Rounded so that 0.1 + 2 * 0.05 prints (and compares) as 0.2.
    return [round(start + k * step, 12) for k in range(n + 1)]


def parse_values(text: str, what: str = "values", allow_none: bool = False) -> list[float | None]:
    """'start:stop:step' (inclusive stop) or a comma list of numbers ('none' = unlimited if allowed)."""
    text = text.strip()
    try:
        if ":" in text:
            parts = text.split(":")
            if len(parts) != 3:
                raise ValueError
            return list(frange(*(float(p) for p in parts)))
        out: list[float | None] = []
        for item in text.split(","):
            item = item.strip()
            if allow_none and item.lower() == "none":
                out.append(None)
            else:
                out.append(float(item))
    except ValueError:
        none = " or 'none'" if allow_none else ""
        raise SpeedoptError(f"{what}: expected start:stop:step or a comma list of numbers{none}, got {text!r}") \
            from None
    if not out:
        raise SpeedoptError(f"{what}: no values in {text!r}")
    for v in out:
        if v is not None and not math.isfinite(v):
            raise SpeedoptError(f"{what}: values must be finite, got {text!r}")
    return out


def _vary_one(machine: Machine, name: str, value: float) -> Machine:
    if name not in VARIABLE_FIELDS:
        import difflib

        hint = difflib.get_close_matches(name, list(VARIABLE_FIELDS), n=1)
        extra = f"did you mean '{hint[0]}'?" if hint else f"choose from {', '.join(VARIABLE_FIELDS)}"
        raise SpeedoptError(f"--vary {name}: not a machine parameter that can be varied ({extra})")
    if not math.isfinite(value) or (value <= 0 if VARIABLE_FIELDS[name] == ">" else value < 0):
        bound = "> 0" if VARIABLE_FIELDS[name] == ">" else ">= 0"
        raise SpeedoptError(f"--vary {name}={value:g}: must be {bound}")
    try:
        if name.startswith("friction."):
            return replace(machine, friction=replace(machine.friction, **{name.split(".", 1)[1]: float(value)}))
        return machine.with_values(**{name: float(value)})
    except MachineError as exc:
        raise SpeedoptError(f"--vary {name}={value:g}: {exc}") from None


def machine_variants(machine: Machine, vary: Sequence[tuple[str, Sequence[float]]]
                     ) -> list[tuple[dict[str, float], Machine]]:
    """Every combination of the varied values: (the values by name, the validated machine).

    Raises :class:`SpeedoptError` naming the parameter and value if one is not a machine
    parameter or makes an invalid machine.
    """
    if not vary:
        return [({}, machine)]
    names = [n for n, _ in vary]
    if len(set(names)) != len(names):
        raise SpeedoptError(f"--vary: a parameter is given twice ({', '.join(names)})")
    out = []
    for combo in itertools.product(*(vals for _, vals in vary)):
        m = machine
        for name, value in zip(names, combo):
            m = _vary_one(m, name, value)
        out.append((dict(zip(names, (float(v) for v in combo))), m))
    return out


# --- tasks and points ------------------------------------------------------------------------

@dataclass(frozen=True)
class DurationTask:
    """Traverse ``path`` under ``law`` in ``duration`` s; ``limits`` only to report utilisation."""

    machine: Machine
    path: str | ToolPath
    duration: float
    law: str = "constant"
    limits: Limits | None = None
    samples: int = DEFAULT_SAMPLES
    label: tuple[tuple[str, float], ...] = ()  # varied machine parameters, copied into the row


@dataclass(frozen=True)
class LimitTask:
    """Shortest traversal of ``path`` within ``limits`` by ``method`` (grid points ``grid``)."""

    machine: Machine
    path: str | ToolPath
    limits: Limits
    method: str = "topp"
    grid: int | None = None
    law: str = "constant"
    samples: int = DEFAULT_SAMPLES
    label: tuple[tuple[str, float], ...] = ()


Task = DurationTask | LimitTask

_PATHS: dict[str, ToolPath] = {}


def _path(spec: str | ToolPath) -> ToolPath:
    """Paths by spec, loaded once per process (G-code parsing is not free)."""
    if not isinstance(spec, str):
        return spec
    if spec not in _PATHS:
        _PATHS[spec] = load_path(spec)
    return _PATHS[spec]


def _trajectory_figures(traj, limits: Limits | None, samples: int) -> dict[str, Any]:
    """Peaks, energy and friction loss of a trajectory from one dense sampling."""
    from ..timing.check import check_samples

    smp = traj.sample(traj.law.check_times(samples))
    check = check_samples(traj, smp, replace(limits or Limits(None, None, None, None, None), jerk=None),
                          tolerance=0.0)
    friction_power = ((smp.f - smp.f_rigid) * smp.qd).sum(axis=1)
    out = {
        "peak_force_N": check.peaks["force"].tolist(),
        "peak_power_W": check.peaks["power"].tolist(),
        "peak_force_max_N": float(check.peaks["force"].max()),
        "peak_power_max_W": float(check.peaks["power"].max()),
        "peak_velocity_m_s": float(check.peaks["velocity"].max()),
        "peak_acceleration_m_s2": float(check.peaks["acceleration"].max()),
        "energy_J": check.energy_j,
        "friction_loss_J": float(np.trapezoid(friction_power, smp.t)),
        "net_work_J": check.net_work_j,
    }
    if limits is not None:
        out["within_limits"] = check.ok
        out["binding"] = check.binding
    return out


def _limit_columns(limits: Limits) -> dict[str, float | None]:
    return {"force_limit_N": limits.force, "power_limit_W": limits.power}


def evaluate_point(task: Task) -> dict[str, Any]:
    """One row of a sweep (pure: the same task gives the same row in any process).

    Infeasible limits (or any other :class:`SpeedoptError` of this point, e.g. an unreachable
    pose on a varied machine) give ``{"infeasible": True, "reason": ...}``, never an exception.
    """
    from ..timing import optimise_duration
    from ..timing.laws import make_law
    from ..timing.trajectory import Trajectory

    row: dict[str, Any] = dict(task.label)
    path = _path(task.path)
    if isinstance(task, DurationTask):
        row.update({"duration_s": task.duration, "law": task.law})
        traj = Trajectory(path, task.machine, make_law(task.law, path.length, task.duration), method=task.law)
        try:
            row.update(_trajectory_figures(traj, task.limits, task.samples))
            row["infeasible"] = False
        except SpeedoptError as exc:
            row.update({"infeasible": True, "reason": str(exc)})
        return row
    row.update(_limit_columns(task.limits))
    row["method"] = task.method
    try:
        res = optimise_duration(path, task.machine, task.limits, method=task.method, grid=task.grid, law=task.law)
    except InfeasibleError as exc:
        row.update({"duration_s": None, "infeasible": True, "reason": str(exc), "infeasible_limit": exc.limit})
        return row
    except SpeedoptError as exc:
        row.update({"duration_s": None, "infeasible": True, "reason": str(exc)})
        return row
    row["duration_s"] = res.duration
    row.update(_trajectory_figures(res.trajectory, task.limits, task.samples))
    row["infeasible"] = False
    return row


def duration_tasks(machine: Machine, path: str | ToolPath, durations: Iterable[float], law: str = "constant",
                   limits: Limits | None = None, samples: int = DEFAULT_SAMPLES,
                   vary: Sequence[tuple[str, Sequence[float]]] = ()) -> list[DurationTask]:
    """Tasks for a duration sweep (s), over every machine variant of ``vary`` (variant-major order)."""
    from ..timing import default_limits
    from ..timing.laws import LAWS

    if law not in LAWS:
        raise SpeedoptError(f"unknown time law {law!r}; choose from {', '.join(LAWS)}")
    durations = [float(d) for d in durations]
    bad = [d for d in durations if not d > 0]
    if bad or not durations:
        raise SpeedoptError(f"durations must be > 0 s, got {bad[0] if bad else 'none'}")
    out = []
    for values, m in machine_variants(machine, vary):
        lim = limits or default_limits(m)
        out += [DurationTask(m, path, d, law, lim, samples, tuple(values.items())) for d in durations]
    return out


def limit_tasks(machine: Machine, path: str | ToolPath, force_limits: Sequence[float | None] | None = None,
                power_limits: Sequence[float | None] | None = None, method: str = "topp",
                grid: int | None = None, law: str = "constant", base: Limits | None = None,
                samples: int = DEFAULT_SAMPLES, vary: Sequence[tuple[str, Sequence[float]]] = ()
                ) -> list[LimitTask]:
    """Tasks for the shortest time over force limits (N) x power limits (W), None = unlimited.

    Limits not swept stay at ``base`` (default: the machine's, jerk off).  Order: machine
    variant, then force limit, then power limit.
    """
    from ..timing import default_limits

    if method not in LIMIT_METHODS:
        raise SpeedoptError(f"unknown method {method!r}; choose from {', '.join(LIMIT_METHODS)}")
    for name, vals in (("force limits", force_limits), ("power limits", power_limits)):
        for v in vals or ():
            if v is not None and not v > 0:
                raise SpeedoptError(f"{name} must be > 0, got {v:g}")
    out = []
    for values, m in machine_variants(machine, vary):
        b = base or default_limits(m)
        for f, p in itertools.product(force_limits or [b.force], power_limits or [b.power]):
            out.append(LimitTask(m, path, replace(b, force=f, power=p), method, grid, law, samples,
                                 tuple(values.items())))
    return out


# --- Pareto ----------------------------------------------------------------------------------

def pareto_mask(points: np.ndarray) -> np.ndarray:
    """Boolean mask of the non-dominated rows of ``points`` (n, k), every objective minimised.

    A row is dominated if another is no worse in every objective and better in one; equal rows
    do not dominate each other.
    """
    pts = np.asarray(points, dtype=float)
    if pts.ndim != 2:
        raise ValueError("points must be (n, k)")
    n = len(pts)
    mask = np.ones(n, dtype=bool)
    for i in range(n):
        no_worse = np.all(pts <= pts[i], axis=1)
        better = np.any(pts < pts[i], axis=1)
        if np.any(no_worse & better):
            mask[i] = False
    return mask


def _objective_value(row: dict[str, Any], key: str) -> float | None:
    v = row.get(key)
    if v is None and key.endswith(("_limit_N", "_limit_W")):
        return math.inf  # an unlimited drive is the costliest choice
    if isinstance(v, bool) or not isinstance(v, int | float) or math.isnan(v):
        return None
    return float(v)


def mark_pareto(rows: list[dict[str, Any]], objectives: Sequence[str]) -> list[dict[str, Any]]:
    """Set ``row["pareto"]`` on every row: True for the non-dominated feasible rows (all minimised).

    An unlimited limit (None in a ``*_limit_N``/``*_limit_W`` column) counts as infinitely large.
    """
    usable, pts = [], []
    for i, r in enumerate(rows):
        r["pareto"] = False
        vals = [_objective_value(r, k) for k in objectives]
        if not r.get("infeasible") and all(v is not None for v in vals):
            usable.append(i)
            pts.append(vals)
    if usable:
        for i, keep in zip(usable, pareto_mask(np.array(pts))):
            rows[i]["pareto"] = bool(keep)
    return rows


# --- executors -------------------------------------------------------------------------------

_WORKER_LIMITS: list[Any] = []


def _init_worker() -> None:
    # Kept referenced for the worker's lifetime so the limit stays in force.
    _WORKER_LIMITS.append(single_threaded_blas().__enter__())


class Executor(Protocol):
    """Runs ``fn`` over tasks and yields (index, result) as results arrive, in any order."""

    def run(self, fn: Callable[[Any], Any], tasks: Sequence[Any]) -> Iterator[tuple[int, Any]]: ...


class SerialExecutor:
    """In this process, one task after the other."""

    def run(self, fn, tasks):
        for i, t in enumerate(tasks):
            yield i, fn(t)


class ProcessExecutor:
    """A local process pool of ``jobs`` workers, started as :func:`speedopt.parallel.start_context`
    decides (forked while this process runs a single thread; from a fork server, or spawned,
    when other threads run, since forking them may copy a lock another thread holds).

    ``start_method`` "forkserver" or "spawn" forces that method; fork is never forced, because
    whether it is safe depends on the threads running when the pool starts.
    """

    def __init__(self, jobs: int | None = None, start_method: str | None = None):
        self.jobs = jobs or os.cpu_count() or 1
        self.start_method = start_method
        if start_method not in (None, "forkserver", "spawn"):
            raise SpeedoptError(f"start method must be forkserver or spawn (fork is chosen when it is safe), "
                                f"got {start_method!r}")

    def _context(self):
        if self.start_method is None:
            return start_context([__name__])
        ctx = multiprocessing.get_context(self.start_method)
        if self.start_method == "forkserver":
            ctx.set_forkserver_preload([__name__])  # workers start with the heavy imports done
        return ctx

    def run(self, fn, tasks):
        from concurrent.futures import ProcessPoolExecutor, as_completed

        if len(tasks) <= 1 or self.jobs == 1:  # a pool would only add its start-up
            yield from SerialExecutor().run(fn, tasks)
            return
        with ProcessPoolExecutor(max_workers=min(self.jobs, len(tasks)), mp_context=self._context(),
                                 initializer=_init_worker) as pool:
            futures = {pool.submit(fn, t): i for i, t in enumerate(tasks)}
            try:
                for fut in as_completed(futures):
                    yield futures[fut], fut.result()
            finally:
                for fut in futures:
                    fut.cancel()


_DASK_LOCK = threading.Lock()


def _locked_call(fn: Callable[[Any], Any], task: Any, path: ToolPath | None = None) -> Any:
    # A Dask worker may run several threads; one point at a time per process keeps CasADi's
    # per-machine caches and toppra free of concurrent use.
    if path is not None:
        task = replace(task, path=path)
    with _DASK_LOCK, single_threaded_blas():
        return fn(task)


class DaskExecutor:
    """An existing Dask cluster at ``address`` (or a ``distributed.Client``); needs dask[distributed].

    Path files (CSV, G-code) are read here and sent to the workers once, so the workers need not
    see this machine's files.
    """

    def __init__(self, address: Any):
        self.address = address

    def run(self, fn, tasks):
        try:
            from distributed import Client, as_completed
        except ImportError:
            raise SpeedoptError("--scheduler needs dask: pip install 'speedopt[distributed]'") from None
        own = not isinstance(self.address, Client)
        try:
            client = Client(self.address, timeout="20s") if own else self.address
        except OSError as exc:
            raise SpeedoptError(f"cannot reach the Dask scheduler at {self.address}: {exc}") from None
        try:
            files = {t.path for t in tasks if isinstance(getattr(t, "path", None), str) and t.path != "paper-helix"}
            scattered = {spec: client.scatter(_path(spec), broadcast=True) for spec in sorted(files)}
            futures = [client.submit(_locked_call, fn, t, scattered.get(getattr(t, "path", None)), pure=False)
                       for t in tasks]
            index = {f.key: i for i, f in enumerate(futures)}
            for fut, res in as_completed(futures, with_results=True):
                yield index[fut.key], res
        finally:
            if own:
                client.close()


def make_executor(jobs: int | None = None, scheduler: Any = None) -> Executor:
    """Dask if ``scheduler`` is given, else serial for one job, else a process pool (None = all cores)."""
    if scheduler is not None:
        return DaskExecutor(scheduler)
    jobs = jobs or os.cpu_count() or 1
    return SerialExecutor() if jobs == 1 else ProcessExecutor(jobs)


# --- sweeps ----------------------------------------------------------------------------------

@dataclass
class SweepResult:
    """Rows in task order, the kind ("duration" or "limits"), the varied machine parameters,
    the objectives of the Pareto marking and the knee (s for durations, N for force limits)."""

    kind: str
    rows: list[dict[str, Any]]
    varied: list[str]
    objectives: list[str]
    knee: float | None
    seconds: float
    limits: dict[str, float | None] | None = None  # the limits shared by every task, if they are shared

    def as_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {"sweep": self.kind, "rows": self.rows, "objectives": self.objectives}
        if self.varied:
            out["varied"] = self.varied
        out["knee_duration_s" if self.kind == "duration" else "knee_force_limit_N"] = self.knee
        return out


def default_objectives(kind: str, tasks: Sequence[Task]) -> list[str]:
    """What trades off, all minimised: duration against the largest peak force (duration sweeps),
    the shortest time against the swept limits (limit sweeps; peak force sits at the limit), and
    with varied machines also the work delivered by the drives."""
    machine_varied = bool(tasks and tasks[0].label)
    if kind == "duration":
        return ["duration_s", "peak_force_max_N"] + (["energy_J"] if machine_varied else [])
    swept = [k for k, attr in (("force_limit_N", "force"), ("power_limit_W", "power"))
             if len({getattr(t.limits, attr) for t in tasks}) > 1]
    if machine_varied:
        return ["duration_s", *swept, "energy_J"]
    return ["duration_s", *swept] if swept else ["duration_s", "peak_force_max_N"]


def _knee(kind: str, rows: list[dict[str, Any]]) -> float | None:
    ok = [r for r in rows if not r.get("infeasible")]
    if kind == "duration":
        return knee_of([r["duration_s"] for r in ok], [r["peak_force_max_N"] for r in ok])
    # Shortest time against the force limit, when only the force limit varies.
    if len({r["power_limit_W"] for r in ok}) != 1 or any(r["force_limit_N"] is None for r in ok):
        return None
    return knee_of([r["force_limit_N"] for r in ok], [r["duration_s"] for r in ok])


def run_sweep(tasks: Sequence[Task], executor: Executor | None = None, objectives: Sequence[str] | None = None,
              progress: bool | None = None) -> SweepResult:
    """Evaluate every task, in task order; mark the Pareto set of ``objectives`` and find the knee.

    ``progress``: a tqdm bar on stderr (None: only when stderr is a terminal).
    """
    from tqdm import tqdm

    if not tasks:
        raise SpeedoptError("nothing to sweep")
    kinds = {type(t) for t in tasks}
    if len(kinds) != 1:
        raise SpeedoptError("a sweep is either over durations or over limits, not both")
    kind = "duration" if kinds == {DurationTask} else "limits"
    objectives = list(objectives or default_objectives(kind, tasks))
    executor = executor or SerialExecutor()
    start = time.perf_counter()
    rows: list[dict[str, Any] | None] = [None] * len(tasks)
    bar = tqdm(total=len(tasks), desc=f"sweep ({kind})", unit="point", file=sys.stderr,
               disable=(not sys.stderr.isatty()) if progress is None else not progress)
    try:
        with single_threaded_blas():
            for i, row in executor.run(evaluate_point, tasks):
                rows[i] = row
                bar.update()
    finally:
        bar.close()
    done: list[dict[str, Any]] = [r for r in rows if r is not None]
    keys = {k for r in done for k in r}
    unknown = [k for k in objectives if k not in keys]
    if unknown:
        raise SpeedoptError(f"unknown objective(s) {', '.join(unknown)}; row columns: {', '.join(sorted(keys))}")
    mark_pareto(done, objectives)
    varied = [k for k, _ in tasks[0].label]
    knee = None if varied else _knee(kind, done)
    shared = {t.limits for t in tasks}
    limits = next(iter(shared)).as_dict() if len(shared) == 1 and None not in shared else None
    return SweepResult(kind, done, varied, objectives, knee, time.perf_counter() - start, limits)


def sweep_throughput(jobs: int = 1, points: int = 8, kind: str = "limits", grid: int = 300,
                     machine: Machine | None = None) -> dict[str, float]:
    """Measure sweep throughput for a benchmark: ``points`` points on the paper helix with ``jobs``
    workers (1 = in this process), pool start-up included.

    ``kind`` "limits": shortest time by topp (grid ``grid``) over force limits 10..30 N;
    "duration": the constant law over 4..40 s.  Returns points, seconds and points_per_s.
    """
    machine = machine or reference_machine()
    if kind == "limits":
        tasks: list[Task] = list(limit_tasks(machine, "paper-helix", list(np.linspace(10, 30, points)), grid=grid))
    else:
        tasks = list(duration_tasks(machine, "paper-helix", list(np.linspace(4, 40, points))))
    res = run_sweep(tasks, make_executor(jobs), progress=False)
    return {"jobs": jobs, "points": len(tasks), "seconds": res.seconds, "points_per_s": len(tasks) / res.seconds}


def row_fields(rows: Sequence[dict[str, Any]]) -> list[str]:
    """Column names of rows in first-seen order (for tables and CSV)."""
    seen: dict[str, None] = {}
    for r in rows:
        for k in r:
            seen.setdefault(k, None)
    return list(seen)


def flat_row(row: dict[str, Any]) -> dict[str, Any]:
    """Per-drive lists as name_1..name_4 (for CSV)."""
    out: dict[str, Any] = {}
    for k, v in row.items():
        if isinstance(v, list | tuple):
            base, unit = k.rsplit("_", 1) if k.endswith(("_N", "_W")) else (k, "")
            for i, x in enumerate(v, start=1):
                out[f"{base}_{i}_{unit}" if unit else f"{k}_{i}"] = x
        else:
            out[k] = v
    return out

