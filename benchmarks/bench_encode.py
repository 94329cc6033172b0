"""The Klipper encoder's CPU time, replayed in one process (issue 16).

One in-process ``retime`` of a file records every call the run makes to its
:class:`~speedopt.firmware.encode.ChainEncoder` objects (construction, ``set_path``, ``add``,
``release``, ``reset``) and to :func:`~speedopt.firmware.encode.travel_entries`, with their
arguments; the calls are then made again on fresh encoders ``--rounds`` times, with the garbage
collector off, and each kind of call's CPU time is reported (the best round).  The encoder is
thus timed without the rest of the run around it, which on a shared machine varies more than
the encoder's own few percent of change: compare two trees by running this in each, alternately.

    python -m benchmarks.bench_encode FILE [--rounds N]
"""

from __future__ import annotations

import argparse
import gc
import sys
import tempfile
import time
from pathlib import Path

RECORDED = ("__init__", "set_path", "add", "release", "reset")


def record(gcode: Path) -> list[tuple]:
    """The encoder calls of one in-process retime of ``gcode``: (encoder id, name, args, kwargs)."""
    import speedopt.retime.travels as travels
    from speedopt.cli import main
    from speedopt.firmware import encode

    log: list[tuple] = []
    cls = encode.ChainEncoder
    original = {name: getattr(cls, name) for name in RECORDED}

    def recorded(name: str):
        fn = original[name]

        def call(self, *args, **kwargs):
            log.append((id(self), name, args, kwargs))
            return fn(self, *args, **kwargs)
        return call

    travel_entries = travels.travel_entries

    def travel_call(*args, **kwargs):
        log.append((0, "travel_entries", args, kwargs))
        return travel_entries(*args, **kwargs)

    for name in RECORDED:
        setattr(cls, name, recorded(name))
    travels.travel_entries = travel_call
    try:
        with tempfile.TemporaryDirectory() as out:
            main(["retime", str(gcode), "-o", f"{out}/out.gcode", "--report", f"{out}/report.json", "--jobs", "1",
                  "--firmware", "klipper"])
    finally:
        for name, fn in original.items():
            setattr(cls, name, fn)
        travels.travel_entries = travel_entries
    return log


def replay(log: list[tuple]) -> dict[str, float]:
    """Make the recorded calls again on fresh encoders: CPU seconds per kind of call."""
    from speedopt.firmware import encode

    encoders, spent = {}, dict.fromkeys((*RECORDED, "travel_entries"), 0.0)
    clock = time.process_time
    for key, name, args, kwargs in log:
        t = clock()
        if name == "__init__":
            encoders[key] = encode.ChainEncoder(*args, **kwargs)
        elif name == "travel_entries":
            encode.travel_entries(*args, **kwargs)
        else:
            getattr(encoders[key], name)(*args, **kwargs)
        spent[name] += clock() - t
    return spent


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("gcode", type=Path)
    ap.add_argument("--rounds", type=int, default=7)
    args = ap.parse_args(argv)
    log = record(args.gcode)
    replay(log)  # (warm: the paths' own caches are made by the recording run already)
    best: dict[str, float] = {}
    enabled = gc.isenabled()
    gc.disable()
    try:
        for _ in range(args.rounds):
            spent = replay(log)
            spent["total"] = sum(spent.values())
            for name, value in spent.items():
                best[name] = min(best.get(name, float("inf")), value)
    finally:
        if enabled:
            gc.enable()
    moves = sum(1 for _, name, _, _ in log if name == "add")
    print(f"{args.gcode.name}: {len(log)} encoder calls ({moves} moves), best of {args.rounds} replays")
    for name, value in best.items():
        print(f"  {name:15s} {value * 1e3:8.1f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
