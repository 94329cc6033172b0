"""Inverse dynamics by Newton-Euler, following the structure of the paper's Eqs. (1)-(15).

Per pod i, both parallel links move alike (same direction u_i, angular velocity and centre
acceleration), so the paper sums them.  With F_i the total force the platform side exerts on
the two links at the attachment point A_i:

* Euler equations of the two links about their slider-side ends (paper Eqs. 1-6), per link
  ``L u x F_bot = I w' + (L/2) m_l u x (a_c - g)``, summed over the two links, fix the part of
  F_i perpendicular to u_i; only the axial part T_i u_i is unknown.
* Newton equation of the platform plus the connector pieces (Eqs. 7, 10, 11) and the Euler
  equation of the platform about the rotation axis, where only pods fixed to the platform
  contribute (Eq. 9; the revolute joint passes no moment about x), give four equations in the
  four axial forces T_i: the paper's system (12), solved here in closed form.
* The Newton equation of each slider (Eq. 13): the drive force is the rail reaction along the
  rail direction (Eq. 14), plus slider friction; the perpendicular part is the rail's normal
  reaction N_i, which also feeds the friction model.

Slider moments reacted by the rail are not part of N_i (a translating slider on a rail takes them
as a couple); only the force component is used for friction.
"""

from __future__ import annotations

import casadi as ca

from ..kinematics import rot_x, symbolic_kinematics, time_derivative
from ..machine import Machine
from .friction import friction_force

OUTPUTS = ["f", "f_rigid", "normal_vec", "normal", "q", "qd", "qdd"]


def build_newton_euler(machine: Machine) -> ca.Function:
    """CasADi Function (p, pd, pdd) -> (f, f_rigid, normal_vec, normal, q, qd, qdd).

    f: drive forces (4) including friction; f_rigid: without friction; normal_vec: rail normal
    reactions on the sliders (3x4, one column per slider); normal: their magnitudes (4).
    """
    sk = symbolic_kinematics(machine)
    p = sk.p
    pd, pdd = ca.SX.sym("pd", 4), ca.SX.sym("pdd", 4)
    g = ca.DM(machine.gravity)
    L, m_l, m_s, m_j, m_p = (machine.link_length, machine.link_mass, machine.slider_mass,
                             machine.connector_mass, machine.platform_mass)
    I_link = m_l * L**2 / 12.0  # slender rod, perpendicular to its axis

    def rates(x: ca.SX) -> tuple[ca.SX, ca.SX]:
        v = time_derivative(x, p, pd)
        a = time_derivative(v, pd, pdd) + time_derivative(v, p, pd)
        return v, a

    q = sk.q
    qd, qdd = rates(q)
    origin = p[:3]
    theta = p[3]
    rot = rot_x(theta)
    com = origin + rot @ ca.DM(machine.platform_com)
    _, a_com = rates(com)
    _, a_origin = rates(origin)
    ex = ca.DM([1.0, 0.0, 0.0])

    # Pod equations: F_i = T_i u_i + F_perp_i.
    us, f_perp, a_link = [], [], []
    for i, (a_pt, s_pt) in enumerate(zip(sk.attachments, sk.sliders)):
        v_a, a_a = rates(a_pt)
        k = ca.DM(machine.pods[i].rail_direction)
        a_s = qdd[i] * k
        u = (a_pt - s_pt) / L
        omega_dot = ca.cross(u, a_a - a_s) / L  # the u' x (v_A - v_S) term vanishes (parallel)
        a_c = 0.5 * (a_a + a_s)
        moment = 2 * (I_link * omega_dot + 0.5 * L * m_l * ca.cross(u, a_c - g))  # both links
        us.append(u)
        f_perp.append(-ca.cross(u, moment) / L)
        a_link.append(a_c)

    # Platform + connectors: Newton (3 equations) and Euler about the rotation axis (1).
    n_conn = sum(pod.body == "connector" for pod in machine.pods)
    newton_rhs = -(m_p * a_com + n_conn * m_j * a_origin - (m_p + n_conn * m_j) * g)
    newton_rhs -= sum(f_perp[1:], f_perp[0])
    Ixx = machine.platform_inertia[0]
    euler_rhs = ca.dot(ex, ca.cross(com - origin, m_p * (g - a_com))) - Ixx * pdd[3]
    rows_newton, row_euler = [], []
    for i, pod in enumerate(machine.pods):
        rows_newton.append(us[i])
        if pod.body == "platform":
            lever = sk.attachments[i] - origin
            row_euler.append(ca.dot(ex, ca.cross(lever, us[i])))
            euler_rhs -= ca.dot(ex, ca.cross(lever, f_perp[i]))
        else:
            row_euler.append(ca.SX(0))
    G = ca.vertcat(ca.horzcat(*rows_newton), ca.horzcat(*row_euler))
    tension = ca.solve(G, ca.vertcat(newton_rhs, euler_rhs))

    # Sliders: Newton along the rail (drive force) and across it (normal reaction).
    rigid, forces, normals = [], [], []
    for i, pod in enumerate(machine.pods):
        k = ca.DM(pod.rail_direction)
        f_pod = tension[i] * us[i] + f_perp[i]
        on_slider = f_pod - 2 * m_l * (a_link[i] - g) + m_s * g  # pod force + slider weight
        along = ca.dot(k, on_slider)
        normal = -(on_slider - along * k)
        f = m_s * qdd[i] - along
        rigid.append(f)
        forces.append(f + friction_force(machine.friction, qd[i], normal))
        normals.append(normal)
    normal_vec = ca.horzcat(*normals)
    return ca.Function("newton_euler", [p, pd, pdd],
                       [ca.vertcat(*forces), ca.vertcat(*rigid), normal_vec,
                        ca.sqrt(ca.sum1(normal_vec**2)).T, q, qd, qdd],
                       ["p", "pd", "pdd"], OUTPUTS)
