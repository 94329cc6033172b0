"""Signals and worker processes: a killed or terminated re-timing leaves no process and no file behind.

Each test runs ``speedopt retime --jobs 2`` on a file of several segments in a temporary directory,
waits until its worker processes exist, signals the parent, and checks that every worker is gone
within a few seconds, that the input is byte-identical and that no temporary file is left (for
SIGTERM and SIGHUP; SIGKILL cannot be caught, so its temporary file is removed by the next run).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

DATA = Path(__file__).parents[1] / "data"
SPEEDOPT = os.path.join(os.path.dirname(sys.executable), "speedopt")


def _children(pid: int) -> list[int]:
    """Every descendant of ``pid`` (Linux /proc)."""
    found, frontier = [], [pid]
    while frontier:
        parent = frontier.pop()
        try:
            kids = Path(f"/proc/{parent}/task/{parent}/children").read_text().split()
        except OSError:
            continue
        found += [int(k) for k in kids]
        frontier += [int(k) for k in kids]
    return found


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()[:80]
    except OSError:
        return "?"


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/task").exists(), reason="needs Linux /proc to find the workers")
@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM, signal.SIGHUP])
def test_workers_die_with_their_parent_and_nothing_is_left(tmp_path, sig):
    src = tmp_path / "in.gcode"
    src.write_bytes((DATA / "box-20mm.gcode").read_bytes())
    before = src.read_bytes()
    proc = subprocess.Popen([SPEEDOPT, "retime", str(src), "--jobs", "2"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, start_new_session=True)
    workers: list[int] = []
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None:
            workers = [pid for pid in _children(proc.pid) if _alive(pid)]
            if len(workers) >= 2:
                break
            time.sleep(0.05)
        assert proc.poll() is None and len(workers) >= 2, "the workers never started"
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=60)
    finally:  # a failed wait must not leave the re-timing behind (its own session, blocked on its pipes)
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate()
    gone_by = time.monotonic() + 10
    while any(_alive(pid) for pid in workers) and time.monotonic() < gone_by:
        time.sleep(0.05)
    left = [pid for pid in workers if _alive(pid)]
    for pid in left:
        os.kill(pid, signal.SIGKILL)
    assert not left, f"worker processes outlived their parent: {left}"
    assert src.read_bytes() == before, (proc.returncode, err.decode()[-2000:], [_cmdline(p) for p in workers])
    if sig != signal.SIGKILL:
        assert proc.returncode == 128 + sig and len(err.decode().strip().splitlines()) == 1, err
        assert sorted(p.name for p in tmp_path.iterdir()) == ["in.gcode"], err.decode()[-2000:]


RACE = """
import multiprocessing, os, signal, sys, time
from concurrent.futures import ProcessPoolExecutor
from speedopt.retime import segments

def start(pid_file):
    with open(pid_file + ".tmp", "w") as f:
        f.write(str(os.getpid()))
    os.replace(pid_file + ".tmp", pid_file)
    time.sleep(1.0)  # the parent is killed meanwhile: this worker starts up an orphan
    segments._die_with_parent()
    time.sleep(120)  # what a worker left behind does: wait for work that never comes

pool = ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("fork"), initializer=start,
                           initargs=(sys.argv[1],))
pool.submit(int, 1)
while not os.path.exists(sys.argv[1]):
    time.sleep(0.01)
os.kill(os.getpid(), signal.SIGKILL)
"""


@pytest.mark.skipif(not Path("/proc/self/task").exists(), reason="needs Linux /proc to see the worker")
def test_a_worker_whose_parent_died_before_its_start_up_ends(tmp_path):
    """A worker that reaches its start-up only after the re-timing was killed (right after the
    fork, before the worker could ask to die with it) ends at once instead of waiting forever."""
    pid_file, err = tmp_path / "worker.pid", tmp_path / "stderr.txt"
    with err.open("wb") as stderr:  # (a file, not a pipe: an orphan holding a pipe would block the wait)
        res = subprocess.run([sys.executable, "-c", RACE, str(pid_file)], stdout=subprocess.DEVNULL, stderr=stderr,
                             timeout=60, env={**os.environ, "PYTHONPATH": str(Path(__file__).parents[2])})
    assert res.returncode == -signal.SIGKILL, err.read_text()[-500:]
    worker = int(pid_file.read_text())
    gone_by = time.monotonic() + 10
    while _alive(worker) and time.monotonic() < gone_by:
        time.sleep(0.05)
    left = _alive(worker)
    if left:
        os.kill(worker, signal.SIGKILL)
    assert not left, "the orphaned worker outlived its parent"


def test_a_signal_between_the_workers_fork_and_the_pool_thread_start_still_ends_cleanly():
    """A termination signal can land in the first submit after the workers are forked and before
    the executor's manager thread starts (CI saw it: SIGHUP became "internal error: RuntimeError:
    cannot join thread before it is started"): closing such a pool kills its workers and raises
    nothing, so the Terminated exception goes on unwinding."""
    import concurrent.futures.process as cf_process
    import multiprocessing

    from speedopt.retime.segments import Segmented

    if not (hasattr(cf_process.ProcessPoolExecutor, "_launch_processes")
            and hasattr(cf_process, "_ExecutorManagerThread")):
        pytest.skip("this Python's process pool has other internals")
    method = "fork" if "fork" in multiprocessing.get_all_start_methods() else "spawn"
    pool = cf_process.ProcessPoolExecutor(1, mp_context=multiprocessing.get_context(method))
    pool._launch_processes()  # what the first submit does first ...
    pool._executor_manager_thread = cf_process._ExecutorManagerThread(pool)  # ... then the signal, before start()
    workers = list(pool._processes.values())
    segmented = Segmented.__new__(Segmented)
    segmented.pool = pool
    segmented._close_pool(kill=True)
    for process in workers:
        process.join(timeout=10)
    assert segmented.pool is None and not any(p.is_alive() for p in workers)
