"""Rigid-grasp kinematics: the twist map T(r), its transpose on wrenches, the grasp matrix G.

A point P rigidly attached to a body at world offset r from point O has
`nu_P = T(r) nu_O` with `T(r) = [[I, -[r]x], [0, I]]`, and a wrench at P acts at O as
`T(r)^T h_P = (f, r x f + tau)`. Twists are (v, omega), wrenches (f, tau), all world frame.
"""

from __future__ import annotations

import jax.numpy as jnp

from coopctl import quat


def twist_at(r, nu):
    """T(r) nu: the twist (..., 6) at offset r (..., 3) of a body moving with twist nu."""
    v, w = nu[..., :3], nu[..., 3:]
    lin = v + jnp.cross(w, r)
    return jnp.concatenate([lin, jnp.broadcast_to(w, lin.shape)], -1)


def accel_at(r, a, omega):
    """T(r) a + (omega x (omega x r), 0): acceleration at offset r of a rigid body."""
    lin = a[..., :3] + jnp.cross(a[..., 3:], r) + jnp.cross(omega, jnp.cross(omega, r))
    return jnp.concatenate([lin, jnp.broadcast_to(a[..., 3:], lin.shape)], -1)


def wrench_to_origin(r, h):
    """T(r)^T h = (f, r x f + tau): a wrench at offset r moved to the origin."""
    f, t = h[..., :3], h[..., 3:]
    return jnp.concatenate([f, jnp.cross(r, f) + t], -1)


def twist_map(r):
    """T(r), the (..., 6, 6) matrix."""
    eye = jnp.broadcast_to(jnp.eye(3, dtype=r.dtype), r.shape[:-1] + (3, 3))
    zero = jnp.zeros_like(eye)
    top = jnp.concatenate([eye, -quat.skew(r)], -1)
    bot = jnp.concatenate([zero, eye], -1)
    return jnp.concatenate([top, bot], -2)


def matrix(r):
    """Grasp matrix G = [T(r_1)^T ... T(r_N)^T], shape (6, 6N), from offsets r (N, 3)."""
    tt = jnp.swapaxes(twist_map(r), -1, -2)  # (..., N, 6, 6), block i = T_i^T
    return jnp.moveaxis(tt, -3, -2).reshape(tt.shape[:-3] + (6, 6 * r.shape[-2]))


def gram(r):
    """G G^T = sum_i T_i^T T_i in closed form: [[N I, -S], [S, N I - sum_i S_i S_i]], S = sum_i [r_i]x."""
    n = r.shape[-2]
    s_i = quat.skew(r)
    s = jnp.sum(s_i, -3)
    eye = jnp.eye(3, dtype=r.dtype) * n
    top = jnp.concatenate([eye, -s], -1)
    bot = jnp.concatenate([s, eye - jnp.sum(s_i @ s_i, -3)], -1)
    return jnp.concatenate([top, bot], -2)


def frames(pos, q, twist, body_pos, body_quat):
    """Frames fixed on a body at (pos, q, twist): world (position, quaternion, twist, offset r).

    `body_pos` (..., 3) and `body_quat` (..., 4) are the frames' poses in the body frame {O}.
    """
    r = quat.rotate(q, body_pos)
    return pos + r, quat.mul(q, body_quat), twist_at(r, twist), r
