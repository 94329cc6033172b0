"""Print time at the same drive-force limit: speedopt against what users would pick instead (issue 6).

Cases: the paper helix, the long spiral chain of the vase fixture and the first print chains of
the 20 mm box (skirt, square perimeters with 90-degree corners, solid infill), corner-blended
with the default tolerance.  Planners, all on the same blended path and the reference machine:

* speedopt ``topp`` and ``nlp`` (the time-optimal timings within every limit);
* the paper's method: the shortest uniform duration of a fixed time law ("constant", "quintic");
* a firmware-style (Klipper) kinematic planner (:mod:`benchmarks.planners.firmware`) with the
  highest Cartesian acceleration whose exact drive forces (and power) stay within the limits,
  found by bisection; and the same planner at common defaults (3000 mm/s^2, 5 mm/s);
* pyGCodeDecode's replay of firmware planning (Marlin junction deviation) of the fixture files.

Every trajectory is evaluated here with the same exact inverse dynamics on a dense time grid that
includes samples inside every geometric element (blend arcs are a few micrometres long; a grid
uniform in t steps over them).  Run: ``python -m benchmarks.bench_print_time [--quick]``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from speedopt.dynamics import dynamics_for
from speedopt.errors import SpeedoptError
from speedopt.gcode import chains, read_gcode
from speedopt.kinematics import pose_from_tip
from speedopt.machine import Limits, Machine, reference_machine
from speedopt.paths import paper_helix
from speedopt.paths.base import ToolPath
from speedopt.paths.blend import BlendedPath, blend_corners
from speedopt.timing import default_limits, optimise_duration
from speedopt.timing.check import TOLERANCE, beyond, limit_magnitudes
from speedopt.timing.laws import TimeLaw, make_law
from speedopt.timing.trajectory import Trajectory
from speedopt.timing.uniform import shortest_uniform_duration

from .common import table
from .planners.firmware import KLIPPER_ACCEL, KLIPPER_SCV, FirmwareLaw, FirmwareSettings, firmware_law

ROOT = Path(__file__).resolve().parent.parent
VASE = ROOT / "tests" / "data" / "paper-cylinder-vase.gcode"
BOX = ROOT / "tests" / "data" / "box-20mm.gcode"
HELIX_CAP = 5.0  # m/s: the helix has no F; a cap that never binds (centripetal rule does)
NLP_MAX_GRID = 6000  # above this nlp takes well over 60 s: skipped, and the table says so
NLP_BUDGET_S = 120.0  # nlp stops starting new chains of a case after this
BISECT_REL_TOL = 2e-3
CHUNK = 50_000  # samples per inverse-dynamics call


# ----------------------------------------------------------------------------- evaluation


@dataclass
class Evaluation:
    """Exact drive forces along one or more trajectories (summed times, worst peaks)."""

    duration: float
    force_ratio: float  # peak |f| / force limit
    power_ratio: float  # peak |f qd| / power limit
    velocity_ratio: float
    acceleration_ratio: float
    time_over_force: float  # share of the time with some |f_i| above the force limit
    samples_over_force: float  # share of the samples with some |f_i| above the force limit
    time_over_power: float
    n_samples: int
    extra: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        return {k: v for k, v in self.__dict__.items()}


def _times_at(law: TimeLaw, s_query: np.ndarray, table_t: np.ndarray) -> np.ndarray:
    if isinstance(law, FirmwareLaw):
        return law.time_at(s_query)
    s_tab = law.state(table_t)[0]
    return np.interp(s_query, np.maximum.accumulate(s_tab), table_t)


def sample_times(path: ToolPath, law: TimeLaw, per_element: int = 3, n: int = 4000, per_phase: int = 3) -> np.ndarray:
    """The law's own check times (for the firmware law: every phase boundary and ``per_phase``
    points inside each phase), and ``per_element`` times inside every geometric element of the
    path (found by inverting s(t))."""
    base = law.check_times(n, per_phase=per_phase) if isinstance(law, FirmwareLaw) else law.check_times(n)
    bp = np.asarray(path.breakpoints(), dtype=float)
    f = (np.arange(per_element) + 0.5) / per_element
    s_in = (bp[:-1, None] + np.diff(bp)[:, None] * f).ravel()
    table_t = np.union1d(base, np.linspace(0.0, law.duration, 20 * n))
    return np.unique(np.concatenate([base, _times_at(law, s_in, table_t)]))


def _weights(t: np.ndarray) -> np.ndarray:
    """Time each sample stands for (half of each neighbouring interval)."""
    if len(t) < 2:
        return np.ones_like(t)
    d = np.diff(t)
    return 0.5 * (np.concatenate([[0.0], d]) + np.concatenate([d, [0.0]]))


@dataclass
class _Acc:
    duration: float = 0.0
    peaks: dict = field(default_factory=lambda: {"f": 0.0, "p": 0.0, "v": 0.0, "a": 0.0})
    t_over_f: float = 0.0
    t_over_p: float = 0.0
    n_over_f: int = 0
    n: int = 0

    def add_samples(self, t, f, p, qd, qdd, limits: Limits) -> None:
        """Peaks, and the time and samples above the force and power limits ("above" as in
        speedopt's re-check: beyond ``(1 + TOLERANCE) * limit``, :func:`speedopt.timing.check.beyond`)."""
        w = _weights(t)
        values = limit_magnitudes(f, p, qd, qdd)
        for key, name in (("f", "force"), ("p", "power"), ("v", "velocity"), ("a", "acceleration")):
            self.peaks[key] = max(self.peaks[key], float(values[name].max()))
        over_f = beyond(values["force"], limits.force, TOLERANCE).any(axis=1)
        over_p = beyond(values["power"], limits.power, TOLERANCE).any(axis=1)
        self.t_over_f += float(w[over_f].sum())
        self.t_over_p += float(w[over_p].sum())
        self.n_over_f += int(over_f.sum())
        self.n += len(t)

    def result(self, limits: Limits, **extra) -> Evaluation:
        d = max(self.duration, 1e-300)
        return Evaluation(self.duration, self.peaks["f"] / limits.force, self.peaks["p"] / limits.power,
                          self.peaks["v"] / limits.velocity, self.peaks["a"] / limits.acceleration,
                          self.t_over_f / d, self.n_over_f / max(self.n, 1), self.t_over_p / d, self.n, extra)


def evaluate(timed_paths: list[tuple[ToolPath, TimeLaw]], machine: Machine, limits: Limits, per_phase: int = 3,
             **extra) -> Evaluation:
    """Exact inverse dynamics along each (path, law), densely sampled; durations add up."""
    acc = _Acc()
    for path, law in timed_paths:
        traj = Trajectory(path, machine, law)
        t = sample_times(path, law, per_phase=per_phase)
        acc.duration += law.duration
        for i in range(0, len(t), CHUNK):
            smp = traj.sample(t[i:i + CHUNK])
            acc.add_samples(smp.t, smp.f, smp.power, smp.qd, smp.qdd, limits)
    return acc.result(limits, **extra)


# ----------------------------------------------------------------------------- cases


@dataclass
class Case:
    name: str
    description: str
    paths: list[ToolPath]
    grids: list[int]
    file: Path | None = None
    lines: list[set[int]] = field(default_factory=list)  # G-code lines of each path's moves

    @property
    def length(self) -> float:
        return sum(p.length for p in self.paths)

    @property
    def n_moves(self) -> int:
        return sum(len(p.moves) for p in self.paths if isinstance(p, BlendedPath))


def _grid_for(path: ToolPath) -> int:
    """Grid density: >= 4 points per move and >= ~320 per metre (2000 on the 6.3 m helix)."""
    n_moves = len(path.moves) if isinstance(path, BlendedPath) else 0
    return max(200, 4 * n_moves, int(math.ceil(318 * path.length)))


def _print_chains(file: Path) -> list[list]:
    return [c for kind, c in chains(read_gcode(file)) if kind == "print"]


def make_cases(quick: bool) -> list[Case]:
    helix = paper_helix()
    cases = [Case("helix", "paper helix (20 turns, r 50 mm, 10 mm high), no F", [helix], [2000])]
    vase_chain = max(_print_chains(VASE), key=len)
    if quick:
        vase_chain = vase_chain[-300:]  # the spiral end
    vase = blend_corners(vase_chain, file=str(VASE.relative_to(ROOT)))
    which = "last 300 moves only" if quick else f"{len(vase_chain)} moves"
    cases.append(Case("vase", f"vase fixture, its long spiral chain ({which})", [vase], [_grid_for(vase)], VASE,
                      [{m.line for m in vase_chain}]))
    n_box = 3 if quick else 10
    box_chains = _print_chains(BOX)[:n_box]
    box = [blend_corners(c, file=str(BOX.relative_to(ROOT))) for c in box_chains]
    cases.append(Case("box", f"20 mm box fixture, first {n_box} print chains (skirt, square perimeters with "
                      f"90-degree corners, solid infill; {sum(len(c) for c in box_chains)} moves), each rest to rest",
                      box, [_grid_for(p) for p in box], BOX, [{m.line for m in c} for c in box_chains]))
    return cases


# ----------------------------------------------------------------------------- planners


def _timed(fn: Callable[[], object]) -> tuple[object, float]:
    t = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t


def run_speedopt(case: Case, machine: Machine, limits: Limits, method: str, law: str = "constant",
                 quick: bool = False):
    """Laws of ``method`` on every path of the case, or a string saying why not."""
    if method == "nlp" and quick and case.name != "helix":
        return "skipped in the quick run"
    if method == "nlp" and max(case.grids) > NLP_MAX_GRID:
        return f"skipped: grid {max(case.grids)} points (> {NLP_MAX_GRID}) would take well over 60 s"
    laws = []
    start = time.perf_counter()
    for k, (path, g) in enumerate(zip(case.paths, case.grids, strict=True)):
        if method == "nlp" and time.perf_counter() - start > NLP_BUDGET_S:
            return f"skipped after {k} of {len(case.paths)} chains ({NLP_BUDGET_S:.0f} s budget)"
        if method == "uniform":
            laws.append(uniform_dense(path, machine, limits, law, quick))
            continue
        try:
            laws.append(optimise_duration(path, machine, limits, method, grid=g).trajectory.law)
        except SpeedoptError as exc:
            return f"failed: {exc}"
    return laws


def uniform_dense(path: ToolPath, machine: Machine, limits: Limits, law: str, quick: bool) -> TimeLaw:
    """The paper's method with the dense check: speedopt's bisection (4000 samples uniform in t, which
    step over micrometre blend arcs), then longer durations until the dense check passes too."""
    t0 = shortest_uniform_duration(path, machine, limits, law).duration
    per = 1 if quick else 3

    def ok(T: float) -> bool:
        ev = evaluate([(path, make_law(law, path.length, T))], machine, limits, per_phase=per)
        return max(ev.force_ratio, ev.power_ratio, ev.velocity_ratio, ev.acceleration_ratio) <= 1.0

    if ok(t0):
        return make_law(law, path.length, t0)
    lo, hi = t0, 2 * t0
    while not ok(hi):
        lo, hi = hi, 2 * hi
    while hi - lo > (10 if quick else 1) * BISECT_REL_TOL * hi:
        mid = math.sqrt(lo * hi)
        lo, hi = (lo, mid) if ok(mid) else (mid, hi)
    law_ = make_law(law, path.length, hi)
    law_.library_duration = t0  # what speedopt's own check accepted
    return law_


def firmware_settings(case: Case, accel: float, scv: float = KLIPPER_SCV, use_feed: bool = True) -> FirmwareSettings:
    blended = isinstance(case.paths[0], BlendedPath)
    return FirmwareSettings(accel=accel, scv=scv, use_feed=use_feed and blended,
                            max_velocity=None if (use_feed and blended) else HELIX_CAP)


def firmware_laws(case: Case, settings: FirmwareSettings) -> list[FirmwareLaw]:
    out = []
    for path in case.paths:
        if isinstance(path, BlendedPath) and not settings.use_feed:
            from .planners.firmware import moves_of_blended
            mv = moves_of_blended(path)
            mv.cap[:] = np.inf
            out.append(firmware_law(path, settings, mv))
        else:
            out.append(firmware_law(path, settings))
    return out


def bisect_accel(case: Case, machine: Machine, limits: Limits, with_power: bool, scale_scv: bool,
                 use_feed: bool = True, quick: bool = False) -> tuple[float, Evaluation, int]:
    """Highest accel (m/s^2) whose exact drive forces (and power) stay within the limits.

    ``scale_scv``: keep the junction deviation of Klipper's defaults (scv 5 mm/s at 3000 mm/s^2)
    instead of the square-corner velocity, so corner speeds grow with sqrt(accel).
    """
    jd0 = KLIPPER_SCV**2 / KLIPPER_ACCEL

    def settings(a: float) -> FirmwareSettings:
        scv = math.sqrt(jd0 * a) if scale_scv else KLIPPER_SCV
        return firmware_settings(case, a, scv, use_feed)

    evals = 0

    def ok(a: float) -> tuple[bool, Evaluation]:
        nonlocal evals
        evals += 1
        ev = evaluate(list(zip(case.paths, firmware_laws(case, settings(a)), strict=True)), machine, limits,
                      per_phase=1 if quick else 3)
        good = ev.force_ratio <= 1.0 and (not with_power or ev.power_ratio <= 1.0)
        return good, ev

    lo, hi = 1.0, None
    good, ev_lo = ok(lo)
    while not good:
        hi, lo = lo, lo / 4
        good, ev_lo = ok(lo)
        if lo < 1e-4:
            raise RuntimeError(f"{case.name}: no acceleration keeps the firmware planner within the limits")
    while hi is None:
        good, ev = ok(lo * 4)
        if good:
            lo, ev_lo = lo * 4, ev
            if lo > 1e4:
                break
        else:
            hi = lo * 4
    while hi is not None and hi - lo > (10 if quick else 1) * BISECT_REL_TOL * lo:
        mid = math.sqrt(lo * hi)
        good, ev = ok(mid)
        if good:
            lo, ev_lo = mid, ev
        else:
            hi = mid
    ev_lo.extra.update(accel_m_s2=lo, scv_m_s=settings(lo).scv)
    return lo, ev_lo, evals


# ----------------------------------------------------------------------------- pyGCodeDecode


def pygcd_replay(case: Case, machine: Machine, limits: Limits, accel: float, scv: float) -> Evaluation | str:
    """pyGCodeDecode's Marlin junction-deviation replay of the case's file, restricted to its chains.

    Its planner blocks are straight segments with constant acceleration, so positions, velocities and
    accelerations are exact (no finite differences); the corners are sharp, with the velocity
    vector turning instantly (an impulse the rigid model cannot evaluate: excluded, its size reported).
    """
    try:
        import importlib.resources

        from pyGCodeDecode.gcode_interpreter import setup, simulation
    except ImportError as exc:
        return f"pyGCodeDecode not installed ({exc})"
    presets = importlib.resources.files("pyGCodeDecode") / "data" / "default_printer_presets.yaml"
    su = setup(presets_file=str(presets), printer="prusa_mini", verbosity_level=0)
    # p_acc in mm/s^2, jerk in mm/s: in the junction_deviation model it plays the scv role
    # (JD = 0.414 jerk^2 / p_acc); axis speed caps raised so only F and the planner limit speed.
    su.set_property({"firmware": "junction_deviation", "p_acc": accel * 1e3, "jerk": scv * 1e3,
                     "vX": 1e4, "vY": 1e4, "vZ": 1e4, "vE": 1e4})
    with contextlib.redirect_stdout(sys.stderr):
        sim = simulation(gcode_path=case.file, initial_machine_setup=su, verbosity_level=0)
    all_segs = [sg for b in sim.blocklist for sg in b.get_segments()]
    file_time = float(all_segs[-1].t_end) if all_segs else 0.0
    acc, dv_max, chain_time = _Acc(), 0.0, 0.0
    dyn = dynamics_for(machine)
    for lines in case.lines:
        segs = [sg for b in sim.blocklist if b.state_B.line_number in lines for sg in b.get_segments()]
        if not segs:
            return "no planner blocks matched the chain's lines"
        t0, t1 = float(segs[0].t_begin), float(segs[-1].t_end)
        chain_time += t1 - t0
        ts, pos, vel, accs = [], [], [], []
        for sg in segs:
            tb, te = float(sg.t_begin), float(sg.t_end)
            if te <= tb:
                continue
            vb = np.array(sg.vel_begin.get_vec()[:3]) * 1e-3
            ve = np.array(sg.vel_end.get_vec()[:3]) * 1e-3
            pb = np.array(sg.pos_begin.get_vec()[:3]) * 1e-3
            a = (ve - vb) / (te - tb)
            tau = np.linspace(0.0, te - tb, 6)
            ts.append(tb + tau)
            pos.append(pb + vb * tau[:, None] + 0.5 * a * tau[:, None] ** 2)
            vel.append(vb + a * tau[:, None])
            accs.append(np.broadcast_to(a, (len(tau), 3)))
        for a_, b_ in zip(segs[:-1], segs[1:], strict=False):
            dv = np.subtract(b_.vel_begin.get_vec()[:3], a_.vel_end.get_vec()[:3]) * 1e-3
            dv_max = max(dv_max, float(np.linalg.norm(dv)))
        t = np.concatenate(ts)
        tip = [np.column_stack([np.concatenate(x), np.zeros(len(t))]) for x in (pos, vel, accs)]
        p, pd, pdd = pose_from_tip(machine, tip)
        out = dyn.full(p, pd, pdd)
        acc.add_samples(t, out["f"], out["f"] * out["qd"], out["qd"], out["qdd"], limits)
    acc.duration = chain_time
    return acc.result(limits, file_time_s=file_time, corner_velocity_jump_m_s=dv_max)


# ----------------------------------------------------------------------------- the benchmark


def _fmt_ratio(x: float) -> str:
    return f"{x:.2f}"


def _row(label: str, ev: Evaluation | str, topp_time: float | None, note: str = "") -> list[str]:
    if isinstance(ev, str):
        return [label, "–", "–", "–", "–", "–", ev]
    ratio = f"{ev.duration / topp_time:.2f}x" if topp_time else "–"
    return [label, f"{ev.duration:.2f}", ratio, _fmt_ratio(ev.force_ratio), _fmt_ratio(ev.power_ratio),
            f"{100 * ev.time_over_force:.1f} % ({100 * ev.samples_over_force:.1f} %)", note]


def run_case(case: Case, machine: Machine, limits: Limits, quick: bool) -> dict:
    rows: dict[str, Evaluation | str] = {}
    notes: dict[str, str] = {}
    solve: dict[str, float] = {}

    def speedopt_row(key: str, method: str, law: str = "constant") -> None:
        out, dt = _timed(lambda: run_speedopt(case, machine, limits, method, law, quick))
        solve[key] = dt
        notes[key] = f"solve {dt:.1f} s"
        if isinstance(out, str):
            rows[key] = out
            return
        laws = out
        rows[key] = evaluate(list(zip(case.paths, laws, strict=True)), machine, limits)
        lib = sum(getattr(x, "library_duration", x.duration) for x in laws)
        if method == "uniform" and lib < rows[key].duration * (1 - 1e-9):
            notes[key] += (f"; speedopt's own uniform check accepted {lib:.2f} s "
                           f"({rows[key].duration / lib:.2f}x shorter), which exceeds the limits inside blend arcs")

    print(f"  {case.name}: speedopt", file=sys.stderr, flush=True)
    speedopt_row("speedopt topp", "topp")
    speedopt_row("speedopt nlp", "nlp")
    speedopt_row("uniform constant (paper)", "uniform", "constant")
    speedopt_row("uniform quintic (paper)", "uniform", "quintic")

    print(f"  {case.name}: firmware bisection", file=sys.stderr, flush=True)
    best = {}
    variants = [("force", False, False), ("force+power", True, False), ("force, scv scaled", False, True),
                ("force+power, scv scaled", True, True)]
    blended = isinstance(case.paths[0], BlendedPath)
    if blended:
        variants.append(("force+power, F ignored", True, False))
    for name, with_power, scale in variants:
        use_feed = "F ignored" not in name
        (a, ev, n_eval), dt = _timed(
            lambda w=with_power, sc=scale, u=use_feed: bisect_accel(case, machine, limits, w, sc, u, quick))
        key = f"firmware, best accel ({name})"
        rows[key] = ev
        best[name] = a
        notes[key] = f"accel {a * 1e3:.0f} mm/s², scv {ev.extra['scv_m_s'] * 1e3:.1f} mm/s ({n_eval} evals, {dt:.0f} s)"
    defaults = firmware_settings(case, KLIPPER_ACCEL, KLIPPER_SCV)
    key = "firmware, defaults 3000 mm/s², 5 mm/s"
    rows[key] = evaluate(list(zip(case.paths, firmware_laws(case, defaults), strict=True)), machine, limits)
    notes[key] = "F from the file" if blended else f"cap {HELIX_CAP * 1e3:.0f} mm/s"

    if case.file is not None:
        print(f"  {case.name}: pyGCodeDecode", file=sys.stderr, flush=True)
        for label, a in [("defaults 3000 mm/s², 5 mm/s", KLIPPER_ACCEL), ("best accel (force)", best["force"])]:
            key = f"pyGCodeDecode Marlin JD, {label}"
            ev, dt = _timed(lambda a=a: pygcd_replay(case, machine, limits, a, KLIPPER_SCV))
            rows[key] = ev
            if isinstance(ev, Evaluation):
                notes[key] = (f"accel {a * 1e3:.0f} mm/s²; sharp corners, velocity jumps up to "
                              f"{ev.extra['corner_velocity_jump_m_s'] * 1e3:.1f} mm/s excluded; whole file "
                              f"{ev.extra['file_time_s']:.0f} s")
    topp = rows["speedopt topp"]
    topp_time = topp.duration if isinstance(topp, Evaluation) else None
    header = ["planner", "time (s)", "vs topp", "peak force / limit", "peak power / limit",
              "time (samples) above force limit", "notes"]
    md_rows = [_row(k, v, topp_time, notes.get(k, "")) for k, v in rows.items()]
    return {"case": case, "table": table(header, md_rows),
            "data": {k: ({"skipped": v} if isinstance(v, str) else v.as_dict()) | {"note": notes.get(k, "")}
                     for k, v in rows.items()},
            "rows": rows, "best_accel": best}


def _paragraph(res: dict) -> str:
    case, rows = res["case"], res["rows"]
    topp = rows["speedopt topp"]
    if not isinstance(topp, Evaluation):
        return f"speedopt topp failed on this case ({topp}); see the table for the other planners."

    def ratio(key: str) -> str:
        v = rows.get(key)
        return f"{v.duration / topp.duration:.2f}x" if isinstance(v, Evaluation) else "n/a"

    fw = rows["firmware, best accel (force+power)"]
    dflt = rows["firmware, defaults 3000 mm/s², 5 mm/s"]
    text = (f"On the {case.name} ({case.length:.2f} m), speedopt topp takes {topp.duration:.2f} s. The paper's "
            f"uniform laws take {ratio('uniform constant (paper)')} (constant) and "
            f"{ratio('uniform quintic (paper)')} (quintic) as long. The firmware planner, given the highest "
            f"acceleration that keeps its exact drive forces and power within the limits "
            f"({fw.extra['accel_m_s2'] * 1e3:.0f} mm/s² at 5 mm/s square-corner velocity), takes "
            f"{ratio('firmware, best accel (force+power)')}; with the force limit alone "
            f"{ratio('firmware, best accel (force)')}, with the junction deviation kept (scv scaled) "
            f"{ratio('firmware, best accel (force+power, scv scaled)')}. ")
    if "firmware, best accel (force+power, F ignored)" in rows:
        text += (f"Part of that gap is the file's F, which speedopt does not obey: with F ignored the firmware "
                 f"planner takes {ratio('firmware, best accel (force+power, F ignored)')}. ")
    text += (f"At common defaults it takes {ratio('firmware, defaults 3000 mm/s², 5 mm/s')} and its peak drive "
             f"force is {dflt.force_ratio:.2f}x the limit ({100 * dflt.time_over_force:.1f} % of the time above it).")
    return text


def run(quick: bool = False) -> dict:
    machine = reference_machine()
    limits = default_limits(machine)
    t_start = time.perf_counter()
    results = []
    for case in make_cases(quick):
        print(f"print_time: {case.name}", file=sys.stderr, flush=True)
        results.append(run_case(case, machine, limits, quick))
    md = [
        f"Reference machine, limits per drive: force {limits.force:g} N, power {limits.power:g} W, velocity "
        f"{limits.velocity:g} m/s, acceleration {limits.acceleration:g} m/s². All planners run on the same "
        f"corner-blended path (tolerance 0.02 mm) and every trajectory is evaluated with the same exact inverse "
        f"dynamics, densely sampled (inside every blend arc too). 'vs topp' is the ratio of print times measured "
        f"in this run. The firmware planner is Klipper's model (trapezoids with one Cartesian acceleration, "
        f"junction deviation from the square-corner velocity, look-ahead; minimum_cruise_ratio 0, its fastest "
        f"setting); its 'best accel' rows are the highest acceleration, by bisection, whose peak force (and "
        f"power) stays within the limit. 'scv scaled' keeps Klipper's default junction deviation "
        f"(scv 5 mm/s at 3000 mm/s²) so that corner speeds grow with the acceleration. The share above the "
        f"force limit is of the time and, in brackets, of the samples.",
    ]
    data = {"quick": quick, "limits": limits.as_dict(), "cases": {}}
    for res in results:
        case = res["case"]
        md.append(f"### {case.name}: {case.description}\n\nLength {case.length:.3f} m, topp/nlp grid "
                  f"{'+'.join(str(g) for g in case.grids) if len(case.grids) <= 3 else sum(case.grids)} points "
                  f"(plus every segment join).\n\n{res['table']}\n\n{_paragraph(res)}")
        data["cases"][case.name] = {"description": case.description, "length_m": case.length,
                                    "grids": case.grids, "rows": res["data"]}
    md.append(NOTES)
    data["elapsed_s"] = time.perf_counter() - t_start
    return {"title": "Print time at the same drive-force limit (issue 6)", "markdown": "\n\n".join(md), "data": data}


NOTES = """Notes.
* Every speedopt result is used as the library returns it (re-checked by speedopt itself), and checked again
  here with this benchmark's own dense sampling, inside every blend arc; the paper's uniform durations would be
  lengthened by bisection if that second check disagreed (the notes column would then give both).
* On the helix the firmware planner sees 1 mm chords (as from a slicer or Klipper's arc support); with the
  square-corner velocity fixed at 5 mm/s its junction-deviation rule caps the speed on those chords at about
  0.45 m/s whatever the acceleration, which is why scaling the square-corner velocity matters there.
* pyGCodeDecode replays Marlin's junction-deviation planner on the whole file (its chain rows add up the time
  of the chain's own lines, so the chain's ends need not be at rest); its corners are sharp, so the velocity
  jumps there are left out of its force evaluation (reported in the notes column)."""


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--json", help="also write the data here")
    args = ap.parse_args(argv)
    res = run(args.quick)
    print(f"## {res['title']}\n\n{res['markdown']}")
    if args.json:
        Path(args.json).write_text(json.dumps(res["data"], indent=2, default=float) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
