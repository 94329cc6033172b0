"""Write re-timed G-code: the parsed stream re-emitted with new feeds on chosen moves.

Output is in the file's own conventions (G20/G21, G90/G91, M82/M83 as in force at each move):
X/Y/Z in mm with 3 decimals (4 in inches), A in degrees with 3 decimals, E with 5 decimals and
F in mm/min with 1 decimal (in/min with 2).  A split G2/G3 arc becomes G1 pieces along the arc
(chords through points on the arc); an arc that keeps one piece stays a G2/G3 with the new F.
Lines are yielded without newlines.
"""

from __future__ import annotations

import contextlib
import math
import os
import stat
import tempfile
from collections.abc import Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import TextIO

from ..errors import SpeedoptError
from .gcode import _CHECKSUM, INCH_MM, Item, Move, Passthrough, arc_sweep, split_comment, tokenize

Timing = Mapping[int, Sequence[tuple[float, float]]]


def _fmt(value: float, decimals: int) -> str:
    text = f"{value:.{decimals}f}"
    return text[1:] if text.startswith("-") and float(text) == 0.0 else text


def _fmt_feed(value: float, decimals: int) -> str:
    """A feed with ``decimals`` decimals, or more when that would round a tiny positive feed to 0
    (a printer ignores F0 and would keep the previous, faster feed)."""
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"feed must be finite and > 0, got {value!r}")
    if value < 10.0 ** -decimals:
        decimals = min(40, decimals + 2 - math.floor(math.log10(value)))
    return f"{value:.{decimals}f}"


def _words(move: Move) -> tuple[dict[str, str], str]:
    code, comment = split_comment(move.text)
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
        (cx, cy), cw = move.arc
        sweep = arc_sweep(s, e, (cx, cy), cw)
        r0 = math.hypot(s[0] - cx, s[1] - cy)
        r1 = math.hypot(e[0] - cx, e[1] - cy)
        phi = math.atan2(s[1] - cy, s[0] - cx) + f * sweep
        r = r0 + f * (r1 - r0)
        x, y = cx + r * math.cos(phi), cy + r * math.sin(phi)
    return x * 1e3, y * 1e3, z * 1e3, theta


def _pieces(move: Move, pieces: Sequence[tuple[float, float]]) -> Iterator[str]:
    fractions = [float(f) for f, _ in pieces]
    increasing = all(b > a for a, b in zip([0.0] + fractions[:-1], fractions, strict=True))
    if not fractions or abs(fractions[-1] - 1.0) > 1e-12 or not increasing:
        raise ValueError(f"line {move.line}: fractions must increase to 1.0, got {fractions}")
    words, comment = _words(move)
    unit = INCH_MM if move.inches else 1.0
    pos_dec, feed_dec = (4, 2) if move.inches else (3, 1)
    tail = f" {comment}" if comment else ""

    if len(pieces) == 1:
        command = move.command if move.arc is not None else "G1"
        kept = " ".join(f"{k}{v}" for k, v in words.items() if k not in "GMTNF")
        body = f"{command} {kept}".rstrip()
        yield f"{body} F{_fmt_feed(pieces[0][1] / unit, feed_dec)}{tail}"
        return

    axes = [a for a in "XYZA" if a in words or (move.arc is not None and a in "XY")]
    start = _position(move, 0.0)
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
                if last:
                    value = _fmt(float(words.get(axis, "0")) - emitted[axis], decimals)
                else:
                    value = _fmt((here[i] - start[i]) / scale - emitted[axis], decimals)
                    emitted[axis] += float(value)
            elif last and axis in words:
                value = words[axis]
            else:
                value = _fmt(here[i] / scale, decimals)
            parts.append(f"{axis}{value}")
        if "E" in words:
            if e_start is not None:
                value = words["E"] if last else _fmt(e_start + f * move.e_delta / unit, 5)
            elif last:
                value = _fmt(float(words["E"]) - emitted["E"], 5)
            else:
                value = _fmt(f * move.e_delta / unit - emitted["E"], 5)
                emitted["E"] += float(value)
            parts.append(f"E{value}")
        parts.append(f"F{_fmt_feed(feed / unit, feed_dec)}")
        yield " ".join(parts) + (tail if n == 0 else "")


class RetimedWriter:
    """Re-emit a parsed stream item by item, keeping the printer's modal F across calls.

    The streaming form of :func:`write_retimed`: ``lines(item, pieces)`` yields the output lines
    of one item (``pieces`` as in a timing entry, or None for verbatim).
    """

    def __init__(self) -> None:
        self.feed_now: float | None = None  # the F the printer has after what we wrote (mm/min)

    def lines(self, item: Item, pieces: Sequence[tuple[float, float]] | None) -> Iterator[str]:
        if isinstance(item, Passthrough):
            yield item.text
            return
        if pieces is not None:
            yield from _pieces(item, pieces)
            self.feed_now = float(pieces[-1][1])
            return
        text = item.text
        if item.feed is not None and self.feed_now is not None and self.feed_now != item.feed \
                and "F" not in _words(item)[0]:
            text = _with_feed(item, item.feed)
        if item.feed is not None:
            self.feed_now = item.feed
        yield text


def write_retimed(items: Iterable[Item], timing: Timing, header_lines: Iterable[str] = ()) -> Iterator[str]:
    """Re-emit a parsed stream with ``timing[line] = [(fraction_of_move_end, feed_mm_per_min), ...]``.

    Passthroughs and moves without a timing entry are copied verbatim, except that a verbatim
    move without its own F gets its original modal F added when a re-timed piece changed it.
    The last fraction of each entry must be 1.0.  ``header_lines`` come first.
    """
    yield from header_lines
    writer = RetimedWriter()
    for item in items:
        yield from writer.lines(item, None if isinstance(item, Passthrough) else timing.get(item.line))


class OutputError(SpeedoptError):
    """The output could not be written (disk full, permissions...); the target is untouched."""


TEMP_MARK = ".speedopt-"  # temporary outputs are ".<name>.speedopt-<pid>-<random>.tmp" beside the target


def temp_prefix(path: Path) -> str:
    """Prefix of this process's temporary files for ``path``."""
    return f".{path.name}{TEMP_MARK}{os.getpid()}-"


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OSError):
        return True
    return True


def clean_stale_temps(path: str | Path) -> list[Path]:
    """Remove temporary outputs for ``path`` left by a killed speedopt (their process is gone).

    A process killed between creating its temporary file and renaming it over the target (SIGKILL,
    power loss) leaves ``.<name>.speedopt-<pid>-<random>.tmp``; the next run for the same target
    removes those whose process no longer exists.  Returns the removed paths.
    """
    path = Path(path)
    removed = []
    head = f".{path.name}{TEMP_MARK}"
    with contextlib.suppress(OSError):
        for entry in os.scandir(path.parent if str(path.parent) else "."):
            name = entry.name
            if not (name.startswith(head) and name.endswith(".tmp")):
                continue
            pid_text = name[len(head):].split("-", 1)[0]
            if pid_text.isdigit() and not _pid_alive(int(pid_text)):
                with contextlib.suppress(OSError):
                    os.unlink(entry.path)
                    removed.append(Path(entry.path))
    return removed


def _output_error(exc: OSError, path: Path) -> OutputError:
    reason = exc.strerror or str(exc)
    return OutputError(f"cannot write {path}: {reason} (errno {exc.errno}); {path} left untouched")


class _GuardedFile:
    """A text file whose write errors (disk full, ...) are :class:`OutputError` s naming the target."""

    def __init__(self, f: TextIO, target: Path):
        self._f, self._target = f, target

    def write(self, text: str) -> int:
        try:
            return self._f.write(text)
        except OSError as exc:
            raise _output_error(exc, self._target) from None

    def writelines(self, lines: Iterable[str]) -> None:
        for line in lines:
            self.write(line)

    def flush(self) -> None:
        try:
            self._f.flush()
        except OSError as exc:
            raise _output_error(exc, self._target) from None

    def fileno(self) -> int:
        return self._f.fileno()


@contextlib.contextmanager
def atomic_output(path: str | Path) -> Iterator[TextIO]:
    """A text file (UTF-8, "\\n" newlines) that replaces ``path`` atomically when the block ends.

    Writes go to ``.<name>.speedopt-<pid>-<random>.tmp`` in the same directory, which is flushed,
    fsynced, given the target's mode and renamed over it (``os.replace``).  On any exception the
    temporary file is removed and ``path`` is untouched; an OSError (disk full, ...) becomes an
    :class:`OutputError` naming the target.  Stale temporary files of killed runs are removed
    first (:func:`clean_stale_temps`).
    """
    path = Path(path)
    clean_stale_temps(path)
    try:
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=temp_prefix(path), suffix=".tmp")
    except OSError as exc:
        raise _output_error(exc, path) from None
    f = os.fdopen(fd, "w", encoding="utf-8", newline="\n")
    try:
        yield _GuardedFile(f, path)
    except BaseException:  # the caller failed (bad input, a kill signal, a write error): keep the target
        with contextlib.suppress(OSError):
            f.close()
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    try:
        f.flush()
        os.fsync(f.fileno())
        f.close()
        mode = stat.S_IMODE(os.stat(path).st_mode) if path.exists() else 0o666 & ~_umask()
        os.chmod(tmp, mode)  # mkstemp makes 0600 files
        os.replace(tmp, path)
    except BaseException as exc:
        with contextlib.suppress(OSError):
            f.close()
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        if isinstance(exc, OSError):
            raise _output_error(exc, path) from None
        raise
    with contextlib.suppress(OSError):  # make the rename itself durable where the OS allows
        dir_fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write_lines(path: str | Path, lines: Iterable[str]) -> None:
    """Write lines (newline added) to ``path`` atomically (:func:`atomic_output`).

    On any exception the temporary file is removed and an existing ``path`` is left untouched.
    """
    with atomic_output(path) as f:
        for line in lines:
            f.write(line if line.endswith("\n") else line + "\n")
