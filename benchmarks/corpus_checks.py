"""Checks of one re-timed G-code file, independent of the timing code.

Shared by the corpus runner (``python -m benchmarks.corpus``) and the CI test on the stored
subset (``tests/retime/test_corpus.py``).  Inputs are what a user has: the original G-code, the
re-timed G-code, the JSON report (``--report``) and the drive-trajectory CSV (``--csv``).  Only
the G-code reader, the machine description, its kinematics and its exact inverse dynamics are
used -- nothing from ``speedopt.timing`` or ``speedopt.retime``:

* extrusion: the sums of positive and of negative E are the same in and out, and so is the
  final position;
* pass-through: every line that is not a move comes out byte for byte, in order;
* geometry: every point of the output (move ends) and of the trajectory (CSV tip positions) is
  within the tolerance of the original path (its lines and arcs, from the G-code text);
* limits: drive forces recomputed from the CSV states (pose, drive rates) by the inverse
  dynamics, power, velocity and acceleration stay within the machine's limits (plus the 0.5 %
  the re-check allows), and the CSV's own forces agree with the recomputed ones;
* report: by_feature sums to duration_s, the move count matches, peaks are within the limits,
  the blend deviation within the tolerance, the trajectory lasts duration_s.

Units: SI inside; the tolerance argument is in mm, as on the command line.
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from speedopt.dynamics import dynamics_for
from speedopt.gcode import Move, Passthrough, read_gcode
from speedopt.gcode.printer_times import is_time_line
from speedopt.gcode.reader import arc_sweep
from speedopt.kinematics import kinematics_for, tip_from_pose
from speedopt.machine import Machine, reference_machine

LIMIT_SLACK = 0.005  # the public re-check's allowance above a limit
E_TOL_MM = 2e-3  # E sums in and out: 5 decimals per written value, a few thousand values
POSITION_ROUND_MM = 1e-3  # output positions are written with 3 decimals
ARC_CHORD_ERROR_M = 1e-7  # original arcs are chorded this finely for the distance check
PIECE_M = 1e-3  # original path pieces indexed for the nearest-segment search


@dataclass
class CheckResult:
    """Outcome of the checks of one file: ``failures`` maps a check name to what is wrong."""

    failures: dict[str, str] = field(default_factory=dict)
    figures: dict[str, Any] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return not self.failures

    def fail(self, check: str, message: str) -> None:
        self.failures.setdefault(check, message)


# --- the original path, from the G-code text -------------------------------------------------

def _move_points(m: Move) -> np.ndarray:
    """Points (k, 3) in m along one move, start included: its ends, or chords of its arc."""
    if m.arc is None:
        return np.array([m.start, m.end])
    (cx, cy), cw = m.arc
    sweep = arc_sweep(m.start, m.end, (cx, cy), cw)
    r0 = math.hypot(m.start[0] - cx, m.start[1] - cy)
    r1 = math.hypot(m.end[0] - cx, m.end[1] - cy)
    r = max(r0, r1, 1e-12)
    step = 2 * math.sqrt(2 * ARC_CHORD_ERROR_M / r) if r > ARC_CHORD_ERROR_M else math.pi
    n = max(2, int(math.ceil(abs(sweep) / step)) + 1)
    f = np.linspace(0.0, 1.0, n)
    phi = math.atan2(m.start[1] - cy, m.start[0] - cx) + f * sweep
    rr = r0 + f * (r1 - r0)
    z = m.start[2] + f * (m.end[2] - m.start[2])
    pts = np.column_stack([cx + rr * np.cos(phi), cy + rr * np.sin(phi), z])
    pts[-1] = m.end
    return pts


class PathIndex:
    """The original tool path as 3-D segments, with a search for the distance of a point to it."""

    def __init__(self, moves: list[Move]):
        a, b = [np.zeros((1, 3))], [np.zeros((1, 3))]  # the machine origin, where the file starts
        for m in moves:
            pts = _move_points(m)
            a.append(pts[:-1])
            b.append(pts[1:])
        self.a, self.b = np.vstack(a), np.vstack(b)
        # Index pieces of at most PIECE_M by their midpoints: a point within d of a segment is
        # within d + PIECE_M / 2 of the midpoint of one of its pieces.
        length = np.linalg.norm(self.b - self.a, axis=1)
        count = np.maximum(1, np.ceil(length / PIECE_M).astype(int))
        seg = np.repeat(np.arange(len(self.a)), count)
        first = np.cumsum(count) - count
        k = np.arange(len(seg)) - np.repeat(first, count)
        frac = (k + 0.5) / np.repeat(count, count)
        mids = self.a[seg] + frac[:, None] * (self.b[seg] - self.a[seg])
        self.seg = seg
        self.tree = cKDTree(mids)

    def distance(self, points: np.ndarray, within: float) -> np.ndarray:
        """Distance (m) of each point (N, 3) to the path; inf where it is more than ``within``."""
        out = np.full(len(points), np.inf)
        candidates = self.tree.query_ball_point(points, within + PIECE_M / 2)
        for i, near in enumerate(candidates):
            if not near:
                continue
            segs = np.unique(self.seg[near])
            a, b = self.a[segs], self.b[segs]
            d = b - a
            dd = np.einsum("ij,ij->i", d, d)
            with np.errstate(divide="ignore", invalid="ignore"):
                t = np.where(dd > 0, np.einsum("ij,ij->i", points[i] - a, d) / dd, 0.0)
            t = np.clip(t, 0.0, 1.0)
            out[i] = np.linalg.norm(a + t[:, None] * d - points[i], axis=1).min()
        return out


# --- reading the outputs ----------------------------------------------------------------------

def read_csv(path: str | Path) -> dict[str, np.ndarray]:
    """The drive-trajectory CSV as columns (SI units)."""
    with open(path, newline="") as f:
        reader = csv.reader(f)
        header = next(reader)
        rows = np.array([[float(v) for v in row] for row in reader], dtype=float).reshape(-1, len(header))
    return {name: rows[:, i] for i, name in enumerate(header)}


def _stack(cols: dict[str, np.ndarray], names: str) -> np.ndarray:
    return np.column_stack([cols[n] for n in names.split(",")])


def extrusion_sums(moves: list[Move]) -> tuple[float, float]:
    """(sum of positive E, sum of negative E) in mm of filament."""
    pos = sum(m.e_delta for m in moves if m.e_delta > 0)
    neg = sum(m.e_delta for m in moves if m.e_delta < 0)
    return pos, neg


# --- the checks -------------------------------------------------------------------------------

def check_extrusion(res: CheckResult, moves_in: list[Move], moves_out: list[Move]) -> None:
    pin, nin = extrusion_sums(moves_in)
    pout, nout = extrusion_sums(moves_out)
    res.figures["extruded_mm"] = pin
    if abs(pin - pout) > E_TOL_MM or abs(nin - nout) > E_TOL_MM:
        res.fail("extrusion", f"E sums differ: +{pin:.5f}/{nin:.5f} mm in, +{pout:.5f}/{nout:.5f} mm out")
    if moves_in and moves_out:
        end_in, end_out = np.array(moves_in[-1].end), np.array(moves_out[-1].end)
        if np.abs(end_in - end_out).max() > POSITION_ROUND_MM * 1e-3:
            res.fail("extrusion", f"final position differs: {end_in * 1e3} mm in, {end_out * 1e3} mm out")


def check_passthrough(res: CheckResult, items_in: list, items_out: list) -> None:
    """Every non-move line of the input, in order, byte for byte; added lines are comments only.
    The lines that state times (M73, the slicer's estimate comments) follow the new time line:
    the same number of M73 lines, with progress that never goes back."""
    want = [p.text for p in items_in if isinstance(p, Passthrough) and not is_time_line(p.text)]
    got = [p.text for p in items_out if isinstance(p, Passthrough) and not is_time_line(p.text)]
    m73_in = [p.text for p in items_in if isinstance(p, Passthrough) and p.command == "M73"]
    m73_out = [p.text for p in items_out if isinstance(p, Passthrough) and p.command == "M73"]
    if len(m73_in) != len(m73_out):
        res.fail("passthrough", f"{len(m73_in)} M73 lines in the input, {len(m73_out)} in the output")
        return
    for letter in "PQ":
        values = [float(w[1:]) for t in m73_out for w in t.split(";")[0].split()[1:] if w[:1].upper() == letter]
        if any(b < a for a, b in zip(values, values[1:])):
            res.fail("passthrough", f"M73 {letter} (progress) goes back in the output")
            return
    # The Klipper encoding adds its settings: an acceleration per line, and the look-ahead's
    # settings at the start and restored at the end.
    klipper = any(p.text.startswith("; speedopt --firmware klipper") for p in items_out if isinstance(p, Passthrough))
    added = ("M204 S", "SET_VELOCITY_LIMIT ") if klipper else ()
    i = 0
    for text in got:
        if i < len(want) and text == want[i]:
            i += 1
        elif text.strip() and not text.lstrip().startswith(";") and not text.startswith(added or ("\0",)):
            res.fail("passthrough", f"output line {text!r} is not in the input")
            return
    if i < len(want):
        res.fail("passthrough", f"input line {want[i]!r} is missing from the output")


def check_geometry(res: CheckResult, index: PathIndex, moves_out: list[Move], tip: np.ndarray | None,
                   tolerance_mm: float) -> None:
    tol = tolerance_mm * 1e-3
    ends = np.array([m.end for m in moves_out]) if moves_out else np.zeros((0, 3))
    d = index.distance(ends, tol + 2 * POSITION_ROUND_MM * 1e-3)
    worst = float(d.max()) if len(d) else 0.0
    res.figures["output_deviation_mm"] = worst * 1e3
    if worst > tol + POSITION_ROUND_MM * 1e-3:
        k = int(np.argmax(d))
        res.fail("geometry", f"output line {moves_out[k].line} ends {worst * 1e3:.4g} mm off the original path")
    if tip is not None and len(tip):
        d = index.distance(tip[:, :3], tol * 1.5)
        worst = float(d.max())
        res.figures["trajectory_deviation_mm"] = worst * 1e3
        if worst > tol * (1 + 1e-3) + 1e-9:
            k = int(np.argmax(d))
            res.fail("geometry", f"trajectory point {tip[k, :3] * 1e3} mm is {worst * 1e3:.4g} mm off the "
                                 f"original path (tolerance {tolerance_mm} mm)")


def check_limits(res: CheckResult, machine: Machine, cols: dict[str, np.ndarray],
                 limits: dict[str, float | None]) -> np.ndarray:
    """Recompute the drive forces of the CSV states by the inverse dynamics; returns the tip (N, 4)."""
    kin, dyn = kinematics_for(machine), dynamics_for(machine)
    t = cols["t"]
    p = _stack(cols, "x,y,z,theta")
    q, qd, qdd = _stack(cols, "q1,q2,q3,q4"), _stack(cols, "qd1,qd2,qd3,qd4"), _stack(cols, "qdd1,qdd2,qdd3,qdd4")
    f_csv, p_csv = _stack(cols, "f1,f2,f3,f4"), _stack(cols, "p1,p2,p3,p4")
    if len(t) == 0:
        res.fail("limits", "the trajectory CSV has no rows")
        return np.zeros((0, 4))
    if np.any(np.diff(t) < 0):
        res.fail("limits", "the trajectory's times are not increasing")
    if not np.all(np.isfinite(np.column_stack([p, q, qd, qdd, f_csv]))):
        res.fail("limits", "the trajectory CSV holds non-finite values")
        return tip_from_pose(machine, np.nan_to_num(p))
    q_ik = kin.drive_positions(p)
    if np.abs(q_ik - q).max() > 1e-7:
        res.fail("limits", f"drive positions differ from the inverse kinematics by {np.abs(q_ik - q).max():.3g} m")
    jac = kin.batch("jacobian")(p)[0].reshape(-1, 4, 4)
    pd = np.linalg.solve(jac, qd[:, :, None])[:, :, 0]
    coriolis = kin.drive_rates(p, pd, np.zeros_like(pd))[2]  # qdd at zero pose acceleration
    pdd = np.linalg.solve(jac, (qdd - coriolis)[:, :, None])[:, :, 0]
    force = dyn.forces(p, pd, pdd)
    power = force * qd
    scale = limits.get("force") or max(1.0, float(np.abs(force).max()))
    diff = float(np.abs(force - f_csv).max())
    res.figures["csv_force_error_N"] = diff
    if diff > 1e-4 * scale + 1e-6:
        res.fail("limits", f"the CSV's forces differ from the inverse dynamics by {diff:.3g} N")
    if float(np.abs(power - p_csv).max()) > 1e-4 * (limits.get("power") or 1.0) + 1e-6:
        res.fail("limits", "the CSV's powers differ from force times drive speed")
    for name, values, unit in (("force", force, "N"), ("power", power, "W"), ("velocity", qd, "m/s"),
                               ("acceleration", qdd, "m/s^2")):
        peak = np.abs(values).max(axis=0)
        res.figures[f"peak_{name}"] = [float(v) for v in peak]
        bound = limits.get(name)
        if bound is None:
            continue
        if peak.max() > bound * (1 + LIMIT_SLACK):
            k = int(np.argmax(np.abs(values).max(axis=1)))
            drive = int(np.argmax(peak)) + 1
            res.fail("limits", f"drive {drive} {name} {peak.max():.4g} {unit} exceeds the limit {bound:.4g} {unit} "
                               f"at t = {t[k]:.4g} s")
    return tip_from_pose(machine, p)


def check_report(res: CheckResult, report: dict[str, Any], moves_in: list[Move], t_end: float | None,
                 tolerance_mm: float) -> None:
    duration = float(report["duration_s"])
    total = sum(report["by_feature"].values())
    if abs(total - duration) > 1e-4 * max(duration, 1.0):
        res.fail("report", f"by_feature sums to {total:.6g} s, duration_s is {duration:.6g} s")
    if report["moves"] != len(moves_in):
        res.fail("report", f"report counts {report['moves']} moves, the file has {len(moves_in)}")
    limits = report.get("limits", {})
    for name, key in (("force", "peak_force_N"), ("power", "peak_power_W")):
        bound = limits.get(name)
        if bound is not None and max(report[key]) > bound * (1 + LIMIT_SLACK):
            res.fail("report", f"report's {key} {max(report[key]):.4g} is beyond the limit {bound:.4g}")
    if report["max_blend_deviation_mm"] > tolerance_mm * (1 + 1e-6):
        res.fail("report", f"blend deviation {report['max_blend_deviation_mm']} mm beyond {tolerance_mm} mm")
    if not (math.isfinite(duration) and duration > 0) and moves_in:
        res.fail("report", f"duration_s is {duration}")
    if t_end is not None and t_end > duration * (1 + 1e-5) + 1e-6:
        res.fail("report", f"the trajectory runs to {t_end:.6g} s, after duration_s {duration:.6g} s")
    for name, key in (("force", "peak_force_N"), ("power", "peak_power_W")):
        # The report's peaks are the re-check's samples and the CSV samples other times, so the CSV
        # may see a higher value between them -- but never one the re-check's verdict could not
        # cover: beyond both the report's peak and the limit (with the shared tolerance).
        if f"peak_{name}" in res.figures:
            csv_peak = max(res.figures[f"peak_{name}"])
            bound = limits.get(name)
            allowed = max(max(report[key]), bound if bound is not None else 0.0) * (1 + LIMIT_SLACK) + 1e-3
            if csv_peak > allowed:
                res.fail("report", f"the trajectory's peak {name} {csv_peak:.4g} is above both the report's "
                                   f"{key} {max(report[key]):.4g} and the limit")


def check_retimed(original: str | Path, output: str | Path, report: str | Path | dict,
                  csv_path: str | Path | None = None, tolerance_mm: float = 0.02,
                  machine: Machine | None = None, offset_mm: tuple[float, ...] | list[float] = (0.0, 0.0, 0.0),
                  ) -> CheckResult:
    """Run every check on one re-timed file (see the module docstring); ``offset_mm`` is the
    ``--offset`` it was re-timed with (the machine position of the G-code origin)."""
    machine = machine or reference_machine()
    res = CheckResult()
    items_in, items_out = list(read_gcode(original)), list(read_gcode(output))
    moves_in = [m for m in items_in if isinstance(m, Move)]
    moves_out = [m for m in items_out if isinstance(m, Move)]
    data = json.loads(Path(report).read_text()) if not isinstance(report, dict) else report
    limits = data.get("limits") or machine.limits.as_dict()
    res.figures["moves"] = len(moves_in)
    check_extrusion(res, moves_in, moves_out)
    check_passthrough(res, items_in, items_out)
    tip, t_end = None, None
    if csv_path is not None:
        cols = read_csv(csv_path)
        tip = check_limits(res, machine, cols, limits)
        tip[:, :3] -= np.asarray(offset_mm, dtype=float) * 1e-3  # back to G-code coordinates
        t_end = float(cols["t"][-1]) if len(cols["t"]) else None
    check_geometry(res, PathIndex(moves_in), moves_out, tip, tolerance_mm)
    check_report(res, data, moves_in, t_end, tolerance_mm)
    return res
