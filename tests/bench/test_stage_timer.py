"""The retime benchmark's stage timers (benchmarks.bench_retime): a stage's CPU time counted once,
also where one of its functions calls another of the same stage."""

from __future__ import annotations

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # benchmarks/ is not installed with the package

from benchmarks.bench_retime import _stage_timer


def _busy(seconds: float) -> None:
    end = time.process_time() + seconds
    while time.process_time() < end:
        pass


def test_a_stage_called_from_within_itself_is_timed_once():
    spent, inside = {"writing": 0.0, "other": 0.0}, set()
    inner = _stage_timer(lambda: _busy(0.02), "writing", spent, False, inside)
    outer = _stage_timer(lambda: (_busy(0.02), inner()), "writing", spent, False, inside)
    start = time.process_time()
    outer()
    total = time.process_time() - start
    assert 0.04 <= spent["writing"] <= total + 1e-9
    inner()  # (on its own: timed)
    assert spent["writing"] >= 0.06 and not inside


def test_a_generator_stage_counts_each_step():
    spent = {"parsing": 0.0}
    steps = _stage_timer(lambda: (_busy(0.01) or k for k in range(3)), "parsing", spent, True)
    assert list(steps()) == [0, 1, 2] and spent["parsing"] >= 0.03
