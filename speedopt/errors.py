"""The one base class of speedopt's own errors: bad input or an infeasible problem.

The CLI prints these as one line and exits non-zero; anything else is a bug and keeps its traceback.
"""


class SpeedoptError(ValueError):
    """Bad input, an unreachable pose or an infeasible problem; the message says where."""


class InfeasibleError(SpeedoptError):
    """No timing satisfies the limits; names the limit, the drive and the place along the path."""

    def __init__(self, message: str, limit: str | None = None, drive: int | None = None, place: str | None = None):
        self.limit, self.drive, self.place = limit, drive, place
        super().__init__(message)
