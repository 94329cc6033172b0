"""Feed maths: move lengths as the printer measures them, and a timed move cut into F pieces.

A timing entry of a move is ``[(fraction_of_move_end, F mm/min), ...]`` (the last fraction is
1.0): the writer emits one G-code line per piece.  Positions along a timed path are SI (m); the
feeds are mm/min, because they are written to G-code as they are.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import replace
from itertools import repeat
from operator import attrgetter, is_not
from typing import TYPE_CHECKING

import numpy as np

from ..gcode.reader import Move
from ..paths.geometry import arc_shape

if TYPE_CHECKING:
    from .options import PieceRule

FeedPieces = list[tuple[float, float]]  # [(fraction of the move at the piece's end, F mm/min)]
FAST_FEED = 6e5  # mm/min written for a piece that takes no time (a rounding artefact)
TRAVEL_PROFILE_SAMPLES = 33  # samples of a travel's ruckig profile for cutting it into pieces


def move_length_mm(m: Move) -> float:
    """Length of the original move as the printer measures it for F: XYZ in mm (A in degrees if
    only A moves)."""
    if m.arc is None:
        d = math.dist(m.start, m.end)
    else:
        d = math.hypot(arc_shape(m.start, m.end, *m.arc).xy_length, m.end[2] - m.start[2])
    if d > 0:
        return d * 1e3
    return abs(math.degrees(m.theta_end - m.theta_start))


def tip_length_m(m: Move) -> float:
    """The original move's XYZ length (m); 0 for an A-only move (its F is in degrees/min)."""
    return move_length_mm(m) * 1e-3 if m.arc is not None or m.start != m.end else 0.0


_START, _END, _ARC = attrgetter("start"), attrgetter("end"), attrgetter("arc")
_POSITIVE = (0.0).__lt__


def move_lengths(moves: Sequence[Move]) -> tuple[np.ndarray, np.ndarray]:
    """:func:`move_length_mm` and :func:`tip_length_m` of many moves, the same floats: the lines'
    lengths by ``math.dist`` mapped over them (no Python frame per move); arcs and moves without
    XYZ length (few) by those functions one by one."""
    d = list(map(math.dist, map(_START, moves), map(_END, moves)))
    dist = np.array(d, dtype=float)
    length_mm = dist * 1e3
    tip_m = length_mm * 1e-3
    arcs = has_arcs(moves)
    if arcs or not all(map(_POSITIVE, d)):  # (not d > 0: NaN too, as in move_length_mm)
        odd = ~(dist > 0)
        if arcs:
            odd |= np.fromiter(map(is_not, map(_ARC, moves), repeat(None)), bool, len(moves))
        for i in odd.nonzero()[0].tolist():
            length_mm[i], tip_m[i] = move_length_mm(moves[i]), tip_length_m(moves[i])
    return length_mm, tip_m


def move_lengths_mm(moves: Sequence[Move]) -> np.ndarray:
    """:func:`move_length_mm` of many moves, the same floats (see :func:`move_lengths`)."""
    return move_lengths(moves)[0]


def line_length_sum(moves: Sequence[Move]) -> float:
    """``sum(math.dist(m.start, m.end) for m in moves)`` (m), the same float, mapped in C."""
    return sum(map(math.dist, map(_START, moves), map(_END, moves)))


def has_arcs(moves: Sequence[Move]) -> bool:
    """True when one of ``moves`` is an arc (G2/G3)."""
    return any(map(is_not, map(_ARC, moves), repeat(None)))


def shifted_all(moves: Sequence[Move], offset: tuple[float, float, float]) -> list[Move]:
    """:func:`shifted` of every move, in a new list (the moves themselves where ``offset`` is 0)."""
    if not any(offset):
        return list(moves)
    return [shifted(m, offset) for m in moves]


def shifted(m: Move, offset: tuple[float, float, float]) -> Move:
    """``m`` in machine coordinates: G-code coordinates plus ``offset`` (m)."""
    if not any(offset):
        return m
    ox, oy, oz = offset
    arc = None if m.arc is None else ((m.arc[0][0] + ox, m.arc[0][1] + oy), m.arc[1])
    return replace(m, start=(m.start[0] + ox, m.start[1] + oy, m.start[2] + oz),
                   end=(m.end[0] + ox, m.end[1] + oy, m.end[2] + oz), arc=arc)


def piece_cuts(a: float, b: float, s: np.ndarray, sd: np.ndarray, rule: PieceRule) -> list[float]:
    """Cut positions (m) of [a, b] on the profile ``sd(s)``: where sd changed by more than the
    rule's fraction since the last cut; the last cut is ``b``."""
    lo, hi = s.searchsorted(a, "right"), s.searchsorted(b, "left")
    cuts: list[float] = []
    if hi > lo and rule.max_pieces > 1:
        ref = float(np.interp(a, s, sd))
        last = a
        for si, vi in zip(s[lo:hi].tolist(), sd[lo:hi].tolist(), strict=True):
            if si - last >= rule.min_length and b - si >= rule.min_length and \
                    abs(vi - ref) > rule.split_fraction * max(ref, vi):
                cuts.append(si)
                last, ref = si, vi
                if len(cuts) == rule.max_pieces - 1:
                    break
    cuts.append(b)
    return cuts


def piece_cuts_many(a: np.ndarray, b: np.ndarray, s: np.ndarray, sd: np.ndarray, rule: PieceRule,
                    whole: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """:func:`piece_cuts` of several moves [a_i, b_i] (m) of one profile at once, the same cuts:
    (cut positions, the move of each), flat, in each move's order, its ``b`` last.  ``whole``
    (bool per move): moves that keep one piece (cut at ``b`` only).

    The rule is sequential (each cut moves the reference), so it runs in rounds: each finds the
    next cut of every move still cutting, over the profile points after its last cut."""
    n = len(a)
    lo, hi = s.searchsorted(a, "right"), s.searchsorted(b, "left")
    cutting = (hi > lo) & (rule.max_pieces > 1)
    if whole is not None:
        cutting &= ~whole
    ref, last, pos, count = np.interp(a, s, sd), a.astype(float), lo.copy(), np.zeros(n, int)
    found_at, found_move = [], []
    while True:
        move = (cutting & (pos < hi)).nonzero()[0]
        if not len(move):
            break
        span = hi[move] - pos[move]
        owner = np.arange(len(move)).repeat(span)
        j = pos[move][owner] + np.arange(len(owner)) - (span.cumsum() - span).repeat(span)
        si, vi = s[j], sd[j]
        r, mv = ref[move][owner], move[owner]
        hit = ((si - last[mv] >= rule.min_length) & (b[mv] - si >= rule.min_length)
                             & (np.abs(vi - r) > rule.split_fraction * np.maximum(r, vi))).nonzero()[0]
        first = hit[np.unique(owner[hit], return_index=True)[1]]  # each move's first point that cuts
        done = np.ones(len(move), bool)
        done[owner[first]] = False
        cutting[move[done]] = False
        at, who = j[first], mv[first]
        found_at.append(s[at])
        found_move.append(who)
        last[who], ref[who], pos[who] = s[at], sd[at], at + 1
        count[who] += 1
        cutting[who[count[who] >= rule.max_pieces - 1]] = False
    where = np.concatenate([*found_at, b])
    owner = np.concatenate([*found_move, np.arange(n)])
    order = np.argsort(owner, kind="stable")  # per move: its cuts in the order found, then b
    return where[order], owner[order]


def feed_pieces_many(moves: list[Move], a: np.ndarray, b: np.ndarray, cuts: np.ndarray, owner: np.ndarray,
                     times: np.ndarray) -> list[FeedPieces]:
    """:func:`feed_pieces` of several moves at once, the same entries: ``cuts`` and ``owner`` as
    :func:`piece_cuts_many` gives them, ``times`` (s) at each move's ``a`` then at its cuts, flat
    in the same order (one more per move than ``cuts``)."""
    n = len(moves)
    count = np.bincount(owner, minlength=n)
    start = count.cumsum() - count  # each move's first cut in the flat arrays
    last = start + count - 1
    length_mm = move_lengths_mm(moves)
    with np.errstate(divide="ignore", invalid="ignore"):
        f = (cuts - a[owner]) / (b[owner] - a[owner])
    f[last] = 1.0
    prev = np.concatenate([[0.0], f[:-1]])
    prev[start] = 0.0
    t_index = np.arange(len(cuts)) + owner  # the time at each cut: a move's times have its a first
    dt = times[t_index + 1] - times[t_index]
    piece_mm = (f - prev) * length_mm[owner]
    with np.errstate(divide="ignore", invalid="ignore"):
        feed = np.where(dt > 0, piece_mm / dt * 60.0, FAST_FEED)
    pairs = list(zip(f.tolist(), np.maximum(feed, 1e-9).tolist(), strict=True))
    return [pairs[x:x + k] for x, k in zip(start.tolist(), count.tolist(), strict=True)]


def travel_cuts(law, length: float, rule: PieceRule) -> list[float]:
    """Cut positions of a travel: its ruckig profile sampled densely, cut like a print move."""
    t = np.linspace(0.0, law.duration, TRAVEL_PROFILE_SAMPLES)
    s, sd, _ = law.state(t)
    s = np.maximum.accumulate(np.clip(s, 0.0, length))
    return piece_cuts(0.0, length, s, sd, rule)


def feed_pieces(m: Move, a: float, b: float, cuts: list[float], times: np.ndarray) -> FeedPieces:
    """The timing entry of a move occupying [a, b] (m) cut at ``cuts``, with ``times`` (s) at a
    and at each cut: each piece's F is its share of the original move's length over its time."""
    length_mm = move_length_mm(m)
    out, prev_f = [], 0.0
    for n, c in enumerate(cuts):
        f = 1.0 if n == len(cuts) - 1 else (c - a) / (b - a)
        dt = float(times[n + 1] - times[n])
        piece_mm = (f - prev_f) * length_mm
        feed = piece_mm / dt * 60.0 if dt > 0 else FAST_FEED
        out.append((f, max(feed, 1e-9)))
        prev_f = f
    return out
