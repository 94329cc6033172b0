"""The ``speedopt`` command: a thin layer over the library, one module per subcommand.

One error path for every subcommand (:func:`main`):

- bad input (a file and line, a machine key, an option value) -> one line on stderr, exit 2;
- a bug (any other exception) -> one line ``internal error: ...`` with a hint to report it, exit 1;
  the traceback only with ``--debug`` or ``SPEEDOPT_DEBUG=1``;
- Ctrl-C -> one line, exit 130, also while the heavy modules (CasADi, toppra, matplotlib, ~2 s)
  load: this module imports nothing heavy, the subcommands are imported inside :func:`main`.
"""

from __future__ import annotations

import argparse
import gc
import importlib
import os
import signal
import sys

from .. import __version__
from .signals import Terminated, terminate_cleanly

# Subcommand modules, each with register(subparsers) setting func=run(args) -> int.
COMMANDS = ["optimise", "trajectory", "paper", "sweep", "retime", "validate", "replay"]
# The module of each command name (aliases included): a named command imports only its own
# module (the others pull in what it may not need: optimise-duration alone costs 0.2 s).
COMMAND_MODULES = {"optimise-duration": "optimise", "optimize-duration": "optimise", "trajectory": "trajectory",
                   "paper": "paper", "sweep": "sweep", "retime": "retime", "validate": "validate", "replay": "replay"}
DEBUG_ENV = "SPEEDOPT_DEBUG"
REPORT_HINT = ("this is a bug in speedopt: please report it with the command line and input files; "
               f"--debug or {DEBUG_ENV}=1 shows the traceback")


def one_line(text: str) -> str:
    """A message on one line (library messages may wrap)."""
    return " ".join(str(text).split())


class Parser(argparse.ArgumentParser):
    """argparse with a one-line error (the option and what is wrong) instead of usage + error."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {one_line(message)} (see {self.prog} --help)\n")


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser of every command, or with ``command`` (a name in :data:`COMMAND_MODULES`) of
    that one only (its module alone is imported)."""
    parser = Parser(
        prog="speedopt",
        description="Time-optimal print timing for a 4-DOF parallel 3D printer, from its inverse dynamics. "
                    "SI units everywhere except G-code (mm, mm/min).")
    parser.add_argument("--version", action="version", version=f"speedopt {__version__}")
    parser.add_argument("--debug", action="store_true",
                        help=f"show the traceback of an internal error (or set {DEBUG_ENV}=1)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in [COMMAND_MODULES[command]] if command in COMMAND_MODULES else COMMANDS:
        try:
            module = importlib.import_module(f".{name}", __name__)
        except ModuleNotFoundError as exc:
            if exc.name == f"{__name__}.{name}":
                continue  # subcommand not part of this build
            raise
        module.register(sub)
    parser.set_defaults(command_names=sorted(sub.choices))
    seen: set[int] = set()
    for subparser in sub.choices.values():  # aliases share one parser
        if id(subparser) not in seen:
            seen.add(id(subparser))
            subparser.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                                   help=f"show the traceback of an internal error (or set {DEBUG_ENV}=1)")
    return parser


def _exit_now(signum, frame) -> None:
    # Ctrl-C while modules load: nothing has been written yet, and a KeyboardInterrupt raised
    # inside the import machinery can be swallowed ("Exception ignored in ... _get_module_lock").
    os.write(2, b"speedopt: interrupted\n")
    os._exit(130)


def _debug_wanted(argv: list[str], args: argparse.Namespace | None) -> bool:
    if os.environ.get(DEBUG_ENV, "").strip().lower() not in ("", "0", "no", "false"):
        return True
    return bool(getattr(args, "debug", False)) if args is not None else "--debug" in argv


def _command_of(argv: list[str]) -> str:
    return next((a for a in argv if not a.startswith("-")), "")


# The variables OpenBLAS reads for its thread count, in its order of precedence.
BLAS_THREAD_ENV = ("OPENBLAS_NUM_THREADS", "GOTO_NUM_THREADS", "OMP_NUM_THREADS")


def run_program() -> int:
    """The ``speedopt`` program (console script and ``python -m speedopt``): :func:`main` in a
    process that does nothing else, with one BLAS thread (:func:`one_blas_thread`) and the garbage
    collector set for it (:func:`collect_for_one_job`)."""
    one_blas_thread()
    collect_for_one_job()
    code = main()
    # The process exits next: the interpreter's last collections would search every object made
    # since start-up for cycles (some 15 ms of a short run), and the memory is the system's now.
    gc.freeze()
    return code


def one_blas_thread() -> None:
    """Start OpenBLAS with one thread, unless the environment already says how many.

    speedopt's BLAS work is many small products, which run fastest on one thread (threads
    contending on a few cores make them far slower; the re-timing and the sweeps limit BLAS to one
    thread anyway, see :mod:`speedopt.blas`), so the thread pool OpenBLAS starts when numpy is
    imported only costs: about 0.1 CPU s per run, a sixth of a short re-timing's start-up.  It
    must happen before numpy is imported; sub-processes inherit it.
    """
    if "numpy" not in sys.modules and not any(os.environ.get(k) for k in BLAS_THREAD_ENV):
        os.environ["OPENBLAS_NUM_THREADS"] = "1"


def collect_for_one_job() -> None:
    """Set this process's garbage collector for one batch job: what is loaded by now is never
    collected (``gc.freeze``), and the young generation collects after 10,000 allocations instead
    of 700.  A re-timing allocates millions of small objects, nearly all freed by reference
    counting: the default settings spend about 1.5 % of a run on collections that find nothing.
    For a process that runs one command and exits (an embedding program keeps its own settings)."""
    gc.freeze()
    gc.set_threshold(10_000, 20, 20)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = None
    name = "speedopt"
    try:
        try:
            previous = signal.signal(signal.SIGINT, _exit_now)
        except ValueError:  # not the main thread (an embedding program): leave signals alone
            previous = None
        try:
            # (a command's options, help and errors need its parser only; no command or a
            # mistyped one gets every command's)
            parser = build_parser(_command_of(argv))
        finally:
            if previous is not None:
                signal.signal(signal.SIGINT, previous)
        args = parser.parse_args(argv)
        if not getattr(args, "func", None):
            parser.error(f"choose a command: {', '.join(args.command_names)}")
        name = f"speedopt {args.command}"
        with terminate_cleanly():
            return int(args.func(args) or 0)
    except Terminated as stop:
        print(f"{name}: stopped by {signal.Signals(stop.signum).name}", file=sys.stderr)
        return 128 + stop.signum
    except SystemExit:
        raise
    except KeyboardInterrupt:
        print(f"{name}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # The reader went away (speedopt ... | head): not an error; stop writing to the closed pipe.
        try:
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        except (OSError, ValueError):
            pass
        return 0
    except Exception as exc:
        return _report(exc, name if args is not None else f"speedopt {_command_of(argv)}".rstrip(),
                       _debug_wanted(argv, args))


def _report(exc: BaseException, name: str, debug: bool) -> int:
    """One line for ``exc`` on stderr; the exit code (2 bad input, 1 a bug)."""
    from ..errors import SpeedoptError

    if isinstance(exc, SpeedoptError):
        print(f"{name}: error: {one_line(exc)}", file=sys.stderr)
        return 2
    if isinstance(exc, OSError):  # a file that cannot be read or written, a full disk
        print(f"{name}: error: {one_line(exc)}", file=sys.stderr)
        return 2
    if isinstance(exc, MemoryError):
        print(f"{name}: error: not enough memory for this input (try smaller --grid or --samples)", file=sys.stderr)
        return 2
    if debug:
        import traceback

        traceback.print_exception(exc)
    print(f"{name}: internal error: {type(exc).__name__}: {one_line(exc)} ({REPORT_HINT})", file=sys.stderr)
    return 1


if __name__ == "__main__":
    sys.exit(main())
