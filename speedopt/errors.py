"""The one base class of speedopt's own errors: bad input or an infeasible problem.

The CLI prints these as one line and exits non-zero; anything else is a bug and keeps its traceback.
"""


class SpeedoptError(ValueError):
    """Bad input, an unreachable pose or an infeasible problem; the message says where."""

    def __reduce__(self):
        # Subclasses take other constructor arguments than their args: rebuild from the state, so
        # that an error raised in a worker process reaches the parent intact (retime --jobs).
        return _rebuild, (type(self), self.args, self.__dict__)


def _rebuild(cls: type, args: tuple, state: dict) -> SpeedoptError:
    err = cls.__new__(cls)
    err.args = args
    err.__dict__.update(state)
    return err


class InfeasibleError(SpeedoptError):
    """No timing satisfies the limits; names the limit, the drive and the place along the path."""

    def __init__(self, message: str, limit: str | None = None, drive: int | None = None, place: str | None = None):
        self.limit, self.drive, self.place = limit, drive, place
        super().__init__(message)


class TimingError(InfeasibleError):
    """A timing method failed numerically (e.g. toppra's passes returned NaN or an empty set) where a
    timing may well exist: not proof of infeasibility, so a caller should fall back to a safer method
    (a smaller problem, a slower profile) before reporting it.  ``place`` says where along the path."""
