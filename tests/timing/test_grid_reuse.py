"""One evaluation of the path per window: both sides of the grid in one pass, reachability on it."""

from __future__ import annotations

from dataclasses import fields

import numpy as np
import pytest

from speedopt.arrays import clip, row_sums, union
from speedopt.errors import TimingError
from speedopt.gcode import Move, parse_gcode
from speedopt.kinematics import pose_from_tip
from speedopt.paths import paper_helix
from speedopt.paths.blend import blend_corners
from speedopt.timing import default_limits
from speedopt.timing.grid import (
    GRID_TURN,
    LEFT_EPS,
    PathGrid,
    left_rows,
    make_grid,
    path_grid,
    path_grid_pair,
    path_grid_sides,
    refine_by_turning,
)
from speedopt.timing.statics import UnreachableError
from speedopt.timing.topp import _check_moves, _reversals, reversal_flags
from speedopt.timing.windows import WindowedTiming, WindowSettings


def _path(points_mm):
    text = ["G90", "G21", "G1 X0 Y0 Z20 F3000"] + [f"G1 X{x:.3f} Y{y:.3f} Z20" for x, y in points_mm]
    moves = [m for m in parse_gcode(text) if isinstance(m, Move)][1:]
    return blend_corners(moves, 0.02e-3)


def test_path_grid_pair_gives_each_side_as_evaluated_alone(machine):
    rng = np.random.default_rng(5)
    path = _path(np.cumsum(rng.uniform(-8.0, 8.0, (12, 2)), axis=0))
    s = make_grid(path, 500)
    grid, left, jumps = path_grid_pair(path, machine, s)
    assert len(jumps) > 5
    alone = path_grid(path, machine, s)
    before = path_grid(path, machine, np.maximum(s[jumps] - LEFT_EPS, s[jumps - 1]))
    smooth = np.setdiff1d(np.arange(len(s)), jumps)
    for f in fields(PathGrid):
        ours, theirs = getattr(grid, f.name), getattr(alone, f.name)
        assert np.array_equal(ours, theirs), f.name
        if f.name != "s":
            assert np.array_equal(getattr(left, f.name)[jumps], getattr(before, f.name)), f.name
            assert np.array_equal(getattr(left, f.name)[smooth], ours[smooth]), f.name
    # what the reachability check reads of the grid: the tips and their poses
    assert np.array_equal(grid.tip, path.evaluate(s))
    assert np.array_equal(grid.p, pose_from_tip(machine, [path.evaluate(s)])[0])


def test_left_rows_are_the_left_grids_rows(machine):
    # the rows the TOPP solve takes of the left grid, without building it: every join, some
    # smooth points around them, none, and all of them, bit for bit path_grid_pair's
    rng = np.random.default_rng(7)
    path = _path(np.cumsum(rng.uniform(-8.0, 8.0, (10, 2)), axis=0))
    s = make_grid(path, 400)
    grid, left, jumps = path_grid_pair(path, machine, s)
    right, both, jumps2 = path_grid_sides(path, machine, s)
    assert np.array_equal(jumps, jumps2) and len(jumps) > 5
    smooth = np.setdiff1d(np.arange(len(s)), jumps)
    for at in (jumps, np.union1d(jumps, rng.choice(smooth, 30, replace=False)), np.zeros(0, int), np.arange(len(s))):
        rows = left_rows(right, both, jumps, at)
        for f in fields(PathGrid):
            assert np.array_equal(getattr(rows, f.name), getattr(left, f.name)[at]), f.name
            assert np.array_equal(getattr(right, f.name), getattr(grid, f.name)), f.name


def test_windows_name_the_first_unreachable_move(machine):
    # 10 mm steps along x from the centre: the 10th move ends at 100 mm, beyond the 90 mm radius
    path = _path([(10.0 * (i + 1), 0.0) for i in range(12)])
    timing = WindowedTiming(path, machine, default_limits(machine), WindowSettings(window=0.02, lookahead=0.004))
    with pytest.raises(UnreachableError) as e:
        for _ in timing.spans():
            pass
    assert e.value.line == 4 + 9 and "printable region" in str(e.value)  # moves from line 4 on
    assert timing.windows_solved >= 3  # the windows before it were timed


def _refined_with_masked_division(path, s, max_turn):
    """refine_by_turning's turning angles as first written (every row through the masked division)."""
    d = path.evaluate(s, 1)[:, :3]
    norm = np.sqrt(row_sums(d * d))[:, None]
    u = np.divide(d, norm, out=np.zeros_like(d), where=norm > 0)
    turn = np.arccos(clip(row_sums(u[1:] * u[:-1]), -1.0, 1.0))
    turn[(norm[1:, 0] == 0) | (norm[:-1, 0] == 0)] = 0.0
    return np.maximum(np.ceil(turn / max_turn).astype(int) - 1, 0)


@pytest.mark.parametrize("a_only", [False, True])
def test_refine_by_turning_is_the_masked_division(a_only):
    # with every tangent non-zero the division is unmasked: the same points, bit for bit; an
    # A-only move (zero tip tangent) goes the masked way and adds no points there
    text = ["G90", "G21", "G1 X0 Y0 Z20 F3000", "G1 X10 Y0 Z20", "G1 X10 Y10 Z20"]
    if a_only:
        text.append("G1 A5")
    text += ["G1 X0 Y10 Z20", "G1 X3 Y2 Z20"]
    moves = [m for m in parse_gcode(text) if isinstance(m, Move)][1:]
    path = blend_corners(moves, 0.02e-3)
    s = union(np.linspace(0.0, path.length, 300), path.breakpoints())
    assert (np.linalg.norm(path.evaluate(s, 1)[:, :3], axis=1) == 0).any() == a_only
    extra = _refined_with_masked_division(path, s, GRID_TURN)
    assert extra.any()
    idx = (extra > 0).nonzero()[0]
    reps = extra[idx]
    base = idx.repeat(reps)
    step = np.arange(len(base)) - (np.cumsum(reps) - reps).repeat(reps) + 1
    new = s[base] + step / (reps + 1).repeat(reps) * (s[base + 1] - s[base])
    assert np.array_equal(refine_by_turning(path, s, GRID_TURN), union(s, new))


def test_stacked_reversal_flags_are_each_grids():
    rng = np.random.default_rng(3)
    k = rng.normal(size=(2, 60, 4))
    k[0, 10:14, 1] = 0.0
    k[1, 30, 2] = 1e-12
    k[1, 40, 3] = np.nan
    both = _reversals(k)
    for i in range(2):
        assert np.array_equal(both[i], reversal_flags(k[i]).astype(bool))
    assert both[0, 10:14, 1].all() and both[1, 30, 2]


def test_still_intervals_are_found_where_two_still_points_meet():
    s = np.array([0.0, 1e-3, 1e-3, 2e-3, 3e-3])
    _check_moves(s, np.array([0.0, 1.0, 0.0, 1.0, 0.0]), paper_helix())  # no two still points in a row
    _check_moves(s, np.array([1.0, 0.0, 0.0, 1.0, 0.0]), paper_helix())  # two, but no length between
    with pytest.raises(TimingError, match="zero on both ends"):
        _check_moves(s, np.array([1.0, 1.0, 0.0, 0.0, 1.0]), paper_helix())
