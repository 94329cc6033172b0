"""Options and helpers shared by subcommands."""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from typing import Any

from ..kinematics import load_checked_machine
from ..machine import LIMIT_RANGES, Machine


def add_machine_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--machine", metavar="FILE", default=None,
                   help="machine description (TOML); default: the built-in reference machine")


def machine_from(args: argparse.Namespace) -> Machine:
    return load_checked_machine(args.machine)


def _range_text(above, minval, maxval, below) -> str:
    parts = []
    if above is not None:
        parts.append(f"> {above:g}")
    if minval is not None:
        parts.append(f">= {minval:g}")
    if maxval is not None:
        parts.append(f"<= {maxval:g}")
    if below is not None:
        parts.append(f"< {below:g}")
    return " and ".join(parts)


def number(above: float | None = None, minval: float | None = None, maxval: float | None = None,
           below: float | None = None):
    """An argparse type: a finite float in the given range (Klipper's ``getfloat(above=, maxval=)``).

    The range is checked where the option is parsed, so a value no computation can honour (1e-300,
    1e300, inf, nan) is one line naming the option, not an overflow deep inside a solver.
    """
    allowed = _range_text(above, minval, maxval, below)

    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        if not (math.isfinite(v) and (above is None or v > above) and (minval is None or v >= minval)
                and (maxval is None or v <= maxval) and (below is None or v < below)):
            raise argparse.ArgumentTypeError(f"must be a finite number {allowed}, got {text!r}")
        return v

    parse.allowed = allowed  # for tests and help texts
    return parse


def integer(minval: int | None = None, maxval: int | None = None):
    """An argparse type: an integer in [minval, maxval]."""
    allowed = _range_text(None, minval, maxval, None)

    def parse(text: str) -> int:
        try:
            v = int(text.strip())
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if (minval is not None and v < minval) or (maxval is not None and v > maxval):
            raise argparse.ArgumentTypeError(f"must be an integer {allowed}, got {text!r}")
        return v

    parse.allowed = allowed
    return parse


# One range per concept, shared by every command that has the option (docs/reliability.md lists them).
# Drive limits (N, W, m/s, m/s^2, m/s^3), the same ranges as a machine file's [limits]: the ceilings
# are far beyond any printer drive but keep products of limits finite; below the floors the
# planners divide by numbers that underflow.
force_limit, power_limit, velocity_limit, acceleration_limit, jerk_limit = (
    number(minval=LIMIT_RANGES[name][0], maxval=LIMIT_RANGES[name][1])
    for name in ("force", "power", "velocity", "acceleration", "jerk"))
NO_LIMIT = math.inf  # what an "or none" limit type returns for 'none': Limits.replace switches it off


def or_none(parse):
    """An argparse type: ``parse``'s value, or 'none' (NO_LIMIT: that limit is switched off)."""
    def parse_or_none(text: str) -> float:
        return NO_LIMIT if text.strip().lower() == "none" else parse(text)

    parse_or_none.allowed = f"{getattr(parse, 'allowed', '')} or none"
    return parse_or_none


duration_s = number(minval=1e-3, maxval=1e6)  # a traversal time: 1 ms to 11.6 days
# Coarser grids cannot resolve a path's forces between their points; finer ones only cost memory.
grid_size = integer(minval=50, maxval=100_000)
sample_count = integer(minval=2, maxval=100_000)  # time samples of a trajectory (rows of its CSV)
jobs_count = integer(minval=1, maxval=1024)
# G-code side (mm, mm/s, mm^3/s): below 1 um a corner blend is below any printer's resolution (and
# below what the path grid can honour); a filament is 1.75, 2.85 or 3 mm.
tolerance_mm = number(minval=1e-3, maxval=10.0)
speed_mm_s = number(minval=0.1, maxval=1e5)
flow_mm3_s = number(minval=0.01, maxval=1e5)
filament_diameter_mm = number(minval=0.1, maxval=10.0)
MAX_SWEEP_POINTS = 10_000  # a sweep longer than this is a typo (a step of 1e-9), not a study


def plot_file(text: str) -> str:
    """An argparse type: a figure file whose extension matplotlib can write (no extension: PNG)."""
    from matplotlib.backend_bases import FigureCanvasBase

    suffix = os.path.splitext(text)[1].lower().lstrip(".")
    formats = sorted(set(FigureCanvasBase.get_supported_filetypes()) - {"pgf"})  # pgf needs a LaTeX install
    if suffix and suffix not in formats:
        raise argparse.ArgumentTypeError(
            f"cannot write a figure as .{suffix}; give a file ending in .{', .'.join(formats)}, got {text!r}")
    return text


def print_json(data: Any) -> None:
    json.dump(data, sys.stdout, indent=2)
    sys.stdout.write("\n")


def available_cpus() -> int:
    """CPUs this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1
