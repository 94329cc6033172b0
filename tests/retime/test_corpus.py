"""The stored corpus subset: real files from PrusaSlicer 2.5, CuraEngine 4.13 and Slic3r 1.3
(``tests/data/corpus/``, sliced by ``benchmarks/corpus.py`` with its generated shapes centred on
the origin), re-timed end to end and checked independently of the timing code by
``benchmarks/corpus_checks.py`` -- the same checks the full corpus runner applies."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from benchmarks.corpus_checks import check_retimed
from speedopt.cli import main as cli_main

CORPUS = Path(__file__).parents[1] / "data" / "corpus"

FILES = sorted(p.name for p in CORPUS.glob("*.gcode"))


def test_the_subset_is_small_and_spans_the_slicers():
    sizes = [(CORPUS / f).stat().st_size for f in FILES]
    assert max(sizes) < 100_000 and sum(sizes) < 2_000_000
    assert {f.split("-")[0] for f in FILES} == {"prusa", "cura", "slic3r"}


# Each file with the default caps, and drive-only (the other cap options are in the full corpus).
OPTIONS = [pytest.param((), id="default"),
           pytest.param(("--no-flow-limit",), id="drive-only", marks=pytest.mark.slow)]


@pytest.mark.parametrize("options", OPTIONS)
@pytest.mark.parametrize("name", FILES)
def test_corpus_file_retimes_and_passes_every_check(tmp_path, capsys, name, options):
    src = CORPUS / name
    out, report, table = tmp_path / "out.gcode", tmp_path / "report.json", tmp_path / "trajectory.csv"
    code = cli_main(["retime", str(src), "-o", str(out), "--jobs", "1", "--report", str(report),
                     "--csv", str(table), *options])
    err = capsys.readouterr().err
    assert code == 0, err
    data = json.loads(report.read_text())
    result = check_retimed(src, out, data, table, tolerance_mm=0.02)
    assert result.ok, result.failures
    # The output (written for Klipper, the default) replayed through Klipper's look-ahead: every
    # drive within its limits at every sampled instant.
    realised = data["realised"]
    assert realised["peak_ratio"]["force"] <= 1.005, realised["peak_ratio"]
    assert all(v == 0.0 for v in realised["time_above_s"].values()), realised["time_above_s"]
