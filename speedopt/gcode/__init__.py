"""G-code at the boundary of the project: reading, chain grouping, writing and files (mm, mm/min).

Everything that knows G-code text lives here; :mod:`speedopt.paths` turns the parsed moves into
geometry, and :mod:`speedopt.retime` times them.

* :mod:`~speedopt.gcode.reader` -- the streaming parser: :class:`Move` (SI positions, G-code
  E and F) and :class:`Passthrough` items with their line numbers;
* :mod:`~speedopt.gcode.estimate` -- the slicer's own print-time estimate from its comments;
* :mod:`~speedopt.gcode.chains` -- which items form a print chain and what interrupts one;
* :mod:`~speedopt.gcode.writer` -- re-emission of the stream with new feed rates per piece;
* :mod:`~speedopt.gcode.files` -- strict UTF-8 line reading and atomic replacement of files.
"""

from .chains import CHAIN_SAFE_COMMANDS, chain_parts, chains
from .estimate import SlicerEstimate, slicer_estimate
from .files import OutputError, atomic_output, atomic_write_lines, iter_lines, read_gcode, read_lines
from .reader import GcodeError, Item, Move, Passthrough, parse_gcode
from .writer import RetimedWriter

__all__ = ["CHAIN_SAFE_COMMANDS", "GcodeError", "Item", "Move", "OutputError", "Passthrough", "RetimedWriter",
           "atomic_output", "atomic_write_lines", "chain_parts", "chains", "iter_lines", "parse_gcode",
           "read_gcode", "read_lines", "SlicerEstimate", "slicer_estimate"]
