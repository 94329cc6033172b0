"""F pieces of many moves at once (speedopt.retime.feeds) against the move-by-move rule."""

from __future__ import annotations

import numpy as np
import pytest

from speedopt.gcode import Move, parse_gcode
from speedopt.retime.feeds import feed_pieces, feed_pieces_many, piece_cuts, piece_cuts_many
from speedopt.retime.options import PieceRule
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
