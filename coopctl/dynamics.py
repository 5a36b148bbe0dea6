"""The plant: a rigid object held by N task-space impedances (paper eqs. 5, 7, 13-14).

World frame throughout. The object state is taken at its centre of mass. Arm i applies
`h_i = h_i^d + h~_i - M_i (a_i - a_i^d) - D_i (nu_i - nu_i^d) - K_i e_i` about its grasp
point; since `a_i` depends on the object acceleration `a_o`, both are solved together:
`H a_o = sum_i T_i^T [h_i^d + h~_i - M_i (b_i - a_i^d) - D_i (..) - K_i e_i]
         - T_t^T h_e + w_g + h~_o - c_o`, with `H = M_o + sum_i T_i^T M_i T_i`.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from coopctl import grasp, linalg, quat


class Body(NamedTuple):
    """A rigid object: mass (kg), inertia (3, 3) about the COM in {O}, grasp and tool frames in {O}."""

    mass: jax.Array  # ()
    inertia: jax.Array  # (3, 3)
    grasp_pos: jax.Array  # (N, 3) m, from the COM
    grasp_quat: jax.Array  # (N, 4)
    tool_pos: jax.Array  # (3,) m, from the COM
    tool_quat: jax.Array  # (4,)


class Arms(NamedTuple):
    """Arm impedances (N, 6, 6), block-diagonal (linear, angular), given in each grasp frame {X_i}."""

    M: jax.Array
    D: jax.Array
    K: jax.Array


class ObjectState(NamedTuple):
    """Object pose and twist: COM position (3,) m, orientation (4,), twist (v, omega) (6,) world."""

    pos: jax.Array
    quat: jax.Array
    twist: jax.Array


class ArmTargets(NamedTuple):
    """What each arm is told (paper eq. 24): pose, twist, acceleration and wrench, world frame."""

    pos: jax.Array  # (N, 3)
    quat: jax.Array  # (N, 4)
    twist: jax.Array  # (N, 6)
    accel: jax.Array  # (N, 6)
    wrench: jax.Array  # (N, 6)


def _blockdiag(a, b):
    """blockdiag(a, b) of two (..., 3, 3) blocks."""
    z = jnp.zeros_like(a)
    return jnp.concatenate(
        [jnp.concatenate([a, z], -1), jnp.concatenate([z, b], -1)], -2
    )


def to_world(mat, q, ops=linalg.FUSED):
    """A (..., 6, 6) matrix given in a frame with orientation q, expressed in the world frame."""
    r = quat.to_matrix(q)
    rb = _blockdiag(r, r)
    return ops.mm(ops.mm(rb, mat), jnp.swapaxes(rb, -1, -2))


def mass_matrix(body, q, ops=linalg.FUSED):
    """M_o = diag(m I, R J R^T) (6, 6) at the COM, world frame."""
    r = quat.to_matrix(q)
    eye = jnp.eye(3, dtype=body.inertia.dtype)
    return _blockdiag(body.mass * eye, ops.mm(ops.mm(r, body.inertia), r.T))


def bias(body, q, omega, ops=linalg.FUSED):
    """c_o = (0, omega x (R J R^T omega)): gyroscopic wrench (6,)."""
    r = quat.to_matrix(q)
    jw = ops.mv(r, ops.mv(body.inertia, ops.mv(r.T, omega)))
    return jnp.concatenate([jnp.zeros_like(omega), jnp.cross(omega, jw)])


def gravity_wrench(body, gravity):
    """w_g = (m g, 0) at the COM."""
    return jnp.concatenate([body.mass * gravity, jnp.zeros_like(gravity)])


def arm_targets(body, ref, accel, wrench):
    """Arm references from a reference object state, its acceleration (6,) and arm wrenches (N, 6)."""
    p, q, nu, r = grasp.frames(ref.pos, ref.quat, ref.twist, body.grasp_pos, body.grasp_quat)
    a = grasp.accel_at(r, accel, ref.twist[3:])
    return ArmTargets(p, q, nu, a, wrench)


def acceleration(body, arms, gravity, state, targets, h_env, h_obj=None, h_arm=None, ops=linalg.FUSED):
    """Solve the object and arm impedances together.

    Args:
      body: the plant's `Body`; arms: `Arms`; gravity: (3,) m/s^2.
      state: `ObjectState`; targets: `ArmTargets`.
      h_env: (6,) wrench the tool exerts on the environment, about the tool point, world.
      h_obj: (6,) object-model disturbance h~_o at the COM; h_arm: (N, 6) arm errors h~_i.
      ops: `linalg.FUSED` (elementwise kernels) or `linalg.REFERENCE` (einsum and LAPACK).
    Returns:
      (a_o (6,) at the COM, h (N, 6) arm wrenches about the grasp points), world frame.
    """
    q, nu = state.quat, state.twist
    omega = nu[3:]
    p_i, q_i, nu_i, r = grasp.frames(state.pos, q, nu, body.grasp_pos, body.grasp_quat)
    r_t = quat.rotate(q, body.tool_pos)
    b = grasp.accel_at(r, jnp.zeros_like(nu), omega)  # (omega x (omega x r_i), 0)
    e = jnp.concatenate([p_i - targets.pos, quat.error(q_i, targets.quat)], -1)
    if ops is linalg.REFERENCE:  # full 6x6 world-frame impedances
        mw, dw, kw = (to_world(x, q_i, ops) for x in arms)
        apply_m = lambda x: ops.mv(mw, x)
        known = targets.wrench - apply_m(b - targets.accel) - ops.mv(dw, nu_i - targets.twist) - ops.mv(kw, e)
        tmap = grasp.twist_map(r)  # (N, 6, 6)
        arm_h = linalg.total(ops.mm(ops.mm(jnp.swapaxes(tmap, -1, -2), mw), tmap), 0)
    else:  # diagonal impedances in the grasp frames: rotations and 3x3 blocks only
        dm, dd, dk = (jnp.diagonal(x, axis1=-2, axis2=-1) for x in arms)
        apply_m = lambda x: _apply_diag(dm, q_i, x)
        known = targets.wrench - apply_m(b - targets.accel) - _apply_diag(dd, q_i, nu_i - targets.twist) - _apply_diag(dk, q_i, e)
        arm_h = _arm_inertia(dm, q_i, r, ops)
    if h_arm is not None:
        known = known + h_arm
    hmat = mass_matrix(body, q, ops) + arm_h
    rhs = (
        linalg.total(grasp.wrench_to_origin(r, known), 0)
        - grasp.wrench_to_origin(r_t, h_env)
        + gravity_wrench(body, gravity)
        - bias(body, q, omega, ops)
    )
    if h_obj is not None:
        rhs = rhs + h_obj
    a_o = ops.solve6(hmat, rhs)
    h = known - apply_m(grasp.twist_at(r, a_o))
    return a_o, h


def _apply_diag(d, q, x):
    """(R D R^T) x for diagonal D = diag(d) (..., 6) given in frames q (..., 4), x (..., 6) world."""
    qc = quat.conj(q)
    lin = quat.rotate(q, d[..., :3] * quat.rotate(qc, x[..., :3]))
    ang = quat.rotate(q, d[..., 3:] * quat.rotate(qc, x[..., 3:]))
    return jnp.concatenate([lin, ang], -1)


def _arm_inertia(d, q, r, ops):
    """sum_i T(r_i)^T M_i T(r_i) (6, 6) for diagonal M_i in frames q_i: [[A, -A S], [S A, B - S A S]]."""
    rot = quat.to_matrix(q)  # (N, 3, 3)
    rt = jnp.swapaxes(rot, -1, -2)
    a = ops.mm(rot * d[..., None, :3], rt)
    bb = ops.mm(rot * d[..., None, 3:], rt)
    sk = quat.skew(r)
    sa = ops.mm(sk, a)
    top = jnp.concatenate([a, -ops.mm(a, sk)], -1)
    bot = jnp.concatenate([sa, bb - ops.mm(sa, sk)], -1)
    return linalg.total(jnp.concatenate([top, bot], -2), 0)


def integrate(state, accel, dt):
    """Semi-implicit Euler: nu += dt a; p += dt v; q = normalize(exp(dt omega / 2) q)."""
    nu = state.twist + dt * accel
    return ObjectState(state.pos + dt * nu[:3], quat.integrate(state.quat, nu[3:], dt), nu)
