"""The compiled TOPP-RA kernel against toppra, its reference, on the same rows."""

from __future__ import annotations

from dataclasses import fields, replace
from pathlib import Path

import numpy as np
import pytest

from speedopt import reference_machine
from speedopt.errors import InfeasibleError
from speedopt.gcode import Move, parse_gcode
from speedopt.machine import Limits
from speedopt.paths import paper_helix
from speedopt.paths.blend import blend_corners
from speedopt.retime import read_lines, retime_gcode
from speedopt.timing import default_limits, kernel, topp
from speedopt.timing.grid import SPEED_CAP, PathGrid, make_grid, path_grid_pair, velocity_bound_x
from speedopt.timing.topp import topp_profile

DATA = Path(__file__).parents[1] / "data"
PREFIX = {"box-20mm.gcode": 500, "paper-cylinder-solid.gcode": 800, "paper-cylinder-vase.gcode": 700}

pytestmark = pytest.mark.skipif(kernel.load_kernel() is None, reason="no C compiler: toppra is used anyway")


def _recorded(run) -> list[tuple]:
    """The arguments of every TOPP-RA pass ``run()`` asks for (``topp.source_passes``: the rows'
    sources, tangent points and bounds).  A pass at the estimate's tangent points
    (``topp.estimated_passes``, one kernel call for the estimate and the passes) is first held
    to the same steps one by one (the numpy estimate, then the kernel's passes at it: the same
    tangent points, profile and controllable sets bit for bit), then recorded as those steps'
    ``source_passes`` arguments.  topp_profile takes the steps one by one here (not its one kernel
    call of them, ``topp._estimated_profile``, which test_estimated_profile_in_one_call_is_the_steps_one_by_one
    holds to them), nor topp._window_profile (test_window_in_one_call_is_the_steps_one_by_one)."""
    calls, passes, estimated, profile = [], topp.source_passes, topp.estimated_passes, topp._estimated_profile

    def record(*args):
        calls.append(args)
        return passes(*args)

    def record_estimated(*args):
        sd, K, x0 = estimated(*args)
        s, right, left, redo, xbound, sd_start, sd_end = args
        lib = kernel.load_kernel()
        kernel.KERNEL.loaded[:] = [None]  # the estimate in numpy
        try:
            x0_ref = topp._source_estimate(right, xbound, sd_start, sd_end)
        finally:
            kernel.KERNEL.loaded[:] = [lib]
        assert np.array_equal(x0, x0_ref, equal_nan=True)
        problem = (s, right, left, redo, x0_ref, xbound, sd_start, sd_end)
        sd_ref, K_ref = passes(*problem)
        assert (sd is None) == (sd_ref is None)
        assert sd is None or np.array_equal(sd.view(np.int64), sd_ref.view(np.int64))
        assert np.array_equal(K.view(np.int64), K_ref.view(np.int64))
        calls.append(problem)
        return sd, K, x0

    topp.source_passes, topp.estimated_passes, topp._estimated_profile = record, record_estimated, lambda *a: None
    fused, topp.FUSED_WINDOW = topp.FUSED_WINDOW, False  # (a window's solve in one call records nothing)
    try:
        run()
    finally:
        topp.source_passes, topp.estimated_passes, topp._estimated_profile = passes, estimated, profile
        topp.FUSED_WINDOW = fused
    return calls


def _both(args) -> tuple:
    """(sd, K) from the kernel (rows built in C) and from toppra (rows from constraint_rows) on
    the same problem."""
    lib = kernel.load_kernel()
    compiled = topp.source_passes(*args)
    kernel.KERNEL.loaded[:] = [None]  # what load_kernel returns without a compiler
    try:
        reference = topp.source_passes(*args)
    finally:
        kernel.KERNEL.loaded[:] = [lib]
    return compiled, reference


def _assert_same_rows(source: topp.RowSource, x0) -> None:
    """The rows the C code builds are constraint_rows' bit for bit."""
    rows = source.rows(x0)
    built = kernel.build_rows(kernel.load_kernel(), *source.kernel_args(x0))
    for name, ours in zip("abc", built, strict=True):
        theirs = getattr(rows, name)
        assert ours.shape == theirs.shape
        assert np.array_equal(ours.view(np.int64), theirs.view(np.int64)), name


def _assert_same(problems) -> None:
    assert problems
    for args in problems:
        s, right, left, redo, x0 = args[:5]
        _assert_same_rows(right, x0)
        if len(redo):
            _assert_same_rows(left, None if x0 is None else x0[redo])
        (sd, K), (sd_ref, K_ref) = _both(args)
        assert (sd is None) == (sd_ref is None)
        if sd is not None:
            np.testing.assert_allclose(sd, sd_ref, rtol=1e-9, atol=0.0)
        np.testing.assert_allclose(K, K_ref, rtol=1e-9, atol=0.0, equal_nan=True)


@pytest.mark.parametrize("name", sorted(PREFIX))
def test_kernel_matches_toppra_on_the_fixtures_chains(name):
    lines = read_lines(DATA / name)[:PREFIX[name]]
    problems = _recorded(lambda: retime_gcode(lines, file=name))
    assert len(problems) >= 3
    _assert_same(problems)


def _zigzag_moves(rng: np.random.Generator, points: int) -> list[Move]:
    """A zig-zag of short moves (points - 1 of them) with sharp corners near the middle of the
    region, at random feeds."""
    pts = np.cumsum(rng.uniform(-0.01, 0.01, (points, 3)), axis=0) + [0.0, 0.0, 0.05]
    text = [f"G1 X{p[0] * 1e3:.3f} Y{p[1] * 1e3:.3f} Z{p[2] * 1e3:.3f} F{rng.uniform(1500, 9000):.0f}" for p in pts]
    return [m for m in parse_gcode(["G90", "G21", *text]) if isinstance(m, Move)][1:]


def test_kernel_matches_toppra_on_random_paths(machine):
    rng = np.random.default_rng(7)
    limits = default_limits(machine)
    problems = []
    for trial in range(6):
        path = blend_corners(_zigzag_moves(rng, 6), 0.02e-3)
        sd = (0.0, 0.0) if trial % 2 else (0.0, float(rng.uniform(0.0, 0.05)))
        problems += _recorded(lambda p=path, v=sd: topp_profile(p, machine, limits, 300, *v))
        problems += _recorded(lambda p=path, v=sd: topp_profile(p, machine, limits, 300, *v, max_rounds=2,
                                                                estimate_start=True))
    _assert_same(problems)


def test_kernel_matches_toppra_on_the_paper_helix(machine):
    limits = default_limits(machine)
    problems = _recorded(lambda: topp_profile(paper_helix(), machine, limits, 1500))
    _assert_same(problems)


def test_kernel_reports_the_limit_drive_and_place(machine):
    with pytest.raises(InfeasibleError) as e:
        topp_profile(paper_helix(), machine, Limits(force=3.0), 400)
    assert e.value.limit == "force" and e.value.drive in (1, 2, 3, 4) and "paper-helix at s =" in e.value.place


def test_without_a_compiler_toppra_is_used(monkeypatch, tmp_path):
    path, machine = paper_helix(), reference_machine()
    limits = default_limits(machine)
    _, x, _ = topp_profile(path, machine, limits, 300)
    monkeypatch.setattr(kernel.KERNEL, "loaded", [])
    monkeypatch.setenv("SPEEDOPT_CACHE", str(tmp_path))
    monkeypatch.setenv("CC", "no-such-compiler")
    monkeypatch.setenv("PATH", str(tmp_path))  # no gcc either
    assert kernel.load_kernel() is None
    _, x_ref, _ = topp_profile(path, machine, limits, 300)
    np.testing.assert_allclose(x, x_ref, rtol=1e-9, atol=0.0)


@pytest.mark.parametrize("friction", ["reference", "coulomb only", "no normal term", "none"])
@pytest.mark.parametrize("limits", ["default", "binding power", "force only", "no force", "acceleration only"])
def test_rows_built_in_c_are_constraint_rows(machine, friction, limits):
    """On the paper helix, with and without tangent points, power rows, reversal flags and each
    friction term: the same rows bit for bit, the same estimate bounds, the same profile."""
    fr = machine.friction
    machine = replace(machine, friction={
        "reference": fr, "coulomb only": replace(fr, normal_coefficient=0.0, viscous=0.0),
        "no normal term": replace(fr, normal_coefficient=0.0), "none": replace(fr, coulomb=0.0, normal_coefficient=0.0,
                                                                                viscous=0.0)}[friction])
    base = default_limits(machine)
    limits = {"default": base, "binding power": replace(base, power=2.0), "force only": Limits(force=base.force),
              "no force": replace(base, force=None),
              "acceleration only": Limits(acceleration=base.acceleration)}[limits]
    path = paper_helix()
    s = make_grid(path, 300)
    grid, left, _ = path_grid_pair(path, machine, s)
    xbound = velocity_bound_x(grid, limits.velocity, SPEED_CAP**2)
    rng = np.random.default_rng(3)
    x0 = rng.uniform(0.0, 0.04, grid.n)
    x0[::7] = 0.0  # below the floor of the tangent points
    flags = topp.reversal_flags(grid.k).astype(bool)
    lib = kernel.load_kernel()
    for reversals in (flags, rng.random(flags.shape) < 0.3):
        for power_rows in (None, True, False):
            source = topp.RowSource(grid, machine, limits, xbound, reversals, power_rows)
            for x in (None, x0):
                _assert_same_rows(source, x)
            for ours, theirs in zip(kernel.row_bounds(lib, *source.kernel_args(None)),
                                    topp._row_bounds(source.rows(None)), strict=True):
                assert np.array_equal(ours, theirs)
    source = topp.RowSource(grid, machine, limits, xbound, flags, None)
    empty = topp.RowSource(left, machine, limits, xbound, flags, None)
    _assert_same([(grid.s, source, empty, np.zeros(0, dtype=int), x, xbound, 0.0, 0.0) for x in (None, x0)])
    # at the estimate's tangent points, in one kernel call, with left rows at some points
    redo = np.array([1, 40, 41, 150, grid.n - 1])
    power_rows = limits.power is not None
    source = topp.RowSource(grid, machine, limits, xbound, flags, power_rows)
    left_sub = topp.RowSource(PathGrid(*(np.take(getattr(left, f.name), redo, axis=0) for f in fields(PathGrid))),
                              machine, limits, xbound[redo], flags[redo], power_rows)
    for sd_start in (0.0, 0.05):
        assert len(_recorded(lambda v=sd_start: topp.estimated_passes(grid.s, source, left_sub, redo, xbound, v,
                                                                       0.0))) == 1


def _divide_always_kernel():
    """The kernel built with TOPP_DIVIDE_ALWAYS: every row of the projected problems divides (the
    skip of rows that provably cannot move a bound is off), the reference for that skip."""
    import ctypes

    from speedopt.numeric import KERNEL_FLAGS, cached_library, install_numpy_loops

    lib = ctypes.CDLL(str(cached_library(kernel.KERNEL.code(), "toppra_kernel_divide_always",
                                         (*KERNEL_FLAGS, "-DTOPP_DIVIDE_ALWAYS"))))
    install_numpy_loops(lib)
    kernel._declare(lib)
    return lib


def _assert_bitwise_same_passes(problems, reference) -> int:
    """Run every recorded problem through the kernel and ``reference``; the status, x and K must
    agree bit for bit (NaN included).  Returns how many problems were compared."""
    lib = kernel.load_kernel()
    count = 0
    for s, right, left, redo, x0, xbound, sd_start, sd_end in problems:
        params, points = right.kernel_args(x0)
        left_points = left.kernel_args(None if x0 is None else x0[redo])[1] if len(redo) else kernel.RowPoints(0)
        outs = [kernel.topp_rows_passes(k, params, points, left_points, s, redo, xbound, sd_start**2, sd_end**2)
                for k in (lib, reference)]
        (status, x, K), (status_ref, x_ref, K_ref) = outs
        assert status == status_ref
        assert np.array_equal(x.view(np.int64), x_ref.view(np.int64))
        assert np.array_equal(K.view(np.int64), K_ref.view(np.int64))
        count += 1
    return count


def test_skipped_divisions_change_no_bit(machine):
    """The projected 1-variable problems skip the division of rows that provably cannot move a
    bound: on random paths (sharp corners, rest and moving ends), random limits including tight
    ones, and a fixture's chains, the passes equal the always-dividing build bit for bit."""
    reference = _divide_always_kernel()
    rng = np.random.default_rng(11)
    base = default_limits(machine)
    problems = []
    for trial in range(8):
        moves = _zigzag_moves(rng, 7)
        path = blend_corners(moves, float(rng.uniform(0.005, 0.05)) * 1e-3)
        scale = rng.uniform(0.3, 1.5, 4)
        limits = replace(base, force=base.force * scale[0], power=base.power * scale[1],
                         velocity=base.velocity * scale[2], acceleration=base.acceleration * scale[3])
        sd = (0.0, 0.0) if trial % 2 else (0.0, float(rng.uniform(0.0, 0.05)))
        try:
            problems += _recorded(lambda p=path, v=sd, lim=limits: topp_profile(p, machine, lim, 300, *v,
                                                                                  max_rounds=2))
        except InfeasibleError:
            pass  # limits this tight can be infeasible on a path: no passes of it are compared
    lines = read_lines(DATA / "box-20mm.gcode")[:400]
    problems += _recorded(lambda: retime_gcode(lines, file="box-20mm.gcode"))
    assert _assert_bitwise_same_passes(problems, reference) >= 20


def test_polygon_rows_and_creep_bound_in_c_are_numpys(machine):
    """The kernel's polygon rows (where compiled_normals_exact holds) and creep bound equal
    _normal_rows and power_speed_bound ** 2 bit for bit, on the helix's coefficients and on
    random ones with drives at rest (k = 0: no bound) and a NaN."""
    lib = kernel.load_kernel()
    path = paper_helix()
    grid, _, _ = path_grid_pair(path, machine, make_grid(path, 200))
    rng = np.random.default_rng(5)
    k = rng.normal(size=(50, 4))
    k[:5] = 0.0
    k[7, 2] = np.nan
    random = replace(grid, c=rng.normal(size=(50, 4)), k=k, normal_c=rng.normal(size=(50, 4, 3)),
                     normal_a=rng.normal(size=(50, 4, 3)), normal_b=rng.normal(size=(50, 4, 3)))
    fr = machine.friction
    for g in (grid, random):
        with np.errstate(invalid="ignore"):
            ours = kernel.creep_bound(lib, g.c, g.k, g.normal_c, fr.coulomb, fr.normal_coefficient, 3.0)
            theirs = topp.power_speed_bound(g, machine, 3.0) ** 2
        assert np.array_equal(ours.view(np.int64), theirs.view(np.int64))
        if topp.compiled_normals_exact(machine, topp.NORMAL_DIRECTIONS):
            mu, dirs = topp._polygon_array(machine, topp.NORMAL_DIRECTIONS)
            for i in range(4):
                theirs = topp._normal_rows(g, i, topp._polygon(machine, topp.NORMAL_DIRECTIONS))
                for coef, want in zip((g.normal_a, g.normal_b, g.normal_c), theirs, strict=True):
                    got = np.ascontiguousarray(kernel.normal_rows(lib, coef, dirs, mu)[:, i])
                    assert np.array_equal(got.view(np.int64), want.view(np.int64))
    assert np.isinf(ours[:5]).all() and np.isnan(ours[7])


def _passes_both_ways(lib, *args) -> list:
    """kernel.topp_passes with the vector code and with the scalar code (the default restored)."""
    outs = []
    try:
        for want in (True, False):
            kernel.use_vectors(lib, want)
            outs.append(kernel.topp_passes(lib, *args))
    finally:
        kernel.use_vectors(lib)
    return outs


def _assert_bitwise(outs) -> None:
    (status, x, K), (status_ref, x_ref, K_ref) = outs
    assert status == status_ref
    assert np.array_equal(x.view(np.int64), x_ref.view(np.int64))
    assert np.array_equal(K.view(np.int64), K_ref.view(np.int64))


def test_vector_polygon_rows_are_the_scalar_ones(machine):
    """The polygon rows in AVX2 vectors with fused multiply-adds (where the processor has both)
    equal the scalar loop's bit for bit: on random coefficients of every magnitude with NaN,
    infinities and signed zeros, for 4, 8 and 16 directions (one direction: the scalar loop)."""
    lib = kernel.load_kernel()
    if not kernel.use_vectors(lib, True):
        kernel.use_vectors(lib)
        pytest.skip("no AVX2 here: only the scalar code runs")
    kernel.use_vectors(lib)
    rng = np.random.default_rng(23)
    specials = np.array([np.nan, np.inf, -np.inf, 0.0, -0.0, 5e-324, 1e308, -1e308])
    for m_dirs in (1, 4, 8, 16):
        dirs = rng.normal(size=(4, m_dirs, 3))
        dirs[0, 0, 1] = -0.0
        for n in (1, 3, 40):
            coef = rng.normal(size=(n, 4, 3)) * 10.0 ** rng.uniform(-300, 300, size=(n, 4, 3))
            flat = coef.reshape(-1)
            pick = rng.random(flat.size) < 0.2
            flat[pick] = rng.choice(specials, size=int(pick.sum()))
            mu = float(rng.uniform(0.01, 2.0))
            outs = []
            try:
                for want in (True, False):
                    kernel.use_vectors(lib, want)
                    outs.append(kernel.normal_rows(lib, coef, dirs, mu))
            finally:
                kernel.use_vectors(lib)
            assert np.array_equal(outs[0].view(np.int64), outs[1].view(np.int64))


def _builds() -> list:
    """The kernel's builds that run here: the AVX2 one, and the AVX-512 one where the processor has it."""
    lib = kernel.KERNEL.load()
    return [lib] + ([kernel.KERNEL_AVX512.load()] if lib.topp_cpu_avx512() and kernel.KERNEL_AVX512.load() else [])


@pytest.mark.parametrize("build", ["avx2", "avx512"])
def test_vector_passes_are_the_scalar_ones(machine, build):
    """The passes in AVX2 vectors (where the processor has them; and compiled for AVX-512, where it
    has that) equal the scalar code bit for bit: on the fixture's chains and random paths with
    tight limits (the rows built in C), and on random rows full of exact duplicates, ties, zeros,
    parallel infeasible rows and NaN (every status)."""
    builds = _builds()
    if build == "avx512" and len(builds) < 2:
        pytest.skip("no AVX-512 here")
    lib = builds[0 if build == "avx2" else 1]
    if not kernel.use_vectors(lib, True):
        kernel.use_vectors(lib)
        pytest.skip("no AVX2 here: only the scalar code runs")
    kernel.use_vectors(lib)
    rng = np.random.default_rng(13)
    base = default_limits(machine)
    problems = []
    for trial in range(6):
        path = blend_corners(_zigzag_moves(rng, 7), float(rng.uniform(0.005, 0.05)) * 1e-3)
        scale = rng.uniform(0.3, 1.5, 4)
        limits = replace(base, force=base.force * scale[0], power=base.power * scale[1],
                         velocity=base.velocity * scale[2], acceleration=base.acceleration * scale[3])
        try:
            problems += _recorded(lambda p=path, lim=limits, v=trial % 2: topp_profile(p, machine, lim, 300, 0.0,
                                                                                         0.02 * v, max_rounds=2))
        except InfeasibleError:
            pass
    problems += _recorded(lambda: retime_gcode(read_lines(DATA / "box-20mm.gcode")[:400], file="box-20mm.gcode"))
    assert len(problems) >= 20
    for s, right, left, redo, x0, xbound, sd_start, sd_end in problems:
        rows = right.rows(x0)
        sub = left.rows(None if x0 is None else x0[redo]) if len(redo) else rows
        if not len(redo):
            sub = topp.RowSet(rows.a[:0], rows.b[:0], rows.c[:0], rows.drive, rows.limit)
        _assert_bitwise(_passes_both_ways(lib, s, rows.a, rows.b, rows.c, redo, sub.a, sub.b, sub.c, xbound,
                                          sd_start**2, sd_end**2))
    statuses = set()
    for trial in range(60):
        n, r = int(rng.integers(3, 40)), int(rng.integers(1, 30))
        # few distinct values, so that rows repeat and projected values tie
        a, b, c = (rng.choice(np.array([-2.0, -1.0, -0.5, 0.0, 0.5, 1.0, 2.0]), size=(n, r)) for _ in range(3))
        c = c - rng.choice([0.0, 1.0, 3.0])
        if trial % 5 == 0:
            a[rng.random((n, r)) < 0.3] = 0.0
            b[rng.random((n, r)) < 0.3] = 0.0
        if trial % 7 == 0:
            c[rng.integers(n), rng.integers(r)] = np.nan
        s = np.cumsum(rng.uniform(0.0, 0.01, n))
        redo = np.unique(rng.integers(1, n, size=int(rng.integers(0, 4))))
        la, lb, lc = (x[redo] + rng.choice([0.0, 0.5], size=(len(redo), r)) for x in (a, b, c))
        xbound = rng.uniform(0.0, 3.0, n)
        outs = _passes_both_ways(lib, s, a, b, c, redo, la, lb, lc, xbound, float(rng.uniform(0, 0.5)), 0.0)
        _assert_bitwise(outs)
        statuses.add(outs[0][0])
    assert {kernel.DONE, kernel.UNCONTROLLABLE} <= statuses


def test_vector_rows_and_bounds_are_the_scalar_ones(machine):
    """The rows and the estimate's bounds built in AVX2 vectors (where the processor has them)
    equal the scalar code's bit for bit: on the helix's grid with and without tangent points, and
    on random coefficients with drives at rest, NaN and zero bounds (where the vectors hand over
    to the scalar code)."""
    lib = kernel.load_kernel()
    if not kernel.use_vectors(lib, True):
        kernel.use_vectors(lib)
        pytest.skip("no AVX2 here: only the scalar code runs")
    kernel.use_vectors(lib)
    path = paper_helix()
    limits = replace(default_limits(machine), power=2.0)
    grid, _, _ = path_grid_pair(path, machine, make_grid(path, 200))
    rng = np.random.default_rng(17)
    n = grid.n
    k = rng.normal(size=(n, 4))
    k[:5] = 0.0
    c = rng.normal(size=(n, 4))
    c[10:14] = limits.force  # rows whose constant is zero: a zero bound
    c[20, 1] = np.nan
    random = replace(grid, a=rng.normal(size=(n, 4)), b=rng.normal(size=(n, 4)), c=c, k=k)
    x0 = rng.uniform(0.0, 0.04, n)
    x0[::7] = 0.0
    fr = machine.friction
    frictionless = replace(machine, friction=replace(fr, coulomb=0.0, normal_coefficient=0.0, viscous=0.0))
    zeros = 0
    for m, g in ((machine, grid), (machine, random), (frictionless, random)):  # the last: rows with c = 0
        xbound = velocity_bound_x(g, limits.velocity, SPEED_CAP**2)
        source = topp.RowSource(g, m, limits, xbound, rng.random((n, 4)) < 0.3, None)
        for x in (None, x0):
            args = source.kernel_args(x)
            outs = []
            try:
                for want in (True, False):
                    kernel.use_vectors(lib, want)
                    with np.errstate(invalid="ignore", divide="ignore"):
                        outs.append((*kernel.build_rows(lib, *args), *kernel.row_bounds(lib, *args)))
            finally:
                kernel.use_vectors(lib)
            for ours, theirs in zip(*outs, strict=True):
                assert np.array_equal(ours.view(np.int64), theirs.view(np.int64))
            zeros += int((outs[0][3] == 0).sum())
    assert zeros > 0


def _numpy_grid(path, n: int) -> np.ndarray:
    """make_grid without the kernel (numpy's way, the reference)."""
    from speedopt.timing import grid as grid_module

    lib = kernel.load_kernel()
    kernel.KERNEL.loaded[:] = [None]
    try:
        assert grid_module.load_kernel() is None
        return make_grid(path, n)
    finally:
        kernel.KERNEL.loaded[:] = [lib]


def test_grid_in_c_is_numpys():
    """make_grid with its arithmetic in the kernel (the union, the turns' extra points, the merge to
    the grid resolution) equals numpy's bit for bit: on random zig-zags with sharp corners (many
    points added inside turns), sub-paths of them (hints, ends near breakpoints), an A-only move
    (no tip direction: no points there), a path far shorter than the resolution and grids from
    2 to 2000 points."""
    from speedopt.paths.subpath import SubPath

    rng = np.random.default_rng(17)
    paths = [blend_corners(_zigzag_moves(rng, int(rng.integers(3, 12))), float(rng.uniform(0.005, 0.05)) * 1e-3)
             for _ in range(6)]
    text = ["G90", "G21", "G1 X0 Y0 Z20 F3000", "G1 X10 Y0 Z20", "G1 X10 Y10 Z20", "G1 A5", "G1 X0 Y10 Z20"]
    paths.append(blend_corners([m for m in parse_gcode(text) if isinstance(m, Move)][1:], 0.02e-3))
    paths.append(paper_helix())
    for p in list(paths):
        length = p.length
        for _ in range(3):
            a, b = np.sort(rng.uniform(0.0, length, 2))
            paths.append(SubPath(p, a, b, rng.uniform(0.0, b - a, 4)))
        bp = p.breakpoints()
        if len(bp) > 2:  # a view ending a hair after a breakpoint, and one far shorter than the resolution
            paths.append(SubPath(p, 0.0, float(bp[1]) + 3e-10))
            paths.append(SubPath(p, float(bp[1]), float(bp[1]) + 4e-10))
    compared = added = 0
    for p in paths:
        for n in (2, 3, 17, 300, 2000):
            ours, theirs = make_grid(p, n), _numpy_grid(p, n)
            assert ours.shape == theirs.shape
            assert np.array_equal(ours.view(np.int64), theirs.view(np.int64))
            compared += 1
            added += len(theirs) > n + len(p.breakpoints())
    assert compared >= 100 and added >= 10  # (turns refined on many of them)


def test_estimated_profile_in_one_call_is_the_steps_one_by_one(machine, monkeypatch):
    """topp_profile's solve at the estimate's tangent points in one kernel call (the passes, then
    sd**2, rest points set to 0, the NaN and still-interval checks) gives the same x bit for bit as
    the steps one by one, with forced stops and moving ends, and the same error where the limits
    are infeasible."""
    rng = np.random.default_rng(23)
    base = default_limits(machine)
    cases = []
    for trial in range(8):
        path = blend_corners(_zigzag_moves(rng, 7), float(rng.uniform(0.005, 0.05)) * 1e-3)
        bp = path.breakpoints()
        stops = bp[1:-1][rng.random(len(bp) - 2) < 0.3] if trial % 2 else None
        scale = rng.uniform(0.3, 1.5, 4)
        if trial == 7:
            scale[0] = 0.01  # a force limit below gravity's: infeasible at rest
        limits = replace(base, force=base.force * scale[0], power=base.power * scale[1],
                         velocity=base.velocity * scale[2], acceleration=base.acceleration * scale[3])
        cases.append((path, limits, (0.0, 0.02 * (trial % 3)), stops))

    def run(path, limits, ends, stops):
        try:
            return topp_profile(path, machine, limits, 200, *ends, max_rounds=1, estimate_start=True, stops=stops)[1]
        except InfeasibleError as exc:
            return str(exc)

    monkeypatch.setattr(topp, "FUSED_WINDOW", False)  # (test_window_in_one_call_is_the_steps_one_by_one)
    ours = [run(*c) for c in cases]
    monkeypatch.setattr(topp, "_estimated_profile", lambda *args: None)
    theirs = [run(*c) for c in cases]
    for a, b in zip(ours, theirs, strict=True):
        assert type(a) is type(b)
        assert a == b if isinstance(a, str) else np.array_equal(a.view(np.int64), b.view(np.int64))
    assert sum(isinstance(a, np.ndarray) for a in ours) >= 5 and isinstance(ours[7], str)


def test_window_in_one_call_is_the_steps_one_by_one(machine, monkeypatch):
    """A window's solve in one kernel call (topp._window_profile: the set-up, the left rows, the
    estimate and the passes) gives topp_profile the same x bit for bit as the steps one by one, and
    the same error: random zig-zags with forced stops, moving ends, speed caps, binding and idle
    power limits, no force limit, a path with one join (one left side: the steps), infeasible
    limits, a frictionless machine without a power limit (no rounds: the steps); and the
    fixture's windows (the re-timed G-code and report)."""
    rng = np.random.default_rng(29)
    base = default_limits(machine)
    fr = machine.friction
    frictionless = replace(machine, friction=replace(fr, coulomb=0.0, normal_coefficient=0.0, viscous=0.0))
    cases = []
    for trial in range(12):
        path = blend_corners(_zigzag_moves(rng, 7 if trial != 9 else 2), float(rng.uniform(0.005, 0.05)) * 1e-3)
        bp = path.breakpoints()
        stops = bp[1:-1][rng.random(len(bp) - 2) < 0.3] if trial % 2 else None
        scale = rng.uniform(0.3, 1.5, 4)
        if trial == 7:
            scale[0] = 0.01  # a force limit below gravity's: infeasible at rest
        power = base.power * (0.02 if trial % 3 == 0 else scale[1])  # (a third binding hard)
        limits = replace(base, force=None if trial == 5 else base.force * scale[0], power=power,
                         velocity=base.velocity * scale[2], acceleration=base.acceleration * scale[3])
        if trial == 11:
            limits = replace(limits, power=None)
        n = 200 if trial != 9 else 12
        s = make_grid(path, n)
        xcap = rng.uniform(0.001, 0.05, len(s)) if trial % 4 == 2 else None
        cases.append((path, frictionless if trial == 11 else machine, limits, n, (0.0, 0.02 * (trial % 3)), stops,
                      xcap, s))

    def run(path, m, limits, n, ends, stops, xcap, s):
        try:
            return topp_profile(path, m, limits, n, *ends, max_rounds=1, estimate_start=True, stops=stops, xcap=xcap,
                                s=s)[1]
        except InfeasibleError as exc:
            return str(exc)

    calls = []
    window = topp._window_profile
    monkeypatch.setattr(topp, "_window_profile", lambda *args: calls.append(window(*args)) or calls[-1])
    ours = [run(*c) for c in cases]
    monkeypatch.setattr(topp, "FUSED_WINDOW", False)
    theirs = [run(*c) for c in cases]
    for a, b in zip(ours, theirs, strict=True):
        assert type(a) is type(b)
        assert a == b if isinstance(a, str) else np.array_equal(a.view(np.int64), b.view(np.int64))
    assert sum(x is not None for x in calls) >= 6 and isinstance(ours[7], str)
    assert sum(isinstance(a, np.ndarray) for a in ours) >= 8
    lines = read_lines(DATA / "box-20mm.gcode")[:400]
    monkeypatch.setattr(topp, "FUSED_WINDOW", True)
    fused = retime_gcode(lines, file="box-20mm.gcode")
    monkeypatch.setattr(topp, "FUSED_WINDOW", False)
    steps = retime_gcode(lines, file="box-20mm.gcode")
    assert fused[0] == steps[0]
    ours, theirs = fused[1].as_json(), steps[1].as_json()
    assert ours == theirs


def test_grid_setup_in_c_is_numpys(machine):
    """The joins and left points of path_grid_sides, and topp_profile's bounds on x, reversal flags,
    redo, left rows and power flags in C (grid_sides, grid_setup) equal numpy's bit for bit: random
    zig-zags with forced stops and speed caps, limits with and without a velocity, power or force
    limit, drives reversing."""
    from dataclasses import fields as dataclass_fields

    from speedopt.timing import grid as grid_module

    rng = np.random.default_rng(29)
    base = default_limits(machine)
    variants = [base, replace(base, velocity=None), replace(base, power=None), replace(base, force=None),
                replace(base, power=base.power * 0.05)]
    lib = kernel.load_kernel()
    compared = 0
    for trial in range(10):
        path = blend_corners(_zigzag_moves(rng, int(rng.integers(3, 9))), float(rng.uniform(0.005, 0.05)) * 1e-3)
        s = make_grid(path, int(rng.integers(20, 300)))
        ours = grid_module.path_grid_sides(path, machine, s)
        kernel.KERNEL.loaded[:] = [None]
        try:
            theirs = grid_module.path_grid_sides(path, machine, s)
        finally:
            kernel.KERNEL.loaded[:] = [lib]
        assert np.array_equal(ours[2], theirs[2]) and len(ours[2]) > 0
        for a, b in zip(ours[:2], theirs[:2], strict=True):
            for f in dataclass_fields(PathGrid):
                assert np.array_equal(getattr(a, f.name), getattr(b, f.name)), f.name
        grid, both, jumps = ours
        n = grid.n
        at = np.unique(rng.integers(0, n, int(rng.integers(0, 4))))
        xcap = rng.uniform(0.001, 0.05, n) if trial % 2 else None
        for limits in variants:
            setup = topp._compiled_setup(lib, grid, both, jumps, limits, xcap, at)
            assert setup is not None
            xbound, rev_right, rev_left, redo, rows, live_right, live_left = setup
            xb_ref, right, left, redo_ref = topp._setup(grid, both, jumps, machine, limits, xcap, at)
            assert np.array_equal(xbound.view(np.int64), xb_ref.view(np.int64))
            assert np.array_equal(redo, redo_ref)
            assert np.array_equal(rev_right, right.reversals) and np.array_equal(rev_left, left.reversals)
            assert np.array_equal(live_right, right._live) and np.array_equal(live_left, left._live)
            left_sub = grid_module.left_rows(grid, both, jumps, redo, rows)
            for f in dataclass_fields(PathGrid):
                mine, ref = getattr(left_sub, f.name), getattr(left.grid, f.name)
                assert (mine is None and ref is None) or np.array_equal(mine, ref), f.name
            compared += 1
    assert compared == 50


def test_rest_points_in_c_are_numpys():
    """topp_profile's stop indices and rest points in C (grid_rests) equal _stop_indices' and the
    ends', and are not taken (None: numpy's way) where rest_midpoints would add points or a stop is
    off the grid (numpy raises there)."""
    from speedopt.timing.grid import rest_midpoints

    rng = np.random.default_rng(31)
    taken = declined = 0
    for trial in range(300):
        n = int(rng.integers(1, 40))
        s = np.cumsum(rng.uniform(1e-9, 1e-3, n)) - 1e-9
        pick = rng.integers(0, n, int(rng.integers(0, 5)))
        stops = s[pick] + rng.choice([0.0, 1e-9, -1.5e-9, 3e-9], len(pick)) if trial % 7 else None
        ends = (float(rng.choice([0.0, 0.1])), float(rng.choice([0.0, 0.1])))
        got = topp._compiled_rests(kernel.load_kernel(), s, stops, *ends)
        try:
            at = topp._stop_indices(s, stops)
        except Exception:
            assert got is None
            declined += 1
            continue
        idx = [i for i, sd in ((0, ends[0]), (n - 1, ends[1])) if sd == 0.0]
        rest = np.concatenate((at, np.array(idx, dtype=int)))
        if len(rest_midpoints(s, rest.astype(int))) > n:
            assert got is None
            declined += 1
            continue
        assert got is not None
        assert np.array_equal(got[0], at) and np.array_equal(got[1], rest)
        taken += 1
    assert taken > 100 and declined > 20


def test_region_test_in_c_is_contains_tips(machine):
    """The reachability check's region test in C (statics._first_outside) names the first tip
    Workspace.contains_tip rejects: random tips around the region's bounds, some exactly on them
    (with the tolerance), NaN ones, and all inside."""
    from speedopt.timing import statics

    ws = machine.workspace
    rng = np.random.default_rng(37)
    edges = [ws.radius + 1e-9, ws.z_min - 1e-9, ws.z_max + 1e-9, np.radians(ws.theta_max_deg) + 1e-9]
    for trial in range(400):
        n = int(rng.integers(1, 30))
        r = ws.radius * rng.uniform(0.0, 1.0 + 2e-9 if trial % 3 else 0.99, n)
        phi = rng.uniform(0.0, 2 * np.pi, n)
        z = rng.uniform(ws.z_min - (1e-9 if trial % 3 else 0.0), ws.z_max + (1e-9 if trial % 3 else 0.0), n)
        theta = np.radians(ws.theta_max_deg) * rng.uniform(-1.0 - 1e-8, 1.0 + 1e-8, n) * (trial % 3 != 0)
        tips = np.column_stack([r * np.cos(phi), r * np.sin(phi), z, theta])
        if trial % 5 == 1:
            tips[rng.integers(n), rng.integers(4)] = np.nan
        if trial % 7 == 2:  # exactly on an edge
            tips[rng.integers(n)] = [edges[0], 0.0, edges[2], -edges[3]]
        bad = (~ws.contains_tip(tips[:, :3], tips[:, 3])).nonzero()[0]
        assert statics._first_outside(machine, np.ascontiguousarray(tips)) == (int(bad[0]) if len(bad) else -1)
