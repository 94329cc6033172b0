"""speedopt.fileio: the strict UTF-8 reader and the atomic writer every output goes through."""

from __future__ import annotations

import os

import pytest

from speedopt.fileio import OutputError, atomic_output, strict_utf8_lines
from speedopt.gcode import GcodeError


def test_strict_reader_names_the_bad_line(tmp_path):
    f = tmp_path / "bad.gcode"
    f.write_bytes(b"G1 X1\r\nG1 X2\n; caf\xe9\n")
    lines = strict_utf8_lines(f, GcodeError, strip_newlines=True)
    assert [next(lines), next(lines)] == ["G1 X1", "G1 X2"]
    with pytest.raises(GcodeError) as info:
        next(lines)
    assert info.value.line == 3 and info.value.file == str(f)
    assert next(strict_utf8_lines(f, GcodeError)) == "G1 X1\r\n"  # newlines kept by default


def test_atomic_output_keeps_target_on_failure_and_mode_on_success(tmp_path):
    target = tmp_path / "out.json"
    target.write_text("old\n")
    os.chmod(target, 0o640)
    with pytest.raises(RuntimeError), atomic_output(target) as fh:
        fh.write("half")
        raise RuntimeError("caller failed")
    assert target.read_text() == "old\n" and os.listdir(tmp_path) == ["out.json"]
    with atomic_output(target) as fh:
        fh.write("new\n")
    assert target.read_text() == "new\n" and (target.stat().st_mode & 0o777) == 0o640


def test_atomic_output_in_a_missing_directory_is_an_output_error(tmp_path):
    with pytest.raises(OutputError, match="missing"), atomic_output(tmp_path / "missing" / "out.csv"):
        pass


# --- targets that are not plain files: never replaced ----------------------------------------

def test_a_fifo_is_written_directly_not_replaced(tmp_path):
    """A FIFO stands in for a device (/dev/null, /dev/stdout): it is written, never renamed over."""
    import os
    import threading

    from speedopt.fileio import atomic_write_lines

    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    got: list[bytes] = []
    reader = threading.Thread(target=lambda: got.append(open(fifo, "rb").read()))  # noqa: SIM115
    reader.start()
    atomic_write_lines(fifo, ["a", "b"])
    reader.join(10)
    assert got == [b"a\nb\n"] and os.path.exists(fifo) and not os.path.isfile(fifo)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["pipe"]


def test_a_symlink_is_followed_and_kept(tmp_path):
    from speedopt.fileio import atomic_write_lines

    real = tmp_path / "real.gcode"
    real.write_text("old\n")
    link = tmp_path / "link.gcode"
    link.symlink_to(real)
    atomic_write_lines(link, ["new"])
    assert link.is_symlink() and real.read_text() == "new\n"


def test_hard_links_and_mode_are_kept(tmp_path):
    import os

    from speedopt.fileio import atomic_write_lines

    a = tmp_path / "a.gcode"
    a.write_text("old\n")
    os.chmod(a, 0o640)
    b = tmp_path / "b.gcode"
    os.link(a, b)
    atomic_write_lines(a, ["new"])
    assert b.read_text() == "new\n" and os.stat(a).st_ino == os.stat(b).st_ino
    assert oct(os.stat(a).st_mode & 0o777) == oct(0o640)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.gcode", "b.gcode"]


def test_retime_in_place_through_a_symlink_retimes_the_real_file(tmp_path):
    from speedopt.retime import retime_file

    real = tmp_path / "real.gcode"
    real.write_text("\n".join(["G21", "G90", "M83", "G1 Z0.3 F3000", "G1 X10 F3000", "G1 X20 E1"]) + "\n")
    link = tmp_path / "part.gcode"
    link.symlink_to(real)
    retime_file(link, progress=False)
    assert link.is_symlink() and real.read_text().startswith("; re-timed by speedopt")


@pytest.mark.parametrize("block", [1, 3, 16, 1 << 18])
def test_lines_read_in_blocks_are_the_lines_read_one_by_one(tmp_path, monkeypatch, block):
    """strict_utf8_lines(strip_newlines=True) decodes a block of lines at once: the same lines, the
    same error (line and byte) after the same lines, whatever the block size, for line ends
    \\n, \\r\\n and \\r, multi-byte characters, a BOM, bad bytes and a last line without newline."""
    import random

    from speedopt import fileio

    def one_by_one(path):
        with open(path, "rb") as f:
            for number, raw in enumerate(f, 1):
                try:
                    yield raw.decode("utf-8").rstrip("\r\n")
                except UnicodeDecodeError as exc:
                    raise GcodeError(f"not valid UTF-8 ({exc.reason} at byte {exc.start})", number, str(path)) from None

    def read(lines):
        out = []
        try:
            out.extend(lines)
        except GcodeError as exc:
            out.append(str(exc))
        return out

    monkeypatch.setattr(fileio, "READ_BLOCK", block)
    rng = random.Random(block)
    pieces = [b"G1 X1 Y2", b"\n", b"\r\n", b"\r", b"\xc3\xa9", b"\xe2\x82\xac", b"\xe2\x82", b"\xff",
              b"\xef\xbb\xbf", b";c", b"\n\n", b"\xed\xa0\x80"]
    path = tmp_path / "lines.gcode"
    errors = 0
    for _ in range(300):
        data = b"".join(rng.choice(pieces) for _ in range(rng.randint(0, 40)))
        if rng.random() < 0.6:
            data = data.replace(b"\xff", b"x").replace(b"\xe2\x82", b"y").replace(b"\xed\xa0\x80", b"z")
        path.write_bytes(data)
        want = read(one_by_one(path))
        assert read(strict_utf8_lines(path, GcodeError, strip_newlines=True)) == want
        errors += bool(want) and want[-1].startswith(str(path))
    assert errors > 20  # (bad bytes were met)
