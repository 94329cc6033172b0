"""The generic output for the tests that check it (``from generic import ...``; tests/ is on the
import path because conftest.py lives there): F pieces on the slicer's moves.  The Klipper
encoding, the default, has its own tests in tests/firmware."""

from speedopt import retime as _retime

GEN = ("--firmware", "generic")  # on a command line


def _generic(function):
    def call(*args, **kw):
        if kw.get("options") is None:
            kw.setdefault("firmware", "generic")
        return function(*args, **kw)
    call.__doc__ = function.__doc__
    return call


retime_gcode = _generic(_retime.retime_gcode)
retime_file = _generic(_retime.retime_file)
