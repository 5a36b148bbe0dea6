"""Unit quaternions (w, x, y, z), scalar first; `R(q)` maps body to world.

Every function broadcasts over leading axes.
"""

from __future__ import annotations

import jax.numpy as jnp

from coopctl import linalg

EPS_SPEED = 1e-6  # MODEL.md: |v|_eps = sqrt(v.v + eps^2)


def skew(r):
    """[r]x, the (..., 3, 3) matrix with [r]x v = r x v."""
    x, y, z = r[..., 0], r[..., 1], r[..., 2]
    o = jnp.zeros_like(x)
    return jnp.stack(
        [jnp.stack([o, -z, y], -1), jnp.stack([z, o, -x], -1), jnp.stack([-y, x, o], -1)], -2
    )


def safe_norm(v, axis=-1):
    """Euclidean norm that is 0 with a zero gradient at v = 0."""
    s = linalg.total(v * v, axis)
    pos = s > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, s, 1.0)), 0.0)


def eps_norm(v, axis=-1, eps=EPS_SPEED):
    """|v|_eps = sqrt(v.v + eps^2): a speed that is differentiable at rest."""
    return jnp.sqrt(linalg.total(v * v, axis) + eps * eps)


def mul(a, b):
    """Hamilton product a (x) b."""
    aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return jnp.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        -1,
    )


def conj(q):
    """q*, the inverse of a unit quaternion."""
    return q * jnp.array([1.0, -1.0, -1.0, -1.0], q.dtype)


def normalize(q):
    """q / |q|."""
    return q / jnp.sqrt(linalg.total(q * q, -1, keepdims=True))


def to_matrix(q):
    """R(q), the (..., 3, 3) rotation matrix (body to world)."""
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return jnp.stack(
        [
            jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def rotate(q, v):
    """R(q) v."""
    u = q[..., 1:]
    w = q[..., :1]
    t = 2.0 * jnp.cross(u, v)
    return v + w * t + jnp.cross(u, t)


def exp(phi):
    """exp(phi / 2) = (cos |phi|/2, sin(|phi|/2) phi/|phi|): the rotation by vector phi."""
    th2 = linalg.total(phi * phi, -1, keepdims=True)
    small = th2 < 1e-8
    th = jnp.sqrt(jnp.where(small, 1.0, th2))
    c = jnp.where(small, 1.0 - th2 / 8.0, jnp.cos(th / 2))
    s = jnp.where(small, 0.5 - th2 / 48.0, jnp.sin(th / 2) / th)
    return jnp.concatenate([c, s * phi], -1)


def integrate(q, omega, dt):
    """normalize(exp(dt omega / 2) (x) q), omega in world coordinates."""
    return normalize(mul(exp(dt * omega), q))


def error(q, qd):
    """e_R(q, q_d) = 2 sign(d_w) (d_x, d_y, d_z) with d = q (x) q_d*: world-frame rotation vector."""
    d = mul(q, conj(qd))
    sign = jnp.where(d[..., :1] >= 0, 1.0, -1.0)
    return 2.0 * sign * d[..., 1:]
