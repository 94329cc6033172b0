"""The safe profile: what a chain gets when the time-optimal route cannot time it.

Every move of the chain is timed alone, rest to rest, with the paper's quintic law at the
shortest duration whose exact re-check passes (:func:`~speedopt.timing.uniform.shortest_uniform_duration`).
A single line or arc is smooth geometry and the law a polynomial, so the re-check samples
resolve the drive forces without gaps; stopping at every vertex makes the corner blends
irrelevant.  It is slow (a stop at each vertex) but it needs nothing from the optimiser that
failed, so a valid file always gets an output.  Only a move that no motion can make within the
limits (gravity and friction alone exceed the force limit while creeping) still raises.
"""

from __future__ import annotations

import numpy as np

from ..errors import InfeasibleError, SpeedoptError
from ..gcode.reader import Move
from ..kinematics import WorkspaceError
from ..paths.blend import blend_corners
from ..timing.uniform import shortest_uniform_duration
from .feeds import shifted
from .options import RetimeOptions
from .timeline import Timeline

SAFE_CHECK_SAMPLES = 400  # exact re-check samples per move: one line or arc under a polynomial law
SAFE_PROFILE_SAMPLES = 65  # samples of each move's law handed to the feed pieces
PROGRAM_ERRORS = (TypeError, AttributeError, NameError, ImportError, AssertionError)


def is_timing_failure(exc: BaseException) -> bool:
    """True for a failure of the optimiser on valid input (an infeasible-looking LP, a failed
    re-check, a library's numerical error), False for bad input (malformed G-code, a point
    outside the printable region), which must reach the user."""
    if isinstance(exc, WorkspaceError):
        return False
    if isinstance(exc, SpeedoptError):
        return isinstance(exc, InfeasibleError)
    # A library's own error (toppra, ruckig, CasADi, numpy): numerical trouble on valid input.
    # Errors of program structure are bugs, which must not be hidden behind a fallback.
    return isinstance(exc, Exception) and not isinstance(exc, PROGRAM_ERRORS)


def failure_reason(exc: BaseException) -> str:
    """One line saying why the fast route failed."""
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    return lines[0] if lines else type(exc).__name__


def time_safely(moves: list[Move], options: RetimeOptions, timeline: Timeline, feature: str | None) -> None:
    """Put ``moves`` on the time line, each rest to rest with the quintic law."""
    for m in moves:
        path = blend_corners([shifted(m, options.offset)], options.tolerance, file=options.source_name)
        if path.length <= 0:
            continue  # F-only moves take no time
        result = shortest_uniform_duration(path, options.machine, options.limits, law="quintic",
                                           n_check=SAFE_CHECK_SAMPLES)
        law = result.trajectory.law
        t = np.linspace(0.0, law.duration, SAFE_PROFILE_SAMPLES)
        s, sd, _ = law.state(t)
        s = np.maximum.accumulate(s)
        timeline.trajectory("print", timeline.t, result.trajectory, result.check)
        timeline.finish_move(m, 0.0, path.length, s, timeline.t + t, sd, feature)
        timeline.t += law.duration
