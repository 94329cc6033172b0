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
