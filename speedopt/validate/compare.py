"""Drive a MuJoCo model of the machine along a trajectory and compare its drive forces with speedopt's.

Three comparisons (SI units: s, m, N):

* **inverse, friction off** -- every joint's qpos/qvel/qacc is set from speedopt's kinematics (exact
  AD rates, not differences), ``mj_inverse`` with constraints disabled gives
  ``qfrc = M qacc + bias - passive``, and the loop-closure reactions lambda and the four slider forces
  f are solved together from ``[J_eq^T, B] [lambda; f] = qfrc`` by least squares.  The mechanism
  is over-constrained (2 redundant closure rows), so lambda is not unique, but f is: the null space
  of ``[J_eq^T, B]`` has no slider component (checked, :attr:`Validation.null_space_f`).
* **forward, friction off and on** -- the sliders follow speedopt's q(t) through very stiff PD
  servos (no feed-forward, so the forces are MuJoCo's alone); the drive force is the actuator force
  actually applied by the implicit integrator.  With friction on, the slide joints carry MuJoCo
  ``damping`` (viscous) and ``frictionloss`` (Coulomb, a constraint solved with the motion), and
  the comparison is against speedopt with ``normal_coefficient = 0``: MuJoCo has no friction
  proportional to a joint's reaction force.
"""

from __future__ import annotations

import time as _time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from ..machine import Machine
from ..paths import paper_helix
from ..paths.base import ToolPath
from ..timing.laws import make_law
from ..timing.trajectory import Samples, Trajectory
from .mujoco_model import SolverSettings, StateMap, build_model, closure_jacobian, connect_sites

N_COMPARE = 2001  # samples evenly in time for the comparisons
# s: forward-run forces are averaged over +-2.5 ms around each output time; the averaging bias,
# f'' W^2 / 24, is < 3 mN even for the quintic law at 10 s, ~0.05 % of the force.
AVERAGE_HALF_WINDOW = 2.5e-3


@dataclass
class ForceComparison:
    """MuJoCo's and speedopt's drive forces at times t (N,); forces (N, 4) in N."""

    label: str
    t: np.ndarray
    speedopt: np.ndarray
    mujoco: np.ndarray

    @property
    def error(self) -> np.ndarray:
        return self.mujoco - self.speedopt

    @property
    def rms_error(self) -> np.ndarray:
        """RMS of the difference per drive (N)."""
        return np.sqrt(np.mean(self.error**2, axis=0))

    @property
    def max_error(self) -> np.ndarray:
        """Largest absolute difference per drive (N)."""
        return np.max(np.abs(self.error), axis=0)

    @property
    def relative_rms(self) -> np.ndarray:
        """RMS difference / RMS of speedopt's force, per drive (dimensionless)."""
        return self.rms_error / np.sqrt(np.mean(self.speedopt**2, axis=0))


@dataclass
class Validation:
    """Outcome of :func:`validate`: the comparisons and the quality of the MuJoCo solution."""

    machine: str
    law: str
    duration_s: float
    inverse: ForceComparison  # friction off, exact kinematic state
    forward: ForceComparison  # friction off, simulated motion
    forward_friction: ForceComparison  # friction on (no normal-force term), simulated motion
    inverse_residual_N: float  # max |[J^T, B] x - qfrc| of the least-squares solves
    null_space_f: float  # largest slider component of a null vector of [J^T, B] (0: f unique)
    violation_inverse_m: float  # max loop-closure gap of the states set from speedopt
    violation_forward_m: float  # max loop-closure gap along both forward runs, every step
    tracking_error_m: float  # max |q - q_ref| of the servos along the forward runs
    qd: np.ndarray | None = None  # speedopt's drive velocities (N, 4) at the comparison times, m/s
    settings: SolverSettings = field(default_factory=SolverSettings)
    runtime_s: float = 0.0

    def to_json(self) -> dict:
        """The ``speedopt validate --json`` document; friction-off inverse figures are the headline."""
        def figures(c: ForceComparison) -> dict:
            return {"rms_error_N": c.rms_error.tolist(), "max_error_N": c.max_error.tolist(),
                    "relative_rms": c.relative_rms.tolist()}

        return {
            "engine": "mujoco",
            "machine": self.machine,
            "law": self.law,
            "duration_s": self.duration_s,
            "samples": int(len(self.inverse.t)),
            **figures(self.inverse),
            "method": "inverse dynamics on speedopt's exact state (mj_inverse + least squares), friction off",
            "forward_friction_off": figures(self.forward),
            "friction_on": {**figures(self.forward_friction),
                            "note": "forward simulation with slide-joint damping (viscous) and frictionloss (Coulomb);"
                                    " compared with speedopt at normal_coefficient = 0"},
            "max_constraint_violation_m": max(self.violation_forward_m, self.violation_inverse_m),
            "max_constraint_violation_forward_m": self.violation_forward_m,
            "max_constraint_violation_inverse_m": self.violation_inverse_m,
            "max_tracking_error_m": self.tracking_error_m,
            "inverse_residual_N": self.inverse_residual_N,
            "null_space_slider_component": self.null_space_f,
            "settings": {"timestep_s": self.settings.timestep, "eq_solref": list(self.settings.eq_solref),
                         "eq_solimp": list(self.settings.eq_solimp), "iterations": self.settings.iterations,
                         "tolerance": self.settings.tolerance, "servo_kp_N_per_m": self.settings.kp,
                         "servo_kv_N_s_per_m": self.settings.kv, "integrator": "implicitfast",
                         "solver": "Newton", "refsafe": self.settings.refsafe,
                         "friction_solref": list(self.settings.friction_solref)},
            "runtime_s": self.runtime_s,
        }


def without_normal_friction(machine: Machine) -> Machine:
    """``machine`` with the friction term proportional to the rail normal reaction removed."""
    return replace(machine, friction=replace(machine.friction, normal_coefficient=0.0))


def inverse_forces(machine: Machine, samples: Samples, settings: SolverSettings | None = None,
                   ) -> tuple[np.ndarray, float, float, float]:
    """MuJoCo's frictionless drive forces (N, 4) on speedopt's exact states ``samples``.

    Returns (forces N, max least-squares residual N, max slider component of a null vector of
    [J^T, B], max loop-closure gap m).
    """
    import mujoco

    model = build_model(machine, friction=False, settings=settings)
    data = mujoco.MjData(model)
    smap = StateMap(machine, model)
    sites = connect_sites(model)
    s1, s2 = np.array(sites).T
    qpos, qvel, qacc = smap.joint_states(samples.pose, samples.pd, samples.pdd, samples.q, samples.qd, samples.qdd)
    # mj_inverse with constraints disabled: qfrc_inverse = M qacc + bias - passive, nothing else.
    model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONSTRAINT)
    B = np.zeros((model.nv, 4))
    B[smap.rail_dof, np.arange(4)] = 1.0
    n = len(qpos)
    forces = np.zeros((n, 4))
    residual = gap = null_f = 0.0
    for k in range(n):
        data.qpos[:], data.qvel[:], data.qacc[:] = qpos[k], qvel[k], qacc[k]
        mujoco.mj_inverse(model, data)  # also runs kinematics and comPos, which the Jacobian needs
        gap = max(gap, float(np.linalg.norm(data.site_xpos[s1] - data.site_xpos[s2], axis=1).max()))
        A = np.hstack([closure_jacobian(model, data, sites).T, B])
        x, _, rank, sv = np.linalg.lstsq(A, data.qfrc_inverse, rcond=None)
        forces[k] = x[-4:]
        residual = max(residual, float(np.abs(A @ x - data.qfrc_inverse).max()))
        if k % 100 == 0:  # uniqueness of f, checked on a subset (SVD is the costly part)
            _, sv, vt = np.linalg.svd(A)
            null = vt[sv < 1e-10 * sv[0]]
            null_f = max(null_f, float(np.abs(null[:, -4:]).max()) if len(null) else 0.0)
    return forces, residual, null_f, gap


def forward_forces(machine: Machine, traj: Trajectory, t_out: np.ndarray, friction: bool,
                   settings: SolverSettings | None = None) -> tuple[np.ndarray, float, float]:
    """Simulate the sliders servoed along ``traj``'s q(t); drive forces (len(t_out), 4) in N.

    The servo is ``f = kp (q_ref - q) + kv (qd_ref - qd)`` with no feed-forward.  implicitfast
    integrates the kv term implicitly, so the force actually applied over a step uses the
    end-of-step velocity; that is the force recorded.  Each output time's force is the mean over
    the steps of its sampling interval, which removes the servo's step-to-step ripple without
    lagging (the interval is centred on the output time).  Returns (forces, max loop-closure gap m
    over every step, max tracking error m).
    """
    import mujoco

    st = settings or SolverSettings()
    model = build_model(machine, friction=friction, settings=st)
    data = mujoco.MjData(model)
    smap = StateMap(machine, model)
    s1, s2 = np.array(connect_sites(model)).T
    dt = st.timestep
    n_steps = int(round(traj.duration / dt))
    t_steps = np.arange(n_steps + 1) * dt
    kin = traj.sample(t_steps)  # references at every step time (kinematics are exact; forces unused)
    q_ref, qd_ref = kin.q, kin.qd
    qpos, qvel, _ = smap.joint_states(kin.pose[:1], kin.pd[:1], kin.pdd[:1], kin.q[:1], kin.qd[:1], kin.qdd[:1])
    data.qpos[:], data.qvel[:] = qpos[0], qvel[0]
    mujoco.mj_forward(model, data)
    rail_q, rail_v = smap.rail_qpos, smap.rail_dof
    f_step = np.zeros((n_steps, 4))
    gap = track = 0.0
    for k in range(n_steps):
        q0 = data.qpos[rail_q].copy()
        # Position error at the start of the step, velocity error at its end (implicit damping).
        data.ctrl[:] = st.kp * q_ref[k] + st.kv * qd_ref[k + 1]
        mujoco.mj_step(model, data)
        f_step[k] = data.ctrl - st.kp * q0 - st.kv * data.qvel[rail_v]
        # site_xpos now holds the state at the start of this step.
        gap = max(gap, float(np.linalg.norm(data.site_xpos[s1] - data.site_xpos[s2], axis=1).max()))
        track = max(track, float(np.abs(q0 - q_ref[k]).max()))
    # A step's force acts over [t_k, t_k+1]: attribute it to the step midpoint and average the
    # steps within half an output interval on each side.
    t_mid = t_steps[:-1] + 0.5 * dt
    half = min(0.5 * (t_out[1] - t_out[0]), AVERAGE_HALF_WINDOW) if len(t_out) > 1 else dt
    half = max(half, dt)
    cs = np.vstack([np.zeros(4), np.cumsum(f_step, axis=0)])
    lo = np.searchsorted(t_mid, t_out - half)
    hi = np.searchsorted(t_mid, t_out + half)
    hi = np.maximum(hi, lo + 1).clip(max=n_steps)
    lo = np.minimum(lo, hi - 1)
    forces = (cs[hi] - cs[lo]) / (hi - lo)[:, None]
    return forces, gap, track


def validate(machine: Machine, duration: float = 10.0, law: str = "constant", path: ToolPath | None = None,
             samples: int = N_COMPARE, settings: SolverSettings | None = None) -> Validation:
    """Compare speedopt's drive forces with MuJoCo's along ``path`` (default: the paper's helix)."""
    start = _time.perf_counter()
    path = path or paper_helix()
    time_law = make_law(law, path.length, duration)
    rigid_machine = machine.without_friction()
    friction_machine = without_normal_friction(machine)
    t = np.linspace(0.0, duration, samples)
    ref = Trajectory(path, friction_machine, time_law).sample(t)  # f: friction w/o normal term
    # Default settings adapt the timestep to the motion so loop closures hold to < 1e-6 m.
    st = settings or SolverSettings().for_acceleration(float(np.abs(ref.qdd).max()))

    f_inv, residual, null_f, gap_inv = inverse_forces(rigid_machine, ref, st)
    f_fwd, gap_fwd, track = forward_forces(rigid_machine, Trajectory(path, rigid_machine, time_law), t, False, st)
    f_fr, gap_fr, track_fr = forward_forces(friction_machine, Trajectory(path, friction_machine, time_law), t,
                                            True, st)
    out = Validation(
        machine=machine.name, law=law, duration_s=duration,
        inverse=ForceComparison("inverse dynamics, friction off", t, ref.f_rigid, f_inv),
        forward=ForceComparison("forward simulation, friction off", t, ref.f_rigid, f_fwd),
        forward_friction=ForceComparison("forward simulation, friction on (Coulomb + viscous)", t, ref.f, f_fr),
        inverse_residual_N=residual, null_space_f=null_f, violation_inverse_m=gap_inv,
        violation_forward_m=max(gap_fwd, gap_fr), tracking_error_m=max(track, track_fr), qd=ref.qd,
        settings=st)
    out.runtime_s = _time.perf_counter() - start
    return out


def plot(result: Validation, filename: str | Path) -> None:
    """The analogue of the paper's Fig. 14: speedopt's and MuJoCo's force per drive (PNG, headless)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(4, 1, figsize=(9, 10), sharex=True)
    inv, fr = result.inverse, result.forward_friction
    for i, ax in enumerate(axes):
        ax.plot(inv.t, inv.speedopt[:, i], color="C0", lw=2.2, label="speedopt Newton-Euler, friction off")
        ax.plot(inv.t, inv.mujoco[:, i], color="C1", lw=1.0, ls="--", label="MuJoCo, friction off")
        ax.plot(fr.t, fr.speedopt[:, i], color="C2", lw=2.2, alpha=0.6,
                label="speedopt, Coulomb + viscous friction")
        ax.plot(fr.t, fr.mujoco[:, i], color="C3", lw=0.8, ls="--", label="MuJoCo forward run, friction on")
        ax.set_ylabel(f"drive {i + 1} force (N)")
        ax.set_title(f"drive {i + 1}: relative RMS difference {100 * inv.relative_rms[i]:.2g} % (friction off), "
                     f"{100 * fr.relative_rms[i]:.2g} % (on)", fontsize=9)
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("time (s)")
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, fontsize=8, ncol=2, loc="lower center")  # below the plots, hiding no data
    fig.suptitle(f"Drive forces, {result.machine} machine, paper helix in {result.duration_s:g} s "
                 f"({result.law} law): speedopt vs MuJoCo")
    fig.tight_layout(rect=(0, 0.05, 1, 1))
    fig.savefig(filename, dpi=120)
    plt.close(fig)
