"""Inverse dynamics by virtual power, independent of the Newton-Euler code (used by the tests).

Every body's velocity (and angular momentum) is written as a function of (p, pd) and its Jacobian
taken by CasADi; the drives' power J^T f must equal the rate of work of inertia and gravity on
all bodies, for every pd:

    J^T f = sum_b J_vb^T m_b (a_b - g) + J_wb^T dH_b/dt

Friction is not modelled here (the rail normal reactions are workless and do not appear).
"""

from __future__ import annotations

import casadi as ca

from ..kinematics import rot_x, symbolic_kinematics
from ..machine import Machine


def build_virtual_work(machine: Machine) -> ca.Function:
    """CasADi Function (p, pd, pdd) -> f, drive forces without friction."""
    sk = symbolic_kinematics(machine)
    p = sk.p
    pd, pdd = ca.SX.sym("pd", 4), ca.SX.sym("pdd", 4)
    state, state_dot = ca.vertcat(p, pd), ca.vertcat(pd, pdd)
    g = ca.DM(machine.gravity)

    def ddt(expr: ca.SX) -> ca.SX:
        return ca.jtimes(expr, state, state_dot)

    def velocity(point: ca.SX) -> ca.SX:
        return ca.jtimes(point, p, pd)

    generalized = ca.SX.zeros(4)

    def add_mass(point: ca.SX, mass: float) -> None:
        nonlocal generalized
        v = velocity(point)
        generalized += ca.jacobian(v, pd).T @ (mass * (ddt(v) - g))

    def add_rotation(omega: ca.SX, inertia_world: ca.SX) -> None:
        nonlocal generalized
        generalized += ca.jacobian(omega, pd).T @ ddt(inertia_world @ omega)

    rot = rot_x(p[3])
    # Platform: mass at its centre of mass, rotation theta about x with the full inertia tensor.
    add_mass(p[:3] + rot @ ca.DM(machine.platform_com), machine.platform_mass)
    add_rotation(ca.vertcat(pd[3], 0, 0), rot @ ca.diag(ca.DM(machine.platform_inertia)) @ rot.T)
    L, m_l = machine.link_length, machine.link_mass
    half_gap = ca.DM([0.5 * machine.link_spacing, 0.0, 0.0])
    for pod, a_pt, s_pt in zip(machine.pods, sk.attachments, sk.sliders):
        add_mass(s_pt, machine.slider_mass)
        if pod.body == "connector":
            add_mass(a_pt, machine.connector_mass)
        u = (a_pt - s_pt) / L
        omega = ca.cross(u, velocity(u))  # spin about the link axis carries no inertia
        inertia = (m_l * L**2 / 12.0) * (ca.DM.eye(3) - u @ u.T)
        for side in (+1, -1):
            add_mass(0.5 * (a_pt + s_pt) + side * half_gap, m_l)
            add_rotation(omega, inertia)
    J = ca.jacobian(sk.q, p)
    f = ca.solve(J.T, generalized)
    return ca.Function("virtual_work", [p, pd, pdd], [f], ["p", "pd", "pdd"], ["f"])
