"""The console script as a user runs it, for the end-to-end tests (``from console import run``:
tests/ is on the import path because conftest.py lives there)."""

import os
import shutil
import subprocess
import sys


def run(*args, ok=True):
    # The console script installed beside this interpreter, as a user would run it.
    exe = os.path.join(os.path.dirname(sys.executable), "speedopt")
    exe = exe if os.path.exists(exe) else shutil.which("speedopt")
    assert exe, "the speedopt console script is not installed"
    cmd = [exe, *args]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    if ok:
        assert res.returncode == 0, res.stderr
    return res
