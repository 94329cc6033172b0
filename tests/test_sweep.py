"""Design sweeps: physics of the curves, determinism across executors, Pareto sets, CLI outputs."""

import json
import logging
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from speedopt.cli.sweep import parse_vary
from speedopt.errors import SpeedoptError
from speedopt.studies.sweep import (
    DaskExecutor,
    ProcessExecutor,
    SerialExecutor,
    duration_tasks,
    frange,
    limit_tasks,
    machine_variants,
    mark_pareto,
    pareto_mask,
    parse_values,
    run_sweep,
)

GRID = 150  # topp grid points: coarse, but every result is still re-checked at 4000 samples


def run_cli(*args, ok=True):
    exe = os.path.join(os.path.dirname(sys.executable), "speedopt")
    exe = exe if os.path.exists(exe) else shutil.which("speedopt")
    res = subprocess.run([exe, "sweep", *args], capture_output=True, text=True, timeout=300)
    if ok:
        assert res.returncode == 0, res.stderr
    return res


def dominates(a, b):
    return np.all(a <= b) and np.any(a < b)


@pytest.fixture(scope="module")
def force_sweep(machine):
    tasks = limit_tasks(machine, "paper-helix", [4.0, 8.0, 12.0, 20.0, 40.0], grid=GRID, samples=1500)
    return tasks, run_sweep(tasks, SerialExecutor(), progress=False)


def test_core_does_not_import_dask():
    code = "import sys, speedopt.studies.sweep, speedopt.cli.sweep; print('distributed' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"


def test_values():
    assert frange(4, 5, 0.5) == [4.0, 4.5, 5.0]
    assert frange(0.1, 0.5, 0.05)[-1] == 0.5 and len(frange(0.1, 0.5, 0.05)) == 9
    assert parse_values("3, 4.5") == [3.0, 4.5]
    assert parse_values("8,none", allow_none=True) == [8.0, None]
    for bad in ("4:40", "a,b", "4:40:0", "40:4:1", "inf"):
        with pytest.raises(SpeedoptError):
            parse_values(bad, "--durations")


def test_duration_sweep_physics(machine):
    durations = [4.0, 6.0, 8.0, 10.0, 14.0, 20.0, 30.0]
    res = run_sweep(duration_tasks(machine, "paper-helix", durations, samples=1500), progress=False)
    rows = res.rows
    assert [r["duration_s"] for r in rows] == durations
    peak = np.array([r["peak_force_max_N"] for r in rows])
    # Beyond the inertia-dominated range (here all of it: the helix is inertia-bound below ~20 s)
    # a slower traversal needs less force, and less power.
    assert np.all(np.diff(peak) < 0)
    assert np.all(np.diff([r["peak_power_max_W"] for r in rows]) < 0)
    for r in rows:
        assert len(r["peak_force_N"]) == 4 and len(r["peak_power_W"]) == 4
        assert r["energy_J"] > 0 and r["friction_loss_J"] > 0
        # Friction is part of what the drives deliver, and the rest (gravity, kinetic energy) is not nothing.
        assert r["friction_loss_J"] < r["energy_J"]
    # Viscous losses fall with speed; Coulomb losses do not depend on it.
    assert np.all(np.diff([r["friction_loss_J"] for r in rows]) < 0)
    assert res.knee is not None and durations[0] < res.knee < durations[-1]
    assert rows[0]["within_limits"] is False and rows[-1]["within_limits"] is True
    assert all(r["pareto"] for r in rows)  # a strictly falling curve has no dominated point


def test_force_limit_sweep(force_sweep):
    _, res = force_sweep
    rows = res.rows
    assert rows[0]["infeasible"] and "force limit 4 N is infeasible" in rows[0]["reason"]
    assert rows[0]["duration_s"] is None and rows[0]["pareto"] is False
    ok = [r for r in rows if not r["infeasible"]]
    assert len(ok) == 4
    t = np.array([r["duration_s"] for r in ok])
    # More force never makes the shortest time longer (up to the re-check tolerance of topp on
    # its grid: at 40 N the power limit binds and the time is flat).
    assert np.all(t[1:] <= t[:-1] * (1 + 1e-3))
    assert t[0] > 1.5 * t[-1]
    for r in ok:
        assert r["peak_force_max_N"] <= r["force_limit_N"] * 1.005
        assert r["energy_J"] > 0 and r["friction_loss_J"] > 0
    assert res.objectives == ["duration_s", "force_limit_N"]


@pytest.mark.slow
def test_jobs_give_identical_rows(force_sweep, machine):
    tasks, serial = force_sweep
    pooled = run_sweep(tasks, ProcessExecutor(2), progress=False)
    assert pooled.rows == serial.rows  # exact: same computations, rows in task order
    dtasks = duration_tasks(machine, "paper-helix", [5.0, 9.0, 13.0], samples=1000)
    assert run_sweep(dtasks, ProcessExecutor(2, "spawn"), progress=False).rows == run_sweep(dtasks).rows


@pytest.mark.slow
def test_dask_local_cluster_identical_rows(force_sweep):
    distributed = pytest.importorskip("distributed", reason="dask[distributed] is not installed")
    tasks, serial = force_sweep
    tasks = tasks[:3]
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                                  silence_logs=logging.ERROR) as cluster:
        res = run_sweep(tasks, DaskExecutor(cluster.scheduler_address), progress=False)
        # The console script on the same cluster, against its own in-process run.
        args = ("--durations", "5,9", "--samples", "800", "--json")
        on_dask = json.loads(run_cli(*args, "--scheduler", cluster.scheduler_address).stdout)
    assert res.rows == serial.rows[:3]
    assert on_dask["rows"] == json.loads(run_cli(*args, "--jobs", "1").stdout)["rows"]


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 6), st.integers(0, 6), st.integers(0, 6)), min_size=1, max_size=30))
def test_pareto_mask_properties(points):
    pts = np.array(points, dtype=float)
    mask = pareto_mask(pts)
    front = pts[mask]
    assert mask.any()
    for i, p in enumerate(pts):
        if mask[i]:
            assert not any(dominates(q, p) for q in pts)
        else:
            assert any(dominates(q, p) for q in front)


@pytest.mark.slow
def test_machine_sweep_pareto(machine):
    masses = [0.1, 0.3, 0.5]
    tasks = limit_tasks(machine, "paper-helix", [10.0, 16.0], grid=GRID, samples=1500,
                        vary=[("platform_mass", masses)])
    res = run_sweep(tasks, progress=False)
    rows = res.rows
    assert [r["platform_mass"] for r in rows] == [0.1, 0.1, 0.3, 0.3, 0.5, 0.5]
    assert res.objectives == ["duration_s", "force_limit_N", "energy_J"] and res.varied == ["platform_mass"]
    # A lighter hotend is never slower at the same force limit.
    for f in (10.0, 16.0):
        t = [r["duration_s"] for r in rows if r["force_limit_N"] == f]
        assert t[0] <= t[1] * (1 + 1e-3) and t[1] <= t[2] * (1 + 1e-3) and t[0] < t[2]
    pts = np.array([[r[k] for k in res.objectives] for r in rows])
    par = [i for i, r in enumerate(rows) if r["pareto"]]
    assert par and len(par) < len(rows)
    for i in range(len(rows)):
        if rows[i]["pareto"]:
            assert not any(dominates(pts[j], pts[i]) for j in range(len(rows)))
        else:
            assert any(dominates(pts[j], pts[i]) for j in par)
    # Infeasible rows are never on the front; an unlimited limit is the costliest.
    marked = mark_pareto([{"a": 1.0, "infeasible": True}, {"a": 2.0, "infeasible": False}], ["a"])
    assert [r["pareto"] for r in marked] == [False, True]
    marked = mark_pareto([{"duration_s": 3.0, "power_limit_W": None}, {"duration_s": 3.0, "power_limit_W": 10.0},
                          {"duration_s": 2.0, "power_limit_W": None}], ["duration_s", "power_limit_W"])
    assert [r["pareto"] for r in marked] == [False, True, True]


def test_machine_variants_validate(machine):
    [(vals, m)] = machine_variants(machine, [("link_length", [0.45])])
    assert vals == {"link_length": 0.45} and m.link_length == 0.45
    with pytest.raises(SpeedoptError, match="platform_mas.*did you mean 'platform_mass'"):
        machine_variants(machine, [("platform_mas", [0.2])])
    with pytest.raises(SpeedoptError, match=r"link_length=0.1: .*too short"):
        machine_variants(machine, [("link_length", [0.1])])
    with pytest.raises(SpeedoptError, match="platform_mass=-0.1: must be > 0"):
        machine_variants(machine, [("platform_mass", [-0.1])])


@pytest.mark.slow
def test_cli_csv_png_json(tmp_path):
    csv_file, png = tmp_path / "d.csv", tmp_path / "d.png"
    res = run_cli("--durations", "6,10,20", "--samples", "800", "--jobs", "1", "--json", "--csv", str(csv_file),
                  "--plot", str(png))
    data = json.loads(res.stdout)
    assert [r["duration_s"] for r in data["rows"]] == [6, 10, 20]
    for key in ("peak_force_N", "peak_power_W", "energy_J", "friction_loss_J", "pareto"):
        assert key in data["rows"][0]
    assert "knee_duration_s" in data
    lines = csv_file.read_text().splitlines()
    assert len(lines) == 4 and "peak_force_1_N" in lines[0].split(",") and "friction_loss_J" in lines[0]
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    res = run_cli("--force-limits", "3,12", "--grid", str(GRID), "--samples", "800", "--jobs", "1", "--json",
                  "--plot", str(tmp_path / "l.png"))
    rows = json.loads(res.stdout)["rows"]
    assert rows[0]["force_limit_N"] == 3 and rows[0]["infeasible"] and "creeping" in rows[0]["reason"]
    assert rows[1]["duration_s"] > 0 and (tmp_path / "l.png").stat().st_size > 10_000


@pytest.mark.slow
def test_cli_bad_vary_is_one_line_error():
    for arg, text in (("platform_mas=0.1:0.5:0.1", "--vary platform_mas: not a machine parameter"),
                      ("link_length=0.1", "--vary link_length=0.1:")):
        res = run_cli("--vary", arg, ok=False)
        assert res.returncode == 2, res.stderr
        assert text in res.stderr and len(res.stderr.strip().splitlines()) == 1, res.stderr
    assert parse_vary(["platform_mass=0.1,0.2"]) == [("platform_mass", [0.1, 0.2])]
    for arg, text in (("platform_mass", "expected NAME=SPEC"),
                      ("platform_mass=a:b", "--vary platform_mass: expected start:stop:step")):
        with pytest.raises(SpeedoptError, match=text):
            parse_vary([arg])
