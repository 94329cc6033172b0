"""What the printer makes of a written file: the ``realised`` block of the re-timing report.

:func:`realised_block` reads a re-timed file back from disk (after it has replaced its target, so
what is replayed is what the printer gets) and replays it through Klipper's look-ahead
(:mod:`speedopt.firmware`) with the printer.cfg values the output was written for
(``RetimeOptions.printer``, e.g. ``--printer-cfg``; ``moves_capped_by_max_velocity`` says
how many written moves its ``max_velocity`` slows); the file's own prologue
(``SET_VELOCITY_LIMIT``, ``M204``) applies from where it stands, as on the printer.  The block
compares the realised motion time with speedopt's estimate of the same motion (the estimate
without retractions, which the firmware plans as extrude-only moves: ``extrude_only_time_s``).

Only Klipper output gets the block by default (:func:`wants_realised`): generic output is meant
for firmwares whose planners this replay does not model, so a Klipper replay of it would claim
a time that no printer running it would take.

Units: SI in every key (s, m/s, shares 0..1); printer.cfg values are converted from mm.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from ..firmware import plan, replay_plan
from ..firmware.replay import moves_from_file
from .options import RetimeOptions
from .report import RetimeReport


def wants_realised(options: RetimeOptions, report: RetimeReport, requested: bool | None = None) -> bool:
    """Whether to replay the written file: ``requested`` if given, else for Klipper output only;
    never for a file left unchanged because speedopt had already re-timed it (no estimate of its own)."""
    if report.already_retimed:
        return False
    return options.firmware == "klipper" if requested is None else requested


def estimate_motion_s(report: RetimeReport) -> float:
    """speedopt's estimate of the motion the firmware counts as kinematic (s): retractions left out."""
    return report.duration_s - report.by_feature.get("retract", 0.0)


def realised_block(path: str | Path, options: RetimeOptions, report: RetimeReport) -> dict[str, Any]:
    """Replay the written file ``path`` through Klipper's look-ahead (``options.printer``, the
    machine, limits and offset of the run) and compare it with ``report``'s estimate.

    Raises what the replay raises (e.g. :class:`speedopt.errors.SpeedoptError` on non-finite
    drive states); :func:`add_realised` turns that into a warning.
    """
    start = time.process_time()
    printer = options.printer
    # speedopt.firmware.replay_lines, with the planned moves kept to see where max_velocity binds
    # (moves_from_file: the table of moves_from_items(parse_gcode(...)), read faster from speedopt's own lines)
    table = moves_from_file(path, printer)
    planned = plan(table)
    r = replay_plan(planned, options.machine, options.limits, options.offset, file=str(path))
    kinematic = planned.kinematic
    feeds = table.speed[kinematic]
    estimate = estimate_motion_s(report)
    return {
        "firmware": r.firmware,
        "printer": {"max_velocity_m_s": printer.max_velocity * 1e-3, "max_accel_m_s2": printer.max_accel * 1e-3,
                    "square_corner_velocity_m_s": printer.square_corner_velocity * 1e-3,
                    "minimum_cruise_ratio": printer.minimum_cruise_ratio, "lookahead": printer.lookahead},
        "moves": r.moves,
        "extrude_only_moves": r.extrude_only_moves,
        "duration_s": r.duration_s,
        "motion_time_s": r.motion_time_s,
        "extrude_only_time_s": r.extrude_only_time_s,
        "estimate_motion_s": estimate,
        "ratio_to_estimate": r.motion_time_s / estimate if estimate > 0 else None,
        "peak_ratio": dict(r.peak_ratio),
        "peak_force_N": list(r.peak_force_N),
        "peak_power_W": list(r.peak_power_W),
        "time_above_s": {k: share * r.motion_time_s for k, share in r.time_above.items() if r.limits.get(k)},
        "time_above_share": {k: share for k, share in r.time_above.items() if r.limits.get(k)},
        "max_corner_jump_m_s": r.max_corner_jump_mm_s * 1e-3,
        # F above printer.cfg's max_velocity is cut to it: the print is slower than written
        "peak_feed_m_s": float(feeds.max()) * 1e-3 if len(feeds) else 0.0,
        "moves_capped_by_max_velocity": int(np.count_nonzero(feeds > table.max_velocity[kinematic])),
        "replay_cpu_s": time.process_time() - start,
    }


def add_realised(report: RetimeReport, path: str | Path, options: RetimeOptions) -> bool:
    """Set ``report.realised`` to :func:`realised_block` of the written file ``path``; if the replay
    fails, warn in the report instead (no block).  True if the block was added."""
    if not Path(path).is_file():
        report.warn(f"{path}: not a regular file, so it cannot be read back: the report has no 'realised' block")
        return False
    try:
        report.realised = realised_block(path, options, report)
    except Exception as exc:  # any replay failure must become a warning, never a traceback
        report.realised = None
        report.warn(f"the report has no 'realised' block: the Klipper replay of the written file failed: {exc}")
        return False
    return True
