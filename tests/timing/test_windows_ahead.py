"""Windows solved ahead of their re-checks (windows._Ahead): the same windows as one by one."""

from __future__ import annotations

import numpy as np
import pytest

from speedopt import Limits
from speedopt.gcode import Move, parse_gcode
from speedopt.paths.blend import blend_corners
from speedopt.timing import check, default_limits, windows
from speedopt.timing.windows import WindowedTiming, WindowSettings


def _path(rng, n: int):
    points = np.cumsum(rng.uniform(-6.0, 6.0, (n, 2)), axis=0)
    text = ["G90", "G21", "G1 X0 Y0 Z20 F3000"] + [f"G1 X{x:.3f} Y{y:.3f} Z20" for x, y in points]
    return blend_corners([m for m in parse_gcode(text) if isinstance(m, Move)][1:], 0.02e-3)


def _same(a, b) -> bool:
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, (np.ndarray, float)):
        a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
        return a.shape == b.shape and a.tobytes() == b.tobytes()
    return a == b


def _timing(path, machine, batch: int, monkeypatch, strict_windows: set[int], spacing: float):
    """The windows and counters of a timing of ``path`` with CHECK_BATCH = batch, where the
    re-check of every window starting in one of the ``strict_windows`` (its start // spacing) is
    against limits 0.7 times lower: those fail and are repaired (in both runs alike)."""
    ct, cw = check.check_trajectory, check.check_windows
    low = {}

    def limits_for(traj, limits):
        if int(traj.path.s0 // spacing) in strict_windows:
            return low.setdefault(id(limits), Limits(**{k: None if v is None else 0.7 * v
                                                       for k, v in limits.as_dict().items()}))
        return limits

    def one(traj, limits, **kwargs):
        return ct(traj, limits_for(traj, limits), **kwargs)

    def batch_of(trajs, limits, ns, grids):
        got = cw(trajs, limits, ns, grids)  # (the batch itself; the strict ones again below)
        return [ct(t, limits_for(t, limits), n_samples=n, grid=g) if limits_for(t, limits) is not limits else c
                for t, n, g, c in zip(trajs, ns, grids, got, strict=True)]

    solves = []
    solve = WindowedTiming._solve
    monkeypatch.setattr(windows, "CHECK_BATCH", batch)
    monkeypatch.setattr(windows, "check_trajectory", one)
    monkeypatch.setattr(windows, "check_windows", batch_of)
    monkeypatch.setattr(WindowedTiming, "_solve", lambda self, *a: solves.append(a[0]) or solve(self, *a))
    wt = WindowedTiming(path, machine, default_limits(machine), WindowSettings(window=spacing, lookahead=0.004),
                        path.intervals)
    wins = [w for _, w in wt.spans(path.cusps)]
    monkeypatch.undo()
    return wins, (wt.windows_solved, wt.grid_points, wt.fallbacks), len(solves)


@pytest.mark.parametrize("seed", range(2))
def test_windows_solved_ahead_are_the_windows_solved_one_by_one(machine, monkeypatch, seed):
    """A span's windows solved CHECK_BATCH ahead and re-checked in batches, some of them failing
    their re-check (and repaired, the windows solved after them dropped): the same windows (grid,
    speeds, times, re-checks, infos) and counters as re-checked one by one."""
    rng = np.random.default_rng(20 + seed)
    path = _path(rng, 40)
    spacing = 0.02
    strict = {2, 3, 7}
    one, counts_one, solves_one = _timing(path, machine, 1, monkeypatch, strict, spacing)
    ahead, counts_ahead, solves_ahead = _timing(path, machine, 8, monkeypatch, strict, spacing)
    assert len(one) > 8 and len(one) == len(ahead)
    for a, b in zip(one, ahead, strict=True):
        assert (a.s0, a.s1, a.t_start, a.offset) == (b.s0, b.s1, b.t_start, b.offset)
        assert _same(a.s, b.s) and _same(a.sd, b.sd) and a.info == b.info
        assert all(_same(getattr(a.check, k), getattr(b.check, k))
                   for k in ("peaks", "utilisation", "violations", "energy_j", "net_work_j", "between"))
    assert counts_one == counts_ahead
    assert any(w.info["repairs"] for w in one)  # (windows did fail their re-check and were repaired)
    assert solves_ahead > solves_one  # (windows solved after a failure were dropped)
