"""The MJX backend: the plant stepped by `mujoco.mjx` instead of the analytic solve.

The object is a free body (frame at its COM, axes of {O}, full inertia). Each arm impedance's
inertia `M_i` is a body welded at its grasp site (mass `m_i`, principal inertia `J_i` in the
grasp frame), so the engine solves the object and the arm inertias together as `ℋ` does; the
rest of each arm wrench (`h_i^d + h̃_i + M_i a_i^d − D_i (ν_i − ν_i^d) − K_i e_i`), the
environment and `h̃_o` are applied as body wrenches (`xfrc_applied`), and the weight of the
arm inertias is cancelled (the impedance model has none). What differs from the analytic plant:
MuJoCo adds the gyroscopic term `ω × J_i ω` of the arm inertias (the impedance has none).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from coopctl import allocation, dynamics, grasp, plants, quat
from coopctl import linalg as la
from coopctl.errors import ConfigError


def load_mjx():
    """`mujoco.mjx`, imported without the two lines its optional Warp backend prints to stdout when
    Warp is not installed (it is not used here)."""
    import contextlib
    import io

    with contextlib.redirect_stdout(io.StringIO()):
        from mujoco import mjx
    return mjx


def _xml(body, arms, gravity, dt) -> str:
    j = np.asarray(body.inertia, np.float64)
    full = " ".join(f"{x:.17g}" for x in (j[0, 0], j[1, 1], j[2, 2], j[0, 1], j[0, 2], j[1, 2]))
    kids = []
    for i, (p, q, mi) in enumerate(zip(np.asarray(body.grasp_pos), np.asarray(body.grasp_quat), np.asarray(arms.M))):
        d = np.diag(mi)
        if not np.allclose(d[:3], d[0]) or not np.allclose(mi, np.diag(d)):
            raise ConfigError([("scenario", f"arms.m (arm {i})", "the mjx backend needs a diagonal M_i with one linear mass (a body has one mass)")])
        kids.append(f'<body name="arm{i}" pos="{" ".join(f"{x:.17g}" for x in p)}" quat="{" ".join(f"{x:.17g}" for x in q)}">'
                    f'<inertial pos="0 0 0" mass="{d[0]:.17g}" diaginertia="{d[3]:.17g} {d[4]:.17g} {d[5]:.17g}"/></body>')
    g = " ".join(f"{x:.17g}" for x in np.asarray(gravity))
    return (f'<mujoco><option timestep="{dt:.17g}" gravity="{g}" integrator="Euler"/><worldbody>'
            f'<body name="object"><freejoint/><inertial pos="0 0 0" mass="{float(body.mass):.17g}" fullinertia="{full}"/>'
            + "".join(kids) + "</body></worldbody></mujoco>")


def build(body, arms, gravity, dt):
    """An `mjx.Model` of the plant (NumPy inputs, at load time)."""
    import mujoco
    mjx = load_mjx()

    m = mujoco.MjModel.from_xml_string(_xml(body, arms, gravity, dt))
    m.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONSTRAINT | mujoco.mjtDisableBit.mjDSBL_CONTACT
    return mjx.put_model(m)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Plant:
    """The MJX plant: an `mjx.Model` of the object and the arm inertias (static to the step,
    outside the traced scenario parameters); its state is the `mjx.Data`, carried step to step."""

    model: object
    dt: float = dataclasses.field(metadata=dict(static=True))  # s, the model's timestep (`plants.same_step`)
    name = "mjx"

    def init(self, params, obj, dtype):
        """`mjx.Data` at the object state `obj` (arrays)."""
        mjx = load_mjx()
        data = mjx.make_data(self.model)
        q, nu = jnp.asarray(obj.quat), jnp.asarray(obj.twist)
        return data.replace(qpos=jnp.concatenate([jnp.asarray(obj.pos), q]).astype(data.qpos.dtype),
                            qvel=jnp.concatenate([nu[:3], quat.rotate(quat.conj(q), nu[3:])]).astype(data.qvel.dtype))

    def step(self, params, data, obj, targets, h_env, h_obj, h_arm, dt):
        """One plant step in MJX (`dynamics.Step`, tuple form)."""
        plants.same_step(self.dt, dt)
        mjx = load_mjx()
        body, arms = params.plant, params.arms
        obj, targets = dynamics.join(obj), dynamics.join(targets)
        h_env = la.join(h_env, "v")
        h_obj = None if h_obj is None else la.join(h_obj, "v")
        h_arm_a = None if h_arm is None else la.join(h_arm, "V")
        body = dynamics.join(body)
        gravity = la.join(params.gravity, "v")
        dm = la.join(arms.M, "V")
        q, nu = obj.quat, obj.twist
        p_i, q_i, nu_i, r = grasp.frames(obj.pos, q, nu, body.grasp_pos, body.grasp_quat)
        zero = jnp.zeros_like(nu_i)
        explicit = dynamics.arm_wrenches(arms, q_i, p_i, nu_i, targets, zero, h_arm_a)  # eq. 7 less M_i a_i
        r_t = quat.rotate(q, body.tool_pos)
        w_obj = allocation.net(r, explicit) - grasp.wrench_to_origin(r_t, h_env)
        if h_obj is not None:
            w_obj = w_obj + h_obj
        n = r.shape[0]
        lift = jnp.concatenate([-dm[:, :1] * gravity, jnp.zeros((n, 3), nu.dtype)], -1)  # cancel the arms' weight
        xfrc = jnp.concatenate([jnp.zeros((1, 6), nu.dtype), w_obj[None], lift], 0)
        out = mjx.step(self.model, data.replace(xfrc_applied=xfrc.astype(data.xfrc_applied.dtype)))
        dtype = nu.dtype
        q2 = quat.normalize(out.qpos[3:7].astype(dtype))
        twist = jnp.concatenate([out.qvel[:3].astype(dtype), quat.rotate(q2, out.qvel[3:6].astype(dtype))])
        a_o = jnp.concatenate([out.qacc[:3].astype(dtype), quat.rotate(q, out.qacc[3:6].astype(dtype))])
        b = grasp.accel_at(r, jnp.zeros_like(nu), nu[3:])
        h = explicit - dynamics.apply_in_frame(dm, q_i, b + grasp.twist_at(r, a_o))
        nxt = dynamics.split(dynamics.ObjectState(out.qpos[:3].astype(dtype), q2, twist))
        return dynamics.Step.rigid(out, nxt, la.split(h, "V"), h_arm, dtype)
