"""Re-time a slicer's G-code so that the print is as fast as the drives allow.

The stages, one module each, in the order the data flows::

    lines (files.iter_lines, or a list)
      -> parse_gcode                         items: Move / Passthrough, SI, with line numbers
      -> segments.Segmented                  cut at rest points; each segment timed on its own,
                                             here or in worker processes, output in file order
      -> stream.Stream + TimingRouter        one pass over a segment; items released in order
           -> chain.ChainTimer               a print chain: blended path, windowed topp
           -> batch.ShortChainBatch          short chains timed together, stops at the joints
           -> travels.TravelQueue            travels: reachability, ruckig, in batches
           -> Timeline.retraction            E-only moves: rest to rest, the [extruder]'s limits
      -> timeline.Timeline                   feed pieces by line, time, report, CSV rows
           (feeds: lengths and F pieces; caps: speed caps; report: totals and header)
      -> gcode.writer.RetimedWriter          the lines with new F per piece
      -> run: header, atomic file output     retime_gcode / retime_file / retime_stream_to

Timing model of the output:

* print chains and travels start and end at rest (the slicer's own joins are kept: a chain
  ends where the slicer travels, retracts or issues a command that is not motion-neutral);
* a move is cut into pieces where the optimal speed changes by more than the piece rule's
  fraction (:class:`~speedopt.retime.options.PieceRule`); each piece gets
  ``F = piece length / piece time`` (mm/min) along the *original* G-code move, so the sum of the
  pieces' times is the optimised time of that move (blends included); G2/G3 arcs keep one piece
  (cut, they would become chords off the arc);
* retractions and other E-only moves run from rest to rest at their F, within the machine's
  ``[extruder]`` limits as Klipper plans them (``timing.travel.extrude_only_time``; without an
  ``[extruder]``, the time their F implies, ``|E| / F``), and leave their line untouched;
  F-only moves take no time; dwell (G4) and heating waits are not counted.

The estimate in the header and the report is the sum of these times.  Every timing is re-checked
with the exact inverse dynamics.  Everything inside is SI; mm and mm/min appear only at the
G-code boundary and in the report's ``_mm`` fields.  All settings are one frozen
:class:`RetimeOptions`.
"""

from ..gcode.files import read_lines
from ..timing.statics import UnreachableError
from .caps import SpeedCaps
from .options import PieceRule, RetimeOptions, StreamSettings
from .report import RetimeReport, header_lines
from .run import retime_file, retime_gcode, retime_lines, retime_stream_to

__all__ = ["PieceRule", "RetimeOptions", "RetimeReport", "SpeedCaps", "StreamSettings", "UnreachableError",
           "header_lines", "read_lines", "retime_file", "retime_gcode", "retime_lines", "retime_stream_to"]
