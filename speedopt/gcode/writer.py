"""Write re-timed G-code: the parsed stream re-emitted with new feeds on chosen moves.

Output is in the file's own conventions (G20/G21, G90/G91, M82/M83 as in force at each move):
X/Y/Z in mm with 3 decimals (4 in inches), A in degrees with 3 decimals, E with 5 decimals and
F in mm/min with 1 decimal (in/min with 2).  A split G2/G3 arc becomes G1 pieces along the arc
(chords through points on the arc); an arc that keeps one piece stays a G2/G3 with the new F.
Lines are yielded without newlines.
"""

from __future__ import annotations

import array
import ctypes
import itertools
import math
import operator
import struct
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np

from ..numeric import CKernel
from ..paths.geometry import arc_shape
from .reader import (
    _CHECKSUM,
    _LINEAR_MOVE,
    _PLAIN_MOVE,
    _PLAIN_WORD,
    INCH_MM,
    PLAIN_MOVE_C,
    Item,
    Move,
    Passthrough,
    split_comment,
    tokenize,
)

MAX_DECIMALS = 9  # a relative remainder keeps the original's digits, up to this many
TEXT_MEMO = 1 << 16  # entries of each of a writer's number-text memos

# writer_kernel.c: its item kinds, why it stops, and the size of its X/Y/Z text slots; the output
# buffer is sized for BYTES_PER_POINT per point (typical lines; a fuller buffer grows)
ITEM_LINE, ITEM_POLYLINE, ITEM_PYTHON, ITEM_VERBATIM = 0, 1, 2, 3
STOP_END, STOP_ITEM, STOP_DECLINED, STOP_FULL = 0, 1, 2, 3
POS_SLOT, POS_NONE, POS_OTHER = 512, -1, -2
BYTES_PER_POINT = 64
DECLINED_ENOUGH = 16  # items the kernel declines in a batch before Python writes the rest (if a quarter)
_FLATTEN = itertools.chain.from_iterable
_TEXT, _ORIGIN, _E_DELTA, _RELATIVE_E, _FEED, _POINTS = (
    operator.attrgetter(name) for name in ("text", "origin", "e_delta", "relative_e", "feed", "points"))


def _declare(lib: ctypes.CDLL) -> None:
    lib.write_items.restype = ctypes.c_long
    lib.write_items.argtypes = [ctypes.c_long, ctypes.c_long, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_char_p,
                                *[ctypes.c_void_p] * 9, ctypes.c_long, *[ctypes.c_void_p] * 2]


KERNEL = CKernel(Path(__file__).with_name("writer_kernel.c"), "writer_kernel", "SPEEDOPT_WRITER_KERNEL", _declare,
                 "Python writes every item", prelude=(PLAIN_MOVE_C,))


def writer_kernel() -> ctypes.CDLL | None:
    """The compiled writer (``writer_kernel.c``) of :meth:`RetimedWriter.batch_lines`, or None: no C
    compiler, or ``SPEEDOPT_WRITER_KERNEL=0`` (then every item by :meth:`RetimedWriter.item_lines`)."""
    return KERNEL.load()


def _fmt(value: float, decimals: int) -> str:
    text = f"{value:.{decimals}f}"
    return text[1:] if text[0] == "-" and not text.strip("-0.") else text  # no "-0.000"


def _decimals(word: str, at_least: int) -> int:
    """Decimals to write a relative remainder of the G-code number ``word`` without losing any of
    its digits (the pieces before it are rounded to ``at_least``)."""
    mantissa, _, exponent = word.lower().partition("e")
    digits = len(mantissa.partition(".")[2])
    if exponent:
        digits -= int(exponent) if exponent.lstrip("+-").isdigit() else 0
    return min(MAX_DECIMALS, max(at_least, digits))


def _fmt_exact(value: float, at_least: int = 3) -> str:
    """``value`` with ``at_least`` decimals, or as many more (up to MAX_DECIMALS) as it has: a
    relative step between positions that carry the slicer's digits loses none of them."""
    text = _fmt(value, MAX_DECIMALS)
    whole, _, frac = text.partition(".")
    frac = frac.rstrip("0").ljust(at_least, "0")
    return _fmt(float(f"{whole}.{frac}"), len(frac))


def _fmt_feed(value: float, decimals: int) -> str:
    """A feed with ``decimals`` decimals, or more when that would round a tiny positive feed to 0
    (a printer ignores F0 and would keep the previous, faster feed)."""
    if decimals == 1 and 0.1 <= value < math.inf:  # (the commonest case: finite, and 0.1 or more)
        return f"{value:.1f}"
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"feed must be finite and > 0, got {value!r}")
    if value < 10.0 ** -decimals:
        decimals = min(40, decimals + 2 - math.floor(math.log10(value)))
    return f"{value:.{decimals}f}"


def _words(move: Move) -> tuple[dict[str, str], str]:
    code, comment = split_comment(move.text)
    # The words tokenize gives (G, then the rest as written), without its general steps.
    matched = move.words  # (the reader's match of this line, where it was the commonest kind)
    if matched is not None and matched.re is _LINEAR_MOVE and matched.string == code:
        g, x, y, z, e, f = matched.groups()
    else:
        linear = _LINEAR_MOVE.fullmatch(code)
        g, x, y, z, e, f = linear.groups() if linear is not None else (None,) * 6
    if g is not None:  # (the commonest line, X Y Z E F in this order: fewer steps again)
        words = {"G": g}
        if x is not None:
            words["X"] = x
        if y is not None:
            words["Y"] = y
        if z is not None:
            words["Z"] = z
        if e is not None:
            words["E"] = e
        if f is not None:
            words["F"] = f
        return words, comment
    plain = _PLAIN_MOVE.fullmatch(code)
    if plain is not None:
        words = {"G": plain.group(1)}
        words.update(_PLAIN_WORD.findall(plain.group(2)))
        return words, comment
    return {letter: value for letter, value in tokenize(code, move.line)}, comment


def _with_feed(move: Move, feed: float) -> str:
    """The move's own line with an F word added (its original modal F was displaced by ours);
    a ``*`` checksum is dropped, as it would no longer match the line."""
    code, comment = split_comment(move.text)
    code = _CHECKSUM.sub("", code)
    decimals = 2 if move.inches else 1
    text = f"{code.rstrip()} F{_fmt_feed(feed / (INCH_MM if move.inches else 1.0), decimals)}"
    return f"{text} {comment}" if comment else text


def _position(move: Move, f: float) -> tuple[float, float, float, float]:
    """Tip (mm) and A (deg) at fraction f of the original move."""
    s, e = move.start, move.end
    theta = math.degrees(move.theta_start + f * (move.theta_end - move.theta_start))
    z = s[2] + f * (e[2] - s[2])
    if move.arc is None:
        x, y = s[0] + f * (e[0] - s[0]), s[1] + f * (e[1] - s[1])
    else:
        arc = arc_shape(s, e, *move.arc)
        (cx, cy) = arc.centre
        phi = arc.phi_start + f * arc.sweep
        r = arc.r_start + f * (arc.r_end - arc.r_start)
        x, y = cx + r * math.cos(phi), cy + r * math.sin(phi)
    return x * 1e3, y * 1e3, z * 1e3, theta


def _pieces(move: Move, pieces: Sequence[tuple[float, float]],
            drift: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)) -> Iterator[str]:
    """``drift`` (G-code units, deg for A): where a relative move starts, less where the file's
    last line left the toolhead (a polyline before it ends on its blend, not on the corner); the
    move's lines take it up so that it ends where the original does."""
    if len(pieces) == 1:  # (the commonest case of the test below)
        fractions = [float(pieces[0][0])]
        increasing = fractions[0] > 0.0
    else:
        fractions = [float(f) for f, _ in pieces]
        increasing = all(map(operator.lt, [0.0, *fractions[:-1]], fractions))  # (each a < b: equal lengths)
    if not fractions or abs(fractions[-1] - 1.0) > 1e-12 or not increasing:
        raise ValueError(f"line {move.line}: fractions must increase to 1.0, got {fractions}")
    words, comment = _words(move)
    unit = INCH_MM if move.inches else 1.0
    pos_dec, feed_dec = (4, 2) if move.inches else (3, 1)
    tail = f" {comment}" if comment else ""

    if move.relative_xyz and any(drift) and move.arc is not None:
        # An arc's centre is relative to where it starts: the toolhead goes there first (a line
        # no longer than the blend tolerance, without E).
        yield "G1 " + " ".join(f"{a}{_fmt(d, max(_decimals(words.get(a, '0'), 3), 4))}"
                               for a, d in zip("XYZA", drift, strict=True) if d)
        drift = (0.0, 0.0, 0.0, 0.0)
    if move.relative_xyz and any(drift):
        words = dict(words)
        for axis, d in zip("XYZA", drift, strict=True):
            if d:
                word = words.get(axis, "0")
                words[axis] = _fmt(float(word) + d, max(_decimals(word, 3), 4))
    if len(pieces) == 1:
        command = move.command if move.arc is not None else "G1"
        kept = " ".join([k + v for k, v in words.items() if k not in "GMTNF"])
        body = f"{command} {kept}".rstrip()
        yield f"{body} F{_fmt_feed(pieces[0][1] / unit, feed_dec)}{tail}"
        return

    axes = [a for a in "XYZA" if a in words or (move.arc is not None and a in "XY")]
    start = _position(move, 0.0)
    origin = (*(v * 1e3 for v in move.origin), math.degrees(move.theta_origin))  # mm, mm, mm, deg
    emitted = {a: 0.0 for a in "XYZAE"}  # sum of relative values written so far
    e_start = None
    if "E" in words and not move.relative_e:
        e_start = float(words["E"]) - move.e_delta / unit
    for n, (f, feed) in enumerate(pieces):
        last = n == len(pieces) - 1
        here = _position(move, 1.0 if last else f)
        parts = ["G1"]
        for axis in axes:
            i = "XYZA".index(axis)
            scale = 1.0 if axis == "A" else unit
            decimals = 3 if axis == "A" else pos_dec
            if move.relative_xyz:
                if last:  # the remainder, with every digit of the original: no drift in G91
                    word = words.get(axis, "0")
                    value = _fmt(float(word) - emitted[axis], _decimals(word, decimals))
                else:
                    value = _fmt((here[i] - start[i]) / scale - emitted[axis], decimals)
                    emitted[axis] += float(value)
            elif last and axis in words:
                value = words[axis]
            else:  # in the file's coordinates: the machine position less the G92 origin
                value = _fmt((here[i] - origin[i]) / scale, decimals)
            parts.append(f"{axis}{value}")
        if "E" in words:
            if e_start is not None:
                value = words["E"] if last else _fmt(e_start + f * move.e_delta / unit, 5)
            elif last:
                value = _fmt(float(words["E"]) - emitted["E"], _decimals(words["E"], 5))
            else:
                value = _fmt(f * move.e_delta / unit - emitted["E"], 5)
                emitted["E"] += float(value)
            parts.append(f"E{value}")
        parts.append(f"F{_fmt_feed(feed / unit, feed_dec)}")
        yield " ".join(parts) + (tail if n == 0 else "")


class RetimedWriter:
    """Re-emit a parsed stream item by item, keeping the printer's modal F across calls.

    ``lines(item, pieces)`` yields the output lines
    of one item (``pieces`` as in a timing entry, a polyline entry, or None for verbatim).
    ``prologue`` lines are written before the first move, ``finish()`` gives the ``epilogue``.
    """

    def __init__(self, prologue: Sequence[str] = (), epilogue: Sequence[str] = (),
                 default_accel: float | None = None) -> None:
        self.feed_now: float | None = None  # the F the printer has after what we wrote (mm/min)
        self.accel_now: float | None = None  # the M204 S we wrote last (mm/s^2)
        self.prologue, self.epilogue = list(prologue), list(epilogue)
        self.pos: list[str | None] = [None, None, None, None]  # X Y Z A as last written by a polyline
        self.e_carry = 0.0  # relative E not written yet (a polyline move ending before its end point)
        self.default_accel = default_accel  # M204 S restored before moves that are not polylines
        # Texts of the numbers a polyline writes, by value: a print goes through the same X, Y, Z,
        # F and accelerations layer after layer (about 9 in 10 are found here), and formatting a
        # float costs several times a lookup.  Bounded: emptied when one grows past TEXT_MEMO.
        self._mm3: dict[float, str] = {}  # value (mm) -> _fmt(value, 3)
        self._feeds: dict[float, tuple[str, float]] = {}  # F (mm/min) -> its text and that text's value
        self._accels: dict[float, str] = {}  # accel (mm/s^2) -> its M204 line
        self._words3: dict[str, str] = {}  # a move's X/Y/Z word -> _fmt(float(word), 3)

    def finish(self) -> Iterator[str]:
        if not self.prologue:  # the prologue was written (a file without moves gets neither)
            yield from self.epilogue

    def lines(self, item: Item, pieces) -> Iterator[str]:
        """The output lines of ``item`` (:meth:`item_lines`, one at a time)."""
        yield from self.item_lines(item, pieces)

    def batch_lines(self, items: Sequence[Item], pieces: Sequence, marks: Sequence[int] = ()
                    ) -> tuple[list[str], list[int]]:
        """The output lines of ``items``, each written with its ``pieces`` (:meth:`item_lines` of
        one after the other: the same lines and state), and where the lines of the items at the
        indices ``marks`` (increasing) start in them.  Passed-through lines and absolute
        polylines are written by the compiled writer (``writer_kernel.c``) where it is
        available, the other items (and any it declines) by :meth:`item_lines`."""
        lib = writer_kernel()
        n = len(items)
        lines: list[str] = []
        starts: list[int] = []
        k = 0
        if lib is None or n == 0:
            item_lines, wanted = self.item_lines, set(marks)
            for k in range(n):
                if k in wanted:
                    starts.append(len(lines))
                lines += item_lines(items[k], pieces[k])
            return lines, starts
        while self.prologue and k < n:  # (up to the first move, which writes the prologue)
            if k in marks:
                starts.append(len(lines))
            lines += self.item_lines(items[k], pieces[k])
            k += 1
        if k == n:
            return lines, starts
        kinds: list[int] = []  # what each item is (of items[k:])
        add = kinds.append
        for item, p in zip(items[k:], pieces[k:]):
            if p is None:
                if type(item) is Passthrough:
                    add(ITEM_LINE if item.command is None or item.command.upper() != "G92" else ITEM_PYTHON)
                elif not item.relative_xyz and not item.inches and (item.feed is None or item.feed == item.feed):
                    add(ITEM_VERBATIM)  # (in mm, a modal F that is a number or none)
                else:
                    add(ITEM_PYTHON)
            elif not item.relative_xyz and getattr(p, "points", None):
                add(ITEM_POLYLINE)
            else:
                add(ITEM_PYTHON)
        wanted = set(marks)
        for j in wanted:  # (Python writes them: where their lines start is then known)
            if k <= j < n:
                kinds[j - k] = ITEM_PYTHON
        count = len(kinds)
        kind = np.array(kinds, dtype=np.int64)
        texts = list(map(_TEXT, items[k:]))  # (the kernel reads those of its own items only)
        joined = "".join(texts)
        text = joined.encode()
        text_at = np.zeros(count + 1, dtype=np.int64)
        # (where the text is ASCII, its items' bytes are their characters)
        sizes = texts if len(text) == len(joined) else [t.encode() for t in texts]
        np.cumsum(np.fromiter(map(len, sizes), np.int64, count), out=text_at[1:])
        slot = np.zeros(count, dtype=np.int64)  # an item's index among the items of its kind
        at = {}
        for one in (ITEM_POLYLINE, ITEM_VERBATIM):
            at[one] = of_kind = np.flatnonzero(kind == one)
            slot[of_kind] = np.arange(len(of_kind))
        polylines = list(map(items.__getitem__, (at[ITEM_POLYLINE] + k).tolist()))
        points = list(map(_POINTS, map(pieces.__getitem__, (at[ITEM_POLYLINE] + k).tolist())))
        verbatim = list(map(items.__getitem__, (at[ITEM_VERBATIM] + k).tolist()))
        point_at = np.zeros(len(points) + 1, dtype=np.int64)
        np.cumsum(np.fromiter(map(len, points), np.int64, len(points)), out=point_at[1:])
        rows = int(point_at[-1])
        try:
            if rows and set(map(len, _FLATTEN(points))) != {7}:
                raise ValueError("points of other than 7 values")
            # (struct converts the floats in one C loop: faster than fromiter or array.array)
            flat = np.frombuffer(struct.pack(f"{7 * rows}d", *_FLATTEN(_FLATTEN(points))), float)
            move_values = np.empty((len(polylines), 5))
            move_values[:, :3] = np.fromiter(_FLATTEN(map(_ORIGIN, polylines)), float,
                                             3 * len(polylines)).reshape(-1, 3)
            move_values[:, 3] = np.fromiter(map(_E_DELTA, polylines), float, len(polylines))
            move_values[:, 4] = np.fromiter(map(_RELATIVE_E, polylines), float, len(polylines))
            feeds = np.fromiter((math.nan if f is None else f for f in map(_FEED, verbatim)), float, len(verbatim))
        except (ValueError, TypeError, struct.error):  # (points of other than 7 numbers: item_lines says what is wrong)
            for j in range(k, n):
                if j in wanted:
                    starts.append(len(lines))
                lines += self.item_lines(items[j], pieces[j])
            return lines, starts
        # (the kernel's state and results in arrays of the array module: Python reads and sets
        # their items several times faster than numpy's)
        state, pos_len = array.array("d", bytes(8 * 8)), array.array("q", bytes(3 * 8))
        pos = ctypes.create_string_buffer(3 * POS_SLOT)
        out_len, stop = array.array("q", [0]), array.array("q", [0])
        capacity = len(text) + BYTES_PER_POINT * rows + count + 1024
        out = ctypes.create_string_buffer(capacity)
        inputs = (kind.ctypes.data, slot.ctypes.data, text, text_at.ctypes.data, point_at.ctypes.data,
                  flat.ctypes.data, move_values.ctypes.data, feeds.ctypes.data, state.buffer_info()[0],
                  ctypes.addressof(pos), pos_len.buffer_info()[0])
        results = (out_len.buffer_info()[0], stop.buffer_info()[0])
        write_items, string_at, item_lines = lib.write_items, ctypes.string_at, self.item_lines
        i = declined = 0  # (the kernel's item i is items[k + i])
        while i < count:
            self._to_kernel(state, pos, pos_len)
            out_len[0] = 0
            i = write_items(i, count, *inputs, ctypes.addressof(out), capacity, *results)
            self._from_kernel(state, pos, pos_len)
            if out_len[0]:
                lines += string_at(ctypes.addressof(out), out_len[0] - 1).decode().split("\n")
            why = stop[0]
            if why == STOP_END:
                break
            if why == STOP_FULL:
                if out_len[0] == 0:  # (one item's lines do not fit: a bigger buffer)
                    capacity *= 4
                    out = ctypes.create_string_buffer(capacity)
                continue
            if why == STOP_DECLINED:
                declined += 1
                if declined >= DECLINED_ENOUGH and 4 * declined > i:
                    # (lines of a form the kernel does not read, often: a return to Python costs
                    # several items' time, so Python writes the rest, the same lines)
                    for j in range(k + i, n):
                        if j in wanted:
                            starts.append(len(lines))
                        lines += item_lines(items[j], pieces[j])
                    break
            # Python writes the item the kernel stopped at (declined, or of another kind), and
            # the items of other kinds right after it.
            while True:
                if k + i in wanted:
                    starts.append(len(lines))
                lines += item_lines(items[k + i], pieces[k + i])
                i += 1
                if i == count or kinds[i] != ITEM_PYTHON:
                    break
        return lines, starts

    def _to_kernel(self, state: array.array, pos: ctypes.Array, pos_len: array.array) -> None:
        """The writer's state as writer_kernel.c reads it."""
        feed, accel, default = self.feed_now, self.accel_now, self.default_accel
        state[0], state[1] = (0.0, 0.0) if feed is None else (feed, 1.0)
        state[2], state[3] = (0.0, 0.0) if accel is None else (accel, 1.0)
        state[4] = self.e_carry
        state[5], state[6] = (0.0, 0.0) if default is None else (default, 1.0)
        state[7] = 0.0
        for a in range(3):
            text = self.pos[a]
            if text is None:
                pos_len[a] = POS_NONE
                continue
            data = text.encode()
            if len(data) > POS_SLOT:
                pos_len[a] = POS_OTHER  # (a text the kernel never writes: unequal to all of its own)
                continue
            ctypes.memmove(ctypes.addressof(pos) + a * POS_SLOT, data, len(data))
            pos_len[a] = len(data)

    def _from_kernel(self, state: array.array, pos: ctypes.Array, pos_len: array.array) -> None:
        """The writer's state back from writer_kernel.c."""
        feed, feed_known, accel, accel_known, self.e_carry, _, _, reset = state
        self.feed_now = feed if feed_known else None
        self.accel_now = accel if accel_known else None
        if reset:  # (a move written as it is: no position is known, A's neither)
            self.pos[3] = None
        at = ctypes.addressof(pos)
        for a in range(3):
            n = pos_len[a]
            if n >= 0:
                self.pos[a] = ctypes.string_at(at + a * POS_SLOT, n).decode()
            elif n == POS_NONE:
                self.pos[a] = None
            # (POS_OTHER: Python's own text, which the kernel kept)

    def item_lines(self, item: Item, pieces) -> list[str]:
        """The output lines of ``item`` written with ``pieces``, as a list (the writer's state moves on)."""
        if isinstance(item, Passthrough):
            if item.command is not None and item.command.upper() == "G92":
                self.pos = [None, None, None, None]  # the same place has other coordinates now
            return [item.text]
        out = []
        if self.prologue:
            out += self.prologue
            self.prologue = []
        if pieces is not None and hasattr(pieces, "points"):
            points = pieces.points
            if points and not item.relative_xyz:  # (the commonest case, without _polyline's generator)
                text = item.text
                i = text.find(";")
                code = text if i < 0 else text[:i]
                matched = item.words  # (_words' first case: the reader's match of this line gives the words)
                if matched is not None and matched.re is _LINEAR_MOVE and matched.string == code:
                    _, x, y, z, e, _ = matched.groups()
                    return self._polyline_xyz(item, points, x, y, z, e, "" if i < 0 else f" {text[i:]}", out)
                words, comment = _words(item)
                if "A" not in words:
                    g = words.get
                    return self._polyline_xyz(item, points, g("X"), g("Y"), g("Z"), g("E"),
                                              f" {comment}" if comment else "", out)
            out += self._polyline(item, points)
            return out
        drift = self._drift(item)
        self.pos = [None, None, None, None]
        if self.default_accel is not None and self.accel_now not in (None, self.default_accel):
            out.append(f"M204 S{self.default_accel:.0f}")
            self.accel_now = self.default_accel
        if pieces is not None:
            out += _pieces(item, pieces, drift)
            self.feed_now = float(pieces[-1][1])
            return out
        text = item.text
        if item.feed is not None and self.feed_now is not None and self.feed_now != item.feed \
                and "F" not in _words(item)[0]:
            text = _with_feed(item, item.feed)
        if item.feed is not None:
            self.feed_now = item.feed
        out.append(text)
        return out

    def _drift(self, move: Move) -> tuple[float, float, float, float]:
        """For a relative move after a polyline: its start less the polyline's last point (mm, deg)."""
        if not move.relative_xyz or move.inches or all(p is None for p in self.pos):
            return (0.0, 0.0, 0.0, 0.0)
        start = (*(v * 1e3 for v in move.start), math.degrees(move.theta_start))
        origin = (*(v * 1e3 for v in move.origin), math.degrees(move.theta_origin))
        return tuple(0.0 if p is None else round(start[i] - origin[i] - float(p), 9)
                     for i, p in enumerate(self.pos))

    def _polyline(self, move: Move, points) -> Iterator[str]:
        """A move as polyline lines: M204 S when the acceleration changes, F when it changes,
        axes only when their written value changes (mm; the points are machine positions, written
        from the file's G92 origin, rounded to 3 decimals).  The last point, where it is the
        move's own end, keeps the slicer's digits.  In relative XYZ (G91) each line is the step
        from where the one before it ends (the first from wherever the printer is), so the points
        land where they would in absolute coordinates and the move ends where the original does.
        (:meth:`lines` writes the commonest case by :meth:`_polyline_xyz`, the same lines.)"""
        words, comment = _words(move)
        tail = f" {comment}" if comment else ""
        relative = move.relative_xyz
        o = move.origin
        origin = (o[0] * 1e3, o[1] * 1e3, o[2] * 1e3, math.degrees(move.theta_origin))
        if relative:  # where the printer is (G-code coordinates): the last polyline's point, else the move's start
            start = (*(v * 1e3 for v in move.start), math.degrees(move.theta_start))
            here = [float(p) if p is not None else round(start[i] - origin[i], MAX_DECIMALS)
                    for i, p in enumerate(self.pos)]
        if not points:
            if comment:
                yield comment
            if move.relative_e:
                self.e_carry += move.e_delta
            return
        has_e = "E" in words or (move.relative_e and self.e_carry != 0.0)
        e_start = None if move.relative_e else float(words.get("E", "0")) - move.e_delta
        e_delta = move.e_delta
        emitted = 0.0
        axes = "XYZA" if "A" in words else "XYZ"
        pos = self.pos
        n_last = len(points) - 1
        for n, point in enumerate(points):
            last = n == n_last
            parts = ["G1"]
            for i, axis in enumerate(axes):
                text = f"{point[i + 1] - origin[i]:.3f}"  # (_fmt, inline: the commonest call of all)
                if text[0] == "-" and not text.strip("-0."):
                    text = text[1:]
                if relative:
                    if last:  # the original's end, every digit kept (an axis without a word stays)
                        end = round(start[i] - origin[i] + float(words.get(axis, "0")), MAX_DECIMALS)
                        if _fmt(end, 3) == text:
                            text = _fmt_exact(end)
                    if text != pos[i] and float(text) != here[i]:
                        parts.append(f"{axis}{_fmt_exact(float(text) - here[i])}")
                        here[i] = float(text)
                        pos[i] = text
                    continue
                if last and axis in words:
                    word = words[axis]
                    if word != text and _fmt(float(word), 3) == text:  # (equal text: nothing to change)
                        text = word
                if text != pos[i]:
                    parts.append(axis + text)
                    pos[i] = text
            if len(parts) == 1:
                continue  # nowhere to go at 3 decimals: an E-only line would stop the firmware; E carries on
            f, feed, accel = point[0], point[5], point[6]
            if accel != self.accel_now:
                yield f"M204 S{accel:.0f}"
                self.accel_now = accel
            if has_e:
                if e_start is not None:
                    if last and f >= 1.0:
                        value = words["E"]
                    else:
                        value = f"{e_start + f * e_delta:.5f}"
                        if value[0] == "-" and not value.strip("-0."):
                            value = value[1:]
                else:
                    value = _fmt(self.e_carry + f * e_delta - emitted, 5)
                    emitted += float(value) - self.e_carry
                    self.e_carry = 0.0
                parts.append("E" + value)
            if feed != self.feed_now:  # (F written with 1 decimal, the encoder's step)
                # (_fmt_feed's common case inline: finite and at least 0.1, so one decimal)
                ftext = f"{feed:.1f}" if 0.1 <= feed < math.inf else _fmt_feed(feed, 1)
                if float(ftext) != self.feed_now:
                    parts.append("F" + ftext)
                    self.feed_now = float(ftext)
            yield " ".join(parts) + tail
            tail = ""
        if tail:
            yield tail.lstrip()
        if relative:  # every axis is known now (a relative move after it takes up any difference)
            self.pos = [p if p is not None and float(p) == h else _fmt_exact(h) for p, h in zip(self.pos, here)]
        if move.relative_e:
            self.e_carry += move.e_delta - emitted

    def _word3(self, word: str) -> str:
        """``_fmt(float(word), 3)`` of a G-code number's text, memoised by the text (:meth:`_polyline_xyz`)."""
        text = self._words3[word] = _fmt(float(word), 3)
        return text

    def _polyline_xyz(self, move: Move, points, word_x: str | None, word_y: str | None, word_z: str | None,
                      word_e: str | None, tail: str, out: list[str]) -> list[str]:
        """:meth:`_polyline`'s commonest case, absolute XYZ without an A word and with points (the
        move's X Y Z E words, None where it has none): the same lines by the same steps (appended
        to ``out``, which is returned), the axes unrolled, the writer's state in locals and the
        numbers' texts memoised by value (equal floats have equal texts; 0.0 and -0.0, equal keys,
        both give "0.000")."""
        o = move.origin
        ox, oy, oz = o[0] * 1e3, o[1] * 1e3, o[2] * 1e3
        relative_e = move.relative_e
        has_e = word_e is not None or (relative_e and self.e_carry != 0.0)
        e_start = None if relative_e else float("0" if word_e is None else word_e) - move.e_delta
        e_delta = move.e_delta
        emitted = 0.0
        pos = self.pos
        px, py, pz = pos[0], pos[1], pos[2]
        accel_now, feed_now = self.accel_now, self.feed_now
        mm3, feeds, accels = self._mm3, self._feeds, self._accels
        known, word3 = mm3.get, self._words3.get
        n_last = len(points) - 1
        for n, (f, x, y, z, _, feed, accel) in enumerate(points):
            v = x - ox
            tx = known(v)
            if tx is None:
                tx = f"{v:.3f}"
                if tx == "-0.000":  # (_fmt's "no -0.000": the only such text of 3 decimals)
                    tx = "0.000"
                mm3[v] = tx
            v = y - oy
            ty = known(v)
            if ty is None:
                ty = f"{v:.3f}"
                if ty == "-0.000":
                    ty = "0.000"
                mm3[v] = ty
            v = z - oz
            tz = known(v)
            if tz is None:
                tz = f"{v:.3f}"
                if tz == "-0.000":
                    tz = "0.000"
                mm3[v] = tz
            last = n == n_last
            if last:  # the move's own end keeps the slicer's digits where they round to the same
                if word_x is not None and word_x != tx and (word3(word_x) or self._word3(word_x)) == tx:
                    tx = word_x
                if word_y is not None and word_y != ty and (word3(word_y) or self._word3(word_y)) == ty:
                    ty = word_y
                if word_z is not None and word_z != tz and (word3(word_z) or self._word3(word_z)) == tz:
                    tz = word_z
            line = "G1"
            if tx != px:
                line += " X" + tx
                px = tx
            if ty != py:
                line += " Y" + ty
                py = ty
            if tz != pz:
                line += " Z" + tz
                pz = tz
            if len(line) == 2:
                continue  # (as in _polyline: no E-only line)
            if accel != accel_now:
                text = accels.get(accel)
                if text is None:
                    text = accels[accel] = f"M204 S{accel:.0f}"
                out.append(text)
                accel_now = accel
            if has_e:
                if e_start is not None:
                    if last and f >= 1.0:
                        value = word_e
                    else:
                        value = f"{e_start + f * e_delta:.5f}"
                        if value == "-0.00000":
                            value = "0.00000"
                else:
                    value = _fmt(self.e_carry + f * e_delta - emitted, 5)
                    emitted += float(value) - self.e_carry
                    self.e_carry = 0.0
                line += " E" + value
            if feed != feed_now:
                feed_text = feeds.get(feed)
                if feed_text is None:
                    ftext = f"{feed:.1f}" if 0.1 <= feed < math.inf else _fmt_feed(feed, 1)
                    feed_text = feeds[feed] = (ftext, float(ftext))
                if feed_text[1] != feed_now:
                    line += " F" + feed_text[0]
                    feed_now = feed_text[1]
            out.append(line + tail)
            tail = ""
        if tail:
            out.append(tail.lstrip())
        pos[0], pos[1], pos[2] = px, py, pz
        self.accel_now, self.feed_now = accel_now, feed_now
        if relative_e:
            self.e_carry += move.e_delta - emitted
        if len(mm3) > TEXT_MEMO or len(feeds) > TEXT_MEMO or len(accels) > TEXT_MEMO or len(self._words3) > TEXT_MEMO:
            mm3.clear()
            feeds.clear()
            accels.clear()
            self._words3.clear()
        return out
