"""Options and helpers shared by subcommands."""

from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Any

from ..kinematics import load_checked_machine
from ..machine import Machine


def add_machine_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--machine", metavar="FILE", default=None,
                   help="machine description (TOML); default: the built-in reference machine")


def machine_from(args: argparse.Namespace) -> Machine:
    return load_checked_machine(args.machine)


def positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not v > 0 or v == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text!r}")
    return v


def int_at_least(minimum: int):
    """An argparse type: an integer >= ``minimum``."""
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if v < minimum:
            raise argparse.ArgumentTypeError(f"must be at least {minimum}, got {text!r}")
        return v

    return parse


sample_count = int_at_least(2)  # a sampling includes both ends
grid_size = int_at_least(50)  # coarser grids cannot resolve a path's forces between their points
jobs_count = int_at_least(1)


def print_json(data: Any) -> None:
    json.dump(data, sys.stdout, indent=2)
    sys.stdout.write("\n")


def available_cpus() -> int:
    """CPUs this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1
