"""Machine description: geometry, bodies, friction, drive limits and printable region.

A machine is read from TOML (see ``speedopt/machines/reference.toml``, the built-in default)
into frozen dataclasses.  Every value is validated; an error names the file and the key, e.g.
``reference.toml: [links] length: must be > 0, got -0.4``.  SI units throughout.

This module knows nothing of CasADi or paths.

Why one file of this length: every dataclass of the machine description and the table of valid
ranges that checks them live together, so that a key and its range cannot drift apart.
"""

from __future__ import annotations

import functools
import math
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field, fields, replace
from pathlib import Path as FilePath
from typing import Any

import numpy as np

from .errors import SpeedoptError

N_PODS = 4
REFERENCE = "reference"


class MachineError(SpeedoptError):
    """A machine description is missing, malformed or physically inconsistent."""

    def __init__(self, source: str, key: str, message: str):
        self.source, self.key = source, key
        super().__init__(f"{source}: {key}: {message}")



def machine_memo(fn: Callable) -> Callable:
    """``fn(machine, *args)`` (a function cached by machine, e.g. with lru_cache) with its results
    for the last machine object kept by identity: hashing a Machine costs microseconds, and a
    re-timing asks for the same machine's objects (dynamics, kinematics) many times per window."""
    last: dict = {}

    @functools.wraps(fn)
    def memo(machine: Machine, *args):
        hit = last.get(args)
        if hit is not None and hit[0] is machine:
            return hit[1]
        value = fn(machine, *args)
        last[args] = (machine, value)
        return value

    return memo

@dataclass(frozen=True)
class Pod:
    """One rail with its slider and parallelogram pod.

    ``rail_point`` and ``rail_direction`` (unit) give the slider-side edge midpoint
    ``S = rail_point + q * rail_direction``; ``attachment`` is the platform-side edge midpoint
    relative to the axis point O, in the frame of ``body`` ("platform" rotates with theta,
    "connector" sits on the rotation axis and does not rotate).
    """

    rail_point: tuple[float, float, float]
    rail_direction: tuple[float, float, float]
    attachment: tuple[float, float, float]
    body: str


@dataclass(frozen=True)
class Limits:
    """Per-drive limits, applied to every drive; None means unlimited.

    force N (|f_i|), power W (|f_i qd_i|), velocity m/s, acceleration m/s^2, jerk m/s^3.
    """

    force: float | None = 20.0
    power: float | None = 10.0
    velocity: float | None = 1.5
    acceleration: float | None = 50.0
    jerk: float | None = 5000.0

    def replace(self, **changes: float | None) -> Limits:
        """A copy with the given limits changed: None leaves a limit as it is, ``math.inf``
        switches it off (no limit at all, as None in a field)."""
        return replace(self, **{k: (None if v == math.inf else v) for k, v in changes.items() if v is not None})

    def as_dict(self) -> dict[str, float | None]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


@dataclass(frozen=True)
class Friction:
    """Slider-on-rail friction: (coulomb + normal_coefficient*|N|) * sgn(v) + viscous * v.

    sgn is smoothed as tanh(v / sign_velocity_scale) so optimisers can differentiate it.
    """

    coulomb: float
    normal_coefficient: float
    viscous: float
    sign_velocity_scale: float

    @property
    def is_zero(self) -> bool:
        return self.coulomb == 0 and self.normal_coefficient == 0 and self.viscous == 0


@dataclass(frozen=True)
class Workspace:
    """Printable region of the tip, and the margins the workspace check enforces."""

    radius: float
    z_min: float
    z_max: float
    theta_max_deg: float
    min_link_elevation_deg: float
    max_condition: float
    theta_scale: float

    def contains_tip(self, tip: np.ndarray, theta: np.ndarray, tol: float = 1e-9) -> np.ndarray:
        """Boolean mask: which tip positions (N, 3) and angles (N,) lie in the region."""
        tip = np.atleast_2d(tip)
        r2 = tip[:, 0] ** 2 + tip[:, 1] ** 2
        return (
            (r2 <= (self.radius + tol) ** 2)
            & (tip[:, 2] >= self.z_min - tol)
            & (tip[:, 2] <= self.z_max + tol)
            & (np.abs(np.atleast_1d(theta)) <= math.radians(self.theta_max_deg) + tol)
        )


@dataclass(frozen=True)
class Hotend:
    """What the hot end can melt: ``max_flow`` (m^3/s of molten filament) and the
    ``filament_diameter`` (m) its E words are measured in.  In the file: ``[hotend]``
    ``max_flow_mm3_s`` and ``filament_diameter_mm`` (mm^3/s and mm, as hot ends are rated)."""

    max_flow: float
    filament_diameter: float


@dataclass(frozen=True)
class Extruder:
    """What the extruder does with an extrude-only move (a retraction or unretraction), as Klipper's
    ``[extruder]`` does: it cruises at no more than ``max_velocity`` (m/s of filament) and speeds up
    and slows down at ``max_accel`` (m/s^2).  In the file: ``[extruder]``
    ``max_extrude_only_velocity`` and ``max_extrude_only_accel`` (mm/s and mm/s^2, as in printer.cfg)."""

    max_velocity: float
    max_accel: float


@dataclass(frozen=True)
class Machine:
    """A complete 3T1R four-pod machine (see the module docstring for units)."""

    name: str
    description: str
    gravity: tuple[float, float, float]
    pods: tuple[Pod, ...]
    link_length: float
    link_spacing: float
    link_mass: float
    slider_mass: float
    connector_mass: float
    platform_mass: float
    platform_com: tuple[float, float, float]
    platform_inertia: tuple[float, float, float]
    nozzle: tuple[float, float, float]
    friction: Friction
    limits: Limits
    workspace: Workspace
    hotend: Hotend | None = None  # None: the file has no [hotend], no flow cap of its own
    extruder: Extruder | None = None  # None: no [extruder], an E-only move takes |E| / F
    source: str = field(default="<built-in>", compare=False)

    @property
    def moving_mass(self) -> float:
        """Total mass carried by the drives (kg)."""
        n_conn = sum(p.body == "connector" for p in self.pods)
        return (
            N_PODS * self.slider_mass
            + 2 * N_PODS * self.link_mass
            + n_conn * self.connector_mass
            + self.platform_mass
        )

    def without_friction(self) -> Machine:
        return replace(self, friction=replace(self.friction, coulomb=0.0, normal_coefficient=0.0, viscous=0.0))

    def with_values(self, **changes: Any) -> Machine:
        """A copy with top-level fields changed (used by design sweeps), re-validated.

        Scalar fields are checked with the same rules as the file's keys (a mass must not be
        negative, a length must be positive); errors name the field.
        """
        for name, value in changes.items():
            kind = _FIELD_KINDS.get(name)
            if kind is not None:
                changes[name] = _value(f"{self.source} (changed)", name, kind, value, _FIELD_KEYS.get(name))
        if isinstance(changes.get("friction"), Friction):
            fr = changes["friction"]
            changes["friction"] = Friction(**{
                f.name: _value(f"{self.source} (changed)", f"friction.{f.name}", _SCHEMA["friction"][f.name],
                               getattr(fr, f.name), f"[friction] {f.name}") for f in fields(Friction)})
        m = replace(self, **changes)
        _check_consistency(m, m.source)
        return m


# --- loading -------------------------------------------------------------------------------

# section -> key -> kind; kinds: "pos" (> 0), "nonneg" (>= 0), "vec3", "unit3", "str", "any"
_SCHEMA: dict[str, dict[str, str]] = {
    "machine": {"name": "str", "description": "str", "gravity": "vec3"},
    "platform": {"mass": "pos", "centre_of_mass": "vec3", "inertia": "vec3nonneg", "nozzle": "vec3"},
    "links": {"length": "pos", "spacing": "pos", "mass": "nonneg"},
    "slider": {"mass": "nonneg"},
    "connector": {"mass": "nonneg"},
    "friction": {"coulomb": "nonneg", "normal_coefficient": "nonneg", "viscous": "nonneg",
                 "sign_velocity_scale": "pos"},
    "limits": {"force": "limit", "power": "limit", "velocity": "limit", "acceleration": "limit",
               "jerk": "limit"},
    "workspace": {"radius": "pos", "z_min": "float", "z_max": "float", "theta_max_deg": "nonneg",
                  "min_link_elevation_deg": "nonneg", "max_condition": "pos", "theta_scale": "pos"},
}
# Optional: a machine without it has no hot-end flow cap of its own.
_HOTEND_SCHEMA = {"max_flow_mm3_s": "pos", "filament_diameter_mm": "pos"}
# Optional: a machine without it times an E-only move as |E| / F.
_EXTRUDER_SCHEMA = {"max_extrude_only_velocity": "pos", "max_extrude_only_accel": "pos"}
_POD_SCHEMA = {"rail_point": "vec3", "rail_direction": "unit3", "attachment": "vec3", "body": "body"}
# Machine fields that with_values validates, by the kinds of their file keys.
_FIELD_KINDS = {"link_length": "pos", "link_spacing": "pos", "link_mass": "nonneg", "slider_mass": "nonneg",
                "connector_mass": "nonneg", "platform_mass": "pos", "platform_com": "vec3",
                "platform_inertia": "vec3nonneg", "nozzle": "vec3", "gravity": "vec3"}
_OPTIONAL = {("machine", "description"), ("limits", "jerk")}

# Allowed ranges (SI): (smallest, largest, unit) of a number, or of each component's magnitude for a
# vector. Far beyond any desktop printer, but every product the dynamics forms stays finite, so a
# typo (1e300, 1e-300, 720 degrees) is one line naming the key instead of "inf"/"nan" downstream.
_LENGTH_M, _MASS_KG = 10.0, 100.0
_BOUNDS: dict[str, tuple[float | None, float, str]] = {
    "[machine] gravity": (None, 100.0, "m/s^2"),
    "[platform] mass": (None, _MASS_KG, "kg"), "[platform] centre_of_mass": (None, _LENGTH_M, "m"),
    "[platform] inertia": (None, 100.0, "kg m^2"), "[platform] nozzle": (None, _LENGTH_M, "m"),
    "[links] length": (None, _LENGTH_M, "m"), "[links] spacing": (None, _LENGTH_M, "m"),
    "[links] mass": (None, _MASS_KG, "kg"), "[slider] mass": (None, _MASS_KG, "kg"),
    "[connector] mass": (None, _MASS_KG, "kg"),
    "[friction] coulomb": (None, 1e4, "N"), "[friction] normal_coefficient": (None, 10.0, ""),
    "[friction] viscous": (None, 1e5, "N s/m"), "[friction] sign_velocity_scale": (1e-6, 1.0, "m/s"),
    # The same ranges as the command line's limit options: below the floors the planners divide
    # by numbers that underflow (a limit of 1e-300 m/s gave a zero speed and numpy warnings).
    # Ceilings far beyond any drive, so that a "no limit to speak of" (1e9) means the same as none.
    "[limits] force": (1e-2, 1e9, "N"), "[limits] power": (1e-2, 1e12, "W"), "[limits] velocity": (1e-3, 100.0, "m/s"),
    "[limits] acceleration": (1e-2, 1e6, "m/s^2"), "[limits] jerk": (1.0, 1e9, "m/s^3"),
    "[workspace] radius": (None, _LENGTH_M, "m"), "[workspace] z_min": (None, _LENGTH_M, "m"),
    "[workspace] z_max": (None, _LENGTH_M, "m"),
    # theta is a tilt about x; the links cannot pass perpendicular to their rails.
    "[workspace] theta_max_deg": (None, 90.0, "deg"), "[workspace] min_link_elevation_deg": (None, 89.0, "deg"),
    "[workspace] max_condition": (1.0, 1e6, ""),  # a condition number is >= 1
    "[workspace] theta_scale": (None, _LENGTH_M, "m/rad"),
    "rail_point": (None, _LENGTH_M, "m"), "attachment": (None, _LENGTH_M, "m"),
    # printer.cfg units (mm of filament); the floors keep a retraction's time finite and sane.
    "[extruder] max_extrude_only_velocity": (1e-3, 1e5, "mm/s"),
    "[extruder] max_extrude_only_accel": (1e-2, 1e8, "mm/s^2"),
}
# (smallest, largest) of each drive limit; the command line's limit options share them.
LIMIT_RANGES = {k.split()[1]: v[:2] for k, v in _BOUNDS.items() if k.startswith("[limits]")}
# Machine fields that with_values validates -> the file key whose range applies.
_FIELD_KEYS = {"link_length": "[links] length", "link_spacing": "[links] spacing", "link_mass": "[links] mass",
               "slider_mass": "[slider] mass", "connector_mass": "[connector] mass", "platform_mass": "[platform] mass",
               "platform_com": "[platform] centre_of_mass", "platform_inertia": "[platform] inertia",
               "nozzle": "[platform] nozzle", "gravity": "[machine] gravity"}


def _bounds_of(key: str) -> tuple[float | None, float, str] | None:
    return _BOUNDS.get(key) or _BOUNDS.get(key.rsplit(" ", 1)[-1])  # pod keys: "[[pods]] #2 attachment"


def _unknown(source: str, where: str, key: str, allowed: list[str]) -> MachineError:
    key = str(key)
    import difflib  # (only for this message)

    hint = difflib.get_close_matches(key, allowed, n=1)
    extra = f" (did you mean '{hint[0]}'?)" if hint else f" (allowed: {', '.join(allowed)})"
    return MachineError(source, f"{where}{key}", "unknown key" + extra)


def _shown(v: Any) -> str:
    text = repr(v)
    return text if len(text) <= 40 else text[:37] + "..."  # a 400-digit integer need not be echoed


def _value(source: str, key: str, kind: str, v: Any, range_key: str | None = None) -> Any:
    bounds = _bounds_of(range_key or key)
    allowed = ""
    if bounds is not None:
        lo, hi, unit = bounds
        allowed = f"between {lo:g} and {hi:g}" if lo is not None else \
            (f"at most {hi:g}" if kind in ("pos", "nonneg", "limit", "vec3nonneg") else f"within +-{hi:g}")
        allowed = ("each component " if kind.startswith("vec3") else "") + "must be " + allowed + \
            (f" {unit}" if unit else "")

    def number(x: Any) -> float:
        if isinstance(x, bool) or not isinstance(x, int | float):
            raise MachineError(source, key, f"must be a number, got {_shown(x)}")
        try:
            x = float(x)
        except OverflowError:  # an integer beyond a double
            raise MachineError(source, key, f"{allowed or 'must be finite'}, got {_shown(v)}") from None
        if not math.isfinite(x):
            raise MachineError(source, key, f"must be finite, got {_shown(x)}")
        if bounds is not None and (abs(x) > bounds[1] or (bounds[0] is not None and x < bounds[0])):
            raise MachineError(source, key, f"{allowed}, got {_shown(v)}")
        return x

    if kind == "str":
        if not isinstance(v, str):
            raise MachineError(source, key, f"must be a string, got {v!r}")
        return v
    if kind == "body":
        if v not in ("platform", "connector"):
            raise MachineError(source, key, f"must be 'platform' or 'connector', got {v!r}")
        return v
    if kind.startswith("vec3") or kind == "unit3":
        if not isinstance(v, list | tuple) or len(v) != 3:
            raise MachineError(source, key, f"must be a list of 3 numbers, got {v!r}")
        vec = tuple(number(x) for x in v)
        if kind == "vec3nonneg" and min(vec) < 0:
            raise MachineError(source, key, f"must not be negative, got {v!r}")
        if kind == "unit3":
            big = max(abs(x) for x in vec)  # scale first: the squares of 1e200 overflow
            if big < 1e-12:
                raise MachineError(source, key, "must not be the zero vector")
            vec = tuple(x / big for x in vec)
            n = math.sqrt(sum(x * x for x in vec))
            vec = tuple(x / n for x in vec)
        return vec
    if kind == "limit":
        if v is False or v == "none":
            return None
        x = number(v)
        if x <= 0:
            raise MachineError(source, key, f"must be > 0 (or \"none\"), got {v!r}")
        return x
    x = number(v)
    if kind == "pos" and x <= 0:
        raise MachineError(source, key, f"must be > 0, got {v!r}")
    if kind == "nonneg" and x < 0:
        raise MachineError(source, key, f"must not be negative, got {v!r}")
    return x


def machine_from_dict(data: dict[str, Any], source: str = "<dict>") -> Machine:
    """Validate a parsed TOML document and build a :class:`Machine`."""
    allowed = [*_SCHEMA, "hotend", "extruder", "pods"]
    for section in data:
        if section not in allowed:
            raise _unknown(source, "", f"[{section}]", [f"[{s}]" for s in allowed])
    vals: dict[str, dict[str, Any]] = {}
    for section, keys in _SCHEMA.items():
        table = data.get(section)
        if table is None:
            raise MachineError(source, f"[{section}]", "missing section")
        if not isinstance(table, dict):
            raise MachineError(source, f"[{section}]", "must be a table")
        for key in table:
            if key not in keys:
                raise _unknown(source, f"[{section}] ", key, list(keys))
        vals[section] = {}
        for key, kind in keys.items():
            if key not in table:
                if (section, key) in _OPTIONAL:
                    vals[section][key] = None if section == "limits" else ""
                    continue
                raise MachineError(source, f"[{section}] {key}", "missing key")
            vals[section][key] = _value(source, f"[{section}] {key}", kind, table[key])

    pods_data = data.get("pods")
    if not isinstance(pods_data, list):
        raise MachineError(source, "[[pods]]", "missing: give exactly four [[pods]] tables")
    if len(pods_data) != N_PODS:
        raise MachineError(source, "[[pods]]", f"this machine family has exactly {N_PODS} pods, got {len(pods_data)}")
    pods = []
    for i, pod in enumerate(pods_data, start=1):
        where = f"[[pods]] #{i} "
        if not isinstance(pod, dict):
            raise MachineError(source, f"[[pods]] #{i}", f"must be a table (rail_point, rail_direction, attachment, "
                                                         f"body), got {_shown(pod)}")
        for key in pod:
            if key not in _POD_SCHEMA:
                raise _unknown(source, where, key, list(_POD_SCHEMA))
        for key in _POD_SCHEMA:
            if key not in pod:
                raise MachineError(source, f"{where}{key}", "missing key")
        pods.append(Pod(**{k: _value(source, f"{where}{k}", kind, pod[k]) for k, kind in _POD_SCHEMA.items()}))

    hotend = _hotend(data.get("hotend"), source)
    extruder = _extruder(data.get("extruder"), source)
    m, p, w = vals["machine"], vals["platform"], vals["workspace"]
    machine = Machine(
        name=m["name"], description=m["description"] or "", gravity=m["gravity"], pods=tuple(pods),
        link_length=vals["links"]["length"], link_spacing=vals["links"]["spacing"],
        link_mass=vals["links"]["mass"], slider_mass=vals["slider"]["mass"],
        connector_mass=vals["connector"]["mass"], platform_mass=p["mass"],
        platform_com=p["centre_of_mass"], platform_inertia=p["inertia"], nozzle=p["nozzle"],
        friction=Friction(**vals["friction"]), limits=Limits(**vals["limits"]),
        workspace=Workspace(**w), hotend=hotend, extruder=extruder, source=source,
    )
    _check_consistency(machine, source)
    return machine


def _optional_section(table: Any, source: str, section: str, schema: dict[str, str]) -> dict[str, Any] | None:
    """The checked values of an optional section with every key required, or None without it."""
    if table is None:
        return None
    if not isinstance(table, dict):
        raise MachineError(source, f"[{section}]", "must be a table")
    for key in table:
        if key not in schema:
            raise _unknown(source, f"[{section}] ", key, list(schema))
    for key in schema:
        if key not in table:
            raise MachineError(source, f"[{section}] {key}", "missing key")
    return {key: _value(source, f"[{section}] {key}", kind, table[key]) for key, kind in schema.items()}


def _hotend(table: Any, source: str) -> Hotend | None:
    """The optional ``[hotend]`` section (mm^3/s and mm in the file), in SI."""
    v = _optional_section(table, source, "hotend", _HOTEND_SCHEMA)
    if v is None:
        return None
    return Hotend(max_flow=v["max_flow_mm3_s"] * 1e-9, filament_diameter=v["filament_diameter_mm"] * 1e-3)


def _extruder(table: Any, source: str) -> Extruder | None:
    """The optional ``[extruder]`` section (mm/s and mm/s^2 in the file), in SI."""
    v = _optional_section(table, source, "extruder", _EXTRUDER_SCHEMA)
    if v is None:
        return None
    return Extruder(max_velocity=v["max_extrude_only_velocity"] * 1e-3,
                    max_accel=v["max_extrude_only_accel"] * 1e-3)


def _check_consistency(machine: Machine, source: str) -> None:
    """Relations between values that no single key can show."""
    ws = machine.workspace
    if ws.z_max <= ws.z_min:
        raise MachineError(source, "[workspace] z_max", f"must exceed z_min ({ws.z_min}), got {ws.z_max}")
    Ixx, Iyy, Izz = machine.platform_inertia
    if Ixx + Iyy < Izz or Iyy + Izz < Ixx or Izz + Ixx < Iyy:
        raise MachineError(source, "[platform] inertia", "principal moments violate the triangle inequality")
    for i, pod in enumerate(machine.pods, start=1):
        if pod.body == "connector" and (abs(pod.attachment[1]) > 1e-12 or abs(pod.attachment[2]) > 1e-12):
            raise MachineError(source, f"[[pods]] #{i} attachment",
                               "a connector sits on the rotation axis: its y and z must be 0")
    _check_reach(machine, source)


def rotation_x(c: Any, s: Any) -> tuple[tuple[Any, Any, Any], ...]:
    """Rows of Rx, the platform's rotation about x by the angle whose cosine and sine are ``c`` and
    ``s`` (numbers, numpy arrays or CasADi symbols): the one form every layer builds it from."""
    return (1, 0, 0), (0, c, -s), (0, s, c)


def _check_reach(machine: Machine, source: str) -> None:
    """Every pod must reach every corner of the printable region (links longer than the distance)."""
    ws = machine.workspace
    th = math.radians(ws.theta_max_deg)
    # Every corner at once (16 angles, then z_min/z_max, then theta -th, 0, +th; one numpy pass
    # instead of 384 small ones: some 5 ms of each process's start-up); the first corner and pod
    # out of reach in that order is named.
    ang, z, theta = (a.ravel() for a in np.meshgrid(np.linspace(0, 2 * np.pi, 16, endpoint=False),
                                                      [ws.z_min, ws.z_max], [-th, 0.0, th], indexing="ij"))
    tips = np.column_stack([ws.radius * np.cos(ang), ws.radius * np.sin(ang), z])
    c, s = np.cos(theta), np.sin(theta)
    rot = np.stack([np.stack(np.broadcast_arrays(*row, c)[:3], axis=-1) for row in rotation_x(c, s)], axis=1)
    origin = tips - rot @ np.array(machine.nozzle)
    perp = np.empty((len(tips), len(machine.pods)))
    for i, pod in enumerate(machine.pods):
        att = np.array(pod.attachment)
        d = origin + (rot @ att if pod.body == "platform" else att) - np.array(pod.rail_point)
        k = np.array(pod.rail_direction)
        perp[:, i] = np.linalg.norm(d - (d @ k)[:, None] * k, axis=1)
    far = (perp >= machine.link_length).ravel().nonzero()[0]
    if len(far):
        corner, i = divmod(int(far[0]), len(machine.pods))
        tip = tips[corner]
        raise MachineError(
            source, "[links] length",
            f"{machine.link_length} m is too short: pod {i + 1} cannot reach tip "
            f"({tip[0]:.3f}, {tip[1]:.3f}, {tip[2]:.3f}) m at theta = {math.degrees(theta[corner]):.0f} deg "
            f"(needs > {perp[corner, i]:.3f} m)")


def load_machine(path: str | FilePath | None = None) -> Machine:
    """Load a machine TOML file; ``None`` or ``"reference"`` gives the built-in reference machine."""
    if path is None or str(path) == REFERENCE:
        # (read beside this module, as the package installs it: importlib.resources costs ~8 ms
        # of imports per process for the same file)
        text = (FilePath(__file__).parent / "machines" / "reference.toml").read_text("utf-8")
        source = "reference.toml (built-in)"
    else:
        fp = FilePath(path)
        source = str(fp)
        try:
            text = fp.read_text("utf-8-sig")  # a byte-order mark (Windows editors) is not TOML
        except FileNotFoundError:
            raise MachineError(source, "file", "not found") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise MachineError(source, "file", f"cannot be read: {exc}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise MachineError(source, "TOML syntax", str(exc)) from None
    return machine_from_dict(data, source)


_REFERENCE_CACHE: Machine | None = None


def reference_machine() -> Machine:
    """The built-in reference machine (loaded once)."""
    global _REFERENCE_CACHE
    if _REFERENCE_CACHE is None:
        _REFERENCE_CACHE = load_machine(None)
    return _REFERENCE_CACHE
