"""Print chains: how a parsed G-code stream groups into chains, travels and retractions.

A print chain is a run of connected extrusion moves that the machine can print without stopping;
it is what gets one corner-blended path and one time-optimal speed profile.  Travels,
retractions and commands that matter to the motion end a chain; comments and the commands in
:data:`CHAIN_SAFE_COMMANDS` do not.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator

from .reader import Item, Move, Passthrough

# Commands that neither move nor stop the motion, so they do not split a print chain.
CHAIN_SAFE_COMMANDS = frozenset({
    "G20", "G21", "G90", "G91", "M82", "M83", "M73", "M104", "M106", "M107", "M117", "M118",
    "M140", "M141", "M204", "M205", "M220", "M221", "M486",
})


def chain_parts(items: Iterable[Item], part: int | None = None) -> Iterator[tuple[str, list[Move] | Move, bool]]:
    """Group a parsed stream into ``("print", [moves], more)``, ``("travel", move, False)`` and
    ``("retract", move, False)``, streaming.

    A print chain is a run of connected extrusion moves; travels, retractions and commands that
    matter (G92, G4, M400, T0, ... anything not in CHAIN_SAFE_COMMANDS) end it; comments do not.
    Zero-length travels (e.g. ``G1 F1800``) inside a chain join it with an empty interval.  With
    ``part``, a chain is handed out every ``part`` moves, ``more`` True while the same chain goes
    on (its last part may then be empty), so that memory is bounded by a part, not a chain.
    """
    chain: list[Move] = []  # moves of the current chain not handed out yet
    last: Move | None = None  # the chain's last extrusion (None: no chain)
    pending: list[Move] = []  # zero-length travels that join the chain if it goes on
    # (the chain's close is written out where it happens: a nested generator per close cost a
    # quarter of the grouping)
    for item in items:
        if isinstance(item, Passthrough):
            if last is not None and item.command is not None and item.command not in CHAIN_SAFE_COMMANDS:
                yield "print", chain, False
                for m in pending:
                    yield "travel", m, False
                chain, last, pending = [], None, []
            continue
        kind = item.kind
        if kind == "extrude":
            if last is not None and item.start == last.end and item.theta_start == last.theta_end:
                if pending:
                    chain.extend(pending)
                    pending = []
                chain.append(item)
            else:
                if last is not None:
                    yield "print", chain, False
                    for m in pending:
                        yield "travel", m, False
                    pending = []
                chain = [item]
            last = item
            if part is not None and len(chain) >= part:
                yield "print", chain, True
                chain = []
        elif kind == "travel" and last is not None and item.is_zero_length:
            pending.append(item)
        else:
            if last is not None:
                yield "print", chain, False
                for m in pending:
                    yield "travel", m, False
                chain, last, pending = [], None, []
            yield kind, item, False
    if last is not None:
        yield "print", chain, False
        for m in pending:
            yield "travel", m, False


def chains(items: Iterable[Item]) -> Iterator[tuple[str, list[Move] | Move]]:
    """Whole print chains and single travels/retractions: :func:`chain_parts` without parts."""
    for kind, obj, _ in chain_parts(items):
        yield kind, obj
