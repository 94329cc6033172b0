"""Issue 18: no input file, machine file or option value gets a traceback.

Every case runs the command line in this process (``speedopt.cli.main``, the console script's
entry point) and checks the exit code, that stderr is exactly one line (at most one for accepted
input) and that no Python warning was printed.  The reproducers of ``tests/data/hardening`` are
copies of ``../shared/gcode/repro``.  A few cases run ``python -m speedopt.cli`` in a subprocess
(Ctrl-C while the heavy modules load, the console script's own output).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import textwrap
import warnings
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import speedopt.cli as cli
from speedopt.machine import _POD_SCHEMA, _SCHEMA

DATA = Path(__file__).parents[1] / "data" / "hardening"
REFERENCE_TOML = (Path(cli.__file__).parent.parent / "machines" / "reference.toml").read_text()
REPO = Path(__file__).parents[2]


def run_cli(capsys, argv: list[str]) -> tuple[int, str, list[str]]:
    """(exit code, stdout, stderr lines) of ``speedopt ARGV``; Python warnings count as stderr lines."""
    capsys.readouterr()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")  # a warning shown once per process must show every time here
        try:
            code = cli.main([str(a) for a in argv])
        except SystemExit as exc:  # argparse (bad option, --help)
            code = exc.code if isinstance(exc.code, int) else 2
    out, err = capsys.readouterr()
    lines = err.splitlines() + [f"warning: {w.category.__name__}: {w.message}" for w in caught]
    return code, out, lines


def assert_one_line_error(code: int, lines: list[str], expected: str, exit_code: int = 2) -> None:
    assert code == exit_code, lines
    assert len(lines) == 1, lines
    assert "Traceback" not in lines[0]
    assert expected in lines[0], lines[0]


def machine_file(tmp_path: Path, name: str, old: str, new: str) -> Path:
    """The reference machine with one line changed."""
    assert old in REFERENCE_TOML
    f = tmp_path / f"{name}.toml"
    f.write_text(REFERENCE_TOML.replace(old, new, 1))
    return f


@pytest.fixture(scope="module")
def tiny_csv(tmp_path_factory) -> Path:
    """A three-point path, 4 mm long: cheap for every command."""
    f = tmp_path_factory.mktemp("paths") / "tiny.csv"
    f.write_text("x,y,z\n0.01,0,0.01\n0.012,0,0.01\n0.012,0.002,0.01\n")
    return f


# --- the table: (argv, exit code, a fragment of the one stderr line) -------------------------
# "{tmp}" is replaced by a temporary directory, "{data}" by tests/data/hardening.

SQUARE = "{data}/square.gcode"
OUT = "{tmp}/out.gcode"
TRAJ = ["trajectory", "--samples", "2", "--csv", "{tmp}/t.csv"]

CASES = {
    # G-code: the command-name parser
    "G1e400": (["retime", "{data}/invalid-overflow-command-number.gcode", "-o", OUT, "--jobs", "1"], 2,
               "invalid-overflow-command-number.gcode:3: G command number '1e400'"),
    # CSV paths, in every command that reads one
    **{f"{cmd[0]}-{name}": ([*cmd, "--path", f"{{data}}/{name}.csv"], 2, msg)
       for cmd in (["optimise-duration", "--method", "uniform"], TRAJ, ["sweep", "--durations", "4", "--jobs", "1"])
       for name, msg in (("csv-all-rows-identical", "csv-all-rows-identical.csv: all points coincide"),
                         ("csv-value-1e308", "csv-value-1e308.csv:3: coordinates must be within +-10 m"),
                         ("csv-two-points-1e-10m-apart", "csv-two-points-1e-10m-apart.csv: all points coincide"))},
    # machine-file reproducers
    "machine-pods-not-tables": ([*TRAJ, "--machine", "{data}/machine-pods-not-tables.toml"], 2,
                                "[[pods]] #1: must be a table"),
    "machine-pods-lists": ([*TRAJ, "--machine", "{data}/machine-pods-lists.toml"], 2,
                           "[[pods]] #1: must be a table (rail_point, rail_direction, attachment, body), got [1]"),
    "machine-400-digit-integer": ([*TRAJ, "--machine", "{data}/machine-400-digit-integer.toml"], 2,
                                  "[platform] mass: must be at most 100 kg"),
    "machine-centre-of-mass-1e300": ([*TRAJ, "--machine", "{data}/machine-centre-of-mass-1e300.toml"], 2,
                                     "[platform] centre_of_mass: each component must be within +-10 m"),
    # options
    "max-speed-1e-300": (["retime", SQUARE, "-o", OUT, "--max-speed", "1e-300"], 2, "argument --max-speed"),
    "max-flow-1e-300": (["retime", SQUARE, "-o", OUT, "--max-flow", "1e-300"], 2, "argument --max-flow"),
    "filament-1e-300": (["retime", SQUARE, "-o", OUT, "--filament-diameter", "1e-300"], 2,
                        "argument --filament-diameter: must be a finite number >= 0.1 and <= 10"),
    "filament-1e300": (["retime", SQUARE, "-o", OUT, "--filament-diameter", "1e300"], 2,
                       "argument --filament-diameter"),
    "tolerance-1e-20": (["retime", SQUARE, "-o", OUT, "--tolerance", "1e-20"], 2, "argument --tolerance"),
    "durations-inf": (["sweep", "--durations", "4:inf:1"], 2, "argument --durations: start, stop and step must be "
                                                               "finite"),
    "durations-1e-9-step": (["sweep", "--durations", "4:40:1e-9"], 2, "gives 3.6e+10 values, more than 10000"),
    "durations-tiny-value": (["sweep", "--durations", "1e-300,4"], 2, "argument --durations: every value must be"),
    "force-limits-zero": (["sweep", "--force-limits", "0,10"], 2, "argument --force-limits: every value must be"),
    "vary-product": (["sweep", "--vary", "platform_mass=0.1:0.5:0.0001", "--vary", "link_mass=0:1:0.1"], 2,
                     "44011 sweep points"),
    "vary-friction-1e-300": (["sweep", "--vary", "friction.sign_velocity_scale=1e-300", "--durations", "4"], 2,
                             "friction.sign_velocity_scale: must be between 1e-06 and 1 m/s"),
    "sweep-grid-2": (["sweep", "--grid", "2"], 2, "argument --grid: must be an integer >= 50"),
    "optimise-grid-2": (["optimise-duration", "--grid", "2"], 2, "argument --grid: must be an integer >= 50"),
    "scheduler": (["sweep", "--scheduler", "notanaddress"], 2, "argument --scheduler: expected a Dask scheduler"),
    "scheduler-port": (["sweep", "--scheduler", "tcp://localhost:99999"], 2, "argument --scheduler"),
    "plot-optimise": (["optimise-duration", "--plot", "x.xyz"], 2, "argument --plot: cannot write a figure as .xyz"),
    "plot-sweep": (["sweep", "--plot", "x.xyz"], 2, "argument --plot: cannot write a figure as .xyz"),
    "plot-validate": (["validate", "--plot", "x.xyz"], 2, "argument --plot: cannot write a figure as .xyz"),
    "samples-1e9": (["trajectory", "--samples", "1000000000"], 2, "argument --samples: must be an integer >= 2 and "
                                                                  "<= 100000"),
    "samples-1": (["sweep", "--samples", "1"], 2, "argument --samples: must be an integer >= 2"),
    "duration-nan": (["trajectory", "--duration", "nan"], 2, "argument --duration: must be a finite number"),
    "paper-durations": (["paper", "--out", "{tmp}/p", "--durations", "5,inf"], 2, "argument --durations"),
    "jobs-0": (["retime", SQUARE, "-o", OUT, "--jobs", "0"], 2, "argument --jobs: must be an integer >= 1"),
    "force-limit-1e300": (["optimise-duration", "--force-limit", "1e300"], 2, "argument --force-limit"),
    "unknown-option": (["trajectory", "--nonsense"], 2, "unrecognized arguments: --nonsense"),
    "no-command": ([], 2, "speedopt: error: choose a command"),
    "missing-machine": ([*TRAJ, "--machine", "{tmp}/missing.toml"], 2, "missing.toml: file: not found"),
    "unwritable-output": (["trajectory", "--samples", "2", "--csv", "{tmp}/no/such/dir/t.csv"], 2, "t.csv"),
}

# Machine files: one value changed in the reference machine -> (old line, new line, message).
MACHINE_CASES = {
    "gravity-1e300": ("gravity = [0.0, 0.0, -9.81]", "gravity = [0.0, 0.0, -1e300]",
                      "[machine] gravity: each component must be within +-100 m/s^2"),
    "nozzle-1e300": ("nozzle = [0.0, 0.0, -0.05]", "nozzle = [0.0, 0.0, -1e300]",
                     "[platform] nozzle: each component must be within +-10 m"),
    "sign-velocity-scale-1e-300": ("sign_velocity_scale = 1.0e-3", "sign_velocity_scale = 1e-300",
                                   "[friction] sign_velocity_scale: must be between 1e-06 and 1 m/s"),
    "theta-720": ("theta_max_deg = 30.0", "theta_max_deg = 720", "[workspace] theta_max_deg: must be at most 90 deg"),
    "elevation-1000": ("min_link_elevation_deg = 5.0", "min_link_elevation_deg = 1000",
                       "[workspace] min_link_elevation_deg: must be at most 89 deg"),
    "z-max-1e300": ("z_max = 0.15", "z_max = 1e300", "[workspace] z_max: must be within +-10 m"),
    "condition-below-1": ("max_condition = 50.0", "max_condition = 0.5",
                          "[workspace] max_condition: must be between 1"),
    "force-nan": ("force = 20.0", "force = nan", "[limits] force: must be finite"),
    "power-1e300": ("power = 10.0", "power = 1e300", "[limits] power: must be between 0.01 and 1e+12 W"),
    "mass-bool": ("mass = 0.30", "mass = true", "[slider] mass: must be a number"),
    "bad-toml": ("[links]", "[links", "TOML syntax"),
}


@pytest.mark.parametrize("case", CASES)
def test_bad_input_is_one_line(case, capsys, tmp_path):
    argv, exit_code, expected = CASES[case]
    argv = [a.replace("{tmp}", str(tmp_path)).replace("{data}", str(DATA)) for a in argv]
    code, _, lines = run_cli(capsys, argv)
    assert_one_line_error(code, lines, expected, exit_code)


@pytest.mark.parametrize("case", MACHINE_CASES)
def test_bad_machine_value_names_key_and_range(case, capsys, tmp_path):
    old, new, expected = MACHINE_CASES[case]
    f = machine_file(tmp_path, case, old, new)
    code, _, lines = run_cli(capsys, ["trajectory", "--samples", "2", "--csv", tmp_path / "t.csv", "--machine", f])
    assert_one_line_error(code, lines, f"{f}: {expected}")


def test_byte_order_mark_is_accepted(capsys, tmp_path):
    """Windows editors write a UTF-8 BOM: the TOML and CSV files must still read."""
    toml = tmp_path / "bom.toml"
    toml.write_text(REFERENCE_TOML, encoding="utf-8-sig")
    csv = tmp_path / "bom.csv"
    csv.write_text("x,y,z\n0.01,0,0.01\n0.012,0,0.01\n0.012,0.002,0.01\n", encoding="utf-8-sig")
    assert toml.read_bytes().startswith(b"\xef\xbb\xbf")
    out = tmp_path / "t.csv"
    code, _, lines = run_cli(capsys, ["trajectory", "--samples", "3", "--machine", toml, "--path", csv,
                                      "--csv", out])
    assert code == 0 and lines == []
    rows = out.read_text().splitlines()
    assert len(rows) == 4
    x_start = float(rows[1].split(",")[1])
    assert x_start == pytest.approx(0.01)  # the first point, read from the row after the BOM header


def test_valid_power_3e5_machine_is_accepted(capsys, tmp_path):
    """machine-power-3e5.toml is valid (its false infeasibility is another issue): it loads and runs."""
    code, _, lines = run_cli(capsys, ["trajectory", "--samples", "2", "--csv", tmp_path / "t.csv",
                                      "--machine", DATA / "machine-power-3e5.toml"])
    assert code == 0 and lines == []


def test_sweep_with_every_point_infeasible_lists_the_rows(capsys):
    code, out, lines = run_cli(capsys, ["sweep", "--force-limits", "1,2", "--grid", "50", "--jobs", "1"])
    assert code == 0 and lines == []
    assert out.count("infeasible: force limit") == 2  # drive 3 needs 5.5 N to creep
    assert "every one of the 2 points is infeasible" in out
    code, out, _ = run_cli(capsys, ["sweep", "--force-limits", "1", "--grid", "50", "--jobs", "1", "--json"])
    rows = json.loads(out)["rows"]
    assert code == 0 and len(rows) == 1 and rows[0]["infeasible"] and "drive" in rows[0]["reason"]


def test_same_concept_same_range_in_every_command(capsys):
    """--grid 49 is refused and 50 accepted wherever a grid is an option (by the same parser)."""
    parser = cli.build_parser()
    commands = parser._subparsers._group_actions[0].choices
    grid_commands = [name for name, p in commands.items() if any("--grid" in a.option_strings for a in p._actions)]
    assert {"optimise-duration", "sweep"} <= set(grid_commands)
    for name in grid_commands:
        action = next(a for a in commands[name]._actions if "--grid" in a.option_strings)
        assert action.type.allowed == ">= 50 and <= 100000"
    code, _, lines = run_cli(capsys, ["sweep", "--grid", "49", "--durations", "4"])
    assert code == 2 and len(lines) == 1


# --- the error path itself ------------------------------------------------------------------

def test_internal_error_is_one_line_with_a_report_hint(capsys, monkeypatch, tmp_path):
    import speedopt.cli.trajectory as trajectory

    def broken(args):
        raise ZeroDivisionError("float division by zero")

    monkeypatch.setattr(trajectory, "run", broken)
    monkeypatch.delenv(cli.DEBUG_ENV, raising=False)
    code, _, lines = run_cli(capsys, ["trajectory"])
    assert_one_line_error(code, lines, "speedopt trajectory: internal error: ZeroDivisionError: float division by zero",
                          exit_code=1)
    assert "please report it" in lines[0] and "--debug" in lines[0]
    for argv, env in ((["trajectory", "--debug"], None), (["trajectory"], "1")):
        if env:
            monkeypatch.setenv(cli.DEBUG_ENV, env)
        code, _, lines = run_cli(capsys, argv)
        assert code == 1 and lines[0].startswith("Traceback") and "internal error" in lines[-1]


def test_ctrl_c_while_running_is_one_line(capsys, monkeypatch):
    import speedopt.cli.trajectory as trajectory

    def interrupted(args):
        raise KeyboardInterrupt

    monkeypatch.setattr(trajectory, "run", interrupted)
    code, _, lines = run_cli(capsys, ["trajectory"])
    assert code == 130 and lines == ["speedopt trajectory: interrupted"]


@pytest.mark.parametrize(("module", "line"), [("numpy", "speedopt: interrupted"),
                                              ("casadi", "speedopt optimise-duration: interrupted")])
def test_ctrl_c_while_modules_load_is_one_line(module, line):
    """SIGINT delivered while a heavy module is being imported: exit 130, one line.  numpy loads
    with the command's module (before the command runs); CasADi where the command first builds
    the machine's Functions (a run that finds them compiled never imports it).

    The child sends itself SIGINT from an import hook the moment the module is imported, so the
    signal lands inside the real import, deterministically (a fresh cache makes the command build).
    """
    child = textwrap.dedent(f"""
        import os, signal, sys

        class InterruptOn:
            def find_spec(self, name, path=None, target=None):
                if name == {module!r}:
                    os.kill(os.getpid(), signal.SIGINT)
                return None

        sys.meta_path.insert(0, InterruptOn())
        from speedopt.cli import main
        sys.exit(main(["optimise-duration"]))
    """)
    with tempfile.TemporaryDirectory() as cache:
        env = {**os.environ, "PYTHONPATH": str(REPO), "SPEEDOPT_CACHE": cache}
        res = subprocess.run([sys.executable, "-c", child], capture_output=True, text=True, timeout=120, env=env)
    assert res.returncode == 130, res.stderr
    assert res.stderr.splitlines() == [line]
    assert res.stdout == ""


def test_entry_module_imports_nothing_heavy():
    """The console script's module must load without CasADi, toppra, numpy or matplotlib, so Ctrl-C
    during their import reaches main's handler."""
    code = "import sys, speedopt.cli; print(sorted(m for m in ('casadi', 'toppra', 'numpy', 'matplotlib', " \
           "'scipy') if m in sys.modules))"
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                         env={**os.environ, "PYTHONPATH": str(REPO)})
    assert res.returncode == 0 and res.stdout.strip() == "[]", res.stdout + res.stderr


def test_a_named_command_imports_its_own_module_only():
    """Every command name (aliases too) maps to its module, and naming one builds its parser
    alone: ``retime`` loads neither the optimiser's nor the sweep's command module."""
    parser = cli.build_parser()
    assert set(parser._subparsers._group_actions[0].choices) == set(cli.COMMAND_MODULES)
    code = ("import sys; from speedopt.cli import main\n"
            "try:\n    main(['retime', '--help'])\nexcept SystemExit:\n    pass\n"
            "print(sorted(m for m in sys.modules if m.startswith('speedopt.cli.') and m != 'speedopt.cli.common'))")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                         env={**os.environ, "PYTHONPATH": str(REPO)})
    assert res.returncode == 0, res.stderr
    assert res.stdout.splitlines()[-1] == "['speedopt.cli.retime', 'speedopt.cli.signals']"


def test_console_script_bad_option_end_to_end(tmp_path):
    """The real process: one stderr line, exit 2, nothing on stdout."""
    res = subprocess.run([sys.executable, "-m", "speedopt.cli", "sweep", "--durations", "4:inf:1"],
                         capture_output=True, text=True, timeout=60, env={**os.environ, "PYTHONPATH": str(REPO)})
    assert res.returncode == 2 and res.stdout == ""
    assert res.stderr.splitlines() == [
        "speedopt sweep: error: argument --durations: start, stop and step must be finite, got 4:inf:1 "
        "(see speedopt sweep --help)"]


# --- random values ---------------------------------------------------------------------------

NASTY = ["0", "-0", "1e-300", "1e300", "-1e300", "inf", "-inf", "nan", "1e400", "0x10", "1_000", " 5 ", "", "1e-9",
         "9" * 400, "1,2", "4:40:1e-9", "4:inf:1", "\u2028", "\x00", "-1", "50", "2", "1e5", "0.001"]
option_text = st.one_of(
    st.sampled_from(NASTY),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers(min_value=-10**30, max_value=10**30).map(str),
    st.text(max_size=8),
)

# One cheap command per option: an accepted value must still finish in well under a second.
OPTION_COMMANDS = {
    "trajectory --duration": ["trajectory", "--samples", "3", "--csv", "{tmp}/t.csv", "--path", "{tiny}"],
    "optimise-duration --force-limit": ["optimise-duration", "--method", "uniform", "--path", "{tiny}"],
    "optimise-duration --power-limit": ["optimise-duration", "--method", "uniform", "--path", "{tiny}"],
    "optimise-duration --velocity-limit": ["optimise-duration", "--method", "uniform", "--path", "{tiny}"],
    "optimise-duration --acceleration-limit": ["optimise-duration", "--method", "uniform", "--path", "{tiny}"],
    "optimise-duration --jerk-limit": ["optimise-duration", "--method", "uniform", "--path", "{tiny}"],
    "optimise-duration --grid": ["optimise-duration", "--method", "uniform", "--path", "{tiny}"],
    "retime --tolerance": ["retime", SQUARE, "-o", OUT, "--jobs", "1"],
    "retime --max-speed": ["retime", SQUARE, "-o", OUT, "--jobs", "1"],
    "retime --max-flow": ["retime", SQUARE, "-o", OUT, "--jobs", "1"],
    "retime --filament-diameter": ["retime", SQUARE, "-o", OUT, "--jobs", "1", "--max-flow", "10"],
    "retime --offset": ["retime", SQUARE, "-o", OUT, "--jobs", "1"],
    "retime --jobs": ["retime", SQUARE, "-o", OUT],
    "sweep --jobs": ["sweep", "--durations", "4", "--samples", "20", "--path", "{tiny}"],
    "sweep --grid": ["sweep", "--durations", "4", "--samples", "20", "--path", "{tiny}"],
    "sweep --force-limits": ["sweep", "--samples", "20", "--grid", "50", "--path", "{tiny}", "--jobs", "1",
                             "--method", "uniform"],
}
HYPOTHESIS = settings(max_examples=100, deadline=None, derandomize=True,
                      suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


@HYPOTHESIS
@given(option=st.sampled_from(sorted(OPTION_COMMANDS)), value=option_text)
def test_random_option_values(option, value, capsys, tmp_path, tiny_csv):
    base = [a.replace("{tmp}", str(tmp_path)).replace("{data}", str(DATA)).replace("{tiny}", str(tiny_csv))
            for a in OPTION_COMMANDS[option]]
    if option == "sweep --force-limits" and ":" in value:
        value = value.split(":")[0]  # a long start:stop:step would be a long (valid) sweep
    code, _, lines = run_cli(capsys, [*base, f"{option.split()[1]}={value}"])
    assert code in (0, 2), lines
    assert len(lines) <= 1, lines
    assert not any("Traceback" in line or "internal error" in line for line in lines)
    if code == 2:
        assert lines, "exit 2 must say why"


toml_value = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(min_value=-10**400, max_value=10**400),
    st.booleans(),
    st.text(max_size=6),
    st.lists(st.floats(allow_nan=True, allow_infinity=True), max_size=4),
    st.lists(st.integers(min_value=-10**30, max_value=10**30), min_size=3, max_size=3),
    st.lists(st.lists(st.integers(0, 3), max_size=2), max_size=4),
    st.sampled_from([0, -1, 1e-300, 1e300, 720, 1e6, "none", [0, 0, 0], [0, 0, 1e300], [1e-300, 0, 0]]),
)


def toml_literal(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return {"inf": "inf", "-inf": "-inf", "nan": "nan"}.get(repr(v), repr(v))
    if isinstance(v, int):
        return str(v)
    if isinstance(v, str):
        return json.dumps(v)
    return "[" + ", ".join(toml_literal(x) for x in v) + "]"


MACHINE_KEYS = [(s, k) for s, keys in _SCHEMA.items() for k in keys] + [("pods", k) for k in _POD_SCHEMA]


@settings(max_examples=50, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(key=st.sampled_from(MACHINE_KEYS), value=toml_value)
def test_random_machine_values(key, value, capsys, tmp_path):
    section, name = key
    lines = REFERENCE_TOML.splitlines()
    start = lines.index("[[pods]]") if section == "pods" else lines.index(f"[{section}]")
    i = next(j for j in range(start + 1, len(lines)) if lines[j].split("=")[0].strip() == name)
    lines[i] = f"{name} = {toml_literal(value)}"
    f = tmp_path / "random.toml"
    f.write_text("\n".join(lines) + "\n")
    code, _, err = run_cli(capsys, ["trajectory", "--samples", "2", "--csv", tmp_path / "t.csv", "--machine", f])
    assert code in (0, 2), err
    assert len(err) <= 1, err
    assert not any("Traceback" in line or "internal error" in line for line in err)
    if code == 2:
        assert err and str(f) in err[0]


@settings(max_examples=30, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(rows=st.lists(st.lists(st.one_of(st.floats(allow_nan=True, allow_infinity=True).map(repr),
                                        st.sampled_from(["", "x", "1e308", "0.01", "0.0100000001", " "])),
                              min_size=1, max_size=4), max_size=5),
       bom=st.booleans())
def test_random_csv_paths(rows, bom, capsys, tmp_path):
    f = tmp_path / "random.csv"
    f.write_text("x,y,z\n" + "".join(",".join(r) + "\n" for r in rows), encoding="utf-8-sig" if bom else "utf-8")
    code, _, err = run_cli(capsys, ["trajectory", "--samples", "2", "--csv", tmp_path / "t.csv", "--path", f])
    assert code in (0, 2), err
    assert len(err) <= 1, err
    assert not any("Traceback" in line or "internal error" in line for line in err)


def test_sigint_handler_is_restored_after_loading(capsys):
    """main's 'exit at once' handler is only for the import phase; a library caller keeps its own."""
    before = signal.getsignal(signal.SIGINT)
    run_cli(capsys, ["trajectory", "--samples", "1"])
    assert signal.getsignal(signal.SIGINT) is before
