"""The time line's sums and finished moves on arrays (speedopt.retime.timeline, .report) against
the move-by-move rules they replace: the same floats, bit for bit, and the same order."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from speedopt.gcode import Move, chains, read_gcode
from speedopt.paths.blend import blend_corners
from speedopt.retime.caps import SpeedCaps
from speedopt.retime.chain import EncoderCaps, encoder_for, encoder_speed_cap
from speedopt.retime.feeds import feed_pieces, piece_cuts
from speedopt.retime.options import PieceRule, RetimeOptions
from speedopt.retime.report import RetimeReport
from speedopt.retime.timeline import ARRAY_MIN_MOVES, Timeline
from speedopt.timing.laws import grid_times_at

DATA = Path(__file__).resolve().parents[1] / "data"
FEATURES = [None, "", "Perimeter", "External perimeter", "Solid infill", "unknown"]


def _moves(rng: np.random.Generator, n: int) -> list[Move]:
    """Moves whose features come in runs (as chains do) and at random, None and "" among them."""
    features, feature = [], FEATURES[0]
    for _ in range(n):
        if rng.random() < 0.3:
            feature = FEATURES[rng.integers(len(FEATURES))]
        features.append(feature)
    return [Move(i + 1, "extrude", (0.0, 0.0, 0.0), (1e-3, 0.0, 0.0), 0.0, 0.0, 0.1, 1200.0, f, None, "G1")
            for i, f in enumerate(features)]


def _report() -> RetimeReport:
    report = RetimeReport(file="t", machine="m")
    report.by_feature = {"Solid infill": 0.1, "unknown": 2.0}  # some features there before
    report.duration_s = 1.25
    return report


def _same_sums(x: RetimeReport, y: RetimeReport) -> bool:
    key = (list(x.by_feature.items()), x.duration_s)  # (items, in order: the report lists them so)
    return key == (list(y.by_feature.items()), y.duration_s) and np.float64(x.duration_s).tobytes() == \
        np.float64(y.duration_s).tobytes()


@pytest.mark.parametrize("feature", [None, "", "travel"])
@pytest.mark.parametrize("seed", range(5))
def test_times_added_at_once_are_the_sums_move_by_move(seed, feature):
    rng = np.random.default_rng(seed)
    moves = _moves(rng, 300)
    seconds = (rng.exponential(0.01, len(moves)) * 10.0 ** rng.integers(-6, 3, len(moves))).tolist()
    seconds[5], seconds[7] = 0.0, -0.0
    one, many = _report(), _report()
    for m, s in zip(moves, seconds, strict=True):
        one.add_time(feature or m.feature or "unknown", s)
    many.add_times(moves, seconds, feature)
    assert _same_sums(one, many)
    many.add_times([], [], feature)
    assert _same_sums(one, many)


class _Recorder:
    """An encoder that records what it is handed."""

    def __init__(self):
        self.added: list[tuple] = []

    def add(self, m, a, b, S, V, duration):
        self.added.append((m.line, a, b, id(S), id(V), np.float64(duration).tobytes()))

    def add_many(self, moves, a, b, S, V, durations, caps=None):
        for m, lo, hi, duration in zip(moves, a, b, durations, strict=True):
            self.add(m, lo, hi, S, V, duration)


@pytest.mark.parametrize("n", [60, ARRAY_MIN_MOVES, 5])
@pytest.mark.parametrize("seed", range(4))
def test_moves_finished_at_once_are_finished_move_by_move(seed, n):
    rng = np.random.default_rng(seed)
    S = np.cumsum(np.concatenate([[0.0], rng.uniform(1e-5, 1e-3, 400)]))
    V = np.abs(0.1 + 0.05 * np.sin(S * 300))
    V[[0, 200, -1]] = 0.0
    T = np.concatenate([[0.0], np.cumsum(2 * np.diff(S) / np.maximum(V[1:] + V[:-1], 1e-9))])
    edges = np.sort(rng.uniform(-1e-4, S[-1] + 1e-4, n + 1))  # (the ends outside the profile too)
    edges[[1, 3]] = edges[[2, 4]]  # zero-length moves
    a, b = edges[:-1].copy(), edges[1:].copy()
    b[-2] = a[-2] - 1e-5  # an interval that ends before it starts takes no time either
    moves = _moves(rng, n)
    if seed == 3:  # moves in inches keep F pieces
        moves = [replace(m, inches=True) if i % 7 == 0 else m for i, m in enumerate(moves)]
    runs = []
    for vectorised in (True, False):
        timeline = Timeline(_report(), PieceRule(), bar=None)
        encoder = _Recorder()
        if vectorised:
            timeline.finish_moves(moves, a, b, S, T, V, None, encoder)
        else:
            ends = np.column_stack([a, b]).ravel()
            timeline._finish_encoded_one_by_one(moves, a, b, S, T, V, None, encoder,
                                                grid_times_at(S, T, V, ends).reshape(-1, 2),
                                                np.interp(ends, S, T).reshape(-1, 2))
        runs.append((timeline, encoder))
    (fast, fast_encoder), (slow, slow_encoder) = runs
    assert fast_encoder.added == slow_encoder.added and len(fast_encoder.added) >= n - 3 - (n // 7 + 1) * (seed == 3)
    assert _same_sums(fast.report, slow.report)
    assert fast.entries == slow.entries and (len(fast.entries) > 0) == (seed == 3)


@pytest.mark.parametrize("seed", range(3))
def test_feed_pieces_of_moves_finished_at_once_are_each_moves_own(seed):
    rng = np.random.default_rng(seed)
    n = 50
    S = np.cumsum(np.concatenate([[0.0], rng.uniform(1e-5, 1e-3, 300)]))
    V = np.abs(0.1 + 0.08 * np.sin(S * 400))
    V[[0, -1]] = 0.0
    T = np.concatenate([[0.0], np.cumsum(2 * np.diff(S) / np.maximum(V[1:] + V[:-1], 1e-9))])
    edges = np.sort(rng.uniform(0.0, S[-1], n + 1))
    edges[5] = edges[6]
    a, b = edges[:-1], edges[1:]
    moves = _moves(rng, n)
    rule = PieceRule(split_fraction=0.05, min_length=0.2e-3, max_pieces=4)
    timeline = Timeline(_report(), rule, bar=None)
    timeline.finish_moves(moves, a, b, S, T, V, None)
    one = _report()
    for m, lo, hi in zip(moves, a, b, strict=True):
        if hi > lo:
            cuts = piece_cuts(lo, hi, S, V, rule)
            times = grid_times_at(S, T, V, np.array([lo, *cuts]))
            assert timeline.entries.pop(m.line) == feed_pieces(m, lo, hi, cuts, times)
            one.add_time(m.feature or "unknown", float(times[-1] - times[0]))
    assert not timeline.entries
    assert _same_sums(one, timeline.report)


def _records(encoder) -> list[tuple]:
    """The encoder's records, each path (its own tuple) by its place among those met."""
    paths: dict[int, int] = {}
    return [(line, a, b, e, np.float64(d).tobytes(), paths.setdefault(id(path), len(paths)), id(S), id(V), cap, per)
            for line, a, b, e, d, path, S, V, cap, per in encoder.timed]


@pytest.mark.parametrize("caps", [False, True])
@pytest.mark.parametrize("flow", [None, 15e-9])
def test_an_encoder_handed_moves_at_once_records_them_as_one_by_one(flow, caps):
    moves = max((obj for kind, obj in chains(read_gcode(DATA / "paper-cylinder-vase.gcode")) if kind == "print"),
                key=len)[:400]
    options = RetimeOptions(caps=SpeedCaps(max_flow=flow), flow_limit=flow is not None).printable(None)
    path = blend_corners(moves, options.tolerance)
    S = np.linspace(0.0, path.length, 50)
    V = np.full(50, 0.05)
    iv = path.intervals
    durations = (iv[:, 1] - iv[:, 0]).tolist()
    table = dict(zip((m.line for m in moves), (encoder_speed_cap(options.caps, m) for m in moves), strict=True))
    for parts in (1, 2):  # with two paths, the older gives way where a move ends past its valid end
        one, many = encoder_for(options, table), encoder_for(options, table)
        for encoder in (one, many):
            encoder.set_path(path, 0.0, False, float(iv[200, 0]) if parts == 2 else math.inf)
            if parts == 2:
                encoder.set_path(path, 0.0, False)
        for m, lo, hi, d in zip(moves, iv[:, 0].tolist(), iv[:, 1].tolist(), durations, strict=True):
            one.add(m, lo, hi, S, V, d)
        pairs = [table[m.line] for m in moves]
        given = ([c for c, _ in pairs], [p for _, p in pairs]) if caps else None
        for lo in range(0, len(moves), 150):
            hi = lo + 150
            many.add_many(moves[lo:hi], iv[lo:hi, 0].tolist(), iv[lo:hi, 1].tolist(), S, V, durations[lo:hi],
                          None if given is None else (given[0][lo:hi], given[1][lo:hi]))
        assert _records(many) == _records(one) and len(one.paths) == len(many.paths) == 1
        assert len({r[5] for r in _records(one)}) == parts
    assert any(r[9] > 0 for r in _records(one)) == (flow is not None)  # (flow caps bind, and record the length)


@pytest.mark.parametrize("listed", [False, True])
def test_moves_finished_at_once_hand_the_encoder_their_caps_as_one_by_one(listed):
    moves = max((obj for kind, obj in chains(read_gcode(DATA / "paper-cylinder-vase.gcode")) if kind == "print"),
                key=len)[:300]
    moves.insert(150, replace(moves[149], line=moves[149].line, start=moves[149].end))  # (zero length: left out)
    moves = [replace(m, line=k + 1) for k, m in enumerate(moves)]
    options = RetimeOptions().printable(None)  # (the machine's flow limit and Klipper's top speed)
    path = blend_corners(moves, options.tolerance)
    S = np.linspace(0.0, path.length, 80)
    V = 0.02 + 0.01 * np.sin(S * 50)
    T = np.concatenate([[0.0], np.cumsum(2 * np.diff(S) / (V[1:] + V[:-1]))])
    iv = path.intervals
    table = dict(zip((m.line for m in moves), (encoder_speed_cap(options.caps, m) for m in moves), strict=True))
    runs = []
    for at_once in (True, False):
        timeline, encoder = Timeline(_report(), PieceRule(), bar=None), encoder_for(options, table)
        encoder.set_path(path, 0.0, False)
        if at_once:
            given = table
            if listed:  # (as a chain holds them: in lists, a run of them sliced out)
                given = EncoderCaps()
                given.set(moves, [table[m.line][0] for m in moves], [table[m.line][1] for m in moves])
            timeline.finish_moves(moves, iv[:, 0], iv[:, 1], S, T, V, None, encoder, given)
        else:
            ends = np.column_stack([iv[:, 0], iv[:, 1]]).ravel()
            timeline._finish_encoded_one_by_one(moves, iv[:, 0], iv[:, 1], S, T, V, None, encoder,
                                                grid_times_at(S, T, V, ends).reshape(-1, 2),
                                                np.interp(ends, S, T).reshape(-1, 2))
        runs.append((timeline, _records(encoder)))
    (fast, fast_records), (slow, slow_records) = runs
    assert fast_records == slow_records and len(fast_records) == int((iv[:, 1] > iv[:, 0]).sum()) > 250
    assert any(r[9] > 0 for r in fast_records)  # flow caps bind
    assert _same_sums(fast.report, slow.report)
