"""Rigid-grasp kinematics: the twist map T(r), its transpose on wrenches, the grasp matrix G.

A point P rigidly attached to a body at world offset r from point O has
`nu_P = T(r) nu_O` with `T(r) = [[I, -[r]x], [0, I]]`, and a wrench at P acts at O as
`T(r)^T h_P = (f, r x f + tau)`. Twists are (v, omega), wrenches (f, tau), all world frame.
Written on tuples (`coopctl.linalg`); each function also takes arrays and broadcasts.
"""

from __future__ import annotations

import functools

import jax.numpy as jnp

from coopctl import linalg as la
from coopctl import quat


@la.lift("vv->v")
def twist_at(r, nu):
    """T(r) nu: the twist (6) at offset r (3) of a body moving with twist nu."""
    w = nu[3:]
    return la.vadd(nu[:3], la.cross(w, r)) + tuple(w)


@la.lift("vvv->v")
def accel_at(r, a, omega):
    """T(r) a + (omega x (omega x r), 0): acceleration at offset r of a rigid body."""
    return la.vadd(la.vadd(a[:3], la.cross(a[3:], r)), la.cross(omega, la.cross(omega, r))) + tuple(a[3:])


@la.lift("vv->v")
def wrench_to_origin(r, h):
    """T(r)^T h = (f, r x f + tau): a wrench at offset r moved to the origin."""
    f = h[:3]
    return tuple(f) + la.vadd(la.cross(r, f), h[3:])


@la.lift("vvvvv->vvvv")
def frames(pos, q, twist, body_pos, body_quat):
    """A frame fixed on a body at (pos, q, twist): world (position, quaternion, twist, offset r).

    `body_pos` (3) and `body_quat` (4) are the frame's pose in the body frame {O}.
    """
    r = quat.rotate(q, body_pos)
    return la.vadd(pos, r), quat.mul(q, body_quat), twist_at(r, twist), r


def _gram(r):
    """G G^T = sum_i T_i^T T_i in closed form: [[N I, -S], [S, N I - sum_i S_i S_i]], S = sum_i [r_i]x."""
    n = float(len(r))
    sks = [la.skew(ri) for ri in r]
    s = functools.reduce(la.madd, sks)
    ss = functools.reduce(la.madd, [la.mm(k, k) for k in sks])
    eye = la.diag((n, n, n))
    return la.block(eye, la.mneg(s), s, la.msub(eye, ss))


gram = la.lift("V->m")(_gram)
gram.__doc__ = """G G^T (6, 6) of offsets r (N, 3), in closed form: [[N I, -S], [S, N I - sum_i S_i S_i]]."""


def twist_map(r):
    """T(r), the (..., 6, 6) matrix (arrays), column j the twist at r of the unit twist e_j."""
    eye = jnp.eye(6, dtype=jnp.asarray(r).dtype)
    return jnp.stack([twist_at(r, jnp.broadcast_to(eye[j], jnp.shape(r)[:-1] + (6,))) for j in range(6)], -1)


def matrix(r):
    """Grasp matrix G = [T(r_1)^T ... T(r_N)^T], shape (6, 6N), from offsets r (N, 3) (arrays)."""
    tt = jnp.swapaxes(twist_map(r), -1, -2)  # (..., N, 6, 6), block i = T_i^T
    return jnp.moveaxis(tt, -3, -2).reshape(tt.shape[:-3] + (6, 6 * r.shape[-2]))
