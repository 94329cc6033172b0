"""F pieces, move lengths and speed caps of many moves at once (speedopt.retime.feeds, .caps) against the
move-by-move rules."""

from __future__ import annotations

import numpy as np
import pytest

from speedopt.gcode import Move, parse_gcode
from speedopt.retime.caps import ARRAY_MIN_MOVES, CAP_NAMES, FLOW, MAX_SPEED, SLICER_SPEED, SpeedCaps
from speedopt.retime.chain import ChainTimer, encoder_speed_cap, encoder_speed_caps
from speedopt.retime.feeds import (
    feed_pieces,
    feed_pieces_many,
    move_length_mm,
    move_lengths,
    move_lengths_mm,
    piece_cuts,
    piece_cuts_many,
    tip_length_m,
)
from speedopt.retime.options import PieceRule, RetimeOptions
from speedopt.retime.report import RetimeReport
from speedopt.retime.timeline import Timeline
from speedopt.timing.laws import grid_times_at


def _moves(n: int, rng: np.random.Generator) -> list[Move]:
    text = ["G1 X0 Y0"] + [f"G1 X{x:.3f} Y{y:.3f} E{i + 1}" for i, (x, y) in
                           enumerate(rng.uniform(-30, 30, (n, 2)))]
    return [m for m in parse_gcode(text, "t.gcode") if isinstance(m, Move)][1:]


@pytest.mark.parametrize("rule", [PieceRule(), PieceRule(split_fraction=0.05, min_length=0.2e-3, max_pieces=3),
                                  PieceRule(max_pieces=1)])
@pytest.mark.parametrize("seed", range(3))
def test_many_moves_at_once_are_the_move_by_move_pieces(rule, seed):
    rng = np.random.default_rng(seed)
    n = 40
    # a profile with speeds that rise and fall sharply, a stop and grid points of every spacing
    s = np.cumsum(np.concatenate([[0.0], rng.uniform(1e-5, 2e-3, 600)]))
    sd = np.abs(0.1 + 0.08 * np.sin(s * 400) + 0.03 * rng.normal(size=len(s)))
    sd[[0, 300, -1]] = 0.0
    t = np.concatenate([[0.0], np.cumsum(2 * np.diff(s) / np.maximum(sd[1:] + sd[:-1], 1e-9))])
    edges = np.sort(rng.uniform(0.0, s[-1], n + 1))
    edges[3] = edges[4]  # a zero-length move
    a, b = edges[:-1], edges[1:]
    whole = rng.random(n) < 0.1
    cuts, owner = piece_cuts_many(a, b, s, sd, rule, whole=whole)
    moves = _moves(n, rng)
    at = np.concatenate([a, cuts])
    times = grid_times_at(s, t, sd, at[np.argsort(np.concatenate([np.arange(n), owner]), kind="stable")])
    many = feed_pieces_many(moves, a, b, cuts, owner, times)
    split = 0
    for i in range(n):
        one = [b[i]] if whole[i] else piece_cuts(a[i], b[i], s, sd, rule)
        assert cuts[owner == i].tolist() == one
        split += len(one) > 1
        if b[i] > a[i]:
            assert many[i] == feed_pieces(moves[i], a[i], b[i], one, grid_times_at(s, t, sd, np.array([a[i], *one])))
    assert (split > 5) == (rule.max_pieces > 1)  # the rule does cut here, where it may


def _odd_moves(rng: np.random.Generator, n: int = 400) -> list[Move]:
    """Moves of every kind the caps and lengths tell apart: lines, arcs (a full circle among them),
    A-only and zero-length moves, E of every sign (NaN, infinite, signed zeros, tiny), F None,
    features kept and not."""
    features = [None, "", "External perimeter", "Perimeter", "Solid infill", "external_perimeter"]
    # (not E so small that the flow cap's denominator underflows to 0: binding raises there)
    e_values = [0.0, -0.0, -0.1, 1e-300, np.nan, np.inf, -np.inf, 0.02, 3.0]
    out = []
    for line in range(n):
        start = tuple(rng.uniform(-0.1, 0.1, 3).round(rng.integers(2, 6)).tolist())
        shape = rng.integers(0, 6)
        end = tuple(rng.uniform(-0.1, 0.1, 3).tolist())
        arc = None
        theta0, theta1 = 0.0, 0.0
        if shape == 1:  # an A-only move
            end, theta1 = start, float(rng.uniform(-3, 3))
        elif shape == 2:  # no motion (F only)
            end = start
        elif shape == 3:  # an arc about a centre (a full circle when it ends where it starts)
            centre = (start[0] + 0.01, start[1] - 0.005)
            end = start if rng.random() < 0.3 else (centre[0] + 0.005, centre[1] + 0.01, start[2])
            arc = (centre, bool(rng.random() < 0.5))
        elif shape == 4:  # nearly the same point, and signed zeros
            end = (start[0] + 1e-300, -0.0 if start[1] == 0.0 else start[1], start[2])
        e = float(e_values[rng.integers(len(e_values))]) if rng.random() < 0.5 else float(rng.uniform(0, 0.5))
        kind = "extrude" if rng.random() < 0.8 else str(rng.choice(["travel", "retract"]))
        feed = None if rng.random() < 0.1 else float(rng.uniform(60, 12000))
        out.append(Move(line + 1, kind, start, end, theta0, theta1, e, feed,
                        features[rng.integers(len(features))], arc, "G1"))
    return out


CAPS = [SpeedCaps(), SpeedCaps(max_speed=0.2), SpeedCaps(max_flow=15e-9),
        SpeedCaps(max_speed=0.05, max_flow=2e-9, filament_diameter=2.85e-3),
        SpeedCaps(keep_slicer_speeds=("external perimeter", "SolidInfill")),
        SpeedCaps(max_speed=0.1, max_flow=8e-9, keep_slicer_speeds=("Perimeter",))]


def _same(x: np.ndarray, y: list[float]) -> bool:
    """Bit for bit, NaN and signed zeros included."""
    return np.array(y, float).tobytes() == np.asarray(x, float).tobytes()


@pytest.mark.parametrize("seed", range(4))
def test_lengths_of_many_moves_are_each_moves_own(seed):
    moves = _odd_moves(np.random.default_rng(seed))
    moves += [m for m in parse_gcode(["G1 X0 Y0", "G2 X10 Y0 I5 J0 E1", "G1 X10 Y0 A30", "G1 F100",
                                      "G3 X10 Y0 I-3 J0 Z1 E2"], "t.gcode") if isinstance(m, Move)]
    lengths = move_lengths_mm(moves)
    assert _same(lengths, [move_length_mm(m) for m in moves])
    assert _same(move_lengths(moves)[1], [tip_length_m(m) for m in moves])
    assert (lengths == 0).any() and np.isfinite(lengths).all()  # (A-only and zero-length moves are there)
    assert len(move_lengths_mm([])) == 0 and len(move_lengths([])[1]) == 0


@pytest.mark.parametrize("n", [400, ARRAY_MIN_MOVES, ARRAY_MIN_MOVES - 1, 3])
@pytest.mark.parametrize("caps", CAPS)
@pytest.mark.parametrize("seed", range(3))
def test_caps_of_many_moves_are_each_moves_own(caps, seed, n):
    moves = _odd_moves(np.random.default_rng(seed))[:n]
    lengths, cap, which = caps.bindings(moves)
    one = [caps.binding(m) for m in moves]
    assert _same(lengths, [tip_length_m(m) for m in moves])
    assert _same(cap, [c for c, _ in one])
    assert [CAP_NAMES[k] for k in which.tolist()] == [w for _, w in one]
    caps_written, per_length = encoder_speed_caps((lengths, cap, which))
    assert [(c, p) for c, p in zip(caps_written, per_length, strict=True)] == \
        [encoder_speed_cap(caps, m) for m in moves]
    given = {MAX_SPEED: caps.max_speed is not None, FLOW: caps.flow is not None,
             SLICER_SPEED: bool(caps.keep_slicer_speeds)}
    if n > 100:  # each cap binds somewhere
        assert {w for _, w in one} - {None} == {name for name, on in given.items() if on}
    iv = np.column_stack([np.zeros(len(moves)), lengths * np.random.default_rng(seed).uniform(0.5, 1.2, len(moves))])
    many = caps.for_moves(moves, iv)
    if caps.active:
        assert _same(many, [caps.for_moves([m], iv[i:i + 1])[0] for i, m in enumerate(moves)])
    else:
        assert many is None


@pytest.mark.parametrize("n", [400, ARRAY_MIN_MOVES, ARRAY_MIN_MOVES - 1, 3])
@pytest.mark.parametrize("caps", CAPS)
@pytest.mark.parametrize("firmware", ["klipper", "generic"])
def test_a_chains_speed_caps_and_its_encoders_are_each_moves_own(caps, firmware, n):
    """ChainTimer.speed_caps, a few moves (in lists) or many (arrays): the timing's caps as
    SpeedCaps.for_moves gives them, and the encoder's cap of every move as encoder_speed_cap does."""
    moves = _odd_moves(np.random.default_rng(n))[:n]
    options = RetimeOptions(caps=caps, firmware=firmware, flow_limit=False)
    timer = ChainTimer(options, Timeline(RetimeReport.empty(options), PieceRule(), bar=None), None)
    for start in (0, min(2, n - 1)):
        iv = np.column_stack([np.zeros(n - start), np.random.default_rng(start).uniform(0.0, 0.05, n - start)])
        if timer.encoder is not None:
            timer.encoder_caps.set(moves[:1], [0.0], [0.0])  # (from an earlier part: dropped)
        got = timer.speed_caps(moves, iv, start)
        if not caps.active:
            assert got is None
            continue
        assert _same(got, caps.for_moves(moves[start:], iv).tolist())
        if firmware == "klipper":
            table = timer.encoder_caps
            assert list(zip(table.caps, table.lengths, strict=True)) == [encoder_speed_cap(caps, m) for m in moves]
            assert [table.get(m.line) for m in moves] == [encoder_speed_cap(caps, m) for m in moves]
            assert table.run_of(moves[1:4]) == tuple(map(list, zip(*[encoder_speed_cap(caps, m) for m in moves[1:4]])))
            assert table.run_of(moves[0:3:2]) is None and table.get(-5) is None
        else:
            assert timer.encoder is None
