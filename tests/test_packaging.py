"""What an installed speedopt needs besides its Python modules is declared as package data.

An editable install and the tests read the source tree, so a data file missing from
``[tool.setuptools.package-data]`` goes unnoticed there, while ``pip install .`` leaves it out:
without its C source a compiled kernel is silently replaced by its (slower) reference code.
"""

from __future__ import annotations

import fnmatch
import os
import tomllib
from pathlib import Path

import speedopt
from speedopt.cli import BLAS_THREAD_ENV

ROOT = Path(speedopt.__file__).resolve().parent.parent
DATA_SUFFIXES = (".c", ".toml")  # read at run time from beside the modules


def _declared() -> dict[str, list[str]]:
    config = tomllib.loads((ROOT / "pyproject.toml").read_text("utf-8"))
    return config["tool"]["setuptools"]["package-data"]


def test_every_data_file_of_the_package_is_installed():
    declared = _declared()
    files = [p for p in (ROOT / "speedopt").rglob("*") if p.suffix in DATA_SUFFIXES and "__pycache__" not in p.parts]
    assert any(p.name == "kernel.c" for p in files)  # (the search finds the kernels' sources)
    missing = []
    for path in files:
        package = ".".join(path.parent.relative_to(ROOT).parts)
        patterns = declared.get(package, []) + declared.get("*", [])
        if not any(fnmatch.fnmatch(path.name, pattern) for pattern in patterns):
            missing.append(str(path.relative_to(ROOT)))
    assert not missing, f"not in pyproject.toml's package-data, so not installed: {missing}"


def test_the_console_script_is_the_program_entry():
    """``speedopt`` (the console script) and ``python -m speedopt`` run the same entry, which sets
    the garbage collector for one batch job and OpenBLAS to one thread before running the command."""
    import importlib
    import subprocess
    import sys

    target = tomllib.loads((ROOT / "pyproject.toml").read_text("utf-8"))["project"]["scripts"]["speedopt"]
    module, _, name = target.partition(":")
    assert callable(getattr(importlib.import_module(module), name))
    code = ("import gc, sys\nfrom speedopt.cli import run_program\nsys.argv = ['speedopt', '--version']\n"
            "try:\n    run_program()\nexcept SystemExit:\n    pass\n"
            "import numpy, threadpoolctl\n"
            "blas = [p['num_threads'] for p in threadpoolctl.threadpool_info() if p['user_api'] == 'blas']\n"
            "print(gc.get_threshold()[0], gc.get_freeze_count() > 0, blas)")
    env = {k: v for k, v in os.environ.items() if k not in BLAS_THREAD_ENV}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env).stdout
    assert out.split()[-3:] == ["10000", "True", "[1]"]
    # a thread count the user chose is left alone
    env["OMP_NUM_THREADS"] = "2"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env).stdout
    assert out.split()[-1] == "[2]"
    assert "run_program()" in (ROOT / "speedopt" / "__main__.py").read_text("utf-8")
