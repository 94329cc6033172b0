"""File input and output shared by every command: strict UTF-8 line reading and atomic output.

* :func:`strict_utf8_lines`: a text file's lines, read lazily; a byte that is not UTF-8 raises
  the caller's error naming the file and line (G-code readers pass ``GcodeError``).
* :func:`atomic_output`: a text file (UTF-8, "\\n" newlines) that replaces its target only when
  fully written, so a failure or a kill leaves the target untouched; write errors (disk full,
  permissions) become :class:`OutputError` naming the target.  G-code, reports, CSV and JSON
  outputs all go through it.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import stat
import tempfile
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import TextIO

from .errors import SpeedoptError

TEMP_MARK = ".speedopt-"  # temporary outputs are ".<name>.speedopt-<pid>-<random>.tmp" beside the target


class OutputError(SpeedoptError):
    """The output could not be written (disk full, permissions...); the target is untouched."""


def strict_utf8_lines(path: str | Path, error: Callable[[str, int, str], Exception],
                      strip_newlines: bool = False) -> Iterator[str]:
    """The lines of ``path`` (strict UTF-8), read lazily, with their newlines unless
    ``strip_newlines``; a bad byte raises ``error(message, line number, str(path))``."""
    if strip_newlines:
        yield from _stripped_lines(path, error)
        return
    with open(path, "rb") as f:
        for number, raw in enumerate(f, 1):
            yield decoded_line(raw, number, path, error)


def decoded_line(raw: bytes, number: int, path: str | Path, error: Callable[[str, int, str], Exception]) -> str:
    """The text of line ``number`` of ``path`` (its bytes ``raw``); ``error(message, number, path)``
    raised where they are not UTF-8."""
    try:
        return raw.decode("utf-8", errors="strict")
    except UnicodeDecodeError as exc:
        raise error(f"not valid UTF-8 ({exc.reason} at byte {exc.start})", number, str(path)) from None


READ_BLOCK = 1 << 18  # bytes read and decoded at once by strict_utf8_lines(strip_newlines=True)


def whole_line_blocks(path: str | Path) -> Iterator[bytes]:
    """The bytes of the file ``path`` in blocks of about :data:`READ_BLOCK`, each ending at a
    newline; last, what follows the file's last newline (a block without one), if anything."""
    with open(path, "rb") as f:
        rest = b""
        while True:
            block = f.read(READ_BLOCK)
            if not block:
                break
            block = rest + block if rest else block
            end = block.rfind(b"\n")
            if end < 0:
                rest = block
                continue
            rest = block[end + 1:]
            yield block[:end + 1]
        if rest:
            yield rest


def _stripped_lines(path: str | Path, error: Callable[[str, int, str], Exception]) -> Iterator[str]:
    """:func:`strict_utf8_lines` without newlines, a block of whole lines decoded at once (a
    newline byte is never part of a UTF-8 sequence, so the lines and their texts are the same);
    a block with a bad byte is decoded line by line, so the lines before it come first and the
    error is the one line's."""
    number = 0
    for block in whole_line_blocks(path):
        if not block.endswith(b"\n"):  # the end of a file without a last newline
            yield decoded_line(block, number + 1, path, error).rstrip("\r\n")
            break
        try:
            text = block[:-1].decode("utf-8", errors="strict")
        except UnicodeDecodeError:
            for raw in block[:-1].split(b"\n"):
                number += 1
                yield decoded_line(raw + b"\n", number, path, error).rstrip("\r\n")
            continue
        texts = text.split("\n")
        number += len(texts)
        if "\r" in text:
            yield from [line.rstrip("\r\n") for line in texts]
        else:
            yield from texts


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


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike) -> Iterator[TextIO]:
    """A text file (UTF-8, "\\n" newlines) that replaces ``path`` atomically when the block ends.

    Writes go to ``.<name>.speedopt-<pid>-<random>.tmp`` in the same directory, which is flushed,
    fsynced, given the target's mode and, where allowed, its owner (a new file the usual mode)
    and renamed over it (``os.replace``).  On any exception the temporary file is removed and
    ``path`` is untouched; an OSError (disk full, ...) becomes an :class:`OutputError` naming the
    target.  Stale temporary files of killed runs are removed first (:func:`clean_stale_temps`).

    What is not a regular file is never replaced: a device, a FIFO or a socket (``/dev/null``,
    ``/dev/stdout``) is written directly; a symbolic link is followed, so the file it points to
    is the one replaced and the link stays; a file with several hard links is rewritten in place
    from the complete temporary copy, so that every link sees the result (if that rewrite fails,
    the complete result stays beside it under its temporary name, and the error says so).
    """
    path = Path(path)
    try:
        st = os.stat(path)  # follows a symbolic link
    except OSError:
        st = None
    if st is not None and not stat.S_ISREG(st.st_mode):
        with _direct_output(path) as f:
            yield f
        return
    if path.is_symlink():
        path = Path(os.path.realpath(path))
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
        os.chmod(tmp, stat.S_IMODE(st.st_mode) if st is not None else 0o666 & ~_umask())  # mkstemp: 0600
        if st is not None and (st.st_uid, st.st_gid) != (os.getuid(), os.getgid()):
            with contextlib.suppress(OSError):  # allowed for root, or a group of ours: keep the owner
                os.chown(tmp, st.st_uid, st.st_gid)
        in_place = st is not None and st.st_nlink > 1
        if not in_place:
            os.replace(tmp, path)
    except BaseException as exc:
        with contextlib.suppress(OSError):
            f.close()
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        if isinstance(exc, OSError):
            raise _output_error(exc, path) from None
        raise
    if in_place:
        _rewrite_in_place(tmp, path)  # keeps the complete temporary copy if it fails
        return
    with contextlib.suppress(OSError):  # make the rename itself durable where the OS allows
        dir_fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)


@contextlib.contextmanager
def _direct_output(path: Path) -> Iterator[TextIO]:
    """A device, FIFO or socket, written as it is: there is nothing to replace."""
    try:
        f = open(path, "w", encoding="utf-8", newline="\n")  # noqa: SIM115 - closed below
    except OSError as exc:
        raise _output_error(exc, path) from None
    try:
        yield _GuardedFile(f, path)
    finally:
        with contextlib.suppress(OSError):
            f.close()


def _rewrite_in_place(tmp: str, path: Path) -> None:
    """Copy the complete ``tmp`` into ``path`` itself (its hard links see it), then remove ``tmp``."""
    try:
        with open(tmp, "rb") as src, open(path, "r+b") as dst:
            shutil.copyfileobj(src, dst, 1 << 20)
            dst.truncate()
            dst.flush()
            os.fsync(dst.fileno())
    except OSError as exc:
        raise OutputError(f"cannot rewrite {path} in place (it has several hard links): {exc.strerror or exc}; "
                          f"the complete result is in {tmp}") from None
    os.unlink(tmp)


def atomic_write_lines(path: str | Path, lines: Iterable[str]) -> None:
    """Write lines (newline added) to ``path`` atomically (:func:`atomic_output`).

    On any exception the temporary file is removed and an existing ``path`` is left untouched.
    """
    with atomic_output(path) as f:
        for line in lines:
            f.write(line if line.endswith("\n") else line + "\n")
