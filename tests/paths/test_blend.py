"""Geometry: segment evaluation, corner blending on the fixtures, chains."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from speedopt.gcode import Move, chains, parse_gcode, read_gcode
from speedopt.paths.base import ROTATION_RADIUS
from speedopt.paths.blend import BlendedPath, blend_corners, line_path
from speedopt.paths.geometry import polyline_distance, segment_distance

DATA = Path(__file__).parents[1] / "data"
TOL = 0.02e-3


def moves_of(text: str) -> list[Move]:
    return [m for m in parse_gcode(text.splitlines(), "t.gcode") if isinstance(m, Move)]


@pytest.fixture(scope="module")
def box_chains() -> list[list[Move]]:
    return [obj for kind, obj in chains(read_gcode(DATA / "box-20mm.gcode")) if kind == "print"]


def samples(path: BlendedPath, per_segment: int = 8) -> np.ndarray:
    bp = path.breakpoints()
    fine = [np.linspace(a, b, per_segment, endpoint=False) for a, b in zip(bp[:-1], bp[1:], strict=True)]
    return np.concatenate(fine + [[path.length]])


def distance_to_moves(path: BlendedPath, s: np.ndarray) -> np.ndarray:
    """Tip distance from path(s) to the straight moves around the move owning each s."""
    pts = path.evaluate(s)[:, :3]
    starts = np.array([m.start for m in path.moves])
    ends = np.array([m.end for m in path.moves])
    owner = np.clip(np.searchsorted(path.intervals[:, 0], s, side="right") - 1, 0, len(path.moves) - 1)
    best = np.full(len(s), np.inf)
    for shift in range(-2, 3):
        k = np.clip(owner + shift, 0, len(path.moves) - 1)
        best = np.minimum(best, segment_distance(pts, starts[k], ends[k]))
    return best


def test_box_blends_within_tolerance_and_partition(box_chains):
    worst = 0.0
    for chain in box_chains:
        path = blend_corners(chain, TOL, file="box-20mm.gcode")
        s = samples(path)
        d = distance_to_moves(path, s)
        worst = max(worst, d.max())
        assert d.max() <= TOL * (1 + 1e-6)
        assert path.max_deviation_m <= TOL * (1 + 1e-9)
        assert path.max_deviation_m == pytest.approx(d.max(), abs=2e-7)
        iv = path.intervals
        assert iv[0, 0] == 0.0 and iv[-1, 1] == pytest.approx(path.length, abs=1e-15)
        assert np.all(iv[1:, 0] == iv[:-1, 1]) and np.all(iv[:, 1] >= iv[:, 0])
    assert worst > 0.5 * TOL  # the corners really were cut


def tangent_jumps(path, h: float = 1e-9) -> np.ndarray:
    """Finite-difference tangent jump |left - right| of the tip at interior breakpoints."""
    bp = path.breakpoints()[1:-1]
    left = (path.evaluate(bp)[:, :3] - path.evaluate(bp - h)[:, :3]) / h
    right = (path.evaluate(bp + h)[:, :3] - path.evaluate(bp)[:, :3]) / h
    return np.linalg.norm(left - right, axis=1)


def test_box_c1_at_breakpoints(box_chains):
    raw = 0.0
    for chain in box_chains[:80]:
        assert tangent_jumps(blend_corners(chain, TOL)).max(initial=0.0) < 1e-2
        raw = max(raw, tangent_jumps(blend_corners(chain, 1e-30)).max(initial=0.0))
    assert raw > 1.0  # without blending the same test sees the 90-degree corners


def test_box_derivatives_and_unit_speed(box_chains):
    path = blend_corners(box_chains[3], TOL)
    rng = np.random.default_rng(1)
    s = np.sort(rng.uniform(0, path.length, 4000))
    bp = path.breakpoints()
    h = 1e-8
    near = np.min(np.abs(s[:, None] - bp[None, :]), axis=1) < 3 * h
    s = s[~near]
    d1, d2 = path.evaluate(s, 1), path.evaluate(s, 2)
    fd1 = (path.evaluate(s + h) - path.evaluate(s - h)) / (2 * h)
    fd2 = (path.evaluate(s + h, 1) - path.evaluate(s - h, 1)) / (2 * h)
    assert np.allclose(d1, fd1, atol=1e-5)
    scale = np.maximum(1.0, np.linalg.norm(d2, axis=1))[:, None]
    assert np.allclose(d2 / scale, fd2 / scale, atol=1e-4)
    assert np.allclose(np.linalg.norm(d1[:, :3], axis=1), 1.0, atol=1e-12)
    # Second derivative straight from positions (order 0), away from joins.
    h2 = 1e-6
    far = np.min(np.abs(s[:, None] - bp[None, :]), axis=1) > 3 * h2
    s2 = s[far]
    fd2_0 = (path.evaluate(s2 + h2) - 2 * path.evaluate(s2) + path.evaluate(s2 - h2)) / h2 ** 2
    assert np.allclose(path.evaluate(s2, 2), fd2_0, rtol=1e-3, atol=1e-3)
    assert np.abs(path.evaluate(s2, 2)).max() > 1e3  # some samples are on blend arcs


def test_arc_corners_blended_and_c1():
    text = ("G1 X0 Y0 F600\nG1 X10 Y0 E1\nG3 X20 Y10 I0 J10 E2\n"  # line -> arc, tangent, no corner
            "G1 X20 Y20 E3\n"  # arc -> line, tangent
            "G2 X30 Y30 I10 J0 E4\n"  # line -> arc, tangent
            "G3 X40 Y20 I10 J0 E5\n"  # arc -> arc with a 90-degree corner
            "G1 X50 Y25 E6\n"  # arc -> line with a corner
            "G2 X60 Y25 R5 E7\n")  # line -> arc with a corner
    moves = moves_of(text)[1:]
    path = blend_corners(moves, TOL)
    s = samples(path, 40)
    assert distance_to_arcs(path, s) <= TOL * (1 + 1e-6)
    bp = path.breakpoints()[1:-1]
    t_left = path.evaluate(bp - 1e-10, 1)
    t_right = path.evaluate(bp + 1e-10, 1)
    assert np.linalg.norm(t_left - t_right, axis=1).max() < 1e-3
    assert np.allclose(np.linalg.norm(path.evaluate(s, 1)[:, :3], axis=1), 1.0, atol=1e-9)
    assert path.max_deviation_m <= TOL
    n_arcs_blended = len(bp) - (len(moves) - 1)
    assert n_arcs_blended >= 3  # three real corners got a blend (one or two arcs each)


def distance_to_arcs(path: BlendedPath, s: np.ndarray) -> float:
    """Distance to the original moves, arcs sampled finely."""
    from speedopt.gcode.writer import _position
    pts = path.evaluate(s)[:, :3]
    poly = np.array([np.array(_position(m, f)[:3]) * 1e-3 for m in path.moves for f in np.linspace(0, 1, 4001)])
    best = np.full(len(pts), np.inf)
    for i in range(0, len(poly) - 1, 4000):  # 4000 segments at a time
        best = np.minimum(best, polyline_distance(pts, poly[i:i + 4001]))
    return float(best.max())


def test_helical_arc_evaluate():
    m = moves_of("G1 X10 Y0 Z1 A0\nG2 X10 Y0 Z3 A45 I-10 J0 E2")[1]
    path = blend_corners([m])
    r, dz, dq = 10e-3, 2e-3, ROTATION_RADIUS * math.pi / 4
    assert path.length == pytest.approx(math.sqrt((2 * math.pi * r) ** 2 + dz ** 2 + dq ** 2))
    s = np.linspace(0, path.length, 9)
    q = path.evaluate(s)
    ang = -2 * math.pi * s / path.length
    assert np.allclose(q[:, 0], r * np.cos(ang), atol=1e-12) and np.allclose(q[:, 1], r * np.sin(ang), atol=1e-12)
    assert np.allclose(q[:, 2], 1e-3 + dz * s / path.length)
    assert np.allclose(q[:, 3], math.pi / 4 * s / path.length)
    h = 1e-7
    for order in (1, 2, 3):
        fd = (path.evaluate(s[1:-1] + h, order - 1) - path.evaluate(s[1:-1] - h, order - 1)) / (2 * h)
        assert np.allclose(path.evaluate(s[1:-1], order), fd, rtol=1e-5, atol=1e-6)
    d1 = path.evaluate(s, 1)
    assert np.allclose(np.linalg.norm(d1[:, :3], axis=1) ** 2 + (ROTATION_RADIUS * d1[:, 3]) ** 2, 1.0)


def test_line_path_and_rotation():
    p = line_path((0, 0, 0), (3e-3, 4e-3, 0), 0.0, 0.0)
    assert p.length == pytest.approx(5e-3)
    assert np.allclose(p.evaluate(np.array([2.5e-3]))[0], [1.5e-3, 2e-3, 0, 0])
    assert np.allclose(p.evaluate(np.array([1e-3]), 1)[0], [0.6, 0.8, 0, 0])
    assert np.all(p.evaluate(np.array([1e-3]), 2) == 0) and np.all(p.evaluate(np.array([1e-3]), 3) == 0)
    rot = line_path((1e-3, 0, 0), (1e-3, 0, 0), 0.0, 0.5)
    assert rot.length == pytest.approx(ROTATION_RADIUS * 0.5)
    assert np.allclose(rot.evaluate(np.array([rot.length]))[0], [1e-3, 0, 0, 0.5])
    still = line_path((1e-3, 0, 0), (1e-3, 0, 0))
    assert still.length == 0.0 and np.allclose(still.evaluate(np.array([0.0]))[0], [1e-3, 0, 0, 0])
    assert list(p.breakpoints()) == [0.0, p.length]


def test_evaluate_is_vectorised(box_chains):
    """Evaluating many s at once gives what evaluating each alone gives, for every derivative order, with
    s unsorted and repeated and placed on both sides of every breakpoint (where a vectorised lookup of
    the owning piece is easiest to get wrong), at the ends and in between."""
    path = blend_corners(max(box_chains, key=len), TOL)
    bp = path.breakpoints()
    eps = 1e-9 * path.length
    rng = np.random.default_rng(7)
    s = np.concatenate([bp, np.clip(bp - eps, 0, path.length), np.clip(bp + eps, 0, path.length),
                        0.5 * (bp[1:] + bp[:-1]), rng.uniform(0, path.length, 200)])
    s = rng.permutation(np.concatenate([s, s[:50]]))
    for order in range(4):
        together = path.evaluate(s, order)
        assert together.shape == (len(s), 4) and np.all(np.isfinite(together))
        alone = np.vstack([path.evaluate(np.array([x]), order) for x in s])
        assert np.array_equal(together, alone), order
    # and the values are the geometry: positions lie on the path between its ends, unit tangents
    assert np.allclose(path.evaluate(np.array([0.0, path.length]))[:, :3],
                       [path.moves[0].start, path.moves[-1].end], atol=TOL)
    tangent = path.evaluate(s, 1)
    assert np.allclose(np.linalg.norm(tangent * [1, 1, 1, ROTATION_RADIUS], axis=1), 1.0, atol=1e-9)


def test_collinear_cusp_and_short_segments():
    moves = moves_of("G1 X0 Y0\nG1 X1 Y0 E1\nG1 X2 Y0 E2\nG1 X0 Y0 E3\nG1 X0 Y0.01 E4\nG1 X0.02 Y0.01 E5")[1:]
    path = blend_corners(moves, TOL)
    assert len(path.cusps) == 1 and path.cusps[0] == pytest.approx(2e-3)
    # The 0.01 mm segment: both blends together use at most all of it.
    k = 3
    assert path.intervals[k, 1] > path.intervals[k, 0]
    assert distance_to_moves(path, samples(path, 50)).max() <= TOL * (1 + 1e-6)
    # collinear join: no breakpoint besides the segment join itself
    assert np.any(np.isclose(path.breakpoints(), 1e-3))


def test_source_and_continuity_check():
    moves = moves_of("G1 X0 Y0\nG1 X1 Y0 E1\nG1 X1 Y1 E2")[1:]
    path = blend_corners(moves, TOL, file="t.gcode")
    assert path.source(0.0).line == 2 and path.source(path.length).line == 3
    assert str(path.source(path.length)) == "t.gcode, line 3"
    with pytest.raises(ValueError, match="do not connect"):
        blend_corners([moves[1], moves[0]])


def test_chains_stream_and_order():
    items = list(read_gcode(DATA / "paper-cylinder-vase.gcode"))
    out = list(chains(iter(items)))
    flat = [m for kind, obj in out for m in (obj if kind == "print" else [obj])]
    assert [m.line for m in flat] == [m.line for m in items if isinstance(m, Move)]
    prints = [obj for kind, obj in out if kind == "print"]
    # The spiral's F-only and zero-length Z moves and M106 do not break it.
    assert max(len(c) for c in prints) > 5000
    assert all(m.kind == "extrude" or m.is_zero_length for c in prints for m in c)
    for kind, obj in out:
        if kind == "retract":
            assert obj.kind == "retract"
        elif kind == "travel":
            assert obj.kind == "travel"
    text = "G1 X0 Y0\nG1 X1 E1\nM106 S100\nG1 X2 E2\nG92 E0\nG1 X3 E1\nG1 E0.5\nG1 X4 E1\nG1 X5\nG1 X6 E2\n"
    kinds = [(k, [m.line for m in o] if k == "print" else o.line) for k, o in chains(parse_gcode(text.splitlines()))]
    assert kinds == [("travel", 1), ("print", [2, 4]), ("print", [6]), ("retract", 7), ("print", [8]),
                     ("travel", 9), ("print", [10])]


def test_vase_spiral_blends_within_tolerance():
    prints = [obj for kind, obj in chains(read_gcode(DATA / "paper-cylinder-vase.gcode")) if kind == "print"]
    path = blend_corners(max(prints, key=len), TOL)
    d = distance_to_moves(path, samples(path))
    assert d.max() <= TOL * (1 + 1e-6)
    assert tangent_jumps(path).max() < 1e-2
    assert path.evaluate(np.array([path.length]))[0, 2] == pytest.approx(0.01)  # the spiral climbs to the 10 mm top


try:
    from hypothesis import given, settings
    from hypothesis import strategies as st
except ImportError:  # pragma: no cover - hypothesis is a test extra
    given = None

if given is not None:
    coords = st.integers(-20000, 20000).map(lambda v: v / 1000)

    @settings(max_examples=40, deadline=None)
    @given(st.lists(st.tuples(coords, coords, st.integers(0, 3), st.integers(-2, 2)), min_size=2, max_size=12))
    def test_random_polylines_blend(points):
        lines = ["G1 X0 Y0 Z0 A0 F600"]
        z, a = 0.0, 0.0
        for k, (x, y, dz, da) in enumerate(points):
            z, a = z + dz * 0.1, a + da * 5
            lines.append(f"G1 X{x} Y{y} Z{z:.1f} A{a} E{k + 1}")
        moves = [m for m in moves_of("\n".join(lines))[1:] if m.kind == "extrude"]
        if not moves:
            return
        path = blend_corners(moves, TOL)
        s = samples(path, 16)
        assert distance_to_moves(path, s).max() <= TOL * (1 + 1e-6)
        assert path.max_deviation_m <= TOL * (1 + 1e-9)
        iv = path.intervals
        assert iv[0, 0] == 0.0 and iv[-1, 1] == path.length and np.all(iv[1:, 0] == iv[:-1, 1])
        # C1 except at cusps (exact reversals are left for the timing layer to stop at): each
        # segment's end tangent equals the next one's start tangent.  (Evaluated on the segments
        # themselves: a blend arc of a near-reversal can be far shorter than any finite offset.)
        n = len(path.seg_length)
        joins = path.s0[1:]
        ok = np.min(np.abs(joins[:, None] - np.r_[path.cusps, -1.0][None, :]), axis=1) > 1e-12
        t_end = path.evaluate_segments(np.arange(n - 1), path.seg_length[:-1], 1)
        t_start = path.evaluate_segments(np.arange(1, n), np.zeros(n - 1), 1)
        assert np.all(np.linalg.norm((t_end - t_start)[:, :3], axis=1)[ok] < 1e-6)


def test_evaluate_orders_equals_evaluate_per_order(box_chains):
    """One call for several orders (the segment and its angles found once) gives each order's
    values bit for bit, on a chain, on chains laid end to end (joints, snapped breakpoints) and on
    a view of them whose end takes the derivatives from inside (and on a path with the default)."""
    from speedopt.paths import HelixPath
    from speedopt.paths.concat import ConcatPath
    from speedopt.paths.subpath import SubPath

    parts = [blend_corners(c, TOL) for c in box_chains[:6]]
    concat = ConcatPath(parts)
    view = SubPath(concat, 0.3 * concat.length, concat.joints[2])
    rng = np.random.default_rng(7)
    for path in (parts[0], concat, view, HelixPath()):
        s = np.concatenate([rng.uniform(0.0, path.length, 200), path.breakpoints(), [0.0, path.length]])
        for orders in ((0, 1, 2), (2, 0), (1,), (0, 1, 2, 3)):
            together = path.evaluate_orders(s, orders)
            assert len(together) == len(orders)
            for k, values in zip(orders, together, strict=True):
                np.testing.assert_array_equal(values, path.evaluate(s, k))


_TABLE = ("kind", "seg_length", "s0", "_c", "_e1", "_e2", "_v", "_r", "_rr", "_phi0", "_omega", "intervals", "cusps")


def _random_line_program(rng: np.random.Generator, n: int) -> str:
    """Straight moves of every kind of join: zig-zags, reversals, collinear runs, repeats (zero
    length), micron steps, A rotations and Z changes."""
    lines, x, y, z, a, e = ["G1 X0 Y0 Z0.2 A0"], 0.0, 0.0, 0.2, 0.0, 0.0
    lx, ly = -1.0, 0.0
    for _ in range(n):
        kind = rng.integers(7)
        px, py = x, y
        if kind == 0:
            pass  # the same point again
        elif kind == 1:
            x, y = x + rng.uniform(-1e-3, 1e-3), y + rng.uniform(-1e-3, 1e-3)
        elif kind == 2:
            x, y = -x, -y  # back through the origin: a reversal or nearly
        elif kind == 3:
            x = x + 2.0  # collinear with nothing in particular
        elif kind == 4:  # nearly straight on, at the slicer's resolution
            x, y = 2 * x - lx + rng.uniform(-1e-3, 1e-3), 2 * y - ly + rng.uniform(-1e-3, 1e-3)
        else:
            x, y = rng.uniform(-20, 20), rng.uniform(-20, 20)
        if rng.random() < 0.1:
            z += 0.2
        if rng.random() < 0.05:
            a += rng.uniform(-5, 5)
        e += 0.1
        lx, ly = px, py
        lines.append(f"G1 X{x:.3f} Y{y:.3f} Z{z:.3f} A{a:.3f} E{e:.5f}")
    return "\n".join(lines)


def _numpy_trig_is_libm() -> bool:
    """Whether numpy's tan and arctan2 give math's (libm's) values here, on values a join uses."""
    x = np.random.default_rng(0).uniform(0.0, math.pi, 4000)
    return (np.tan(x / 4).tolist() == [math.tan(v / 4) for v in x]
            and np.arctan2(np.sin(x), np.cos(x)).tolist() == [math.atan2(math.sin(v), math.cos(v)) for v in x])


@pytest.mark.parametrize("seed", range(6))
def test_line_chains_in_arrays_are_the_move_by_move_path(seed, box_chains, monkeypatch):
    """blend_corners builds a chain of straight moves in arrays: the same path to the last bit
    as the move-by-move route (segment table, intervals, cusps, deviation)."""
    import speedopt.paths.blend as blend

    rng = np.random.default_rng(seed)
    chains_ = [moves_of(_random_line_program(rng, 60))[1:] for _ in range(5)] + box_chains[seed::6][:20]
    # a join a few microradians from straight (found by the stream fuzzing): its bound needs no cancellation
    chains_.append(moves_of("G21\nG90\nM83\nG1 Z0.3 F3000\nG1 X0 Y0 F3000\nG1 X0.796242 Y0.604978 E0.050010\n"
                            "G1 X1.592485 Y1.209955 E0.050010")[-2:])
    routes = []
    if blend.blend_kernel() is not None:  # the compiled arrays (blend_kernel.c)
        routes.append([blend_corners(ch, TOL) for ch in chains_])
    monkeypatch.setattr(blend, "_KERNEL_STATE", [None])
    routes.append([blend_corners(ch, TOL) for ch in chains_])  # numpy's arrays
    monkeypatch.setattr(blend, "_line_chain", lambda *args: None)
    slow = [blend_corners(ch, TOL) for ch in chains_]
    # The move-by-move route takes math's tan and atan2 (libm's), the arrays numpy's; where numpy
    # has SIMD versions of its own (AVX-512: SVML) they differ in the last bit, and so do the paths.
    bitwise = _numpy_trig_is_libm()
    for fast in routes:
        for a, b in zip(fast, slow, strict=True):
            for name in _TABLE:
                x, y = getattr(a, name), getattr(b, name)
                assert x.dtype == y.dtype and x.shape == y.shape, name
                if bitwise or x.dtype.kind != "f":
                    assert np.array_equal(x, y), name
            if bitwise:
                assert a.max_deviation_m == b.max_deviation_m and a.length == b.length
            else:  # (a nearly straight join's arc centre is ill-conditioned: compare the paths' points)
                assert a.length == pytest.approx(b.length, rel=1e-12)
                assert a.max_deviation_m == pytest.approx(b.max_deviation_m, rel=1e-6, abs=1e-15)
                at = np.linspace(0.0, min(a.length, b.length), 501)
                assert np.abs(a.evaluate(at) - b.evaluate(at)).max() < 1e-12
                assert np.abs(a.evaluate(at, 1) - b.evaluate(at, 1)).max() < 1e-6
            assert a.deviation_bound_m >= a.max_deviation_m
        assert sum(len(p.cusps) for p in fast) > 0 and sum(p.max_deviation_m > 0 for p in fast) > 0
    if len(routes) == 2:  # the compiled route's bound is the numpy route's
        assert [a.deviation_bound_m for a in routes[0]] == [b.deviation_bound_m for b in routes[1]]


def test_the_compiled_blending_is_used_only_where_it_is_the_reference(tmp_path):
    """The kernel passes its check against numpy here; a kernel that sums a dot product in
    another order (numpy's einsum pairs the terms) fails it, and the numpy route is then used."""
    import speedopt.paths.blend as blend
    from speedopt.numeric import NUMPY_LOOPS, CKernel

    if blend.blend_kernel() is None:
        pytest.skip("no C compiler")
    assert blend.compiled_blending_exact(blend.blend_kernel())
    source = blend._KERNEL_SOURCE.read_text()
    swapped = source.replace("return (p0 + p2) + (p1 + p3);", "return ((p0 + p1) + p2) + p3;")
    assert swapped != source
    (tmp_path / "blend_kernel.c").write_text(swapped)
    wrong = CKernel(tmp_path / "blend_kernel.c", "blend_kernel_test_order", "SPEEDOPT_BLEND_KERNEL",
                    blend._declare, "", prelude=(NUMPY_LOOPS,)).load()
    assert wrong is not None and not blend.compiled_blending_exact(wrong)


@pytest.mark.parametrize("seed", range(3))
def test_deviation_bound_decides_what_a_running_maximum_measures(seed, box_chains):
    """A line chain measures its deviation only when asked: its bound is never below the
    measurement, and a running maximum that skips paths whose bound it exceeds is the maximum
    of every path's measured deviation (the report's figure)."""
    rng = np.random.default_rng(seed)
    chains_ = [moves_of(_random_line_program(rng, 40))[1:] for _ in range(8)] + box_chains[seed::5][:30]
    measured = [blend_corners(ch, TOL).max_deviation_m for ch in chains_]
    running, skipped = 0.0, 0
    for ch, value in zip(chains_, measured, strict=True):
        path = blend_corners(ch, TOL)
        assert path.deviation_bound_m >= value
        if path.may_deviate_beyond(running):
            running = max(running, path.max_deviation_m)
        else:
            assert path._max_deviation is None  # not measured
            assert value <= running
            skipped += 1
    assert running == max(measured) > 0 and skipped > len(chains_) // 2


@pytest.mark.parametrize("seed", range(3))
def test_batch_breakpoints_from_segment_starts_are_the_part_by_part_ones(seed, box_chains, monkeypatch):
    """A batch of chains finds its parts' breakpoints from their segment starts all at once: the
    same breakpoints, snap points, local values and parts as part by part (chains with zero-length
    moves, repeats, reversals and single moves among them)."""
    import speedopt.paths.concat as concat

    rng = np.random.default_rng(seed)
    chains_ = [moves_of(_random_line_program(rng, int(rng.integers(2, 30))))[1:] for _ in range(12)]
    chains_ += box_chains[seed::7][:25]
    paths = [blend_corners(ch, TOL) for ch in chains_]
    order = rng.permutation(len(paths))
    fast = concat.ConcatPath([paths[i] for i in order])
    monkeypatch.setattr(concat, "_segment_breakpoints", concat._breakpoints_by_part)
    slow = concat.ConcatPath([paths[i] for i in order])
    # and as the batch found them one part at a time before
    parts, off = fast.parts, fast.offsets
    reference = {"_bp": np.unique(np.concatenate([np.clip(p.breakpoints(), 0.0, p.length) + o
                                                  for p, o in zip(parts, off[:-1], strict=True)] + [off]))}
    local = [np.union1d(np.unique(np.clip(p.breakpoints(), 0.0, p.length)), [0.0]) for p in parts]
    local = [b if i == len(parts) - 1 else b[b < p.length] for i, (b, p) in enumerate(zip(local, parts, strict=True))]
    reference["_snap_local"] = np.concatenate(local)
    reference["_snap_s"] = np.concatenate([b + o for b, o in zip(local, off[:-1], strict=True)])
    reference["_snap_part"] = np.concatenate([np.full(len(b), i) for i, b in enumerate(local)])
    for name, expected in reference.items():
        for built in (fast, slow):
            got = getattr(built, name)
            assert got.dtype == expected.dtype and np.array_equal(got, expected), name
            assert np.array_equal(np.signbit(got), np.signbit(expected)), name
    assert len(fast._bp) > len(paths)
