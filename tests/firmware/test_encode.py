"""The Klipper encoding of a re-timed file: geometry within the tolerance, extrusion kept, settings."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from speedopt.firmware import KlipperSettings, replay_lines
from speedopt.gcode import parse_gcode
from speedopt.gcode.reader import Move
from speedopt.retime import RetimeOptions, retime_gcode
from speedopt.retime.options import StreamSettings

DATA = Path(__file__).parents[1] / "data"

SQUARE = ["G21", "G90", "M82", "G92 E0", "G1 X-10 Y-10 Z0.3 F6000", "G1 X10 Y-10 E1 F1800", "G1 X10 Y10 E2",
          "G1 X-10 Y10 E3", "G1 X-10 Y-9 E3.05", "G1 X0 Y0 F6000"]


def _dist_to_polyline(p: np.ndarray, poly: np.ndarray) -> float:
    a, b = poly[:-1], poly[1:]
    ab = b - a
    t = np.clip(np.sum((p - a) * ab, axis=1) / np.maximum(np.sum(ab * ab, axis=1), 1e-30), 0, 1)
    return float(np.min(np.linalg.norm(a + t[:, None] * ab - p, axis=1)))


def test_klipper_encoding_follows_the_path_and_keeps_extrusion():
    tol = 0.05e-3
    out, rep = retime_gcode(SQUARE, options=RetimeOptions(firmware="klipper", tolerance=tol, jobs=1))
    assert out[0].startswith("; speedopt --firmware klipper") or any("MINIMUM_CRUISE_RATIO=0" in x for x in out[:8])
    assert any(x.startswith("M204 S") for x in out) and "MINIMUM_CRUISE_RATIO=0.5" in out[-1]
    moves = [m for m in parse_gcode(out) if isinstance(m, Move)]
    orig = [m for m in parse_gcode(SQUARE) if isinstance(m, Move)]
    assert len(moves) > len(orig) + 8  # the corners are written as chords
    poly = np.array([orig[0].start] + [m.end for m in orig[:5]])[:, :2]
    for m in moves[:-1]:
        if m.e_delta > 0:
            assert _dist_to_polyline(np.array(m.end[:2]), poly) <= tol + 1e-6  # 3-decimal rounding
    assert math.isclose(sum(m.e_delta for m in moves), sum(m.e_delta for m in orig), abs_tol=1e-9)
    # Klipper plans the written lines without stopping on the chords and within the drive limits.
    r = replay_lines(out, KlipperSettings(max_accel=3000, square_corner_velocity=5, minimum_cruise_ratio=0.5))
    assert max(r.peak_force_N) <= 1.05 * 20.0
    assert r.motion_time_s < 1.5 * rep.duration_s


def test_klipper_encoding_of_real_layers_runs_as_estimated_within_the_limits():
    """The first layers of the box fixture (PrusaSlicer), drive-only, re-timed for Klipper and
    replayed through Klipper's look-ahead (the file's own M204 and SET_VELOCITY_LIMIT, printer.cfg
    max_velocity above the machine's top speed): the realised motion time is within 5 % of
    speedopt's estimate, and no drive goes above its limits at any sampled instant."""
    lines = (DATA / "box-20mm.gcode").read_text().splitlines()[:1500]
    printer = KlipperSettings(max_velocity=5000)
    out, rep = retime_gcode(lines, options=RetimeOptions(firmware="klipper", jobs=1, flow_limit=False, printer=printer))
    r = replay_lines(out, printer)
    estimate_motion = rep.duration_s - rep.by_feature.get("retract", 0.0)
    assert r.motion_time_s <= 1.05 * estimate_motion
    assert r.motion_time_s >= 0.9 * estimate_motion  # not faster than physics allows: the estimate is tight
    assert r.peak_ratio["force"] <= 1.005
    assert all(share == 0.0 for share in r.time_above.values()), r.time_above
    assert len("\n".join(out)) <= 10 * len("\n".join(lines))


def test_klipper_encoding_of_a_spiral_vase_in_parts():
    """A spiral vase is one long chain, timed in parts: every written point stays within the
    tolerance of the slicer's path (moves finished after the next part's path is set are read on
    the path they lie on), E is kept, and Klipper runs it as estimated within the limits."""
    lines = (DATA / "paper-cylinder-vase.gcode").read_text().splitlines()[:1300]
    tol = 0.02e-3
    printer = KlipperSettings(max_velocity=5000)
    opts = RetimeOptions(firmware="klipper", jobs=1, flow_limit=False, tolerance=tol, printer=printer,
                         stream=StreamSettings(chain_part_moves=150))
    out, rep = retime_gcode(lines, options=opts)
    orig = [m for m in parse_gcode(lines) if isinstance(m, Move)]
    moves = [m for m in parse_gcode(out) if isinstance(m, Move)]
    printed = [m for m in orig if m.e_delta > 0 and m.start != m.end]
    a, b = np.array([m.start for m in printed]), np.array([m.end for m in printed])
    ab = b - a

    def distance(p: np.ndarray) -> float:  # to the nearest printed move's segment
        t = np.clip(np.sum((p - a) * ab, axis=1) / np.maximum(np.sum(ab * ab, axis=1), 1e-30), 0, 1)
        return float(np.min(np.linalg.norm(a + t[:, None] * ab - p, axis=1)))

    worst = max(distance(np.array(m.end)) for m in moves if m.e_delta > 0 and m.start != m.end)
    assert worst <= tol + 1e-6  # 3-decimal rounding
    assert math.isclose(sum(m.e_delta for m in moves), sum(m.e_delta for m in orig), rel_tol=1e-9, abs_tol=1e-4)
    r = replay_lines(out, printer)
    estimate_motion = rep.duration_s - rep.by_feature.get("retract", 0.0)
    assert 0.9 * estimate_motion <= r.motion_time_s <= 1.05 * estimate_motion
    assert r.peak_ratio["force"] <= 1.005
    assert all(share == 0.0 for share in r.time_above.values()), r.time_above


def test_klipper_encoding_keeps_the_hot_end_flow_cap():
    """The box's first layers with the reference hot end's flow cap (15 mm^3/s): the flow of every
    written line (its F times its E per length) is within the cap, E being spread over the
    written length (shorter than the slicer's where corners are blended), up to the rounding of
    E to 5 decimals on the shortest lines."""
    lines = (DATA / "box-20mm.gcode").read_text().splitlines()[:1200]
    out, rep = retime_gcode(lines, options=RetimeOptions(firmware="klipper", jobs=1))
    area = math.pi * 1.75**2 / 4
    flows, lengths = [], []
    for m in parse_gcode(out):
        if isinstance(m, Move) and m.kind == "extrude" and m.e_delta > 0 and m.start != m.end:
            length = math.dist(m.start, m.end) * 1e3
            flows.append(m.feed / 60 * m.e_delta / length * area)
            lengths.append(length)
    flows, lengths = np.array(flows), np.array(lengths)
    assert flows.max() > 0.8 * 15.0  # the cap binds
    assert flows[lengths > 0.5].max() <= 15.0 * 1.002
    assert flows.max() <= 15.0 * 1.01


REPRO = DATA / "repro"


@pytest.mark.parametrize("name", sorted(p.name for p in REPRO.glob("*.gcode")))
def test_reproducers_run_on_klipper_within_the_limits(name):
    """The odd files (near-reversals, tiny moves and arcs, a 1-um move after a travel), re-timed for
    Klipper and replayed through its look-ahead: no drive above its limits at any sampled
    instant (the caps are computed on the line as the file writes it, the slicer's digits
    included)."""
    lines = (REPRO / name).read_text().splitlines()
    out, _ = retime_gcode(lines, options=RetimeOptions(firmware="klipper", jobs=1, flow_limit=False, file=name))
    r = replay_lines(out, KlipperSettings())
    assert r.peak_ratio["force"] <= 1.005, r.peak_ratio
    assert all(share == 0.0 for share in r.time_above.values()), r.time_above


def test_relative_moves_are_encoded_and_end_where_the_original_does():
    """G91 moves with 5 decimals (a zig-zag whose points drift off the 3-decimal grid): written as
    polylines of relative steps, they follow the path within the tolerance, end exactly where
    the original does with all its extrusion, and Klipper runs them at speedopt's estimate
    within the limits (as F pieces they realised 1.3x the estimate)."""
    lines = (REPRO / "relative-mode-position-drift.gcode").read_text().splitlines()
    tol = 0.02e-3
    out, rep = retime_gcode(lines, options=RetimeOptions(firmware="klipper", jobs=1, flow_limit=False,
                                                         tolerance=tol))
    assert "G91" in out and any(x.startswith("M204 S") for x in out)
    before = [m for m in parse_gcode(lines) if isinstance(m, Move)]
    after = [m for m in parse_gcode(out) if isinstance(m, Move)]
    assert len(after) > 2 * len(before)  # the corners are written as chords
    assert after[-1].end == pytest.approx(before[-1].end, abs=1e-12)
    assert sum(m.e_delta for m in after) == pytest.approx(sum(m.e_delta for m in before), abs=1e-9)
    poly = np.array([before[0].start] + [m.end for m in before])
    assert max(_dist_to_polyline(np.array(m.end), poly) for m in after) <= tol
    r = replay_lines(out, KlipperSettings(max_velocity=5000))
    assert r.peak_ratio["force"] <= 1.005 and all(share == 0.0 for share in r.time_above.values())
    assert r.motion_time_s <= 1.05 * rep.duration_s
