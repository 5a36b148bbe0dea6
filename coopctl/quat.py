"""Unit quaternions (w, x, y, z), scalar first; `R(q)` maps body to world.

Written once on tuples (`coopctl.linalg`); each function also takes arrays (..., 4) / (..., 3)
and broadcasts over their leading axes.
"""

from __future__ import annotations

import jax.numpy as jnp

from coopctl import linalg as la

EPS_SPEED = 1e-6  # MODEL.md: |v|_eps = sqrt(v.v + eps^2)


@la.lift("v->m")
def skew(r):
    """[r]x, the (..., 3, 3) matrix with [r]x v = r x v."""
    return la.skew(r)


@la.lift("v->s")
def safe_norm(v):
    """Euclidean norm that is 0 with a zero gradient at v = 0."""
    s = la.dot(v, v)
    pos = s > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, s, 1.0)), 0.0)


@la.lift("v->s")
def eps_norm(v):
    """|v|_eps = sqrt(v.v + eps^2): a speed that is differentiable at rest."""
    return jnp.sqrt(la.dot(v, v) + EPS_SPEED ** 2)


@la.lift("vv->v")
def mul(a, b):
    """Hamilton product a (x) b."""
    m, p, s = la.mul, la.add, la.sub
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (s(s(s(m(aw, bw), m(ax, bx)), m(ay, by)), m(az, bz)),
            s(la.total(m(aw, bx), m(ax, bw), m(ay, bz)), m(az, by)),
            la.total(s(m(aw, by), m(ax, bz)), m(ay, bw), m(az, bx)),
            la.total(s(p(m(aw, bz), m(ax, by)), m(ay, bx)), m(az, bw)))


@la.lift("v->v")
def conj(q):
    """q*, the inverse of a unit quaternion."""
    return (q[0], la.sub(0.0, q[1]), la.sub(0.0, q[2]), la.sub(0.0, q[3]))


@la.lift("v->v")
def normalize(q):
    """q / |q|."""
    n = jnp.sqrt(la.dot(q, q))
    return tuple(x / n for x in q)


@la.lift("v->m")
def to_matrix(q):
    """R(q), the (..., 3, 3) rotation matrix (body to world)."""
    w, x, y, z = q
    m, p, s = la.mul, la.add, la.sub
    two = lambda a, b, c, d, sign: m(2.0, (p if sign > 0 else s)(m(a, b), m(c, d)))
    dg = lambda a, b: s(1.0, m(2.0, p(m(a, a), m(b, b))))
    return ((dg(y, z), two(x, y, w, z, -1), two(x, z, w, y, 1)),
            (two(x, y, w, z, 1), dg(x, z), two(y, z, w, x, -1)),
            (two(x, z, w, y, -1), two(y, z, w, x, 1), dg(x, y)))


@la.lift("vv->v")
def rotate(q, v):
    """R(q) v."""
    u = q[1:]
    t = la.scale(2.0, la.cross(u, v))
    return la.vadd(la.vadd(v, la.scale(q[0], t)), la.cross(u, t))


@la.lift("v->v")
def exp(phi):
    """exp(phi / 2) = (cos |phi|/2, sin(|phi|/2) phi/|phi|): the rotation by vector phi."""
    th2 = la.dot(phi, phi)
    small = th2 < 1e-8
    th = jnp.sqrt(jnp.where(small, 1.0, th2))
    c = jnp.where(small, 1.0 - th2 / 8.0, jnp.cos(th / 2))
    s = jnp.where(small, 0.5 - th2 / 48.0, jnp.sin(th / 2) / th)
    return (c,) + la.scale(s, phi)


@la.lift("vvs->v")
def integrate(q, omega, dt):
    """normalize(exp(dt omega / 2) (x) q), omega in world coordinates."""
    return normalize(mul(exp(la.scale(dt, omega)), q))


@la.lift("vv->v")
def error(q, qd):
    """e_R(q, q_d) = 2 sign(d_w) (d_x, d_y, d_z) with d = q (x) q_d*: world-frame rotation vector."""
    d = mul(q, conj(qd))
    s = (2.0 if d[0] >= 0 else -2.0) if la.known(d[0]) else jnp.where(d[0] >= 0, 2.0, -2.0)
    return la.scale(s, d[1:])
