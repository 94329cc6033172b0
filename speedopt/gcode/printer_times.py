"""The lines that tell a printer and its front ends about time, rewritten to a new time line.

* ``M73 P<percent> R<minutes remaining>`` (Marlin, Prusa firmware; PrusaSlicer's
  ``remaining_times``) and the silent-mode ``M73 Q<percent> S<minutes>``: rewritten from the
  elapsed and total time, in the numbers' own style (whole numbers stay whole: firmware reads
  them so);
* the slicer's estimate comment -- PrusaSlicer's ``; estimated printing time (normal mode) =
  1h 2m 3s``, OrcaSlicer's ``; total estimated time: 1h 2m 3s``, Cura's ``;TIME:3723`` -- states
  the new total in the slicer's own format, and the next line keeps the slicer's value as
  ``; speedopt: the slicer estimated ...`` (worded so that neither
  :func:`~speedopt.gcode.estimate.slicer_estimate` nor the front ends' parsers, which look for
  ``; estimated printing time``, ``total estimated time`` and ``;TIME:``, read it);
* Cura's ``;TIME_ELAPSED:<s>`` at each layer: the new elapsed time.

Times are seconds; every function is pure.
"""

from __future__ import annotations

import math
import re

from .estimate import is_estimate_line

_M73_WORD = re.compile(r"([PQRS])\s*([-+]?\d*\.?\d+)", re.IGNORECASE)
_TOTAL = re.compile(r"(total estimated time\s*[:=]\s*)([^;]*)", re.IGNORECASE)


def format_duration(seconds: float) -> str:
    """``1d 2h 3m 4s`` as PrusaSlicer and OrcaSlicer write it (whole seconds)."""
    if not math.isfinite(seconds):
        return str(seconds)
    s = int(round(max(seconds, 0.0)))
    d, s = divmod(s, 86400)
    h, s = divmod(s, 3600)
    m, s = divmod(s, 60)
    return (f"{d}d " if d else "") + (f"{h}h " if h or d else "") + (f"{m}m " if m or h or d else "") + f"{s}s"


def is_m73(text: str) -> bool:
    return text.lstrip()[:3].upper() == "M73" and not text.lstrip()[3:4].isdigit()


def is_time_line(text: str) -> bool:
    """True for the lines :func:`retimed_lines` rewrites: M73 and the slicer's time comments."""
    # ("73" first: no other character upper-cases to a digit, so every M73 line has it)
    return ("73" in text and is_m73(text)) or is_estimate_line(text)


def _number_like(original: str, value: float) -> str:
    """``value`` written with as many decimals as ``original`` had (none: a whole number)."""
    decimals = len(original.split(".", 1)[1]) if "." in original else 0
    return f"{value:.{decimals}f}"


def retimed_m73(text: str, elapsed: float, total: float) -> str:
    """An ``M73`` line with its progress (P, Q: % of ``total``) and remaining time (R, S:
    minutes) at ``elapsed`` seconds; other words (C, D: time to a change) and a comment kept."""
    code, sep, comment = text.partition(";")
    remaining = max(total - elapsed, 0.0)
    percent = 100.0 * min(max(elapsed / total, 0.0), 1.0) if total > 0 else 100.0

    def new(match: re.Match) -> str:
        letter, value = match.group(1), match.group(2)
        number = percent if letter.upper() in "PQ" else remaining / 60.0
        return f"{letter}{_number_like(value, number)}"

    return _M73_WORD.sub(new, code) + sep + comment


def retimed_estimate(text: str, elapsed: float, total: float) -> list[str]:
    """The slicer's time comment ``text`` for the new time line: an estimate states ``total``
    and is followed by a comment keeping the slicer's value; Cura's ``;TIME_ELAPSED:`` states
    ``elapsed``.  A line that is neither is returned unchanged."""
    body = text[1:].strip()
    low = body.lower()
    if low.startswith("time_elapsed:"):
        return [f";TIME_ELAPSED:{elapsed:.6f}"]
    if low.startswith("time:"):
        return [f";TIME:{int(round(total))}", f";speedopt: the slicer estimated TIME {body[5:].strip()}"]
    if low.startswith("estimated printing time") and "=" in body:
        label, _, value = body.partition("=")
        mode = label[len("estimated printing time"):].strip()
        kept = f"; speedopt: the slicer estimated {mode + ' ' if mode else ''}= {value.strip()}"
        return [f"; {label.strip()} = {format_duration(total)}", kept]
    match = _TOTAL.search(text)
    if match is not None:
        value = match.group(2)
        trailing = value[len(value.rstrip()):]
        new = text[:match.start(2)] + format_duration(total) + trailing + text[match.end(2):]
        return [new, f"; speedopt: the slicer estimated total = {value.strip()}"]
    return [text]


def retimed_lines(text: str, elapsed: float, total: float) -> list[str]:
    """A time line (:func:`is_time_line`) rewritten for ``elapsed`` of ``total`` seconds."""
    if is_m73(text):
        return [retimed_m73(text, elapsed, total)]
    return retimed_estimate(text, elapsed, total)
