"""Quasi-static drive forces along a path: the floor no timing can go below."""

from __future__ import annotations

import math

import numpy as np

from ..arrays import union
from ..dynamics import dynamics_for
from ..errors import InfeasibleError
from ..kinematics import WorkspaceError, kinematics_for, pose_from_tip
from ..machine import Limits, Machine
from ..numeric import data_address
from ..paths.base import PathSource, ToolPath
from .kernel import load_kernel


def creep_speed(machine: Machine) -> float:
    """A path speed slow enough for inertia to vanish, fast enough for full Coulomb friction (m/s)."""
    return 20.0 * machine.friction.sign_velocity_scale


def quasi_static_forces(path: ToolPath, machine: Machine, n: int = 2000) -> tuple[np.ndarray, np.ndarray]:
    """Path positions s (n,) and drive forces (n, 4) when creeping along the path.

    Exact inverse dynamics with the pose velocity of the creep speed (so friction points the way
    the drives move) and no acceleration at all: the limit of slow motion, gravity plus friction.
    The curvature term p'' sd^2 is left out on purpose: it vanishes as the speed goes to zero, but
    on a tight corner blend it is not small at any fixed creep speed.
    """
    s = union(np.linspace(0.0, path.length, n), path.breakpoints())
    p, dp = pose_from_tip(machine, path.evaluate_orders(s, (0, 1)))
    return s, dynamics_for(machine).forces(p, dp * creep_speed(machine), np.zeros_like(p))


class UnreachableError(WorkspaceError):
    """A path point lies outside the printable region or at a pose the kinematics reject.

    ``str()`` is ``file:line: message`` when the place has a line (G-code), else ``place: message``.
    """

    def __init__(self, reason: str, place: PathSource):
        self.reason, self.place = reason, place
        self.file, self.line = place.description, place.line
        prefix = f"{place.description}:{place.line}" if place.line is not None else place.description
        super().__init__(f"{prefix}: {reason}")


def _first_fault(machine: Machine, tips: np.ndarray, poses: np.ndarray | None = None) -> tuple[int, str | None] | None:
    """The first tip (x, y, z, theta rows, m and rad) that cannot be reached: ``(index, None)`` if
    it lies outside the printable region, ``(index, reason)`` if the kinematics reject its pose
    (checked only when every tip is inside); None if all are fine.  ``poses``: the tips' poses,
    when the caller has them already."""
    first = _first_outside(machine, tips)
    if first is None:
        inside = machine.workspace.contains_tip(tips[:, :3], tips[:, 3])
        bad = (~inside).nonzero()[0]
        first = int(bad[0]) if len(bad) else -1
    if first >= 0:
        return first, None
    if poses is None:
        poses = pose_from_tip(machine, [tips])[0]
    return kinematics_for(machine).first_unusable(poses)


def _first_outside(machine: Machine, tips: np.ndarray) -> int | None:
    """The first tip ``machine.workspace.contains_tip`` rejects (-1: none), by the TOPP kernel
    (``first_outside``: the same test, its bounds worked out here as contains_tip does), or None
    where numpy must test (no kernel, tips not a C-contiguous (n, 4) float array)."""
    lib = load_kernel()
    if lib is None or tips.__class__ is not np.ndarray or tips.dtype != np.float64 or tips.ndim != 2 \
            or tips.shape[1] != 4 or not tips.flags.c_contiguous or not len(tips):
        return None
    ws, tol = machine.workspace, 1e-9  # (contains_tip's default tolerance)
    return lib.first_outside(len(tips), data_address(tips), (ws.radius + tol) ** 2, ws.z_min - tol, ws.z_max + tol,
                             math.radians(ws.theta_max_deg) + tol)


def assert_reachable(path: ToolPath, machine: Machine, s: np.ndarray, tips: np.ndarray | None = None,
                     poses: np.ndarray | None = None) -> None:
    """Raise :class:`UnreachableError` for the first s (m) whose tip is outside the printable
    region (``machine.workspace.contains_tip``) or whose pose ``check_workspace`` rejects.
    ``tips`` and ``poses`` (each (n, 4)): the path's tips at s and their poses, when the caller
    has evaluated them already (e.g. on a timing grid)."""
    s = np.asarray(s, dtype=float)
    tips = path.evaluate(s) if tips is None else tips
    fault = _first_fault(machine, tips, poses)
    if fault is None:
        return
    i, reason = fault
    x, y, z = tips[i, :3] * 1e3
    if reason is None:
        ws = machine.workspace
        raise UnreachableError(
            f"point ({x:.3f}, {y:.3f}, {z:.3f}) mm, A {math.degrees(tips[i, 3]):.2f} deg is outside the printable "
            f"region (radius {ws.radius * 1e3:g} mm, z {ws.z_min * 1e3:g} to {ws.z_max * 1e3:g} mm, "
            f"|A| <= {ws.theta_max_deg:g} deg)", path.source(float(s[i])))
    raise UnreachableError(f"pose at ({x:.3f}, {y:.3f}, {z:.3f}) mm is not usable: {reason}", path.source(float(s[i])))


def first_unreachable(paths: list[ToolPath], machine: Machine, samples: list[np.ndarray]) -> int | None:
    """Index of the first path with a sample s (m) that :func:`assert_reachable` would reject
    (one set of CasADi calls for all of them), else None."""
    tips = np.vstack([p.evaluate(s) for p, s in zip(paths, samples, strict=True)])
    fault = _first_fault(machine, tips)
    if fault is None:
        return None
    owner = np.arange(len(paths)).repeat([len(s) for s in samples])
    return int(owner[fault[0]])


def assert_path_usable(path: ToolPath, machine: Machine, n: int = 2000) -> None:
    """:func:`assert_reachable` on ``n`` points along the path and every breakpoint."""
    assert_reachable(path, machine, union(np.linspace(0.0, path.length, n), path.breakpoints()))


def assert_quasi_static_feasible(path: ToolPath, machine: Machine, limits: Limits, n: int = 2000) -> None:
    """Raise if the path is unusable (:func:`assert_path_usable`) or if creeping along it already
    exceeds the force limit (:class:`InfeasibleError`)."""
    assert_path_usable(path, machine, n)
    if limits.force is None:
        return
    s, f = quasi_static_forces(path, machine, n)
    over = np.abs(f) - limits.force
    bad = (over.max(axis=1) > 0).nonzero()[0]
    if len(bad):  # name the first place along the path, and its worst drive
        i = int(bad[0])
        j = int(np.argmax(over[i]))
        place = str(path.source(float(s[i])))
        raise InfeasibleError(
            f"force limit {limits.force:g} N is infeasible: drive {j + 1} needs {abs(f[i, j]):.3f} N "
            f"even when creeping (gravity and friction alone) at {place}",
            limit="force", drive=int(j) + 1, place=place)
