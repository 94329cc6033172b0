"""One evaluation of the path per window: both sides of the grid in one pass, reachability on it."""

from __future__ import annotations

from dataclasses import fields

import numpy as np
import pytest

from speedopt.gcode import Move, parse_gcode
from speedopt.kinematics import pose_from_tip
from speedopt.paths.blend import blend_corners
from speedopt.timing import default_limits
from speedopt.timing.grid import (
    LEFT_EPS,
    PathGrid,
    left_rows,
    make_grid,
    path_grid,
    path_grid_pair,
    path_grid_sides,
)
from speedopt.timing.statics import UnreachableError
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
