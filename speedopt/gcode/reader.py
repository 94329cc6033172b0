"""Streaming G-code reader: moves with their source line numbers, in SI units.

We parse G-code ourselves because the existing libraries (gcodeparser, pygcode) neither stream
large files with line numbers nor implement Marlin's arc and E-mode semantics the way we need.

This module is the unit boundary of the project: G-code is in mm (or inches after G20), mm/min
and degrees; a :class:`Move` carries its tip positions in **metres** and its A angle in
**radians**, while ``e_delta`` (mm of filament) and ``feed`` (mm/min) stay in G-code units.

Model of the machine state, following Marlin:

* Positions start at the machine origin ``(0, 0, 0)``, A = 0, E = 0: a move made before any
  absolute position is known (before a G92 or an absolute move naming every axis) starts
  there.  G28 resets nothing in this model (it is passed through).
* G90/G91 set XYZ(A) absolute/relative and make E follow them; M82/M83 then override the E
  mode until the next G90/G91 (so ``G91`` alone makes E relative, ``G91`` + ``M82`` keeps
  it absolute).
* G20/G21 switch inches/mm for X Y Z E I J R and F.  A is always degrees.
* ``F`` is modal; a non-positive F is ignored as Marlin does, so ``feed`` is None only before
  the first F.
* G2/G3 arcs are in the XY plane (G17); Z, A and E change linearly along the arc.  ``I``/``J``
  are always offsets from the start; ``R > 0`` picks the short arc and ``R < 0`` the long one.
* ``G92`` renames the current position (Marlin and Klipper): the machine stays where it is and
  later coordinates are relative to the shifted origin, so a :class:`Move` is in machine
  coordinates and keeps the shift in ``origin`` for writing.  ``G92`` with no axis sets every
  axis to zero (RepRap convention).

Why one file of this length: the reader is one state machine (modes, units, G92 origin, arcs):
splitting its word handling from its state would spread one set of Marlin/Klipper rules over
modules that must change together.
"""

from __future__ import annotations

import ctypes
import itertools
import math
import operator
import re
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np

from ..errors import SpeedoptError
from ..numeric import CKernel

MM = 1e-3  # m per mm
INCH_MM = 25.4
MAX_MAGNITUDE_MM = 1e6
# An I/J arc whose end radius differs from its start radius by more than this is rejected.
ARC_RADIUS_ABS_TOL_MM = 1e-3
ARC_RADIUS_REL_TOL = 1e-4

Vec3 = tuple[float, float, float]


class GcodeError(SpeedoptError):
    """A G-code file that cannot be read (a ValueError); ``str()`` is ``file:line: message``."""

    def __init__(self, message: str, line: int, file: str | None = None):
        self.file = file
        self.line = line
        self.reason = message
        super().__init__(f"{file if file is not None else '<gcode>'}:{line}: {message}")


@dataclass(slots=True)
class Move:
    """One motion command (G0/G1/G2/G3) with its resolved start and end.

    ``start``/``end`` are tip positions in metres, ``theta_*`` the A angle in radians,
    ``e_delta`` the filament increment in mm, ``feed`` the modal F in mm/min (None before any F).
    ``kind`` is "extrude" (positive E and the move goes somewhere), "travel" or "retract"
    (E changes but nothing moves).  ``arc`` is ``((cx, cy) in m, clockwise)`` for G2/G3.
    The mode flags record how the file expresses the move, for re-writing it.
    """

    line: int
    kind: str
    start: Vec3
    end: Vec3
    theta_start: float
    theta_end: float
    e_delta: float
    feed: float | None
    feature: str | None
    arc: tuple[tuple[float, float], bool] | None
    text: str
    command: str = "G1"
    layer: int = 0
    layer_z: float | None = None  # m, from the last ";Z:" comment
    relative_xyz: bool = False
    relative_e: bool = False
    inches: bool = False
    origin: Vec3 = (0.0, 0.0, 0.0)  # m: machine position of the file's zero (G92 moves it)
    theta_origin: float = 0.0  # rad, likewise for A
    # The reader's match of the commonest line (G0/G1 with X Y Z E F: _LINEAR_MOVE on the code part
    # of ``text``), so that the writer need not read the line again; None for other lines, and
    # where the compiled scan read the line (the writer then matches it itself).  Not part of the
    # move's value (equality, repr), nor pickled (worker processes do not write).
    words: re.Match | None = field(default=None, compare=False, repr=False)

    @property
    def is_zero_length(self) -> bool:
        """True when neither the tip nor A moves (F-only or E-only commands); a full circle moves."""
        return self.start == self.end and self.theta_start == self.theta_end and self.arc is None

    def __reduce_ex__(self, protocol: object) -> tuple:
        # Pickled (to the worker processes) as the constructor's arguments: a third of the time and
        # size of the slots' default form; ``words`` is left out (only the writer reads it).
        return Move, _MOVE_VALUES(self)


@dataclass(slots=True, frozen=True)
class Passthrough:
    """A line that is not a move, to be re-emitted verbatim; ``command`` is e.g. "G92" or None."""

    line: int
    text: str
    command: str | None = None

    def __reduce_ex__(self, protocol: object) -> tuple:
        # (pickled as its fields, made again without the frozen __init__: a third of the default's time)
        return _passthrough, (self.line, self.text, self.command)


Item = Move | Passthrough
_MOVE_VALUES = operator.attrgetter(*(f.name for f in fields(Move) if f.name != "words"))

_new_object = object.__new__
_SET_PASS_LINE, _SET_PASS_TEXT, _SET_PASS_COMMAND = (Passthrough.line.__set__, Passthrough.text.__set__,
                                                     Passthrough.command.__set__)


def _passthrough(line: int, text: str, command: str | None) -> Passthrough:
    """``Passthrough(line, text, command)``, without the frozen dataclass's ``__init__`` (which sets
    each field through ``object.__setattr__``: it cost the parser as much as a whole Move)."""
    item = _new_object(Passthrough)
    _SET_PASS_LINE(item, line)
    _SET_PASS_TEXT(item, text)
    _SET_PASS_COMMAND(item, command)
    return item

_NUMBER = r"[-+]?(?:\d+\.?\d*|\.\d+)"
_SINGLE_WORD = re.compile(rf"([A-Za-z])({_NUMBER}(?:[eE][-+]?\d+)?)")
_COMPACT_WORD = re.compile(rf"([A-Za-z])({_NUMBER})")
_COMPACT = re.compile(rf"(?:[A-Za-z]{_NUMBER})+")
_NUMBER_ONLY = re.compile(_NUMBER)
_PAREN_COMMENT = re.compile(r"\([^)]*\)")
_CHECKSUM = re.compile(r"\*\d+\s*$")
_NON_FINITE = re.compile(r"[-+]?(nan|inf|infinity)", re.IGNORECASE)
_CONTROL = re.compile(r"[\x00-\x08\x0b-\x1f\x7f\ufffd]")

# Commands whose argument is free text, not words.
_STRING_COMMANDS = {"M23", "M28", "M30", "M32", "M117", "M118", "M0", "M1", "M16"}
_MODE_COMMANDS = {"G20", "G21", "G90", "G91", "M82", "M83"}
# The commands read word by word; every other command line is passed through verbatim.
_PARSED_COMMANDS = _MODE_COMMANDS | {"G0", "G1", "G2", "G3", "G92", "G17", "G18", "G19"}
_LINE_NUMBER = re.compile(r"[Nn]\d+(?:\s+|(?=[A-Za-z]))")
# A G/M/T word that starts a line: the letter, the number and an optional sub-code (G29.1);
# a "_" or digit right after would make it part of a Klipper command name (G1_FOO).
_CLASSIC_HEAD = re.compile(r"([GgMmTt])\s*(\d+)(?:\.(\d+))?(?![0-9_])")
# A Klipper extended command: NAME then KEY=VALUE parameters (a value may be quoted).
_EXTENDED_COMMAND = re.compile(
    r"([A-Za-z_][A-Za-z0-9_]*)((?:\s+[A-Za-z_][A-Za-z0-9_]*=(?:\"[^\"]*\"|'[^']*'|\S*))*)\s*")
# The common line, "G1 X10.5 Y-3 E0.12345 F1800" (upper case, words apart, plain numbers): read
# without the general word parser (the same words come out of it; anything else takes that path).
_PLAIN_MOVE = re.compile(r"[ \t]*+G([0-3])((?:[ \t]++[XYZAEFIJR][-+]?+(?:\d++(?:\.\d*+)?+|\.\d++))*+)[ \t]*+")
# (possessive throughout: a line that is nearly a plain move but not quite, with long numbers,
# would otherwise take exponential time to be rejected)
_PLAIN_WORD = re.compile(r"([XYZAEFIJR])(\S+)")
_PLAIN_COMMANDS = {"0": "G0", "1": "G1", "2": "G2", "3": "G3"}
# The commonest line of all, a G0/G1 with X Y Z E F in this order, each at most once and of at most
# six integer digits (so within MAX_MAGNITUDE_MM): read into its five numbers at once.  Whatever it
# matches, _PLAIN_MOVE matches with the same words; anything else takes that path.
_NUMBER_6 = r"[-+]?+(?:\d{1,6}+(?:\.\d*+)?+|\.\d++)"
_LINEAR_MOVE = re.compile(r"[ \t]*+G([01])" + "".join(rf"(?:[ \t]++{a}({_NUMBER_6}))?+" for a in "XYZEF")
                          + r"[ \t]*+")
# A classic command such as "M204 S3000" at the start of the line, its number without leading
# zeros (so that it is the command's name as _unparsed_command gives it).
_CLASSIC_NAME = re.compile(r"[GMT](?:0|[1-9]\d*+)(?=[ \t]|\Z)")
PASSED_MEMO = 4096  # command lines whose name parse_gcode keeps (emptied when full)
SCAN_LINES = 1024  # lines parse_gcode reads at a time (its compiled scan reads their plain moves at once)
SCAN_MIN_LINES = 16  # fewer lines (a file's last few, a line at a time) are read by Python alone
PLAIN_MOVE_C = Path(__file__).with_name("plain_move.c")  # _PLAIN_MOVE's moves in C, for the kernels' preludes


def _declare(lib: ctypes.CDLL) -> None:
    lib.scan_linear.restype = ctypes.c_long
    lib.scan_linear.argtypes = [ctypes.c_long, ctypes.c_char_p, *[ctypes.c_void_p] * 4]


KERNEL = CKernel(Path(__file__).with_name("reader_kernel.c"), "reader_kernel", "SPEEDOPT_READER_KERNEL", _declare,
                 "Python reads every line", prelude=(PLAIN_MOVE_C,))


def reader_kernel() -> ctypes.CDLL | None:
    """The compiled scan of :func:`parse_gcode` (``reader_kernel.c``), or None: no C compiler, or
    ``SPEEDOPT_READER_KERNEL=0`` (then Python reads every line, by the same steps)."""
    return KERNEL.load()
_MOVE_LETTERS = set("XYZAEFIJRNS")
_LINEAR_LETTERS = set("XYZEF")
_MAGNITUDE_LETTERS = set("XYZAEFIJR")


def split_comment(text: str) -> tuple[str, str]:
    """Split a line into its code and its ';' comment (the comment keeps its ';')."""
    i = text.find(";")
    return (text, "") if i < 0 else (text[:i], text[i:])


def _fail(message: str, line: int, file: str | None) -> GcodeError:
    return GcodeError(message, line, file)


def tokenize(code: str, line: int = 0, file: str | None = None) -> list[tuple[str, str]]:
    """Words ``(LETTER, value text)`` of the code part of a line (comments already removed)."""
    code = _CHECKSUM.sub("", _PAREN_COMMENT.sub(" ", code))
    if "(" in code or ")" in code:
        raise _fail("unbalanced parenthesis comment", line, file)
    words: list[tuple[str, str]] = []
    chunks = code.split()
    i = 0
    while i < len(chunks):
        chunk = chunks[i]
        m = _SINGLE_WORD.fullmatch(chunk)
        if m:
            words.append((m.group(1).upper(), m.group(2)))
        elif _COMPACT.fullmatch(chunk):
            words.extend((a.upper(), b) for a, b in _COMPACT_WORD.findall(chunk))
        elif len(chunk) == 1 and chunk.isalpha() and i + 1 < len(chunks) and _NUMBER_ONLY.fullmatch(chunks[i + 1]):
            words.append((chunk.upper(), chunks[i + 1]))  # "X 10": a space inside a word
            i += 1
        else:
            letter, value = chunk[0], chunk[1:]
            if not letter.isalpha():
                raise _fail(f"unexpected text {chunk!r} (a word is a letter and a number)", line, file)
            if value == "":
                raise _fail(f"word {letter.upper()} has no number", line, file)
            if _NON_FINITE.fullmatch(value):
                raise _fail(f"{letter.upper()} value {value!r} is not a finite number", line, file)
            raise _fail(f"{letter.upper()} value {value!r} is not a number", line, file)
        i += 1
    return words


def _number(letter: str, text: str, line: int, file: str | None) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise _fail(f"{letter} value {text!r} is not a finite number", line, file)
    if letter in _MAGNITUDE_LETTERS and abs(value) > MAX_MAGNITUDE_MM:
        raise _fail(f"{letter} value {text!r} is out of range (|value| > {MAX_MAGNITUDE_MM:g})", line, file)
    return value


def arc_sweep(start: Vec3, end: Vec3, center: tuple[float, float], clockwise: bool) -> float:
    """Signed XY sweep (rad, negative for clockwise) of an arc; equal start and end is a full turn."""
    a0 = math.atan2(start[1] - center[1], start[0] - center[0])
    a1 = math.atan2(end[1] - center[1], end[0] - center[0])
    if clockwise:
        sweep = (a0 - a1) % (2 * math.pi)
    else:
        sweep = (a1 - a0) % (2 * math.pi)
    if abs(end[0] - start[0]) < 1e-12 and abs(end[1] - start[1]) < 1e-12:
        sweep = 2 * math.pi
    return -sweep if clockwise else sweep


class _State:
    __slots__ = ("pos", "a", "origin", "a_origin", "e", "feed", "relative", "e_mode", "inches", "feature", "layer",
                 "layer_z", "pos_m", "origin_m", "a_origin_rad")

    def __init__(self) -> None:
        self.pos = [0.0, 0.0, 0.0]  # mm, in the file's (G92-shifted) coordinates
        self.a = 0.0  # degrees, likewise
        self.origin = [0.0, 0.0, 0.0]  # mm: machine position of the file's zero (moved by G92)
        self.a_origin = 0.0  # degrees, likewise
        self.e = 0.0  # mm, in the file's (G92-shifted) coordinate
        self.feed: float | None = None  # mm/min
        self.relative = False
        self.e_mode: str | None = None  # "abs"/"rel" after M82/M83, None = follow G90/G91
        self.inches = False
        self.feature: str | None = None
        self.layer = 0
        self.layer_z: float | None = None
        # Machine-coordinate (m, rad) forms of pos, origin and a_origin as a Move carries them, kept
        # with them (pos_m is the last move's end, None after a G92: the next move recomputes it).
        self.pos_m: Vec3 | None = (0.0, 0.0, 0.0)
        self.origin_m: Vec3 = (0.0, 0.0, 0.0)
        self.a_origin_rad = 0.0

    @property
    def relative_e(self) -> bool:
        return self.e_mode == "rel" or (self.e_mode is None and self.relative)


def _comment_hints(state: _State, comment: str) -> None:
    body = comment[1:].strip()
    if body.startswith("TYPE:"):
        state.feature = body[5:].strip()
    elif body == "LAYER_CHANGE":
        state.layer += 1
    elif body.startswith("Z:"):
        try:
            z = float(body[2:])
        except ValueError:
            return
        if math.isfinite(z):
            state.layer_z = z * MM


def parse_gcode(lines: Iterable[str], file: str | None = None, *, state: _State | None = None,
                first_line: int = 1) -> Iterator[Item]:
    """Parse G-code lines (with or without newlines) into Moves and Passthroughs, streaming.

    Line numbers are 1-based.  Raises :class:`GcodeError` naming ``file`` and the line.
    ``state`` and ``first_line``: go on from the reader state of the lines before (a reader of
    its own that hands a line it does not know to this one: ``state`` is changed in place; its
    modes, origin, A and the comments' feature and layer are read again after every line that
    is not a plain move, which are the lines that change them).
    """
    state = _State() if state is None else state
    linear_move, radians, nan = _LINEAR_MOVE.fullmatch, math.radians, math.nan
    passed: dict[str, str] = {}  # code -> name of the passed-through classic commands met (their code decides it)
    lib = reader_kernel()
    source = iter(lines)
    number = first_line - 1
    while True:
        # The lines in blocks: the compiled scan reads a block's plain moves at once.  (extend
        # keeps the lines read before an error of the source: their items come first, as
        # one line at a time gives them.)
        block: list[str] = []
        error = None
        try:
            block.extend(itertools.islice(source, SCAN_LINES))
        except Exception as exc:  # noqa: BLE001 - raised again below, after the lines before it
            error = exc
        scanned = _scan_block(lib, block) if lib is not None and len(block) >= SCAN_MIN_LINES else None
        modes = None  # (the state a move takes but does not change, read again after any other line)
        for index, raw in enumerate(block):
            number += 1
            if scanned is not None and scanned[0][index]:  # (the scan's numbers: the same floats as float's)
                g1 = scanned[0][index] == 2
                x, y, z, e, f = next(scanned[1])
                text, linear = raw, None
            else:
                modes = None
                text = raw.rstrip("\r\n")
                if number == 1 and text.startswith("\ufeff"):
                    text = text[1:]
                if "\x00" in text:
                    raise _fail("NUL byte in line (binary junk?)", number, file)
                i = text.find(";")
                if i < 0:
                    code = text
                else:
                    code = text[:i]
                    _comment_hints(state, text[i:])
                    if not code:
                        yield _passthrough(number, text, None)
                        continue
                linear = linear_move(code)
                if linear is None:
                    item = _other_line(state, code, text, number, file, passed)
                    if item is not None:
                        yield item
                    continue
                g, x, y, z, e, f = linear.groups()
                g1 = g == "1"
                x = nan if x is None else float(x)
                y = nan if y is None else float(y)
                z = nan if z is None else float(z)
                e = nan if e is None else float(e)
                f = nan if f is None else float(f)
            # (_linear, inline: the commonest line, its numbers NaN where absent; the same steps
            # in mm, where unit = 1)
            if modes is None:
                e_mode, relative = state.e_mode, state.relative
                modes = (state.inches, INCH_MM if state.inches else 1.0, relative,
                         e_mode == "rel" or (e_mode is None and relative), state.origin,
                         radians(state.a + state.a_origin), state.feature, state.layer, state.layer_z,
                         state.origin_m, state.a_origin_rad)
            inches, unit, relative, relative_e, o, theta, feature, layer, layer_z, origin_m, theta_origin = modes
            if f == f:
                if f < 0:
                    raise _fail(f"F value {f:g} is negative", number, file)
                if f > 0:
                    state.feed = f * unit if inches else f
            x0, y0, z0 = state.pos
            if inches:
                x1 = x0 if x != x else (x0 if relative else 0.0) + x * unit
                y1 = y0 if y != y else (y0 if relative else 0.0) + y * unit
                z1 = z0 if z != z else (z0 if relative else 0.0) + z * unit
            else:  # (v * 1.0 is v, bit for bit)
                x1 = x0 if x != x else (x0 if relative else 0.0) + x
                y1 = y0 if y != y else (y0 if relative else 0.0) + y
                z1 = z0 if z != z else (z0 if relative else 0.0) + z
            e_delta = 0.0
            if e == e:
                e_value = e * unit if inches else e
                if relative_e:
                    e_delta = e_value
                    state.e = state.e + e_value
                else:
                    e_delta = e_value - state.e
                    state.e = e_value
            if x1 != x0 or y1 != y0 or z1 != z0:
                kind = "extrude" if e_delta > 0 and g1 else "travel"
            else:
                kind = "retract" if e_delta != 0 else "travel"
            start = state.pos_m
            if start is None:
                start = ((x0 + o[0]) * MM, (y0 + o[1]) * MM, (z0 + o[2]) * MM)
            end = ((x1 + o[0]) * MM, (y1 + o[1]) * MM, (z1 + o[2]) * MM)
            move = Move(number, kind, start, end, theta, theta, e_delta, state.feed, feature, None, text,
                        "G1" if g1 else "G0", layer, layer_z, relative, relative_e, inches, origin_m, theta_origin,
                        linear)
            state.pos = [x1, y1, z1]
            state.pos_m = end
            yield move
        if error is not None:
            raise error
        if len(block) < SCAN_LINES:
            return


def _scan_block(lib: ctypes.CDLL, block: list[str]) -> tuple[list[int], Iterator[tuple[float, ...]]] | None:
    """The compiled scan of a block of lines (``reader_kernel.c``): whether each is a plain move
    it read (1 for a G0, 2 for a G1, else 0), and the X Y Z E F of those moves in order (NaN
    where absent); None where it finds none."""
    joined = "\n".join(block)
    data = joined.encode(errors="surrogatepass")  # (a line of any text: the scan reads ASCII lines only)
    n = len(block)
    # (ASCII: a line's bytes are its characters)
    sized = block if len(data) == len(joined) else [line.encode(errors="surrogatepass") for line in block]
    lengths = np.fromiter(map(len, sized), np.int64, n)
    start = np.zeros(n, dtype=np.int64)
    np.cumsum(lengths[:-1] + 1, out=start[1:])
    end = start + lengths
    linear, values = np.zeros(n, dtype=np.int64), np.empty(5 * n)
    found = lib.scan_linear(n, data, start.ctypes.data, end.ctypes.data, linear.ctypes.data, values.ctypes.data)
    if not found:
        return None
    numbers = iter(values[:5 * found].tolist())
    return linear.tolist(), zip(numbers, numbers, numbers, numbers, numbers)  # (five a move, in order)


def _other_line(state: _State, code: str, text: str, number: int, file: str | None,
                passed: dict[str, str]) -> Item | None:
    """The item of a line that is not the commonest move (:func:`parse_gcode`'s other cases;
    ``passed``: its memo of passed-through command lines)."""
    name = passed.get(code)  # (a command line seen before: "M204 S3000" comes back thousands of times)
    if name is not None:
        return _passthrough(number, text, name)
    classic = _CLASSIC_NAME.match(code)
    if classic is not None:
        name = classic.group()
        if name not in _PARSED_COMMANDS:  # (the path below, without its steps that cannot apply)
            if _CONTROL.search(code):
                raise _fail("control or undecodable character in a command (binary junk?)", number, file)
            if len(passed) >= PASSED_MEMO:
                passed.clear()
            passed[code] = name
            return _passthrough(number, text, name)
    plain = _PLAIN_MOVE.fullmatch(code)  # (no control character can be in it)
    if plain is not None:
        params: dict[str, float] = {}
        for letter, value in _PLAIN_WORD.findall(plain.group(2)):
            if letter in params:
                raise _fail(f"word {letter} given twice", number, file)
            v = float(value)  # plain digits: finite
            if letter in _MAGNITUDE_LETTERS and abs(v) > MAX_MAGNITUDE_MM:
                v = _number(letter, value, number, file)  # (raises, naming the line)
            params[letter] = v
        command = _PLAIN_COMMANDS[plain.group(1)]
        if command in ("G0", "G1") and params.keys() <= _LINEAR_LETTERS:
            g = params.get
            return _linear(state, command, g("X"), g("Y"), g("Z"), g("E"), g("F"), number, text, file)
        return _motion(state, command, params, number, text, file)
    if not code.strip():
        return _passthrough(number, text, None)
    if _CONTROL.search(code):
        raise _fail("control or undecodable character in a command (binary junk?)", number, file)
    head = code.split(None, 1)
    first = head[0].upper()
    if first.startswith("N") and len(head) > 1:
        first = head[1].split(None, 1)[0].upper()
    if first in _STRING_COMMANDS:
        return _passthrough(number, text, first)
    other = _unparsed_command(code)
    if other is not None:
        return _passthrough(number, text, other)
    return _apply(state, tokenize(code, number, file), number, text, file)


def _unparsed_command(code: str) -> str | None:
    """The name of a command this reader does not interpret, or None when the line is to be parsed.

    Only the commands in ``_PARSED_COMMANDS`` are read word by word; every other G/M/T command
    (``M204 P1000 T1500``, ``M84 X Y E``, ``G28 X Y``, ``T1``) and every Klipper extended command
    (``PRINT_START BED=60``, ``EXCLUDE_OBJECT_DEFINE NAME=...``: a name that is not a letter and a
    number, then ``KEY=VALUE`` parameters) is passed through verbatim under its upper-case name.
    A leading ``N`` line number is skipped; a trailing ``*`` checksum is ignored.
    """
    rest = code.lstrip()
    if "(" in rest or rest[:1] in ("N", "n"):
        rest = _LINE_NUMBER.sub("", _PAREN_COMMENT.sub(" ", code).lstrip(), count=1)
    classic = _CLASSIC_HEAD.match(rest)
    if classic is not None:
        letter, number, fraction = classic.groups()
        name = f"{letter.upper()}{int(number)}" + (f".{fraction}" if fraction and int(fraction) else "")
        return None if name in _PARSED_COMMANDS else name
    extended = _EXTENDED_COMMAND.fullmatch(_CHECKSUM.sub("", rest))
    if extended is not None and not _SINGLE_WORD.fullmatch(extended.group(1)):
        return extended.group(1).upper()
    return None  # parameters without a command, or junk: the word parser says what is wrong


_COMMAND_NUMBER = re.compile(r"\d{1,6}(\.\d{0,6})?")


def _command_name(letter: str, value: str, number: int, file: str | None) -> str:
    # A command number is plain digits (G1, M600, G29.1): firmware reads 'G1e400' as G1 with
    # E400, and int(float('1e400')) overflows.
    if not _COMMAND_NUMBER.fullmatch(value.lstrip("+")):
        raise _fail(f"{letter} command number {value!r} is not a plain number (such as {letter}1)", number, file)
    v = float(value)
    return f"{letter}{int(v)}" if v == int(v) else f"{letter}{value}"


def _apply(state: _State, words: list[tuple[str, str]], number: int, text: str, file: str | None) -> Item | None:
    commands = [_command_name(letter, v, number, file) for letter, v in words if letter in "GMT"]
    if not commands:
        if all(letter == "N" for letter, _ in words):
            return Passthrough(number, text, None)
        raise _fail("parameters without a G, M or T command", number, file)
    if len(commands) > 1:
        if all(c in _MODE_COMMANDS for c in commands):
            for c in commands:
                _set_mode(state, c)
            return Passthrough(number, text, commands[0])
        raise _fail(f"more than one command on a line: {' '.join(commands)}", number, file)
    command = commands[0]
    if command in _MODE_COMMANDS:
        _set_mode(state, command)
        return Passthrough(number, text, command)
    if command in ("G18", "G19"):
        raise _fail(f"{command}: only XY-plane (G17) arcs are supported", number, file)
    if command not in ("G0", "G1", "G2", "G3", "G92"):
        return Passthrough(number, text, command)

    params: dict[str, float] = {}
    for letter, value in words:
        if letter in "GMTN":
            continue
        if letter in params:
            raise _fail(f"word {letter} given twice", number, file)
        if letter not in _MOVE_LETTERS:
            raise _fail(f"unsupported word {letter} on {command}", number, file)
        params[letter] = _number(letter, value, number, file)
    if command == "G92":
        return _set_position(state, params, number, text)
    return _motion(state, command, params, number, text, file)


def _set_position(state: _State, params: dict[str, float], number: int, text: str) -> Passthrough:
    """G92 names the current position anew: the machine does not move, the file's origin does."""
    unit = INCH_MM if state.inches else 1.0
    if not any(k in params for k in "XYZAE"):
        params = {"X": 0.0, "Y": 0.0, "Z": 0.0, "A": 0.0, "E": 0.0}
    for i, axis in enumerate("XYZ"):
        if axis in params:
            state.origin[i] += state.pos[i] - params[axis] * unit
            state.pos[i] = params[axis] * unit
    if "A" in params:
        state.a_origin += state.a - params["A"]
        state.a = params["A"]
    if "E" in params:
        state.e = params["E"] * unit
    o = state.origin
    state.pos_m = None
    state.origin_m = (o[0] * MM, o[1] * MM, o[2] * MM)
    state.a_origin_rad = math.radians(state.a_origin)
    return Passthrough(number, text, "G92")


def _linear(state: _State, command: str, x: float | None, y: float | None, z: float | None, e: float | None,
            f: float | None, number: int, text: str, file: str | None) -> Move:
    """:func:`_motion` of a G0/G1 with no words but X Y Z E F (each None where absent): the same
    arithmetic without the general case's dictionary and arc steps."""
    unit = INCH_MM if state.inches else 1.0
    if f is not None:
        if f < 0:
            raise _fail(f"F value {f:g} is negative", number, file)
        if f > 0:
            state.feed = f * unit
    x0, y0, z0 = state.pos
    relative = state.relative
    x1 = x0 if x is None else (x0 if relative else 0.0) + x * unit
    y1 = y0 if y is None else (y0 if relative else 0.0) + y * unit
    z1 = z0 if z is None else (z0 if relative else 0.0) + z * unit
    e_mode = state.e_mode
    relative_e = e_mode == "rel" or (e_mode is None and relative)
    e_delta = 0.0
    if e is not None:
        e_value = e * unit
        if relative_e:
            e_delta = e_value
            state.e = state.e + e_value
        else:
            e_delta = e_value - state.e
            state.e = e_value
    if x1 != x0 or y1 != y0 or z1 != z0:
        kind = "extrude" if e_delta > 0 and command == "G1" else "travel"
    else:
        kind = "retract" if e_delta != 0 else "travel"
    o = state.origin
    start = state.pos_m
    if start is None:
        start = ((x0 + o[0]) * MM, (y0 + o[1]) * MM, (z0 + o[2]) * MM)
    end = ((x1 + o[0]) * MM, (y1 + o[1]) * MM, (z1 + o[2]) * MM)
    theta = math.radians(state.a + state.a_origin)
    move = Move(number, kind, start, end, theta, theta, e_delta, state.feed, state.feature, None, text,
                command, state.layer, state.layer_z, relative, relative_e, state.inches,
                state.origin_m, state.a_origin_rad)
    state.pos = [x1, y1, z1]
    state.pos_m = end
    return move


def _motion(state: _State, command: str, params: dict[str, float], number: int, text: str,
            file: str | None) -> Move:
    """The move a G0-G3 ``command`` with the numbers ``params`` makes from ``state`` (updated)."""
    unit = INCH_MM if state.inches else 1.0
    if "F" in params:
        if params["F"] < 0:
            raise _fail(f"F value {params['F']:g} is negative", number, file)
        if params["F"] > 0:
            state.feed = params["F"] * unit
    start = tuple(state.pos)
    end = list(state.pos)
    for i, axis in enumerate("XYZ"):
        if axis in params:
            end[i] = (end[i] if state.relative else 0.0) + params[axis] * unit
    a_end = state.a
    if "A" in params:
        a_end = (state.a if state.relative else 0.0) + params["A"]
    e_delta = 0.0
    if "E" in params:
        e_value = params["E"] * unit
        e_delta = e_value if state.relative_e else e_value - state.e
        state.e = state.e + e_value if state.relative_e else e_value

    arc = None
    if command in ("G2", "G3"):
        arc = _arc_center(params, start, end, command == "G2", unit, number, file)
    elif any(k in params for k in "IJR"):
        raise _fail(f"I, J or R on {command}", number, file)

    # A G2/G3 that ends where it starts is a full circle (arc_sweep treats it so): it moves.
    moved = tuple(end) != start or a_end != state.a or arc is not None
    if moved:
        kind = "extrude" if e_delta > 0 and command != "G0" else "travel"
    else:
        kind = "retract" if e_delta != 0 else "travel"
    o, ao = state.origin, state.a_origin
    start_m = state.pos_m
    if start_m is None:
        start_m = ((start[0] + o[0]) * MM, (start[1] + o[1]) * MM, (start[2] + o[2]) * MM)
    end_m = ((end[0] + o[0]) * MM, (end[1] + o[1]) * MM, (end[2] + o[2]) * MM)
    move = Move(  # (positional, in the fields' order: a keyword call costs a third more per move)
        number, kind, start_m, end_m,
        math.radians(state.a + ao), math.radians(a_end + ao), e_delta, state.feed, state.feature,
        None if arc is None else (((arc[0] + o[0]) * MM, (arc[1] + o[1]) * MM), command == "G2"),
        text, command, state.layer, state.layer_z, state.relative, state.relative_e, state.inches,
        state.origin_m, state.a_origin_rad,
    )
    state.pos = end
    state.pos_m = end_m
    state.a = a_end
    return move


def _set_mode(state: _State, command: str) -> None:
    if command == "G20":
        state.inches = True
    elif command == "G21":
        state.inches = False
    elif command == "G90":
        state.relative, state.e_mode = False, None
    elif command == "G91":
        state.relative, state.e_mode = True, None
    elif command == "M82":
        state.e_mode = "abs"
    elif command == "M83":
        state.e_mode = "rel"


def _arc_center(params: dict[str, float], start: tuple[float, ...], end: list[float], clockwise: bool,
                unit: float, number: int, file: str | None) -> tuple[float, float]:
    """Centre (mm) of a G2/G3 arc, validating its radius."""
    name = "G2" if clockwise else "G3"
    has_ij = "I" in params or "J" in params
    if "P" in params:
        raise _fail(f"{name} P (full turns) is not supported", number, file)
    if has_ij and "R" in params:
        raise _fail(f"{name} with both I/J and R", number, file)
    x0, y0, x1, y1 = start[0], start[1], end[0], end[1]
    if has_ij:
        cx = x0 + params.get("I", 0.0) * unit
        cy = y0 + params.get("J", 0.0) * unit
        r0 = math.hypot(x0 - cx, y0 - cy)
        r1 = math.hypot(x1 - cx, y1 - cy)
        if r0 == 0.0:
            raise _fail(f"{name} arc has zero radius (I and J are 0)", number, file)
        if abs(r1 - r0) > ARC_RADIUS_ABS_TOL_MM + ARC_RADIUS_REL_TOL * r0:
            raise _fail(f"{name} arc radius inconsistent: {r0:.4f} mm at start, {r1:.4f} mm at end", number, file)
        return cx, cy
    if "R" not in params:
        raise _fail(f"{name} needs I/J or R", number, file)
    r = params["R"] * unit
    dx, dy = x1 - x0, y1 - y0
    chord = math.hypot(dx, dy)
    if chord == 0.0:
        raise _fail(f"{name} R-form arc with the same start and end is undefined", number, file)
    half = chord / 2
    if r == 0.0 or half > abs(r) + ARC_RADIUS_ABS_TOL_MM + ARC_RADIUS_REL_TOL * abs(r):
        raise _fail(f"{name} arc radius inconsistent: R {abs(r):.4f} mm for a {chord:.4f} mm chord", number, file)
    k = math.sqrt(max(r * r - half * half, 0.0))
    sign = 1.0 if (not clockwise) != (r < 0) else -1.0  # centre left of the chord for short G3 arcs
    return x0 + dx / 2 - sign * k * dy / chord, y0 + dy / 2 + sign * k * dx / chord
