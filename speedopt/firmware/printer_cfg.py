"""A Klipper ``printer.cfg``: the ``[printer]`` and ``[extruder]`` values its look-ahead uses.

Klipper's config format is INI-like (``key: value`` or ``key = value``, ``#`` and ``;`` comments,
``[include FILE]`` sections, a ``#*#`` block that ``SAVE_CONFIG`` appends); only the keys the
planner reads are taken, in Klipper's units (mm, mm/s, mm/s^2).  ``[include]`` files are read
relative to the including file, as Klipper does (glob patterns included).
"""

from __future__ import annotations

import glob
import math
import os
from typing import TYPE_CHECKING

from ..errors import SpeedoptError
from .klipper import KlipperSettings

if TYPE_CHECKING:
    import configparser

# The keys read, each a KlipperSettings field of the same name.
PRINTER_KEYS = ("max_velocity", "max_accel", "minimum_cruise_ratio", "max_accel_to_decel", "square_corner_velocity")
EXTRUDER_KEYS = ("instant_corner_velocity", "max_extrude_only_velocity", "max_extrude_only_accel",
                 "nozzle_diameter", "filament_diameter")


def _parser() -> configparser.RawConfigParser:
    import configparser

    return configparser.RawConfigParser(inline_comment_prefixes=("#", ";"), comment_prefixes=("#", ";"),
                                        strict=False, delimiters=(":", "="), interpolation=None)


class PrinterConfigError(SpeedoptError):
    """A printer.cfg that cannot be read, or a value in it that is not a number in range."""


def _sections(path: str, seen: set[str]) -> list[tuple[str, str, dict[str, str]]]:
    """(file, section, values) of ``path`` and its includes, in the order Klipper reads them."""
    import configparser  # (imported by a run that reads a printer.cfg only)

    real = os.path.realpath(path)
    if real in seen:
        raise PrinterConfigError(f"{path}: includes itself")
    seen.add(real)
    try:
        with open(path, encoding="utf-8") as fh:
            text = fh.read()
    except (OSError, UnicodeDecodeError) as exc:
        raise PrinterConfigError(f"{path}: cannot read the printer config: {exc}") from None
    # SAVE_CONFIG's block is commented with '#*#': its values override the ones above.
    body, saved = [], []
    for line in text.splitlines():
        if not line.startswith("#*#"):
            body.append(line)
        elif saved or line[3:].lstrip().startswith("["):  # the block's header lines come before its first section
            saved.append(line[3:].lstrip())
    out = []
    for chunk in ("\n".join(body), "\n".join(saved)):
        parser = _parser()
        try:
            parser.read_string(chunk, source=path)
        except configparser.Error as exc:
            raise PrinterConfigError(f"{path}: not a printer config: {exc.message.splitlines()[0]}") from None
        for name in parser.sections():
            if name.startswith("include "):
                pattern = os.path.join(os.path.dirname(path), name[len("include "):].strip())
                found = sorted(glob.glob(pattern))
                if not found and not glob.has_magic(pattern):
                    raise PrinterConfigError(f"{path}: [{name}]: no such file {pattern}")
                for inc in found:
                    out.extend(_sections(inc, seen))
            else:
                out.append((path, name, dict(parser.items(name))))
    return out


def read_printer_cfg(path: str, base: KlipperSettings | None = None) -> KlipperSettings:
    """The planner's settings of a printer.cfg (values it does not set are ``base``'s, by default
    :class:`KlipperSettings`'); an old config with ``max_accel_to_decel`` and no
    ``minimum_cruise_ratio`` is planned the way current Klipper converts it."""
    values: dict[str, float] = {}
    for file, section, items in _sections(path, set()):
        keys = PRINTER_KEYS if section == "printer" else EXTRUDER_KEYS if section == "extruder" else None
        if keys is None:
            continue
        for key, value in items.items():
            if key not in keys:
                continue
            try:
                number = float(value)
            except ValueError:
                raise PrinterConfigError(f"{file}: [{section}] {key}: {value!r} is not a number") from None
            if not (math.isfinite(number) and number >= 0) or (number == 0 and key not in (
                    "minimum_cruise_ratio", "square_corner_velocity")):
                raise PrinterConfigError(f"{file}: [{section}] {key}: {value!r} must be a positive number")
            values[key] = number
    settings = base or KlipperSettings()
    if "max_accel_to_decel" in values and "minimum_cruise_ratio" not in values:
        # Current Klipper's conversion of the deprecated key.
        accel = values.get("max_accel", settings.max_accel)
        values["minimum_cruise_ratio"] = max(0.0, 1.0 - values["max_accel_to_decel"] / accel)
    try:
        return settings.updated(**values)
    except ValueError as exc:
        raise PrinterConfigError(f"{path}: {exc}") from None
