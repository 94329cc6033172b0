"""The slicer's own print-time estimate, read from the comments of a G-code file (seconds).

Slicers state it in different places:

* PrusaSlicer / Slic3r PE: ``; estimated printing time (normal mode) = 1h 2m 3s`` (also a
  ``(silent mode)`` line; the normal mode is preferred);
* OrcaSlicer / Bambu Studio: ``; total estimated time: 1h 2m 3s``;
* Cura: ``;TIME:1234`` in the header and ``;TIME_ELAPSED:1200.5`` at the end of every layer.
  CuraEngine run from the command line (without the Cura front end, which fills in the header)
  writes the placeholder ``;TIME:6666``; the estimate is then the last ``;TIME_ELAPSED:``.

:func:`slicer_estimate` reads every line once and keeps O(1) state, so it can be given a whole
file; :func:`is_estimate_line` says which lines it looks at, for a caller that keeps only those.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable

# What CuraEngine writes in ";TIME:" when no front end replaces it.
CURA_TIME_PLACEHOLDER = 6666.0

_DURATION = re.compile(r"(?:(\d+)d)?\s*(?:(\d+)h)?\s*(?:(\d+)m(?!s))?\s*(?:(\d+(?:\.\d+)?)s)?")
_ESTIMATE_LINE = re.compile(
    r"^;\s*(?:time:|time_elapsed:|estimated printing time)|total estimated time", re.IGNORECASE)


def is_estimate_line(line: str) -> bool:
    """True for the comment lines :func:`slicer_estimate` reads (a cheap pre-filter)."""
    # Every such line has "time" in some case; in ASCII text lower() finds it exactly as the
    # pattern's IGNORECASE does (which also takes a few non-ASCII letters: those lines are searched).
    return line.startswith(";") and (not line.isascii() or "time" in line.lower()) \
        and _ESTIMATE_LINE.search(line) is not None


def _duration_s(text: str) -> float | None:
    """``1d 2h 3m 4s`` (any part may be missing) in seconds, or None."""
    m = _DURATION.match(text.strip())
    if not m or not any(m.groups()):
        return None
    d, h, mi, s = (float(g) if g else 0.0 for g in m.groups())
    return ((d * 24 + h) * 60 + mi) * 60 + s


def _seconds(text: str) -> float | None:
    try:
        value = float(text)
    except ValueError:
        return None
    return value if math.isfinite(value) and value >= 0 else None


class SlicerEstimate:
    """Streaming form of :func:`slicer_estimate`: ``add`` each line (or only the comment lines),
    then read ``value``.  Keeps O(1) state whatever the file's length."""

    __slots__ = ("found", "elapsed")

    def __init__(self) -> None:
        self.found: dict[str, float] = {}
        self.elapsed: float | None = None  # the last ";TIME_ELAPSED:" so far

    def add(self, raw: str) -> None:
        if not raw.startswith(";"):
            return
        body = raw[1:].strip()
        low = body.lower()
        found = self.found
        if low.startswith("time_elapsed:"):
            value = _seconds(body[13:])
            if value is not None:
                self.elapsed = value
        elif low.startswith("time:") and "cura" not in found:
            value = _seconds(body[5:])
            if value is not None:
                found["cura"] = value
        if "total estimated time" in low and "total" not in found:
            value = _duration_s(re.split(r"total estimated time\s*[:=]", body, flags=re.I)[-1].split(";")[0])
            if value is not None:
                found["total"] = value
        if low.startswith("estimated printing time") and "=" in body:
            value = _duration_s(body.split("=", 1)[1])
            if value is not None:
                key = "normal" if "normal" in low or "(" not in low else "other"
                found.setdefault(key, value)

    @property
    def value(self) -> float | None:
        """The estimate in seconds from the lines added so far, or None."""
        found = dict(self.found)
        cura = found.pop("cura", None)
        if cura is None or cura == CURA_TIME_PLACEHOLDER:
            cura = self.elapsed
        if cura is not None:
            found["cura"] = cura
        for key in ("normal", "total", "other", "cura"):
            if key in found:
                return found[key]
        return None


def slicer_estimate(lines: Iterable[str]) -> float | None:
    """The slicer's print-time estimate in seconds, or None when the file states none.

    Preference: PrusaSlicer's normal mode, OrcaSlicer's total, another PrusaSlicer mode, then
    Cura's ``;TIME:`` (first occurrence) -- unless it is CuraEngine's placeholder 6666 or
    missing, when the last ``;TIME_ELAPSED:`` is the estimate (a placeholder without any
    TIME_ELAPSED is no estimate).  Lines may keep their newlines.
    """
    estimate = SlicerEstimate()
    for raw in lines:
        estimate.add(raw)
    return estimate.value
