"""End-to-end runs of the console script."""

import csv
import io

import pytest
from console import run

from speedopt.timing.trajectory import CSV_COLUMNS


def test_trajectory_csv_to_stdout():
    res = run("trajectory", "--duration", "10", "--law", "quintic", "--samples", "11")
    rows = list(csv.reader(io.StringIO(res.stdout)))
    assert rows[0] == CSV_COLUMNS
    assert len(rows) == 12
    assert float(rows[-1][0]) == pytest.approx(10.0)
    # starts and ends at rest: drive velocities zero
    assert all(abs(float(v)) < 1e-12 for v in rows[1][9:13])


def test_trajectory_csv_file(tmp_path):
    out = tmp_path / "traj.csv"
    run("trajectory", "--duration", "5", "--samples", "101", "--csv", str(out))
    rows = list(csv.reader(out.open()))
    assert len(rows) == 102 and rows[0] == CSV_COLUMNS


def test_bad_input_is_one_line_error(tmp_path):
    res = run("trajectory", "--machine", str(tmp_path / "missing.toml"), ok=False)
    assert res.returncode == 2
    assert "missing.toml" in res.stderr and "Traceback" not in res.stderr
    res = run("trajectory", "--duration", "-1", ok=False)
    assert res.returncode == 2 and "--duration: must be a finite number >= 0.001" in res.stderr
