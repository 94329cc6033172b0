"""Kinematics of the four-pod 3T1R machine as CasADi functions of the pose p = (x, y, z, theta).

(x, y, z) is the point O on the platform's rotation axis (direction x) and theta the platform's
rotation about it.  The drive coordinate q_i is the slider's position along its rail.  Units SI.

Everything symbolic is built once per machine (:func:`kinematics_for`) and reused; numeric
helpers (forward kinematics, workspace check, tip <-> pose with derivatives) live here too but
only call the built functions.  This module knows no masses and no time laws.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import TYPE_CHECKING

import numpy as np

from . import path_kernel
from .errors import SpeedoptError
from .machine import Machine, MachineError, machine_memo, rotation_x
from .machine import load_machine as _load_machine_file
from .numeric import BatchEvaluator, FunctionRecords, checked_once, code_signature, jit_mode, recorded_evaluator

if TYPE_CHECKING:
    import casadi as ca  # (imported where symbolic expressions are built: see numeric.FunctionRecords)

RAD_PER_DEG = math.pi / 180.0


class WorkspaceError(SpeedoptError):
    """A pose (or a tip point) cannot be reached, or only near a singularity."""


def rot_x(theta: ca.SX | float) -> ca.SX:
    """Rotation matrix about x (symbolic)."""
    import casadi as ca

    return ca.vertcat(*(ca.horzcat(*row) for row in rotation_x(ca.cos(theta), ca.sin(theta))))


@dataclass(frozen=True)
class SymbolicKinematics:
    """Symbolic expressions in p (4), shared by the dynamics builders."""

    p: ca.SX
    attachments: list[ca.SX]  # A_i(p), world frame
    sliders: list[ca.SX]  # S_i(p) = rail_point + q_i(p) * k_i
    q: ca.SX  # drive positions (4)


def symbolic_kinematics(machine: Machine) -> SymbolicKinematics:
    """Build A_i(p), S_i(p) and q(p) for ``machine`` (fresh symbols each call)."""
    import casadi as ca

    p = ca.SX.sym("p", 4)
    origin, rot = p[:3], rot_x(p[3])
    L = machine.link_length
    attachments, sliders, qs = [], [], []
    for pod in machine.pods:
        att = ca.DM(pod.attachment)
        a = origin + (rot @ att if pod.body == "platform" else att)
        k = ca.DM(pod.rail_direction)
        d = a - ca.DM(pod.rail_point)
        along = ca.dot(k, d)
        # The slider sits on the far side of its attachment point along the rail (+ root).
        q = along + ca.sqrt(along**2 - ca.dot(d, d) + L**2)
        attachments.append(a)
        sliders.append(ca.DM(pod.rail_point) + q * k)
        qs.append(q)
    return SymbolicKinematics(p, attachments, sliders, ca.vertcat(*qs))


def time_derivative(expr: ca.SX, x: ca.SX, xdot: ca.SX) -> ca.SX:
    """d/dt expr(x) = (d expr / dx) xdot, by forward-mode AD (no Jacobian formed)."""
    import casadi as ca

    return ca.jtimes(expr, x, xdot)


def frobenius_condition_bound(M: ca.SX) -> ca.SX:
    """||M||_F ||M^-1||_F of a 4x4 matrix, by its cofactors (||M^-1||_F = ||cof M||_F / |det M|):
    an upper bound on the 2-norm condition number (by at most a factor 4), inf or NaN where M is
    singular or not finite."""
    import casadi as ca

    cof = [[ca.det(M[[r for r in range(4) if r != i], [c for c in range(4) if c != j]]) for j in range(4)]
           for i in range(4)]
    det = sum((-1) ** j * M[0, j] * cof[0][j] for j in range(4))
    cof_squares = sum(cof[i][j] ** 2 for i in range(4) for j in range(4))
    return ca.sqrt(ca.sumsqr(M) * cof_squares) / ca.fabs(det)


class Kinematics:
    """CasADi functions of one machine's kinematics; use :func:`kinematics_for` to get one."""

    def __init__(self, machine: Machine):
        self.machine = machine
        self._functions: dict[str, ca.Function] | None = None
        self._fk: ca.Function | None = None
        self._batch: dict[str, BatchEvaluator] = {}
        self._records = FunctionRecords("kinematics", repr(machine))

    # The symbolic Functions, built together on first use (about 0.05 s): the numeric evaluation
    # of a process that finds their compiled code recorded does not need them (see batch).
    inverse = property(lambda self: self._symbolic()["inverse"])
    jacobian = property(lambda self: self._symbolic()["jacobian"])
    rates = property(lambda self: self._symbolic()["rates"])
    perpendicular_distance = property(lambda self: self._symbolic()["perpendicular_distance"])
    workspace_terms = property(lambda self: self._symbolic()["workspace_terms"])
    _fk_residual = property(lambda self: self._symbolic()["fk_residual"])

    def _symbolic(self) -> dict[str, ca.Function]:
        if self._functions is None:
            self._functions = self._build()
            if jit_mode() != "never":
                for name, fn in self._functions.items():
                    self._records.note(name, fn)
        return self._functions

    def _build(self) -> dict[str, ca.Function]:
        import casadi as ca

        machine = self.machine
        sk = symbolic_kinematics(machine)
        p = sk.p
        pd, pdd = ca.SX.sym("pd", 4), ca.SX.sym("pdd", 4)
        q = sk.q
        J = ca.jacobian(q, p)
        qd = J @ pd
        qdd = J @ pdd + time_derivative(qd, p, pd)
        # Radicand of the inverse kinematics: L^2 minus the squared distance perpendicular to the rail.
        perp2 = []
        for pod, a in zip(machine.pods, sk.attachments):
            d = a - ca.DM(pod.rail_point)
            k = ca.DM(pod.rail_direction)
            perp2.append(ca.dot(d, d) - ca.dot(k, d) ** 2)
        perp = ca.sqrt(ca.vertcat(*perp2))
        out = {"inverse": ca.Function("inverse_kinematics", [p], [q], ["p"], ["q"]),
               "jacobian": ca.Function("jacobian", [p], [J], ["p"], ["J"]),
               "rates": ca.Function("drive_rates", [p, pd, pdd], [q, qd, qdd], ["p", "pd", "pdd"],
                                    ["q", "qd", "qdd"]),
               "perpendicular_distance": ca.Function("perpendicular_distance", [p], [perp], ["p"], ["d"])}
        # The workspace check in one call (:meth:`first_unusable`): 1 where every pod reaches with
        # its links far enough from perpendicular (the tests of :meth:`_workspace_terms`, in its
        # arithmetic), and a bound on the scaled Jacobian's condition number.
        ws, L = machine.workspace, machine.link_length
        along = ca.sqrt(ca.fmax(L**2 - perp**2, 0.0))
        reaches = ca.mmin(ca.vertcat(perp < L, along >= L * math.sin(ws.min_link_elevation_deg * RAD_PER_DEG)))
        scaled = J @ ca.diag(ca.DM([1.0, 1.0, 1.0, 1.0 / ws.theta_scale]))
        out["workspace_terms"] = ca.Function("workspace_terms", [p], [reaches, frobenius_condition_bound(scaled)],
                                             ["p"], ["reaches", "bound"])
        # Forward kinematics: Newton on q(p) - q_target, from a guess (the rootfinder is built on
        # first use: CasADi refuses a structurally singular Jacobian, which only a broken geometry has).
        q_target = ca.SX.sym("q", 4)
        out["fk_residual"] = ca.Function("fk_residual", [p, q_target], [q - q_target])
        return out

    def batch(self, name: str) -> BatchEvaluator:
        """Numeric evaluation of ``getattr(self, name)`` over many states (built once): from its
        compiled code alone where an earlier process recorded it for this machine and this code
        (:class:`~speedopt.numeric.FunctionRecords`), else from the Function."""
        ev = self._batch.get(name)
        if ev is None:
            known = self._records.get(name) if self._functions is None else None
            ev = recorded_evaluator(*known) if known is not None else None
            if ev is None:
                ev = BatchEvaluator(getattr(self, name))
            self._batch[name] = ev
        return ev

    # --- numeric helpers (arrays of shape (N, 4)) --------------------------------------------

    def drive_positions(self, poses: np.ndarray) -> np.ndarray:
        poses = np.atleast_2d(poses)
        return self.batch("inverse")(poses)[0]

    def drive_rates(self, p: np.ndarray, pd: np.ndarray, pdd: np.ndarray) -> tuple[np.ndarray, ...]:
        """(q, qd, qdd), each (N, 4), for N states."""
        return tuple(self.batch("rates")(p, pd, pdd))

    def forward(self, q: np.ndarray, guess: np.ndarray | None = None) -> np.ndarray:
        """Poses (N, 4) with drive positions q (N, 4), by Newton from ``guess`` (default: home)."""
        q = np.atleast_2d(q)
        if self._fk is None:
            import casadi as ca

            try:
                self._fk = ca.rootfinder("forward_kinematics", "newton", self._fk_residual,
                                         {"abstol": 1e-13, "max_iter": 50, "error_on_fail": False})
            except RuntimeError as exc:
                raise WorkspaceError(f"forward kinematics impossible: the drive Jacobian is singular ({exc})") from None
        if guess is None:
            guess = np.tile(self.home_pose(), (len(q), 1))
        sol = np.asarray(self._fk.map(len(q))(np.atleast_2d(guess).T, q.T)).T
        err = np.abs(self.drive_positions(sol) - q).max(axis=1)
        if np.any(~(err < 1e-9)):
            bad = int(np.argmax(~(err < 1e-9)))
            raise WorkspaceError(f"forward kinematics did not converge for q = {q[bad]} (residual {err[bad]:.2e} m)")
        return sol

    def home_pose(self) -> np.ndarray:
        """Pose whose tip is at the centre of the printable region, theta = 0."""
        ws = self.machine.workspace
        tip = np.array([[0.0, 0.0, 0.5 * (ws.z_min + ws.z_max), 0.0]])
        return pose_from_tip(self.machine, [tip])[0][0]

    def check_workspace(self, poses: np.ndarray) -> list[str | None]:
        """For each pose: None if usable, else why not, naming the pod.

        Checks, per pod, that it reaches (perpendicular distance < link length), that its links
        keep ``min_link_elevation_deg`` away from perpendicular to the rail, and that the scaled
        Jacobian's condition number stays below ``max_condition``.
        """
        poses = np.atleast_2d(poses)
        out: list[str | None] = [None] * len(poses)
        checked = self._workspace_terms(poses)
        for i in checked[0].nonzero()[0]:
            out[i] = self._workspace_message(checked, int(i))
        return out

    def first_unusable(self, poses: np.ndarray) -> tuple[int, str] | None:
        """The first pose :meth:`check_workspace` rejects, with its message; None if all are usable
        (the same checks, without a message per pose).

        The distances and the condition bound come from one compiled call (``workspace_terms``);
        the Jacobian and its singular values only where the bound does not settle the condition
        test (see :func:`condition_within`, whose verdicts these are)."""
        poses = np.atleast_2d(poses)
        ws = self.machine.workspace
        reaches, bound = (x[:, 0] for x in self.batch("workspace_terms")(poses))
        usable = reaches == 1.0
        with np.errstate(invalid="ignore"):
            unsure = (~(bound * (1.0 + 1e-9) <= ws.max_condition)).nonzero()[0]  # NaN: not sure either
        if len(unsure):
            J = self.batch("jacobian")(poses[unsure])[0] * np.array([1.0, 1.0, 1.0, 1.0 / ws.theta_scale])
            usable[unsure] &= condition_numbers(J) <= ws.max_condition
        bad = (~usable).nonzero()[0]
        if not len(bad):
            return None
        i = int(bad[0])
        return i, self._workspace_message(self._workspace_terms(poses[i:i + 1]), 0)

    def _workspace_terms(self, poses: np.ndarray) -> tuple[np.ndarray, ...]:
        """(unusable (n,), reach_ok, along, perp (n, 4) each, scaled Jacobians (n, 4, 4))."""
        ws = self.machine.workspace
        L = self.machine.link_length
        perp = self.batch("perpendicular_distance")(poses)[0]
        min_along = L * math.sin(ws.min_link_elevation_deg * RAD_PER_DEG)
        reach_ok = perp < L
        along = np.sqrt(np.maximum(L**2 - perp**2, 0.0))
        elev_ok = along >= min_along
        J = self.batch("jacobian")(poses)[0]
        J = J * np.array([1.0, 1.0, 1.0, 1.0 / ws.theta_scale])
        cond_ok = condition_within(J, ws.max_condition)
        return ~(reach_ok.all(axis=1) & elev_ok.all(axis=1) & cond_ok), reach_ok, along, perp, J

    def _workspace_message(self, checked: tuple[np.ndarray, ...], i: int) -> str:
        """Why pose i of :meth:`_workspace_terms` is unusable."""
        _, reach_ok, along, perp, J = checked
        ws = self.machine.workspace
        L = self.machine.link_length
        if not reach_ok[i].all():
            j = int(np.argmax(perp[i]))
            return f"pod {j + 1} cannot reach: distance to its rail {perp[i, j]:.4f} m >= link length {L:.4f} m"
        if not (along[i] >= L * math.sin(ws.min_link_elevation_deg * RAD_PER_DEG)).all():
            j = int(np.argmin(along[i]))
            ang = math.degrees(math.asin(min(1.0, along[i, j] / L)))
            return (f"pod {j + 1} links are {ang:.2f} deg from perpendicular to the rail "
                    f"(minimum {ws.min_link_elevation_deg} deg): near-singular")
        cond = float(condition_numbers(J[i:i + 1])[0])
        u, _, _ = np.linalg.svd(J[i])
        j = int(np.argmax(np.abs(u[:, -1])))
        what = "singular" if not np.isfinite(cond) or cond > 1e12 else "near-singular"
        return (f"Jacobian condition number {cond:.3g} > {ws.max_condition:g} "
                f"(pod {j + 1} contributes most to the weak direction): {what} pose")


def condition_within(J: np.ndarray, max_condition: float) -> np.ndarray:
    """Whether each matrix of J (n, 4, 4) has a 2-norm condition number of at most
    ``max_condition`` (False where J is not finite or is singular).

    ``||J||_F ||J^-1||_F`` bounds the condition number from above (by at most a factor 4 for
    4x4) and needs an inverse, about five times cheaper than singular values: where the bound is
    within the limit (every usable pose of the reference machine: 3-9 against 50) that settles it;
    elsewhere :func:`condition_numbers` does."""
    within = np.zeros(len(J), bool)
    finite = np.isfinite(J).all(axis=(1, 2)).nonzero()[0]
    exact = finite
    if len(finite):
        Jf = J[finite]
        with np.errstate(all="ignore"):
            try:
                inv = np.linalg.inv(Jf)
            except np.linalg.LinAlgError:  # a singular one among them: all by their singular values
                inv = None
            if inv is not None:
                bound = np.sqrt((Jf * Jf).sum(axis=(1, 2)) * (inv * inv).sum(axis=(1, 2)))
                sure = np.isfinite(bound) & (bound * (1.0 + 1e-9) <= max_condition)
                within[finite[sure]] = True
                exact = finite[~sure]
    if len(exact):
        within[exact] = condition_numbers(J[exact]) <= max_condition
    return within


def condition_numbers(J: np.ndarray) -> np.ndarray:
    """2-norm condition numbers of the matrices J (n, 4, 4), inf where not finite or singular
    (np.linalg.cond's arithmetic, without its extra passes)."""
    cond = np.full(len(J), np.inf)
    finite = np.isfinite(J).all(axis=(1, 2))
    if finite.any():
        sv = np.linalg.svd(J[finite], compute_uv=False)
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = sv[:, 0] / sv[:, -1]
        cond[finite] = np.where(np.isnan(ratio), np.inf, ratio)
    return cond


@machine_memo
@lru_cache(maxsize=16)
def kinematics_for(machine: Machine) -> Kinematics:
    """The (cached) :class:`Kinematics` of ``machine``."""
    return Kinematics(machine)


def _rot_yz(theta: np.ndarray, v: np.ndarray, quarter_turns: int) -> np.ndarray:
    """Rx(theta + k*pi/2) v for k = quarter_turns, zeroing x for k >= 1 (derivatives of Rx)."""
    ang = theta + quarter_turns * math.pi / 2
    _, (_, yy, yz), (_, zy, zz) = rotation_x(np.cos(ang), np.sin(ang))
    out = np.empty((len(theta), 3))
    out[:, 0] = v[0] if quarter_turns == 0 else 0.0
    out[:, 1] = yy * v[1] + yz * v[2]
    out[:, 2] = zy * v[1] + zz * v[2]
    return out


def pose_from_tip(machine: Machine, tip_derivs: list[np.ndarray]) -> list[np.ndarray]:
    """Poses from tip data: ``tip_derivs[k]`` is the k-th derivative (N, 4) of (tip x, y, z, theta).

    O = tip - Rx(theta) nozzle; derivatives follow by the chain rule (orders 0..3 supported).
    Returns the pose derivatives of the same orders.  Orders 0..2 of float64 arrays are computed
    by :mod:`speedopt.path_kernel` where it is loaded (the same values).
    """
    lib = path_kernel.load()
    if lib is not None:
        out = path_kernel.poses(lib, np.array(machine.nozzle, dtype=float), tip_derivs)
        if out is not None:
            return out
    nozzle = np.array(machine.nozzle)
    th = tip_derivs[0][:, 3]
    r = [_rot_yz(th, nozzle, k) for k in range(len(tip_derivs))]  # d^k/dtheta^k Rx(theta) n
    out = []
    for order, tip in enumerate(tip_derivs):
        pose = tip.copy()
        if order == 0:
            off = r[0]
        elif order == 1:
            off = r[1] * tip_derivs[1][:, 3:4]
        elif order == 2:
            t1, t2 = tip_derivs[1][:, 3:4], tip_derivs[2][:, 3:4]
            off = r[2] * t1**2 + r[1] * t2
        elif order == 3:
            t1, t2, t3 = (tip_derivs[k][:, 3:4] for k in (1, 2, 3))
            off = r[3] * t1**3 + 3 * r[2] * t1 * t2 + r[1] * t3
        else:
            raise ValueError("orders 0..3 only")
        pose[:, :3] -= off
        out.append(pose)
    return out


def tip_from_pose(machine: Machine, poses: np.ndarray) -> np.ndarray:
    """Tip (x, y, z, theta) for poses (N, 4)."""
    poses = np.atleast_2d(poses)
    out = poses.copy()
    out[:, :3] += _rot_yz(poses[:, 3], np.array(machine.nozzle), 0)
    return out


def check_region(machine: Machine, per_axis: int = 9) -> None:
    """Raise MachineError if the declared printable region holds a pose the workspace check rejects.

    Samples tips on a grid over the region (boundary included) at theta = -max, 0, +max; names the
    ``[workspace]`` table and the first failing point and pod.
    """
    ws = machine.workspace
    g = np.linspace(-ws.radius, ws.radius, per_axis)
    X, Y, Z = np.meshgrid(g, g, np.linspace(ws.z_min, ws.z_max, max(2, per_axis // 2)))
    inside = X**2 + Y**2 <= ws.radius**2 * (1 + 1e-12)
    ring = np.linspace(0, 2 * np.pi, 4 * per_axis, endpoint=False)
    xs = np.concatenate([X[inside], (ws.radius * np.cos(ring)).repeat(2)])
    ys = np.concatenate([Y[inside], (ws.radius * np.sin(ring)).repeat(2)])
    zs = np.concatenate([Z[inside], np.tile([ws.z_min, ws.z_max], len(ring))])
    th_max = math.radians(ws.theta_max_deg)
    for theta in (0.0, -th_max, th_max):
        tips = np.column_stack([xs, ys, zs, np.full(len(xs), theta)])
        poses = pose_from_tip(machine, [tips])[0]
        for tip, msg in zip(tips, kinematics_for(machine).check_workspace(poses)):
            if msg is not None:
                raise MachineError(
                    machine.source, "[workspace]",
                    f"the printable region contains an unusable pose at tip ({tip[0] * 1e3:.1f}, {tip[1] * 1e3:.1f}, "
                    f"{tip[2] * 1e3:.1f}) mm, theta = {math.degrees(theta):.1f} deg: {msg}; shrink the region "
                    f"(radius, z_min/z_max, theta_max_deg) or change the geometry")


def load_checked_machine(path: str | None = None) -> Machine:
    """:func:`speedopt.machine.load_machine` plus :func:`check_region`: the loader users call.

    A machine that passed the check is known to the cache directory (under its repr, the code
    and what numpy's arithmetic depends on: :func:`speedopt.numeric.checked_once`), so that later
    processes skip it (some 5-10 ms of kinematics each); a machine that fails is checked, and
    named, every time."""
    machine = _load_machine_file(path)

    def passes() -> bool:
        check_region(machine)  # (raises MachineError where it does not pass)
        return True

    checked_once("machine_region", passes, (repr(machine) + "\n" + code_signature()).encode())
    return machine
