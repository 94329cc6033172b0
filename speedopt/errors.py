"""The one base class of speedopt's own errors: bad input or an infeasible problem.

The CLI prints these as one line and exits non-zero; anything else is a bug and keeps its traceback.
"""


class SpeedoptError(ValueError):
    """Bad input, an unreachable pose or an infeasible problem; the message says where."""
