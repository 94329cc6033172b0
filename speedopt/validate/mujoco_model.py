"""MJCF model of any speedopt machine, and the map from a speedopt state to MuJoCo's joints.

Model (SI units, world frame = speedopt's base frame):

* each slider is a body on a ``slide`` joint along its rail (``qpos`` = speedopt's drive coordinate q_i);
* BOTH links of every parallelogram are bodies, uniform slender rods (mass m, m L^2/12 about the
  centre perpendicular to the rod).  MuJoCo needs a positive axial moment; we give it
  :data:`AXIAL_INERTIA` (kg m^2, ~1e-7 of the perpendicular one) -- with the universal joint the
  rod's spin is not free, and with zero axial inertia the rod's angular momentum depends on u x u'
  only, so the difference to speedopt is of that relative size;
* a link hangs from the slider at one end of the slider-side edge (edge along x, length
  ``link_spacing``, centred on the slider point) by a universal joint: hinge about x, then hinge
  about the rotated y (no spin degree of freedom).  The link points along its local -z;
* the platform is a free body (origin = the axis point O, frame = platform frame), with its mass
  and principal inertia at the centre-of-mass offset and a ``nozzle`` site;
* a connector piece (pods with body "connector") is a point mass at its attachment point, a child
  of the platform on a hinge about x (the revolute axis), with a tiny inertia
  :data:`TINY_INERTIA`.  Both of its link ends lie on the x axis, so its spin about x is a free,
  force-free mode (the hinge angle is -theta when it does not rotate; it stays so in simulation);
* loop closures: a ``connect`` equality between each link's platform-side end site and the matching
  site (attachment +- spacing/2 along x) on the platform or connector;
* slide joints get ``damping`` (viscous) and ``frictionloss`` (Coulomb) when friction is on; the part
  of speedopt's friction proportional to the rail normal reaction has no MuJoCo joint equivalent;
* one ``general`` actuator per slider: force = ctrl - kp q - kv qd, so ctrl = kp q_ref + kv qd_ref
  (+ feed-forward) makes a stiff PD servo whose damping the implicit integrator treats implicitly.

The mechanism is over-constrained: the 24 connect rows have rank 22 for 28 joint DOF, a mobility
of 6 = 4 drives + 2 connector spins, so 2 rows are redundant (the parallelogram couples).  MuJoCo's
solver handles that since the constraints are soft; the inverse problem is solved by least squares.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import lru_cache

import casadi as ca
import numpy as np

from ..kinematics import symbolic_kinematics, time_derivative
from ..machine import Machine

AXIAL_INERTIA_FRACTION = 1e-7  # axial moment of a link = this x its perpendicular moment
TINY_INERTIA = 1e-10  # kg m^2: connector pieces (point masses) and sliders (translate only)
ACC_AT_DEFAULT_STEP = 12.0  # m/s^2: peak slider acceleration up to which the default 1e-4 s step is kept
TINY_MASS = 1e-9  # kg: MuJoCo rejects massless moving bodies; used only if a machine gives mass 0


@dataclass(frozen=True)
class SolverSettings:
    """MuJoCo settings chosen so that loop closures hold to < 1e-6 m (see docs/validation.md).

    timestep s; eq_solref = (time constant s, damping ratio) of the loop closures: the time constant
    is the recommended minimum of 2 timesteps, so violations are corrected as fast as the integrator
    allows; eq_solimp d0 = d_width = 0.9999 makes the closures nearly hard (impedance ~1);
    kp N/m and kv N s/m: slider servo gains (closed-loop ~ 300 Hz for ~0.5 kg of reflected mass).
    """

    timestep: float = 1e-4
    eq_solref: tuple[float, float] = (2e-4, 1.0)
    eq_solimp: tuple[float, float, float, float, float] = (0.9999, 0.9999, 0.001, 0.5, 2.0)
    friction_solref: tuple[float, float] = (2e-4, 1.0)
    friction_solimp: tuple[float, float, float, float, float] = (0.9999, 0.9999, 0.001, 0.5, 2.0)
    iterations: int = 200
    tolerance: float = 1e-12
    kp: float = 2e6
    kv: float = 4e3
    refsafe: bool = True  # keep MuJoCo's clamp of solref time constants to >= 2 timesteps (stability)

    def for_acceleration(self, peak: float) -> SolverSettings:
        """A copy whose timestep keeps the loop-closure gap below ~5e-7 m for slider accelerations
        up to ``peak`` (m/s^2).

        Measured: the gap grows linearly with the acceleration, about 4e-8 m per m/s^2 at a 1e-4 s
        step (3.3e-7 m on the paper's 10 s helix), and with the cube of the timestep (0.13x at half
        the step), as the closures are stabilised with a time constant of 2 timesteps.  So the step
        is shrunk by (ACC_AT_DEFAULT_STEP / peak)^(1/3) above that acceleration.
        """
        if peak <= ACC_AT_DEFAULT_STEP:
            return self
        dt = self.timestep * (ACC_AT_DEFAULT_STEP / peak) ** (1.0 / 3.0)
        dt = float(f"{dt:.2g}")  # a readable step
        tc = self.eq_solref[0] / self.timestep * dt
        ftc = self.friction_solref[0] / self.timestep * dt
        return replace(self, timestep=dt, eq_solref=(tc, self.eq_solref[1]),
                       friction_solref=(ftc, self.friction_solref[1]))


def _v(x) -> str:
    return " ".join(f"{float(c):.17g}" for c in np.atleast_1d(x))


def _pos(mass: float) -> float:
    return mass if mass > 0 else TINY_MASS


def mjcf(machine: Machine, friction: bool = False, settings: SolverSettings | None = None) -> str:
    """The MJCF (XML text) of ``machine``; ``friction`` adds slider damping and frictionloss."""
    st = settings or SolverSettings()
    L, w = machine.link_length, machine.link_spacing
    m_l = _pos(machine.link_mass)
    I_perp = m_l * L**2 / 12.0
    fr = machine.friction
    joint_fr = f'damping="{fr.viscous:.17g}" frictionloss="{fr.coulomb:.17g}"' if friction else ""
    xs = []
    xs.append(f'<mujoco model="speedopt-{machine.name}">')
    xs.append('  <compiler angle="radian" autolimits="true"/>')
    xs.append(f'  <option timestep="{st.timestep:.17g}" gravity="{_v(machine.gravity)}" integrator="implicitfast" '
              f'solver="Newton" iterations="{st.iterations}" tolerance="{st.tolerance:.17g}" jacobian="dense" '
              f'cone="pyramidal">')
    xs.append(f'    <flag contact="disable" refsafe="{"enable" if st.refsafe else "disable"}"/>')
    xs.append('  </option>')
    xs.append('  <default>')
    xs.append(f'    <equality solref="{_v(st.eq_solref)}" solimp="{_v(st.eq_solimp)}"/>')
    xs.append(f'    <joint solreffriction="{_v(st.friction_solref)}" solimpfriction="{_v(st.friction_solimp)}"/>')
    xs.append('  </default>')
    xs.append('  <worldbody>')
    eqs = []
    for i, pod in enumerate(machine.pods, start=1):
        xs.append(f'    <body name="slider{i}" pos="{_v(pod.rail_point)}">')
        xs.append(f'      <joint name="rail{i}" type="slide" axis="{_v(pod.rail_direction)}" {joint_fr}/>')
        xs.append(f'      <inertial pos="0 0 0" mass="{_pos(machine.slider_mass):.17g}" '
                  f'diaginertia="{_v([TINY_INERTIA] * 3)}"/>')
        for side, sx in (("a", -0.5 * w), ("b", 0.5 * w)):
            n = f"link{i}{side}"
            xs.append(f'      <body name="{n}" pos="{sx:.17g} 0 0">')
            xs.append(f'        <joint name="{n}_x" type="hinge" axis="1 0 0"/>')
            xs.append(f'        <joint name="{n}_y" type="hinge" axis="0 1 0"/>')
            xs.append(f'        <inertial pos="0 0 {-0.5 * L:.17g}" mass="{m_l:.17g}" '
                      f'diaginertia="{_v([I_perp, I_perp, AXIAL_INERTIA_FRACTION * I_perp])}"/>')
            xs.append(f'        <site name="{n}_end" pos="0 0 {-L:.17g}"/>')
            xs.append('      </body>')
            eqs.append(f'    <connect name="close{i}{side}" site1="{n}_end" site2="pod{i}{side}"/>')
        xs.append('    </body>')
    xs.append('    <body name="platform" pos="0 0 0">')
    xs.append('      <freejoint name="platform"/>')
    xs.append(f'      <inertial pos="{_v(machine.platform_com)}" mass="{machine.platform_mass:.17g}" '
              f'diaginertia="{_v(machine.platform_inertia)}"/>')
    xs.append(f'      <site name="nozzle" pos="{_v(machine.nozzle)}"/>')
    for i, pod in enumerate(machine.pods, start=1):
        att = np.array(pod.attachment)
        if pod.body == "platform":
            for side, sx in (("a", -0.5 * w), ("b", 0.5 * w)):
                xs.append(f'      <site name="pod{i}{side}" pos="{_v(att + [sx, 0, 0])}"/>')
        else:
            xs.append(f'      <body name="connector{i}" pos="{_v(att)}">')
            xs.append(f'        <joint name="connector{i}" type="hinge" axis="1 0 0"/>')
            xs.append(f'        <inertial pos="0 0 0" mass="{_pos(machine.connector_mass):.17g}" '
                      f'diaginertia="{_v([TINY_INERTIA] * 3)}"/>')
            for side, sx in (("a", -0.5 * w), ("b", 0.5 * w)):
                xs.append(f'        <site name="pod{i}{side}" pos="{sx:.17g} 0 0"/>')
            xs.append('      </body>')
    xs.append('    </body>')
    xs.append('  </worldbody>')
    xs.append('  <equality>')
    xs.extend(eqs)
    xs.append('  </equality>')
    xs.append('  <actuator>')
    for i in range(1, len(machine.pods) + 1):
        xs.append(f'    <general name="drive{i}" joint="rail{i}" gainprm="1" biastype="affine" '
                  f'biasprm="0 {-st.kp:.17g} {-st.kv:.17g}"/>')
    xs.append('  </actuator>')
    xs.append('</mujoco>')
    return "\n".join(xs) + "\n"


def build_model(machine: Machine, friction: bool = False, settings: SolverSettings | None = None):
    """A compiled ``mujoco.MjModel`` of ``machine`` (imports mujoco)."""
    import mujoco

    return mujoco.MjModel.from_xml_string(mjcf(machine, friction, settings))


@lru_cache(maxsize=16)
def joint_state_function(machine: Machine) -> ca.Function:
    """CasADi Function (p, pd, pdd) -> (angles, rates, accels), each 8 x 1: universal-joint angles
    (hinge x, hinge y) of pod 1..4 (both links of a pod share them), rad, rad/s, rad/s^2.

    With the link along its local -z, u = Rx(a) Ry(b) (0, 0, -1) = (-sin b, sin a cos b, -cos a cos b),
    so b = -asin(u_x) and a = atan2(u_y, -u_z).  Rates by forward-mode AD: exact, not differenced.
    """
    sk = symbolic_kinematics(machine)
    p = sk.p
    pd, pdd = ca.SX.sym("pd", 4), ca.SX.sym("pdd", 4)
    ang = []
    for a_pt, s_pt in zip(sk.attachments, sk.sliders, strict=True):
        u = (a_pt - s_pt) / machine.link_length
        ang += [ca.atan2(u[1], -u[2]), -ca.asin(u[0])]
    ang = ca.vertcat(*ang)
    rate = time_derivative(ang, p, pd)
    acc = time_derivative(rate, pd, pdd) + time_derivative(rate, p, pd)
    return ca.Function("joint_state", [p, pd, pdd], [ang, rate, acc])


class StateMap:
    """Addresses of the model's joints, and speedopt state -> MuJoCo qpos, qvel, qacc."""

    def __init__(self, machine: Machine, model):
        import mujoco

        self.machine, self.model = machine, model
        jid = lambda name: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)  # noqa: E731
        self.rail_qpos = np.array([model.jnt_qposadr[jid(f"rail{i}")] for i in range(1, 5)])
        self.rail_dof = np.array([model.jnt_dofadr[jid(f"rail{i}")] for i in range(1, 5)])
        self.link_qpos, self.link_dof = [], []
        for i in range(1, 5):
            for side in "ab":
                ids = [jid(f"link{i}{side}_{ax}") for ax in "xy"]
                self.link_qpos.append([model.jnt_qposadr[j] for j in ids])
                self.link_dof.append([model.jnt_dofadr[j] for j in ids])
        self.free_qpos = model.jnt_qposadr[jid("platform")]
        self.free_dof = model.jnt_dofadr[jid("platform")]
        self.conn_qpos, self.conn_dof = [], []
        for i, pod in enumerate(machine.pods, start=1):
            if pod.body == "connector":
                j = jid(f"connector{i}")
                self.conn_qpos.append(model.jnt_qposadr[j])
                self.conn_dof.append(model.jnt_dofadr[j])
        self._joint_state = joint_state_function(machine)

    def joint_states(self, p: np.ndarray, pd: np.ndarray, pdd: np.ndarray, q: np.ndarray, qd: np.ndarray,
                     qdd: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(qpos (N, nq), qvel (N, nv), qacc (N, nv)) for N speedopt states (arrays (N, 4), SI)."""
        n = len(p)
        m = self.model
        f = self._joint_state.map(n)
        ang, rate, acc = (np.asarray(x).T for x in f(p.T, pd.T, pdd.T))
        qpos, qvel, qacc = np.zeros((n, m.nq)), np.zeros((n, m.nv)), np.zeros((n, m.nv))
        qpos[:, self.rail_qpos], qvel[:, self.rail_dof], qacc[:, self.rail_dof] = q, qd, qdd
        for k, (qa, da) in enumerate(zip(self.link_qpos, self.link_dof, strict=True)):
            pod = k // 2
            qpos[:, qa] = ang[:, 2 * pod:2 * pod + 2]
            qvel[:, da] = rate[:, 2 * pod:2 * pod + 2]
            qacc[:, da] = acc[:, 2 * pod:2 * pod + 2]
        th, thd, thdd = p[:, 3], pd[:, 3], pdd[:, 3]
        a, d = self.free_qpos, self.free_dof
        qpos[:, a:a + 3] = p[:, :3]
        qpos[:, a + 3] = np.cos(0.5 * th)  # quaternion of Rx(theta)
        qpos[:, a + 4] = np.sin(0.5 * th)
        # Free joint: linear velocity of the body origin in world axes, angular velocity in body
        # axes; rotation about x leaves x fixed, so both are (O', theta' e_x) and their derivatives.
        qvel[:, d:d + 3], qvel[:, d + 3] = pd[:, :3], thd
        qacc[:, d:d + 3], qacc[:, d + 3] = pdd[:, :3], thdd
        # Connectors do not rotate: hinge angle = -theta.
        for qa, da in zip(self.conn_qpos, self.conn_dof, strict=True):
            qpos[:, qa], qvel[:, da], qacc[:, da] = -th, -thd, -thdd
        return qpos, qvel, qacc


def connect_sites(model) -> list[tuple[int, int]]:
    """(site1, site2) ids of every connect equality, in model order."""
    import mujoco

    out = []
    for e in range(model.neq):
        if model.eq_type[e] != mujoco.mjtEq.mjEQ_CONNECT or model.eq_objtype[e] != mujoco.mjtObj.mjOBJ_SITE:
            raise ValueError("expected site-based connect equalities only")
        out.append((int(model.eq_obj1id[e]), int(model.eq_obj2id[e])))
    return out


def closure_jacobian(model, data, sites: list[tuple[int, int]] | None = None) -> np.ndarray:
    """(3 n_closures, nv) Jacobian of site1 - site2 of every closure (needs mj_kinematics + mj_comPos)."""
    import mujoco

    sites = sites if sites is not None else connect_sites(model)
    J = np.zeros((3 * len(sites), model.nv))
    j1, j2 = np.zeros((3, model.nv)), np.zeros((3, model.nv))
    for k, (a, b) in enumerate(sites):
        mujoco.mj_jacSite(model, data, j1, None, a)
        mujoco.mj_jacSite(model, data, j2, None, b)
        J[3 * k:3 * k + 3] = j1 - j2
    return J
