"""The plant: a rigid object held by N task-space impedances (paper eqs. 5, 7, 13-14).

World frame throughout. The object state is taken at its centre of mass. Arm i applies
`h_i = h_i^d + h~_i - M_i (a_i - a_i^d) - D_i (nu_i - nu_i^d) - K_i e_i` about its grasp
point (eq. 7, `arm_wrench`); since `a_i` depends on the object acceleration `a_o`, both are
solved together:
`H a_o = sum_i T_i^T [h_i^d + h~_i - M_i (b_i - a_i^d) - D_i (..) - K_i e_i]
         - T_t^T h_e + w_g + h~_o - c_o`, with `H = M_o + sum_i T_i^T M_i T_i`.
Arm impedances are diagonal in each grasp frame {X_i}. Written on tuples (`coopctl.linalg`);
`acceleration` and `integrate` also take arrays.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from coopctl import grasp, quat
from coopctl import linalg as la


class Body(NamedTuple):
    """A rigid object: mass (kg), inertia (3, 3) about the COM in {O}, grasp and tool frames in {O}."""

    mass: jax.Array  # ()
    inertia: jax.Array  # (3, 3)
    grasp_pos: jax.Array  # (N, 3) m, from the COM
    grasp_quat: jax.Array  # (N, 4)
    tool_pos: jax.Array  # (3,) m, from the COM
    tool_quat: jax.Array  # (4,)


class Arms(NamedTuple):
    """Arm impedances (N, 6, 6), diagonal (x y z rx ry rz), given in each grasp frame {X_i}.
    In tuple form each field is a list of N diagonals (6)."""

    M: jax.Array
    D: jax.Array
    K: jax.Array


class ObjectState(NamedTuple):
    """Object pose and twist: COM position (3,) m, orientation (4,), twist (v, omega) (6,) world."""

    pos: jax.Array
    quat: jax.Array
    twist: jax.Array


class ArmTargets(NamedTuple):
    """What each arm is told (paper eq. 24): pose, twist, acceleration and wrench, world frame.
    Arrays (N, k), or in tuple form lists of N tuples."""

    pos: jax.Array  # (N, 3)
    quat: jax.Array  # (N, 4)
    twist: jax.Array  # (N, 6)
    accel: jax.Array  # (N, 6)
    wrench: jax.Array  # (N, 6)


# -- arrays <-> tuples --------------------------------------------------------------------------

KINDS = {Body: Body("s", "m", "V", "V", "v", "v"), ObjectState: ObjectState("v", "v", "v"),
         ArmTargets: ArmTargets("V", "V", "V", "V", "V")}


def split(x):
    """A `Body`, `ObjectState` or `ArmTargets` of arrays in tuple form; `Arms` as lists of diagonals."""
    if isinstance(x, Arms):
        return Arms(*_split_arms(x))
    return type(x)(*(la.split(v, k) for v, k in zip(x, KINDS[type(x)])))


def _split_arms(arms):
    def diag(m):  # NumPy stays NumPy (a scene compiled in as constants is split while tracing)
        m = m if isinstance(m, np.ndarray) else jnp.asarray(m)
        return la.split((np if isinstance(m, np.ndarray) else jnp).diagonal(m, axis1=-2, axis2=-1), "V")

    return [diag(m) for m in arms]


def join(x):
    """The inverse of `split` for a `Body`, `ObjectState` or `ArmTargets`."""
    return type(x)(*(la.join(v, k) for v, k in zip(x, KINDS[type(x)])))


def check_diagonal(arms, field="arms") -> None:
    """ValueError unless concrete arm impedances are diagonal (the model's assumption)."""
    for name, x in zip(Arms._fields, arms):
        try:
            x = np.asarray(x)
        except jax.errors.TracerArrayConversionError:
            return
        if np.any(x - np.eye(6) * np.diagonal(x, axis1=-2, axis2=-1)[..., None, :] != 0):
            raise ValueError(f"{field}.{name}: arm impedances must be diagonal in the grasp frame")


# -- the pieces (tuple form) --------------------------------------------------------------------

def inertia_world(rot, j):
    """R J R^T (3x3); c I when J is known to be c I (then `rot`, a thunk, is never called)."""
    c = la.iso_m(j)
    if c is not None:
        return la.diag((c, c, c))
    r = rot()
    return la.mm(la.mm(r, j), la.mt(r))


def gyro(w, jw):
    """w x (J_w w), zero when J_w is known to be c I."""
    return (0.0, 0.0, 0.0) if la.iso_m(jw) is not None else la.cross(w, la.mv(jw, w))


def apply_diag(rot, d, x):
    """(R diag(d) R^T) x for 3-vectors (`rot` a thunk: never built for an isotropic d)."""
    c = la.iso(d)
    if c is not None:
        return la.scale(c, x)
    r = rot()
    y = la.mv(la.mt(r), x)
    return la.mv(r, tuple(la.mul(di, yi) for di, yi in zip(d, y)))


def apply_arm(rot, d, x):
    """(R_b diag(d) R_b^T) x for a diagonal d (6) in a grasp frame and x (6) world."""
    return apply_diag(rot, d[:3], x[:3]) + apply_diag(rot, d[3:], x[3:])


def rotation_of(q):
    """R(q) as a cached thunk: built once, on first use (never for isotropic impedances)."""
    return functools.cache(lambda: quat.to_matrix(q))


def gravity_wrench(body, gravity):
    """w_g = (m g, 0) at the COM (6)."""
    if not la.is_tuple_form(gravity):
        return la.join(gravity_wrench(body._replace(mass=jnp.asarray(body.mass)), la.split(gravity, "v")), "v")
    return la.scale(body.mass, gravity) + (0.0, 0.0, 0.0)


def arm_targets(body, ref, accel, wrench):
    """Arm references (eq. 24) from a reference object state, its acceleration a (6) and the arm
    wrenches h^d (N x 6): `ArmTargets` of lists, world frame."""
    out = []
    for bp, bq, h in zip(body.grasp_pos, body.grasp_quat, wrench):
        p, q, nu, r = grasp.frames(ref.pos, ref.quat, ref.twist, bp, bq)
        out.append((p, q, nu, grasp.accel_at(r, accel, ref.twist[3:]), h))
    return ArmTargets(*map(list, zip(*out)))


def arm_wrench(rot, arm, frame, target, b, h_arm=None):
    """Eq. 7 without the arm's acceleration: `h^d + h~ - M (b - a^d) - D (nu - nu^d) - K e`.

    rot: thunk of R(q_i); arm: the diagonals (M, D, K) (6 each) in {X_i}; frame: the grasp's
    (position, quaternion, twist) world; target: (pos, quat, twist, accel, wrench) world;
    b (6): the part of a_i that does not depend on a_o (0 for the wrench applied explicitly).
    The arm's wrench on the object is this minus `M T(r_i) a_o`.
    """
    (dm, dd, dk), (p_i, q_i, nu_i) = arm, frame
    t_pos, t_quat, t_twist, t_acc, t_h = target
    e = la.vsub(p_i, t_pos) + quat.error(q_i, t_quat)
    h = la.vsub(la.vsub(la.vsub(t_h, apply_arm(rot, dm, la.vsub(b, t_acc))), apply_arm(rot, dd, la.vsub(nu_i, t_twist))),
                apply_arm(rot, dk, e))
    return h if h_arm is None else la.vadd(h, h_arm)


def _arm_inertia(rot, d, r):
    """T(r)^T M T(r) (4 blocks) for a diagonal M (6) in the frame R: [[A, -A S], [S A, B - S A S]]."""
    a, bb, sk = inertia_world(rot, la.diag(d[:3])), inertia_world(rot, la.diag(d[3:])), la.skew(r)
    sa = la.mm(sk, a)
    return a, la.mneg(la.mm(a, sk)), sa, la.msub(bb, la.mm(sa, sk))


def acceleration(body, arms, gravity, state, targets, h_env, h_obj=None, h_arm=None):
    """Solve the object and arm impedances together.

    Args:
      body: the plant's `Body`; arms: `Arms`; gravity: (3) m/s^2.
      state: `ObjectState`; targets: `ArmTargets`.
      h_env: (6) wrench the tool exerts on the environment, about the tool point, world.
      h_obj: (6) object-model disturbance h~_o at the COM; h_arm: (N x 6) arm errors h~_i.
      Tuple form, or arrays (`Arms` (N, 6, 6) then, diagonal).
    Returns:
      (a_o (6) at the COM, h (N x 6) arm wrenches about the grasp points), world frame.
    """
    if not la.is_tuple_form(state.pos):
        check_diagonal(arms)
        a, h = acceleration(split(body), _split_arms(arms), la.split(gravity, "v"), split(state), split(targets),
                            la.split(h_env, "v"), None if h_obj is None else la.split(h_obj, "v"),
                            None if h_arm is None else la.split(h_arm, "V"))
        return la.join(a, "v"), la.join(h, "V")
    pos, q, nu = state
    w = nu[3:]
    jw = inertia_world(rotation_of(q), body.inertia)
    a11, a12, a21, a22 = la.diag((body.mass,) * 3), None, None, jw
    rhs_f, rhs_t = la.scale(body.mass, gravity), la.scale(-1.0, gyro(w, jw))
    arm_parts = []
    for i in range(len(body.grasp_pos)):
        p_i, q_i, nu_i, r = grasp.frames(pos, q, nu, body.grasp_pos[i], body.grasp_quat[i])
        rot = rotation_of(q_i)
        arm = (arms[0][i], arms[1][i], arms[2][i])
        b = la.cross(w, la.cross(w, r)) + (0.0, 0.0, 0.0)
        k = arm_wrench(rot, arm, (p_i, q_i, nu_i), tuple(t[i] for t in targets), b,
                       None if h_arm is None else h_arm[i])
        m11, m12, m21, m22 = _arm_inertia(rot, arm[0], r)
        a11 = la.madd(a11, m11)
        a12 = m12 if a12 is None else la.madd(a12, m12)
        a21 = m21 if a21 is None else la.madd(a21, m21)
        a22 = la.madd(a22, m22)
        kw = grasp.wrench_to_origin(r, k)
        rhs_f, rhs_t = la.vadd(rhs_f, kw[:3]), la.vadd(rhs_t, kw[3:])
        arm_parts.append((r, rot, arm[0], k))
    r_t = quat.rotate(q, body.tool_pos)
    he = grasp.wrench_to_origin(r_t, h_env)
    rhs = la.vsub(rhs_f, he[:3]) + la.vsub(rhs_t, he[3:])
    if h_obj is not None:
        rhs = la.vadd(rhs, h_obj)
    a_o = la.solve6(la.block(a11, a12, a21, a22), rhs)
    h = [la.vsub(k, apply_arm(rot, dm, grasp.twist_at(r, a_o))) for r, rot, dm, k in arm_parts]
    return a_o, h


def integrate(state, accel, dt):
    """Semi-implicit Euler: nu += dt a; p += dt v; q = normalize(exp(dt omega / 2) q)."""
    if not la.is_tuple_form(state.pos):
        return join(integrate(split(state), la.split(accel, "v"), dt))
    nu = la.vadd(state.twist, la.scale(dt, accel))
    return ObjectState(la.vadd(state.pos, la.scale(dt, nu[:3])), quat.integrate(state.quat, nu[3:], dt), nu)


# -- the analytic plant (the backend protocol; see `coopctl.rollout`) ---------------------------

class Step(NamedTuple):
    """What a plant's step returns: its own state, the object's next state, the arm wrenches
    h_i (N x 6) on the object, the arms' departure h~_i from eq. 7 (N x 6), and the joint
    angles and torques (arrays (N, 6), or (0,) for a plant without joints)."""

    state: object
    obj: ObjectState
    arm_wrench: list
    arm_error: list
    joint_pos: jax.Array
    joint_torque: jax.Array

    @classmethod
    def rigid(cls, state, obj, arm_wrench, h_arm, dtype) -> "Step":
        """The step of a plant without joints whose arms obey eq. 7 exactly: the departure is
        the disturbance `h_arm` (zero where None); no joint angles or torques ((0,))."""
        err = h_arm if h_arm is not None else [(0.0,) * 6 for _ in arm_wrench]
        none = jnp.zeros((0,), dtype)
        return cls(state, obj, arm_wrench, err, none, none)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Plant:
    """The analytic plant: the joint solve of `acceleration`, semi-implicit Euler."""

    name = "analytic"  # a `coopctl.plants.Plant`

    def init(self, params, obj, dtype):
        """The plant's own state (none)."""
        return ()

    def step(self, params, state, obj, targets, h_env, h_obj, h_arm, dt):
        """One step: `Step` (tuple form)."""
        a, h = acceleration(params.plant, params.arms, params.gravity, obj, targets, h_env, h_obj, h_arm)
        return Step.rigid((), integrate(obj, a, dt), h, h_arm, jnp.result_type(dt))


# -- array forms for the backends that step arrays (MJX, articulated arms) ------------------------

@la.lift("vvv->v")
def apply_in_frame(d, q, x):
    """(R_b diag(d) R_b^T) x, R = R(q): a diagonal d (6) in the frame q (4) applied to x (6) world."""
    return apply_arm(rotation_of(q), d, x)


def arm_wrenches(ds, q_i, pos_i, twist_i, targets, b, h_arm=None):
    """`arm_wrench` of every arm, arrays: grasp frames (N, 3), (N, 4), (N, 6), `ArmTargets` (N, k),
    b (N, 6), h_arm (N, 6) or None; `ds` the arms in tuple form (`split`). Returns (N, 6), world."""
    sp = lambda x, i: la.split(x[i], "v")
    out = []
    for i in range(len(ds[0])):
        out.append(arm_wrench(rotation_of(sp(q_i, i)), (ds[0][i], ds[1][i], ds[2][i]),
                              (sp(pos_i, i), sp(q_i, i), sp(twist_i, i)), tuple(sp(t, i) for t in targets),
                              sp(b, i), None if h_arm is None else sp(h_arm, i)))
    return la.join(out, "V")
