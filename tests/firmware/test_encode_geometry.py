"""The written lines of the Klipper encoding (ChainEncoder's geometry step) for moves that end inside
a blend: the polygon is the same however the path is cut into moves."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from speedopt.firmware.encode import ChainEncoder, inside_arcs
from speedopt.gcode import parse_gcode
from speedopt.gcode.reader import Move
from speedopt.machine import load_machine
from speedopt.paths.blend import blend_corners
from speedopt.paths.geometry import polyline_distance

# A zig-zag turning 33 deg at each corner: blended within 0.1 mm, each corner's polygon has four
# vertices 0.33 mm apart, the corner (a move's end) halfway between the second and the third.
ZIGZAG = ["G21", "G90", "M82", "G92 E0", "G1 X-10 Y-5 Z0.3 F6000", "G1 X0 Y-2 E1 F1800", "G1 X10 Y-5 E2",
          "G1 X20 Y-2 E3", "G1 X30 Y-5 E4"]
TOLERANCE = 0.1e-3


def _lines(path, pieces: list[tuple[Move, float, float]]) -> list:
    """The written lines of the moves ``pieces`` (a move, its interval on ``path``) in one group."""
    machine = load_machine()
    enc = ChainEncoder(machine, machine.limits, TOLERANCE)
    enc.set_path(path, 0.0, False)
    S = np.linspace(0.0, path.length, 400)
    V = np.full(len(S), 0.05)
    for m, a, b in pieces:
        enc.add(m, a, b, S, V, 0.01)
    enc._geometry()
    return [m for group in enc.pending for m in group.views()]


def test_moves_ending_inside_blends_write_the_same_polygon():
    """Each move that ends in a blend cut in three along the polygon side its end lies on (at 20 %
    and 35 % of the side, the end being near 50 %): the later two parts have no polygon vertex of
    their own, each is cut from the point the part before it ends at.  The lines join up end to
    start, every part's lines run from its own start to its own end, and the polygon is the one of the whole moves:
    the same vertices, every written point on it (within the 3-decimal rounding)."""
    moves = [m for m in parse_gcode(ZIGZAG) if isinstance(m, Move) and m.e_delta > 0]
    path = blend_corners(moves, TOLERANCE)
    whole = _lines(path, [(m, float(a), float(b)) for m, (a, b) in zip(moves, path.intervals, strict=True)])
    polygon = np.vstack([whole[0].p0[:1]] + [m.p1 for m in whole])
    vertex_s = np.concatenate([m.s1[m.d1 > 0] for m in whole])
    vertices = np.vstack([m.p1[m.d1 > 0] for m in whole])
    assert len(vertices) == 4 * (len(moves) - 1)

    parts = []
    for m, (a, b) in zip(moves, path.intervals, strict=True):
        k = np.searchsorted(vertex_s, b)
        if 0 < k < len(vertex_s):
            u, w = vertex_s[k - 1], vertex_s[k]
            assert a < u < b < w and 0.4 < (b - u) / (w - u) < 0.6
            c1, c2 = u + 0.2 * (w - u), u + 0.35 * (w - u)
            parts += [(m, float(a), float(c1)), (m, float(c1), float(c2)), (m, float(c2), float(b))]
        else:
            parts.append((m, float(a), float(b)))
    assert len(parts) == len(moves) + 2 * (len(moves) - 1)
    split = _lines(path, parts)
    assert len(split) == len(parts)
    assert inside_arcs(path, np.array([b for _, _, b in parts])).sum() == 3 * (len(moves) - 1)
    assert sum(not (m.d1 > 0).any() for m in split) >= 2 * (len(moves) - 1)  # the case this test is about

    lines = [(m.p0[k], m.p1[k]) for m in split for k in range(len(m.s0))]
    for (_, end), (start, _) in zip(lines[:-1], lines[1:]):
        assert np.array_equal(end, start)
    points = np.vstack([m.p1 for m in split])
    assert polyline_distance(points[:, :3], polygon[:, :3]).max() <= 1e-6
    for v in vertices:
        assert np.min(np.linalg.norm(points - v, axis=1)) == 0.0
    for m, (_, a, b) in zip(split, parts, strict=True):
        assert len(m.s1) and m.s0[0] == a and m.s1[-1] == b  # every part writes lines, from its start to its end
        assert math.isclose(m.length, float(np.linalg.norm((m.p1 - m.p0)[:, :3], axis=1).sum()))


def test_polygon_of_a_batch_in_one_pass_is_the_part_by_part_one():
    """The polygon vertices of a batch of chains from one pass over their stacked segments: the
    same floats as part by part (each part's vertices shifted by its offset, then in order of s)."""
    from speedopt.firmware.encode import polygon_vertices
    from speedopt.gcode import read_gcode
    from speedopt.gcode.chains import chains
    from speedopt.paths.concat import ConcatPath

    prints = [obj for kind, obj in chains(read_gcode(Path(__file__).parents[1] / "data" / "box-20mm.gcode"))
              if kind == "print"]
    batch = ConcatPath([blend_corners(ch, 2e-5) for ch in prints[40:80]])
    angle = math.radians(10.0)
    one_pass = polygon_vertices(batch, angle, 2e-5, False, 1e-5)
    batch._table = None  # what a batch of other paths gets: part by part
    by_part = polygon_vertices(batch, angle, 2e-5, False, 1e-5)
    assert len(one_pass[0]) > 100 and len(batch.parts) == 40
    for a, b in zip(one_pass, by_part, strict=True):
        np.testing.assert_array_equal(a, b)


def test_inside_arcs_of_a_batch_in_one_pass_is_the_part_by_part_verdict():
    """Whether points of a batch lie inside its blends, found on the stacked table: the same verdict
    as part by part, at every breakpoint, within rounding of one, at the joints and in between."""
    from speedopt.gcode import read_gcode
    from speedopt.gcode.chains import chains
    from speedopt.paths.concat import ConcatPath

    prints = [obj for kind, obj in chains(read_gcode(Path(__file__).parents[1] / "data" / "box-20mm.gcode"))
              if kind == "print"]
    batch = ConcatPath([blend_corners(ch, 2e-5) for ch in prints[100:160]])
    bp = np.concatenate([part.breakpoints() + off for part, off in zip(batch.parts, batch.offsets, strict=False)])
    rng = np.random.default_rng(0)
    s = np.concatenate([bp, bp + 5e-13, bp - 5e-13, bp + 2e-12, bp - 2e-12, np.nextafter(bp, np.inf),
                        rng.uniform(0.0, batch.length, 2000)])
    one_pass = inside_arcs(batch, s)
    batch._table = None
    by_part = inside_arcs(batch, s)
    np.testing.assert_array_equal(one_pass, by_part)
    assert 0.05 < one_pass.mean() < 0.95


def test_segment_rows_are_each_parts_own_searchsorted():
    """A batch finds each query's segment as a searchsorted on its own part would, also where the
    keys (part * span + s0) round two rows together: gaps of an ulp, repeats, many parts."""
    from speedopt.paths.blend import LINE, SegmentPath, SegmentTable
    from speedopt.paths.concat import ConcatPath

    rng = np.random.default_rng(1)
    paths = []
    for _ in range(300):
        n = int(rng.integers(1, 12))
        gaps = rng.choice([0.0, 1e-16, 1e-15, 1e-6, 1e-3], size=n - 1)
        length = np.append(gaps + rng.uniform(0, 1e-3, n - 1) * (gaps > 1e-7), 1e-3)
        zeros, v = np.zeros((n, 4)), np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
        paths.append(SegmentPath(SegmentTable(np.full(n, LINE, np.int8), length, zeros, zeros, zeros, v,
                                              *(np.zeros(n) for _ in range(4)))))
    batch = ConcatPath(paths)
    count = np.array([len(p.s0) for p in paths])
    first = np.concatenate([[0], np.cumsum(count)[:-1]])
    part = rng.integers(0, len(paths), 5000)
    local = np.array([rng.choice(paths[k].s0) + rng.choice([0.0, 1e-16, -1e-16, 5e-16, 1e-4]) for k in part])
    found = batch.segment_rows(part, local)
    expected = [first[k] + np.clip(np.searchsorted(paths[k].s0, x, "right") - 1, 0, len(paths[k].s0) - 1)
                for k, x in zip(part, local, strict=True)]
    np.testing.assert_array_equal(found, expected)
    rough = np.clip(np.searchsorted(batch._keys, part * batch._span + local, "right") - 1, first[part],
                    first[part] + count[part] - 1)
    assert (rough != found).any()  # the keys alone would have put some off


def test_compiled_polygon_vertices_are_numpys():
    """The blends' circumscribed polygons by the compiled loops (numpy's arccos, arctan, cos and sin
    between them) and by numpy, on the box fixture's chains one by one and as a batch (its stacked
    table), and on G2/G3 arcs of radii from 0.05 mm to 50 mm (polygons the tolerance makes
    narrower among them), for several chord angles and shortest chords: the same bytes."""
    from speedopt.firmware.encode import polygon_vertices
    from speedopt.firmware.kernel import load_kernel
    from speedopt.gcode import read_gcode
    from speedopt.gcode.chains import chains
    from speedopt.paths.concat import ConcatPath

    if load_kernel() is None:
        return
    prints = [obj for kind, obj in chains(read_gcode(Path(__file__).parents[1] / "data" / "box-20mm.gcode"))
              if kind == "print"]
    paths = [blend_corners(ch, 2e-5) for ch in prints[30:90]]
    paths.append(ConcatPath(paths[:40]))
    rng = np.random.default_rng(5)
    arcs = ["G21", "G90", "M82", "G92 E0", "G1 X0 Y0 Z0.3 F3000"]
    x = e = 0.0
    for radius in np.exp(rng.uniform(np.log(0.05), np.log(50.0), 40)):
        e += 0.1
        arcs.append(f"G2 X{x + 2 * radius:.3f} Y0 I{radius:.3f} J0 E{e:.4f}")
        x += 2 * radius
        arcs.append(f"G1 X{x:.3f} Y-1 E{e + 0.05:.4f}")
        arcs.append(f"G1 X{x:.3f} Y0 E{e + 0.1:.4f}")
        e += 0.1
    arc_moves = [m for m in parse_gcode(arcs) if isinstance(m, Move) and m.e_delta > 0]
    paths.append(blend_corners(arc_moves, 2e-5))
    vertices = 0
    for path in paths:
        for angle in (math.radians(10.0), math.radians(3.0), 0.5):
            for original in (False, True):
                for min_chord in (0.0, 0.05e-3, 1e-3):
                    got = polygon_vertices(path, angle, 2e-5, original, min_chord)
                    ref = polygon_vertices(path, angle, 2e-5, original, min_chord, kernel=False)
                    for a, b in zip(got, ref, strict=True):
                        assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()
                    vertices += len(got[0])
    assert vertices > 50_000
