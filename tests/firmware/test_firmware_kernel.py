"""The compiled look-ahead loops against the Python they mirror (bit for bit)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from speedopt.firmware.encode import ChainEncoder
from speedopt.firmware.kernel import load_kernel
from speedopt.firmware.klipper import KlipperSettings, moves_from_items, plan
from speedopt.gcode import parse_gcode
from speedopt.machine import load_machine

DATA = Path(__file__).parents[1] / "data"

pytestmark = pytest.mark.skipif(load_kernel() is None, reason="no C compiler: the Python loops are the only ones")


def test_compiled_profile_is_the_python_one():
    """The encoder's plan of Klipper's look-ahead (carried rows, chain starts, free or stopping
    ends, rows that cannot change speed) on random rows: the same floats."""
    rng = np.random.default_rng(0)
    cases = 0
    for _ in range(1500):
        n = int(rng.integers(1, 60))
        cap = rng.uniform(0, 1e6, n) * (rng.random(n) > 0.1)
        delta = rng.uniform(0, 2e5, n) * (rng.random(n) > 0.2)
        top = rng.uniform(1e3, 2e6, n)
        restart = rng.random(n) < 0.1
        base = int(rng.integers(0, min(2, n)))
        if n <= base:
            continue
        carry = float(rng.uniform(0, 1e6))
        for final in (False, True):
            for free in (False, True):
                compiled = ChainEncoder._klipper_profile(cap, delta, top, restart, base, carry, final, free)
                python = ChainEncoder._klipper_profile(cap, delta, top, restart, base, carry, final, free,
                                                       kernel=False)
                for a, b in zip(compiled, python, strict=True):
                    np.testing.assert_array_equal(a, b)
                cases += 1
    assert cases > 4000


@pytest.mark.parametrize("lookahead", ["current", "legacy"])
@pytest.mark.parametrize("name", ["box-20mm.gcode", "repro/relative-mode-position-drift.gcode"])
def test_compiled_flush_plans_as_python(monkeypatch, name, lookahead):
    """Klipper's plan of a slicer file with the compiled junction recurrence and flush and with the
    Python ones: identical (the legacy look-ahead has only the recurrence compiled)."""
    lines = (DATA / name).read_text().splitlines()
    table = moves_from_items(parse_gcode(lines, name), KlipperSettings(max_velocity=5000, lookahead=lookahead))
    if name == "box-20mm.gcode":  # junctions with extrude-only moves (NaN caps) among them
        assert (~plan(table).kinematic).any()
    compiled = plan(table)
    monkeypatch.setenv("SPEEDOPT_FIRMWARE_KERNEL", "0")
    python = plan(table)
    for key in ("max_start_v2", "start_v", "cruise_v", "end_v", "accel_t", "cruise_t", "decel_t"):
        np.testing.assert_array_equal(getattr(compiled, key), getattr(python, key))


def test_compiled_level_plan_is_the_python_one():
    """The end pieces' level plan on random rows (carried rows, chain starts, rows that must
    cruise, free or stopping ends): the same floats."""
    rng = np.random.default_rng(1)
    for _ in range(1500):
        n = int(rng.integers(1, 50))
        base = int(rng.integers(0, min(2, n)))
        if n <= base:
            continue
        cap, top = rng.uniform(0, 1e6, n), rng.uniform(1e3, 2e6, n)
        delta = rng.uniform(0, 2e5, n) * (rng.random(n) > 0.3)
        restart, carry = rng.random(n) < 0.1, float(rng.uniform(0, 1e6))
        for final in (False, True):
            np.testing.assert_array_equal(
                ChainEncoder._level_plan(cap, delta, top, restart, base, carry, final),
                ChainEncoder._level_plan(cap, delta, top, restart, base, carry, final, kernel=False))


def _random_rows(rng: np.random.Generator, n: int) -> dict[str, np.ndarray]:
    """Rows as the encoder writes them: mm positions at 3 decimals, with repeats (extrude-only
    rows), pure retractions, retracting moves, straight runs and reversals among them."""
    xyz = np.round(np.cumsum(rng.normal(0, 2, (n + 1, 3)) * (rng.random((n + 1, 1)) > 0.15), axis=0), 3)
    repeat = np.flatnonzero(rng.random(n) < 0.1) + 1
    xyz[repeat] = xyz[repeat - 1]  # no XYZ motion: extrude-only rows
    straight = np.flatnonzero(rng.random(n) < 0.15) + 1
    xyz[straight[straight < n]] = 2 * xyz[straight[straight < n] - 1] - xyz[np.maximum(straight[straight < n] - 2, 0)]
    de = rng.uniform(0, 0.2, n + 1) * (rng.random(n + 1) > 0.1) - (rng.random(n + 1) < 0.1) * rng.uniform(0, 2)
    e = np.cumsum(de)
    return {"xyz_start": xyz[:-1], "xyz": xyz[1:], "e_start": e[:-1], "e_end": e[1:]}


def test_compiled_junction_table_is_the_planners():
    """The encoder's junction caps, move set-up and cruise caps by the compiled loop and by the
    planner's own numpy functions (extrude-only rows, retractions, straight joins, reversals, the
    extruder's limits binding or not): the same floats, NaN where the planner has NaN."""
    rng = np.random.default_rng(3)
    cases = 0
    for _ in range(400):
        n = int(rng.integers(1, 80))
        rows = _random_rows(rng, n)
        feed = rng.uniform(60.0, 3e4, n)
        accel = rng.uniform(50.0, 5e4, n)
        printer = KlipperSettings(max_velocity=float(rng.choice([300.0, 5000.0])),
                                  max_extrude_only_velocity=float(rng.choice([1.0, 50.0, 1e4])),
                                  max_extrude_only_accel=float(rng.choice([10.0, 1e3, 1e6])))
        encoder = ChainEncoder(load_machine(), load_machine().limits, 2e-5, printer=printer)
        compiled = encoder._junctions(rows | {"restart": np.zeros(n, bool)}, feed, accel)
        python = encoder._junctions(rows | {"restart": np.zeros(n, bool)}, feed, accel, kernel=False)
        for a, b in zip(compiled, python, strict=True):
            np.testing.assert_array_equal(a, b)
        cases += n
    assert cases > 10000


def test_compiled_bands_pieces_and_rounds_are_the_numpy_ones(monkeypatch):
    """The collinear cuts of long lines, the pieces of cut lines (end pieces, middle pieces, E
    fractions, written points, F and accelerations), a release's rows (E, start points, restarts,
    motion) and its rounds (levels, Klipper's plans, the checks and what they mend) by the
    compiled loops and by numpy, on every cut and
    release of the box fixture's first layers and of a square with sharp corners: the same bytes."""
    from speedopt.firmware import encode
    from speedopt.retime import RetimeOptions, retime_gcode

    compared = []
    pieces = encode.ChainEncoder._pieces

    def both(self, *args, kernel=True):
        table, bounds = pieces(self, *args)
        ref_table, ref_bounds = pieces(self, *args, kernel=False)
        assert bounds == ref_bounds
        for key, ref in ref_table.items():
            got = table[key]
            assert got.dtype == ref.dtype and got.shape == ref.shape and got.tobytes() == ref.tobytes(), key
        compared.append(len(table["kind"]))
        return table, bounds

    rounds = encode.ChainEncoder._rounds

    def both_rounds(self, *args, kernel=True):
        got = rounds(self, *args)
        for a, b in zip(got, rounds(self, *args, kernel=False), strict=True):
            assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()
        compared_rounds.append(len(got[0]))
        loads = args[-1]  # (the rows' loads: read from their sources by the kernel, joined by the reference)
        sourced.append(len(loads.sources))
        return got

    band_split = encode.band_split

    def both_bands(*args, kernel=True):
        got = band_split(*args)
        for a, b in zip(got, band_split(*args, kernel=False), strict=True):
            assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()
        compared_bands.append(len(got[0]) > len(args[2]))
        return got

    rows_of = encode.ChainEncoder._rows

    def both_rows(self, kernel=True):
        ref, ref_base = self._rows_numpy()
        counts, self._counts = self._counts, None
        got, base = rows_of(self)
        assert base == ref_base and self._counts.tobytes() == counts.tobytes() and set(got) == set(ref)
        for key, want in ref.items():
            have = got[key]
            assert have.dtype == want.dtype and have.shape == want.shape and have.tobytes() == want.tobytes(), key
        compared_rows.append(int(got["restart"].sum()))
        return got, base

    compared_rounds, compared_bands, compared_rows, sourced = [], [], [], []
    monkeypatch.setattr(encode.ChainEncoder, "_rows", both_rows)
    monkeypatch.setattr(encode.ChainEncoder, "_group", encode.ChainEncoder._group_numpy)  # (band_split's user)
    monkeypatch.setattr(encode, "band_split", both_bands)
    monkeypatch.setattr(encode.ChainEncoder, "_pieces", both)
    monkeypatch.setattr(encode.ChainEncoder, "_rounds", both_rounds)
    square = ["G21", "G90", "M82", "G92 E0", "G1 X-10 Y-10 Z0.3 F6000", "G1 X10 Y-10 E1 F1800", "G1 X10 Y10 E2",
              "G1 X-10 Y10 E3", "G1 X-10 Y-9 E3.05", "G1 X0 Y0 F6000"]
    lines = (DATA / "box-20mm.gcode").read_text().splitlines()[:1200]
    for source in (square, lines):
        retime_gcode(source, options=RetimeOptions(firmware="klipper", jobs=1))
    assert len(compared) > 10 and sum(compared) > 2000
    assert len(compared_rounds) > 10 and sum(compared_bands) > 5
    assert sum(sources > 1 for sources in sourced) >= 2  # (rows from several tables; see also below)
    assert len(compared_rows) > 10 and sum(compared_rows) > 10  # (chain starts among them)


def _random_loads(machine, rng: np.random.Generator, n: int, lengths=(1e-4, 1e-3, 5e-3, 2e-2)):
    """Loads of ``n`` random lines in the printable region, of the ``lengths`` (m; from 1 mm on
    with inner points)."""
    from speedopt.firmware import encode

    p0 = np.array([0.0, 0.0, 0.05, 0.0]) + rng.uniform(-0.04, 0.04, (n, 4)) * [1, 1, 0.5, 0]
    d = rng.normal(size=(n, 4)) * [1, 1, 0.3, 0]
    d /= np.linalg.norm(d[:, :3], axis=1)[:, None]
    p1 = p0 + d * rng.choice(lengths, n)[:, None]
    return encode._LineLoads(machine, machine.limits, p0, p1)


def test_compiled_rounds_read_the_rows_loads_where_they_are():
    """A release's rounds with the rows' loads in several tables (two cut batches, lines picked
    with repeats, and lines evaluated for the release) by the compiled loop, which reads each row's
    line in its own table, and by the reference on the tables joined: the same bytes, with lines
    found to break a limit (and mended) and lines that hold among them."""
    from speedopt.firmware import encode

    machine = load_machine()
    rng = np.random.default_rng(11)
    encoder = ChainEncoder(machine, machine.limits, 2e-5)
    batches = [_random_loads(machine, rng, 30), _random_loads(machine, rng, 12, (1e-4, 5e-4))]  # (no inner points)
    assert len(batches[0].extra) and not len(batches[1].extra)
    mended = held = compiled = 0
    for _ in range(120):
        n = int(rng.integers(2, 60))
        r = _random_rows(rng, n)
        r["feed"] = rng.uniform(600.0, 3e4, n)
        accel = np.floor(rng.uniform(500.0, 6e4, n))
        r["accel_two"] = np.floor(accel * rng.uniform(0.2, 1.0, n))
        r["restart"] = rng.random(n) < 0.05
        kind = rng.choice([0, encode.END, encode.MONO], n, p=[0.7, 0.2, 0.1])
        kind[[0, -1]] = 0  # (a middle piece has a neighbour on either side)
        base = int(rng.integers(0, 2))
        maybe = ((kind != encode.END) & (accel > r["accel_two"]) & (np.arange(n) >= base)).nonzero()[0]
        which = rng.integers(0, 3, len(maybe))  # batch 0, batch 1, or evaluated here
        uses = [(which == b).nonzero()[0] for b in range(2)]
        uses = [(b, use) for b, use in zip(batches, uses, strict=True) if len(use)]
        fresh = (which == 2).nonzero()[0]
        slot, used, lines, before = np.full(n, -1), [], [], 0  # (slot: the line among all the sources' lines)
        for loads, use in uses:
            line = rng.integers(0, loads.n, len(use))
            slot[maybe[use]] = before + line
            used.append(loads)
            lines.append(line)
            before += loads.n
        if len(fresh):
            slot[maybe[fresh]] = before + np.arange(len(fresh))
            used.append(_random_loads(machine, rng, len(fresh), (1e-4, 2e-2) if rng.random() < 0.7 else (1e-4,)))
        row_loads = encode._RowLoads(used, slot, lines, [use for _, use in uses], fresh, maybe, machine,
                                     machine.limits)
        args = (r, kind, accel, base, bool(rng.random() < 0.5), float(rng.uniform(0, 1e5)), float(rng.uniform(0, 1e5)))
        got = encoder._rounds_compiled(load_kernel(), *args, row_loads)  # (None: the caps alone do not decide)
        want = encoder._rounds(*args, row_loads, kernel=False)
        if got is None:
            continue
        compiled += 1
        for a, b in zip(got, want, strict=True):
            assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()
        checked = (kind != encode.END) & (accel > r["accel_two"]) & (np.arange(n) >= base)
        mended += int((checked & (got[1] == r["accel_two"])).sum())
        held += int((checked & (got[1] == accel)).sum())
    assert compiled > 100 and mended > 100 and held > 50


def test_compiled_line_speeds_are_numpys():
    """The profile's peak, lowest and end speeds along lines by the compiled loop and by numpy
    (lines outside the profile, on its samples, without length, in order or not; repeated
    samples; stops): the same bytes (the compiled loop hands back where numpy's order could show,
    zeros compared)."""
    from speedopt.firmware import encode

    rng = np.random.default_rng(4)
    answered = 0
    for _ in range(2000):
        k = int(rng.integers(2, 80))
        S = np.sort(rng.uniform(0, 0.1, k))
        if rng.random() < 0.2:
            j = rng.integers(0, k - 1)
            S[j + 1] = S[j]
        V = rng.uniform(0, 1, k) * (rng.random(k) > 0.02)
        n = int(rng.integers(1, 40))
        s0 = rng.uniform(-0.01, 0.11, n)
        s0[: n // 2] = S[rng.integers(0, k, n // 2)]
        if rng.random() < 0.5:  # in order along the profile, as a group's lines are (searched from the one before)
            s0.sort()
        s1 = s0 + rng.uniform(0, 0.05, n) * (rng.random(n) > 0.1)
        got, ref = encode.line_speeds(S, V, s0, s1), encode.line_speeds(S, V, s0, s1, kernel=False)
        assert all(a.tobytes() == b.tobytes() for a, b in zip(got, ref, strict=True))
        out = np.empty((4, n))
        answered += load_kernel().line_speeds(n, s0, s1, k, S, V, *out) == 0
    assert answered > 1000


def test_compiled_written_points_are_numpys():
    """Tip points rounded as the file writes them (0.001 mm, 0.001 deg, after G-code offsets) by the
    compiled loop and by numpy: the same bytes (zeros of both signs among them)."""
    machine = load_machine()
    rng = np.random.default_rng(2)
    for offset in ((0.0, 0.0, 0.0), (0.1, -0.05, 0.002)):
        encoder = ChainEncoder(machine, machine.limits, 2e-5, gcode_offset=offset)
        for _ in range(50):
            p = rng.normal(size=(int(rng.integers(1, 300)), 4)) * rng.choice([1e-3, 0.05, 1.0])
            p[rng.random(p.shape) < 0.05] = -0.0
            assert encoder._written(p).tobytes() == encoder._written(p, kernel=False).tobytes()


def _same_lines(got: list, ref: list) -> None:
    """Groups of timed moves (``_Moves``), move by move: the same lines, the same bytes."""
    from speedopt.firmware import encode

    assert len(got) == len(ref)
    for g, r in zip(got, ref, strict=True):
        assert g.bounds.tobytes() == r.bounds.tobytes() and g.top.tobytes() == r.top.tobytes()
    got, ref = [m for g in got for m in g.views()], [m for g in ref for m in g.views()]
    assert len(got) == len(ref)
    for m, r in zip(got, ref, strict=True):
        assert (m.line, m.restart, m.length, m.top, m.count) == (r.line, r.restart, r.length, r.top, r.count)
        for key in encode._LINE_COLUMNS:
            assert getattr(m, key).tobytes() == getattr(r, key).tobytes(), key


def test_compiled_group_lines_are_numpys(monkeypatch):
    """The written lines of every group of timed moves (vertices, side cuts at moves' ends on the
    blends, restarts, band splits, end points as written, speeds, written lengths, and which
    points lie on the blends) by the compiled calls and by numpy, on the box fixture's first
    layers, a square and an arc, and on a path cut into short moves (some ending on a blend's side without a vertex of
    their own): the same bytes, and the same point left for the next group."""
    from speedopt.firmware import encode
    from speedopt.retime import RetimeOptions, retime_gcode

    group = encode.ChainEncoder._group
    compared, groups, arcs = [], [], []

    def both(self, moves):
        before = (self.last_s, self.last_p, self.last_turn, len(self.pending))
        group(self, moves)
        got = self.pending[before[3]:]
        after = (self.last_s, self.last_p, self.last_turn)
        kept, self.pending = self.pending, []
        self.last_s, self.last_p, self.last_turn = before[:3]
        self._group_numpy(moves)
        ref, self.pending = self.pending, kept
        assert (self.last_s, self.last_turn) == (after[0], after[2])
        assert np.asarray(self.last_p).tobytes() == np.asarray(after[1]).tobytes()
        self.last_s, self.last_p, self.last_turn = after
        _same_lines(got, ref)
        compared.append(sum(m.count for g in got for m in g.views()))
        # which points lie on the blends: at the moves' ends, at and about the breakpoints, and along
        path, offset = moves[0][5][:2]
        bp = path.breakpoints()
        probe = np.concatenate([[g[2] - offset for g in moves], bp, *(bp + d for d in (-2e-12, -1e-12, 1e-12, 2e-12)),
                                np.linspace(-1e-3, path.length + 1e-3, 101)])
        arcs.append(encode.inside_arcs(path, probe).sum())
        assert (encode.inside_arcs(path, probe) == encode.inside_arcs(path, probe, kernel=False)).all()
        groups.append((self, moves))

    band_split, cut = encode.band_split, []

    def counted(*args, **kwargs):
        out = band_split(*args, **kwargs)
        cut.append(len(out[0]) > len(args[2]))
        return out

    monkeypatch.setattr(encode, "band_split", counted)  # (called by the numpy code)
    monkeypatch.setattr(encode.ChainEncoder, "_group", both)
    square = ["G21", "G90", "M82", "G92 E0", "G1 X-10 Y-10 Z0.3 F6000", "G1 X10 Y-10 E1 F1800", "G1 X10 Y10 E2",
              "G1 X-10 Y10 E3", "G1 X-10 Y-9 E3.05", "G2 X-9 Y-10 I1 J0 E3.1", "G1 X0 Y0 F6000"]
    lines = (DATA / "box-20mm.gcode").read_text().splitlines()[:1200]
    for source in (square, lines):
        retime_gcode(source, options=RetimeOptions(firmware="klipper", jobs=1))
    assert len(compared) > 10 and sum(compared) > 2000 and sum(arcs) > 1000 and sum(cut) > 5
    # The group with the most vertices cut into short moves: between its vertices at a quarter and
    # a half of their distance (a move on a blend's side without a vertex), and at its own ends.
    encoder, moves = max(groups, key=lambda g: len(g[1][0][5][2]))
    path, offset, vs = moves[0][5][:3]
    a0, b0 = moves[0][1], moves[-1][2]
    inner = vs[(vs > a0) & (vs < b0)]
    step = np.diff(inner)
    ends = np.unique(np.concatenate([[a0, b0], [m[2] for m in moves], inner[:-1] + 0.25 * step,
                                     inner[:-1] + 0.5 * step]))
    short = [(k, float(x), float(y), 0.01, 0.001, *moves[0][5:]) for k, (x, y) in enumerate(zip(ends[:-1], ends[1:]))]
    b = ends[1:]
    hi = vs.searchsorted(b + encode.VERTEX_EPS, "right")
    side_only = encode.inside_arcs(path, b - offset) & (hi < len(vs)) \
        & (hi == vs.searchsorted(ends[:-1] + encode.VERTEX_EPS, "right"))
    assert side_only.sum() > 10
    for last in (None, (float(moves[0][1]), moves[0][5][3][0], 0.3)):
        runs = []
        for name in ("_group", "_group_numpy"):
            fresh = ChainEncoder(encoder.machine, encoder.limits, encoder.tolerance)
            if last is not None:
                fresh.last_s, fresh.last_p, fresh.last_turn = last
            getattr(fresh, name)(short) if name == "_group_numpy" else group(fresh, short)
            runs.append(fresh)
        _same_lines(runs[0].pending, runs[1].pending)
        assert (runs[0].last_s, runs[0].last_turn) == (runs[1].last_s, runs[1].last_turn)
        assert runs[0].last_p.tobytes() == np.asarray(runs[1].last_p).tobytes()
