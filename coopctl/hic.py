"""Hybrid impedance control (paper eqs. 2-3) in the constraint frame {C}, and tool to object.

With diagonal positive gains, `e = (p - p^d, e_R(q, q^d))` and `de = nu - nu^d`:

    motion axis j:  a_j = a^d_j - (D_j de_j + K_j e_j + h_e,j) / M_j
    force axis  j:  a_j = (h^d_j - h_e,j - D_j nu_j) / M_j

(the paper's compact eq. 4 has sign errors; these are eqs. 2-3 solved for the acceleration).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from coopctl import quat


class Gains(NamedTuple):
    """Target impedance diagonals (6,) in {C}, axes (x, y, z, rx, ry, rz): M_t (kg, kg m^2),
    D_t (N s/m, N m s/rad), K_t (N/m, N m/rad)."""

    M: jax.Array
    D: jax.Array
    K: jax.Array


def accel(gains, selection, pos, q, twist, plan_pos, plan_quat, h_des, h_meas):
    """Target tool acceleration (6,) in {C}, for a regulation task (nu^d = a^d = 0).

    pos (3,) m, q (4,), twist (6,) are the tool's pose and twist in {C}; h_des (6,) the
    filtered desired wrench, h_meas (6,) the measured tool wrench on the environment, both {C}.
    """
    e = jnp.concatenate([pos - plan_pos, quat.error(q, plan_quat)])
    motion = -(gains.D * twist + gains.K * e + h_meas) / gains.M
    force = (h_des - h_meas - gains.D * twist) / gains.M
    return jnp.where(selection > 0.5, motion, force)


def tool_to_object(a_tool, omega, r_t):
    """COM acceleration (6,) from the tool's (6,) (world): (a - alpha x r_t - w x (w x r_t), alpha)."""
    alpha = a_tool[3:]
    lin = a_tool[:3] - jnp.cross(alpha, r_t) - jnp.cross(omega, jnp.cross(omega, r_t))
    return jnp.concatenate([lin, alpha])
