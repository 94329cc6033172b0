"""The compiled path and pose evaluation (speedopt/path_kernel.c) against numpy, bit for bit."""

from __future__ import annotations

import ctypes
import math
from pathlib import Path

import numpy as np
import pytest

from speedopt import path_kernel
from speedopt.gcode import Move, chains, parse_gcode, read_gcode
from speedopt.kinematics import pose_from_tip
from speedopt.machine import load_machine
from speedopt.paths.blend import SegmentPath, blend_corners, line_path
from speedopt.paths.concat import ConcatPath
from speedopt.paths.helix import paper_helix
from speedopt.paths.subpath import SubPath

DATA = Path(__file__).parents[1] / "data"
TOL = 0.02e-3

pytestmark = pytest.mark.skipif(path_kernel.load() is None,
                                reason="no C compiler, or libm's trigonometry is not numpy's")


def reference(monkeypatch, fn, *args):
    """``fn(*args)`` with the kernel switched off: numpy's values."""
    with monkeypatch.context() as m:
        m.setenv(path_kernel.VARIABLE, "0")
        assert path_kernel.load() is None
        return fn(*args)


def assert_bits(a: list[np.ndarray], b: list[np.ndarray]) -> None:
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        assert x.shape == y.shape and x.dtype == y.dtype
        bad = (x.view(np.int64) != y.view(np.int64)).any(axis=1)
        assert not bad.any(), (bad.nonzero()[0][:5], x[bad][:3], y[bad][:3])


@pytest.fixture(scope="module")
def box_paths() -> list:
    prints = [obj for kind, obj in chains(read_gcode(DATA / "box-20mm.gcode")) if kind == "print"]
    return [blend_corners(c, TOL, file="box-20mm.gcode") for c in prints[:60]]


def arc_path():
    text = "\n".join(["G1 X0 Y0 Z0.2 A0 F3000", "G2 X10 Y0 I5 J0 A5", "G1 X10 Y5 A2", "G3 X5 Y10 I-5 J0 Z0.4",
                      "G1 X0 Y10 A-3", "G2 X0 Y0 I0 J-5 A0", "G1 X0.001 Y0", "G1 X-3 Y-0.5 A10"])
    moves = [m for m in parse_gcode(text.splitlines(), "t.gcode") if isinstance(m, Move)]
    return blend_corners(moves[1:], TOL, file="t.gcode")


def probes(path, rng, n=400) -> np.ndarray:
    """Random s, every breakpoint, a hair either side, and values outside the path."""
    bp = path.breakpoints()
    eps = np.array([-1e-13, -5e-14, 0.0, 5e-14, 1e-13, 1e-12])
    return np.concatenate([rng.uniform(0.0, path.length, n), bp, (bp[:, None] + eps[None, :]).ravel(),
                           [-1.0, -0.0, path.length, path.length * (1 + 1e-15), 2 * path.length + 1]])


ORDER_SETS = [(0, 1, 2), (0,), (1,), (2,), (0, 1), (2, 0), (1, 2)]


@pytest.mark.parametrize("seed", [0, 1])
def test_segment_concat_and_sub_paths_evaluate_as_numpy(seed, box_paths, monkeypatch):
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(box_paths), 25, replace=False)
    parts = [box_paths[i] for i in pick] + [arc_path(), line_path([0, 0, 0], [0, 0, 0]),
                                            line_path([0.01, 0, 0], [0.01, 0, 0], 0.0, 0.3)]
    rng.shuffle(parts)
    concat = ConcatPath(parts)
    paths = [concat, arc_path(), box_paths[int(pick[0])], line_path([0, 0, 0], [0.02, 0.01, 0.0], 0.0, -0.5)]
    for path in list(paths):
        for a, b in ((0.0, 1.0), (0.1, 0.35), (0.5, 0.5), (0.2, 0.2000001), (0.9, 1.0)):
            paths.append(SubPath(path, a * path.length, b * path.length))
    for path in paths:
        assert path._kernel() is not None or isinstance(path, SubPath)
        s = probes(path, rng)
        for orders in ORDER_SETS:
            assert_bits(path.evaluate_orders(s, orders), reference(monkeypatch, path.evaluate_orders, s, orders))
        for order in (0, 1, 2):
            assert_bits([path.evaluate(s, order)], [reference(monkeypatch, path.evaluate, s, order)])


def test_windows_of_a_batch_evaluate_as_numpy(box_paths, monkeypatch):
    """A re-timing's own SubPaths: windows on a ConcatPath of many short chains, at their grids."""
    concat = ConcatPath(box_paths)
    bp = concat.breakpoints()
    for a, b in zip(bp[::7][:-1], bp[::7][1:], strict=True):
        sub = SubPath(concat, float(a), float(b))
        s = np.union1d(np.linspace(0.0, sub.length, 50), sub.breakpoints())
        assert_bits(sub.evaluate_orders(s), reference(monkeypatch, sub.evaluate_orders, s))


def test_what_the_kernel_does_not_take_is_numpy(box_paths, monkeypatch):
    path = box_paths[0]
    s = np.linspace(0.0, path.length, 7)
    assert_bits(path.evaluate_orders(s, (0, 1, 2, 3)), reference(monkeypatch, path.evaluate_orders, s, (0, 1, 2, 3)))
    assert_bits(path.evaluate_orders(s, (1, 1)), reference(monkeypatch, path.evaluate_orders, s, (1, 1)))
    with_nan = np.array([0.0, math.nan, path.length])
    got, want = path.evaluate_orders(with_nan, (0, 1)), reference(monkeypatch, path.evaluate_orders, with_nan, (0, 1))
    for x, y in zip(got, want, strict=True):
        np.testing.assert_array_equal(x, y)
    assert path.evaluate_orders(np.zeros(0), (0,))[0].shape == (0, 4)
    with pytest.raises(ValueError, match="order"):
        path.evaluate(s, 4)
    helix = paper_helix()  # not a segment path: numpy all the way
    assert helix._kernel() is None
    sub = SubPath(helix, 0.0, 0.5 * helix.length)
    assert_bits(sub.evaluate_orders(s), reference(monkeypatch, sub.evaluate_orders, s))


def test_poses_are_numpys(monkeypatch):
    machine = load_machine(None)
    rng = np.random.default_rng(3)
    n = 500
    for theta in (np.zeros(n), -np.zeros(n), rng.uniform(-1.2, 1.2, n), np.repeat(rng.uniform(-1, 1, 5), n // 5)):
        tips = [np.column_stack([rng.uniform(-0.1, 0.1, (n, 3)), theta * (k + 1) + 0.0 * k]) for k in range(3)]
        for m in (1, 2, 3):
            assert_bits(pose_from_tip(machine, tips[:m]), reference(monkeypatch, pose_from_tip, machine, tips[:m]))
    four = [np.ascontiguousarray(rng.uniform(-1, 1, (9, 4))) for _ in range(4)]  # order 3: numpy's
    assert_bits(pose_from_tip(machine, four), reference(monkeypatch, pose_from_tip, machine, four))
    view = rng.uniform(-1, 1, (9, 8))[:, ::2]  # not contiguous: numpy's
    assert_bits(pose_from_tip(machine, [view]), reference(monkeypatch, pose_from_tip, machine, [view]))


def test_trigonometry_check_sees_a_difference():
    """The once-per-process check compares bits: a cos off by one unit in the last place fails it."""
    x = path_kernel.trig_probe_values()
    assert len(x) > 5000 and np.isfinite(x).all()
    lib = path_kernel.load()
    assert path_kernel.trig_exact(lib)

    class OffByOne:
        def trig_probe(self, n, xp, cp, sp):
            lib.trig_probe(n, xp, cp, sp)
            c = np.ctypeslib.as_array((ctypes.c_double * n).from_address(cp))
            c[n // 2] = np.nextafter(c[n // 2], np.inf)

    assert not path_kernel.trig_exact(OffByOne())


def test_tables_whose_searches_have_no_unique_answer_stay_with_numpy(box_paths):
    path = box_paths[0]
    assert path_kernel.segment_table(path_kernel.load(), path) is not None
    two = SegmentPath.stacked([path, path])  # the starts restart at the second path: not sorted
    assert path_kernel.segment_table(path_kernel.load(), two) is None
    nan = SegmentPath.stacked([path])
    nan.s0 = nan.s0.copy()
    nan.s0[-1] = math.nan
    assert path_kernel.segment_table(path_kernel.load(), nan) is None


def test_view_names_are_formatted_when_asked(box_paths):
    path = box_paths[1]
    sub = SubPath(path, 0.25 * path.length, 0.5 * path.length)
    assert sub.name == f"{path.name} [{sub.s0 * 1e3:.3f}, {sub.s1 * 1e3:.3f}] mm"
    sub.name = "renamed"
    assert sub.name == "renamed" and sub.source(0.0) == path.source(sub.s0)


def test_segment_rows_are_numpys(box_paths, monkeypatch):
    rng = np.random.default_rng(5)
    concat = ConcatPath(box_paths[:30])
    part = rng.integers(0, len(concat.parts), 2000)
    lengths = concat._lengths[part]
    local = np.concatenate([rng.uniform(-0.1, 1.1, 1500) * lengths[:1500],
                            concat._table.s0[concat._first[part[1500:]] + (concat._count[part[1500:]] - 1) // 2]])
    got = concat.segment_rows(part, local)
    want = reference(monkeypatch, concat.segment_rows, part, local)
    assert got.dtype == want.dtype and (got == want).all()
    s = np.sort(rng.uniform(0.0, concat.length, 3000))  # the encoder's use: sorted, part by part
    idx = np.clip(concat.offsets.searchsorted(s, "left") - 1, 0, len(concat.parts) - 1)
    local = s - concat.offsets[idx]
    assert (concat.segment_rows(idx, local) == reference(monkeypatch, concat.segment_rows, idx, local)).all()
