"""The ``speedopt`` command: a thin layer over the library, one module per subcommand."""

from __future__ import annotations

import argparse
import importlib
import sys

from .. import __version__
from ..errors import SpeedoptError

# Subcommand modules, each with register(subparsers) setting func=run(args) -> int.
COMMANDS = ["optimise", "trajectory", "paper", "sweep", "retime", "validate", "replay"]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="speedopt",
        description="Time-optimal print timing for a 4-DOF parallel 3D printer, from its inverse dynamics. "
                    "SI units everywhere except G-code (mm, mm/min).")
    parser.add_argument("--version", action="version", version=f"speedopt {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        try:
            module = importlib.import_module(f".{name}", __name__)
        except ModuleNotFoundError as exc:
            if exc.name == f"{__name__}.{name}":
                continue  # subcommand not part of this build
            raise
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except SpeedoptError as exc:
        print(f"speedopt {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:
        return 0
    except KeyboardInterrupt:
        print(f"speedopt {args.command}: interrupted (no file was changed)", file=sys.stderr)
        return 130
    except OSError as exc:
        print(f"speedopt {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
