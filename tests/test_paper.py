"""The paper's 5/10/20/40 s study: numbers, figures and CSVs, the CLI end to end."""

import csv
import json

import numpy as np
import pytest
from test_cli import run

from speedopt.paths import paper_helix
from speedopt.studies.knee import knee_of
from speedopt.studies.paper import DECOMPOSITION_TERMS, paper_study
from speedopt.timing import default_limits
from speedopt.timing.check import check_trajectory
from speedopt.timing.laws import make_law
from speedopt.timing.trajectory import Trajectory

LAWS = ("constant", "quintic")
JSON_KEYS = {"law", "durations_s", "peak_force_N", "peak_power_W", "quasi_static_force_N", "knee_duration_s",
             "min_duration_s"}


@pytest.fixture(scope="module", params=LAWS)
def study(request, machine):
    return paper_study(machine, request.param, samples=801)


def test_peak_force_falls_as_duration_grows(study):
    peaks = np.array([r.peak_force_N for r in study.results.values()])  # rows: 5, 10, 20, 40 s
    assert np.all(np.diff(peaks, axis=0) < 0), peaks
    # The dense curve too, as long as it is clearly above the quasi-static floor: close to the floor
    # it may creep up by millinewtons (inertia slightly relieving gravity at the peak's place).
    worst = study.curve_peak_force_N.max(axis=1)
    above = worst > 1.05 * study.quasi_static_peak_N.max()
    assert above[0] and np.all(np.diff(worst[above]) < 0)
    # and the paper's "strong growth at 5 s": more than twice the 40 s peak on every drive
    assert np.all(study.results[5.0].peak_force_N > 2 * study.results[40.0].peak_force_N)


def test_decomposition_adds_up(study, machine):
    for res in study.results.values():
        d = res.decomposition
        total = sum(d.at_peak[k] for k in DECOMPOSITION_TERMS)
        np.testing.assert_allclose(total, d.f_at_peak - d.f_qs_at_peak, atol=1e-9)
        np.testing.assert_allclose(np.abs(d.f_at_peak), res.peak_force_N, rtol=1e-12)
        np.testing.assert_allclose(d.sup["viscous"], machine.friction.viscous * res.check.peaks["velocity"])
    # Inertia, not friction, makes the 5 s peak: it is most of the excess over the quasi-static value.
    d5 = study.results[5.0].decomposition
    inertia = d5.at_peak["inertia_tangential"] + d5.at_peak["inertia_velocity"]
    assert np.all(inertia > 0.8 * (d5.f_at_peak - d5.f_qs_at_peak))


def test_40s_is_close_to_quasi_static(study):
    """Tolerance from the decomposition at 40 s, per drive.

    |peak|f| - peak|f_qs|| <= sup|viscous| + sup|inertia| + the dry-friction change at the peaks.
    The last term is the change of 0.05 |N| with the normal force plus the smoothed sign; away
    from slider reversals it is below 0.2 N (measured at most 0.17 N at the peaks).  With the
    reference machine the tolerance is 0.5-0.8 N (constant law) and 0.9-1.7 N (quintic), and it
    is itself at most 30 % of the quasi-static force: 40 s is nearly quasi-static.
    """
    d = study.results[40.0].decomposition
    tol = d.sup["viscous"] + d.sup["inertia_tangential"] + d.sup["inertia_velocity"] + 0.2
    qs = study.quasi_static_peak_N
    assert np.all(tol < 0.3 * qs), tol
    diff = study.results[40.0].peak_force_N - qs
    assert np.all(np.abs(diff) <= tol), (diff, tol)
    assert np.all(np.abs(d.at_peak["dry_friction"]) < 0.2)


def test_knee_lies_inside_the_study(study):
    assert study.knee_s is not None
    assert min(study.results) < study.knee_s < max(study.results)
    lo, hi = study.knee_range_s
    assert lo <= study.knee_s <= hi
    # Kneedle normalises away a and b in a + b / T^2: the knee is that of the pure 1 / T^2 curve.
    grid = study.curve_durations_s
    assert study.knee_s == pytest.approx(knee_of(grid, grid**-2.0), rel=0.1)


def test_min_duration_satisfies_the_limits(study, machine):
    limits = default_limits(machine)
    T = study.min_duration_s
    helix = paper_helix()

    def check(duration):
        traj = Trajectory(helix, machine, make_law(study.law, helix.length, duration))
        return check_trajectory(traj, limits, 4000, tolerance=0.0)

    assert check(T).ok
    shorter = check(0.99 * T)
    assert not shorter.ok and shorter.binding == study.min_duration_binding
    # consistent with the study's own per-duration feasibility
    for d, res in study.results.items():
        assert res.feasible == (d >= T)


@pytest.mark.slow
def test_cli_end_to_end(tmp_path):
    out = tmp_path / "paper"
    res = run("paper", "--out", str(out), "--law", "quintic", "--json")
    data = json.loads(res.stdout)
    assert JSON_KEYS <= set(data)
    assert data["law"] == "quintic" and data["durations_s"] == [5, 10, 20, 40]
    assert set(data["peak_force_N"]) == {"5", "10", "20", "40"}
    assert all(len(v) == 4 for v in data["peak_force_N"].values())
    assert len(data["quasi_static_force_N"]) == 4
    assert 5 < data["knee_duration_s"] < 40 and data["min_duration_s"] > 0
    pngs, csvs = sorted(out.glob("*.png")), sorted(out.glob("*.csv"))
    assert len(pngs) == 7 and len(csvs) == 8
    for png in pngs:
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and 10_000 < png.stat().st_size < 300_000, png
        assert png.with_suffix(".csv").exists()  # the data behind every figure
    for f in csvs:
        rows = list(csv.reader(f.open()))
        assert len(rows) >= 3 and all(len(r) == len(rows[0]) for r in rows), f
        assert all(np.isfinite(float(v)) for v in rows[1])
    assert all("quintic" in p.name for p in pngs if "fig12" not in p.name)
    full = json.loads((out / "paper-study-quintic.json").read_text())
    assert full["peak_force_N"] == data["peak_force_N"]


@pytest.mark.slow
def test_cli_table_names_law_and_files(tmp_path):
    out = tmp_path / "new" / "dir"
    res = run("paper", "--out", str(out), "--durations", "10,40")
    assert "time law constant" in res.stdout
    assert "knee" in res.stdout and "shortest duration" in res.stdout
    assert str(out / "paper-fig18-force-constant.png") in res.stdout
    bad = run("paper", "--out", str(out), "--durations", "5,-1", ok=False)
    assert bad.returncode == 2 and "durations" in bad.stderr
