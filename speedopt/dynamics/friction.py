"""Slider-on-rail friction model (symbolic).

Force opposing the slider's motion: (coulomb + normal_coefficient * |N|) * sgn(v) + viscous * v.
sgn is smoothed as tanh(v / sign_velocity_scale) and |N| as sqrt(N.N + NORMAL_EPS^2), so that the
model is differentiable for the optimisers.  With the default scale of 1 mm/s, the smooth sign
reaches 0.995 of full Coulomb friction at 3 mm/s, far below printing speeds.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from ..machine import Friction

if TYPE_CHECKING:
    import casadi as ca  # (imported where the expressions are built: NORMAL_EPS is read without it)

NORMAL_EPS = 1e-6  # N: smoothing of |N| near zero, far below any physical normal force


def smooth_sign(v: ca.SX, scale: float) -> ca.SX:
    import casadi as ca

    return ca.tanh(v / scale)


def smooth_norm(vec: ca.SX) -> ca.SX:
    import casadi as ca

    return ca.sqrt(ca.dot(vec, vec) + NORMAL_EPS**2)


def dry_friction_magnitude(friction: Friction, normal: ca.SX) -> ca.SX:
    """|Coulomb + normal-proportional friction| once sliding, N."""
    return friction.coulomb + friction.normal_coefficient * smooth_norm(normal)


def friction_force(friction: Friction, velocity: ca.SX, normal: ca.SX) -> ca.SX:
    """Force the drive must add to overcome friction (same sign as the velocity), N."""
    sgn = smooth_sign(velocity, friction.sign_velocity_scale)
    return dry_friction_magnitude(friction, normal) * sgn + friction.viscous * velocity
