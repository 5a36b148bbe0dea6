"""The articulated-arms backend: 6-joint arms of an MJCF scene hold the object through welds.

Each arm is a chain of six hinge joints from a base fixed in the world to an end-effector site
welded (a `<weld site1=EE site2=GRASP>` equality) to its grasp site on the object. Its joint
torques come from an operational-space impedance law (Khatib 1987) that realises the paper's
eq. 7 at the end-effector, with the arm's own joint-space inertia `A(q)`, Jacobian `J(q)`,
`dJ/dt` and bias forces from MJX (`Λ = (J A⁻¹ Jᵀ)⁻¹`), clipped to each actuator's torque limit:

  law "natural" (default; no force sensor): τ = Jᵀ (Λ (a^d − J̇ q̇) + h^d + h̃ − D (ν − ν^d) − K e) + c + g,
    which gives `Λ(q) (a − a^d) + D (ν − ν^d) + K e = h^d + h̃ − h`: eq. 7 with the arm's own
    inertia Λ(q) in place of M_i, so `h̃_i = (M_i − Λ) (a − a^d)` plus what the weld adds;
  law "sensor": the flange's wrench sensor, read one step late (h_meas), shapes the inertia to M_i:
    a* = a^d + M⁻¹ (h^d + h̃ − h_meas − D (ν − ν^d) − K e),  τ = Jᵀ (Λ (a* − J̇ q̇) + h_meas) + c + g.
    With an instantaneous sensor it is eq. 7 exactly; the one-step lag leaves
    `h̃ ≈ (I − M Λ⁻¹) ḣ dt`, and with a wrist far lighter than M_i (Λ down to 0.006 kg m² against
    J_i = 1.3 here) that force-rate term destabilises the closed loop of the paper's scenario
    within half a second (docs/model.md, "Articulated arms").

What the end-effector does is logged as `arm_error` (`h̃_i` of eq. 7, world frame, about the grasp):
`h_i − h^d + M (a_i − a^d) + D (ν_i − ν^d) + K e_i`, with `h_i` the weld's wrench on the
object and `a_i` the end-effector's acceleration over the step. Sources: the sensor's one-step
lag, the weld's compliance, torque saturation, the Euler step of the joints. Every step solves
the welds (equality rows only, a quadratic problem: one Newton iteration is exact, and is what
keeps the solver reverse-differentiable). The object's freejoint, the arms and the welds are
one MuJoCo model; the environment wrench and `h̃_o` act on the object as `xfrc_applied`.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from coopctl import allocation, dynamics, grasp, plants, quat
from coopctl import linalg as la
from coopctl.errors import ConfigError


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Rig:
    """The scene as an `mjx.Model` with the arms' indices (static) and the initial joint state."""

    model: object  # mjx.Model: object freejoint, arms, welds
    qpos0: jax.Array  # (nq,) the object at its initial pose, the arms on it (inverse kinematics)
    h0: jax.Array  # (N, 6) the sensors' first reading: the object's weight split by G⁺
    obj_ipos: jax.Array  # (3,) the object's COM in its body frame
    dt: float = dataclasses.field(metadata=dict(static=True))  # s, the model's timestep (`plants.same_step`)
    obj_body: int = dataclasses.field(metadata=dict(static=True))
    obj_qadr: int = dataclasses.field(metadata=dict(static=True))
    obj_dadr: int = dataclasses.field(metadata=dict(static=True))
    ee_site: tuple = dataclasses.field(metadata=dict(static=True))  # (N,)
    ee_body: tuple = dataclasses.field(metadata=dict(static=True))  # (N,)
    dof: tuple = dataclasses.field(metadata=dict(static=True))  # (N, 6) dof addresses, base to flange
    qadr: tuple = dataclasses.field(metadata=dict(static=True))  # (N, 6) qpos addresses
    act: tuple = dataclasses.field(metadata=dict(static=True))  # (N, 6) the motor of each joint
    names: tuple = dataclasses.field(metadata=dict(static=True))  # (N,) the arms' root bodies


def _name(m, kind, i):
    import mujoco

    return mujoco.mj_id2name(m, kind, int(i)) or f"#{int(i)}"


def _chain(m, body, field):
    """The hinge joints from the world to `body`, base first; ConfigError if not 6 hinges on a fixed base."""
    import mujoco

    joints, b = [], body
    while b != 0:
        for j in range(m.body_jntadr[b], m.body_jntadr[b] + m.body_jntnum[b]):
            if m.jnt_type[j] != mujoco.mjtJoint.mjJNT_HINGE:
                raise ConfigError([(field[0], field[1], f"joint {_name(m, mujoco.mjtObj.mjOBJ_JOINT, j)!r} of the arm "
                                    f"holding it is not a hinge (the arms backend takes 6 hinge joints on a fixed base)")])
            joints.insert(0, j)
        root, b = b, m.body_parentid[b]
    if len(joints) != 6:
        raise ConfigError([(field[0], field[1], f"the arm from body {_name(m, mujoco.mjtObj.mjOBJ_BODY, root)!r} has "
                            f"{len(joints)} joints; the arms backend takes 6 hinge joints on a fixed base")])
    return root, joints


MARGIN = np.radians(5.0)  # the initial pose keeps this far from every joint limit


def _ik(m, d, arms, iters=500):
    """Damped least squares on every arm at once: each end-effector site onto its grasp site,
    joints kept `MARGIN` inside their ranges."""
    import mujoco

    for _ in range(iters):
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        worst = 0.0
        for ee, target, joints in arms:
            err = np.zeros(6)
            err[:3] = d.site_xpos[target] - d.site_xpos[ee]
            qe, qt = np.zeros(4), np.zeros(4)
            mujoco.mju_mat2Quat(qe, d.site_xmat[ee])
            mujoco.mju_mat2Quat(qt, d.site_xmat[target])
            mujoco.mju_subQuat(err[3:], qt, qe)
            worst = max(worst, float(np.abs(err).max()))
            jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
            mujoco.mj_jacSite(m, d, jp, jr, ee)
            jac = np.concatenate([jp, jr])[:, [m.jnt_dofadr[j] for j in joints]]
            step = jac.T @ np.linalg.solve(jac @ jac.T + 1e-6 * np.eye(6), err)
            for j, s in zip(joints, step):
                a = m.jnt_qposadr[j]
                lo, hi = m.jnt_range[j] + np.array([1, -1]) * MARGIN
                d.qpos[a] = np.clip(d.qpos[a] + s, lo, hi)
        if worst < 1e-10:
            break
    return worst


def _layout(m, src, grasps, obj, object_name):
    """Per grasp (in order): (EE site, grasp site, arm root body, 6 joints, 6 motors); and root names."""
    import mujoco

    site = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, n)
    welds = {}
    for e in range(m.neq):
        if m.eq_type[e] == mujoco.mjtEq.mjEQ_WELD and m.eq_objtype[e] == mujoco.mjtObj.mjOBJ_SITE:
            a, b = int(m.eq_obj1id[e]), int(m.eq_obj2id[e])
            for ee, g in ((a, b), (b, a)):
                if m.site_bodyid[g] == obj and m.site_bodyid[ee] != obj:
                    welds[g] = (e, ee)
    if not welds:
        raise ConfigError([(src, "equality", "the scene has no arms: no <weld site1=... site2=...> joins a site of an "
                            f"arm to a site of body {object_name!r} (the arms backend welds each end-effector to its grasp)")])
    rows, names = [], []
    for g in grasps:
        gid = site(g)
        if gid < 0:
            raise ConfigError([(src, "scene.grasps", f"no site named {g!r}")])
        if gid not in welds:
            raise ConfigError([(src, f"site {g!r}", "no weld equality holds this grasp site (expected "
                                f"<weld site1=\"ARM_EE\" site2=\"{g}\"/>)")])
        e, ee = welds[gid]
        root, joints = _chain(m, m.site_bodyid[ee], (src, f"weld {_name(m, mujoco.mjtObj.mjOBJ_EQUALITY, e)!r}"))
        acts = []
        for j in joints:
            jn = _name(m, mujoco.mjtObj.mjOBJ_JOINT, j)
            if not m.jnt_limited[j]:
                raise ConfigError([(src, f"joint {jn!r}", "expected a joint range (limited=\"true\" range=\"lo hi\")")])
            mine = [a for a in range(m.nu) if m.actuator_trntype[a] == mujoco.mjtTrn.mjTRN_JOINT
                    and m.actuator_trnid[a, 0] == j]
            if len(mine) != 1 or m.actuator_gear[mine[0], 0] != 1 or m.actuator_biastype[mine[0]] != 0 \
                    or m.actuator_gaintype[mine[0]] != 0 or m.actuator_gainprm[mine[0], 0] != 1:
                raise ConfigError([(src, f"joint {jn!r}", "expected exactly one <motor joint=... gear=\"1\"> on it")])
            if not m.actuator_ctrllimited[mine[0]]:
                raise ConfigError([(src, f"actuator on {jn!r}", "expected a torque limit (ctrlrange=\"-T T\")")])
            acts.append(mine[0])
        if any(r[2] == root for r in rows):
            raise ConfigError([(src, f"body {_name(m, mujoco.mjtObj.mjOBJ_BODY, root)!r}", "one arm holds two grasps")])
        rows.append((ee, gid, root, joints, acts))
        names.append(_name(m, mujoco.mjtObj.mjOBJ_BODY, root))
    return rows, names


def build(mjcf, grasps, object_name, init, mass, gravity, dt) -> Rig:
    """The arms of scene `mjcf` holding body `object_name` at its grasp sites `grasps` (load time).

    `init` is the object's initial `ObjectState` (COM, world); the arms start on it at rest
    (inverse kinematics from the scene's reference joint angles or its keyframe "grasp").
    Errors name the scene element: no weld on a grasp site, a missing site, an arm that is not
    six limited hinges on a fixed base with a torque-limited motor on each, an unreachable grasp.
    """
    import mujoco
    from coopctl.mjxplant import load_mjx

    mjx = load_mjx()

    src = str(mjcf)
    try:
        m = mujoco.MjModel.from_xml_path(src)
    except ValueError as e:
        raise ConfigError([(src, "scene", f"MuJoCo cannot load it: {str(e).strip()}")]) from None
    obj = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, object_name)
    if obj < 0:
        raise ConfigError([(src, "scene.object", f"no body named {object_name!r}")])
    jnt = m.body_jntadr[obj]
    if m.body_jntnum[obj] != 1 or m.jnt_type[jnt] != mujoco.mjtJoint.mjJNT_FREE:
        raise ConfigError([(src, f"body {object_name!r}", "the arms backend needs the object to have one <freejoint/>")])
    rows, names = _layout(m, src, grasps, obj, object_name)
    m.opt.timestep = dt
    m.opt.gravity[:] = np.asarray(gravity, np.float64)
    m.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT
    d = mujoco.MjData(m)
    key = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_KEY, "grasp")
    if key >= 0:
        mujoco.mj_resetDataKeyframe(m, d, key)
    qa = m.jnt_qposadr[jnt]
    q0 = np.asarray(init.quat, np.float64)
    r_ipos = np.zeros(3)
    mujoco.mju_rotVecQuat(r_ipos, m.body_ipos[obj], q0)
    d.qpos[qa:qa + 3] = np.asarray(init.pos, np.float64) - r_ipos
    d.qpos[qa + 3:qa + 7] = q0
    worst = _ik(m, d, [(ee, g, joints) for ee, g, _, joints, _ in rows])
    if worst > 1e-6:
        raise ConfigError([(src, "arms", f"the arms cannot all reach their grasp sites at the object's initial pose "
                            f"(inverse kinematics left {worst:.3g} m/rad); move the bases or widen the joint ranges")])
    r = np.stack([d.site_xpos[g] - (d.qpos[qa:qa + 3] + r_ipos) for _, g, *_ in rows])
    weight = np.concatenate([-float(mass) * np.asarray(gravity, np.float64), np.zeros(3)])
    h0 = np.asarray(allocation.split(jnp.asarray(r), jnp.asarray(weight)))
    tup = lambda rows_: tuple(tuple(int(x) for x in row) for row in rows_)
    return Rig(
        model=mjx.put_model(m), qpos0=jnp.asarray(d.qpos.copy()), h0=jnp.asarray(h0), obj_ipos=jnp.asarray(m.body_ipos[obj].copy()),
        dt=float(m.opt.timestep), obj_body=int(obj), obj_qadr=int(qa), obj_dadr=int(m.jnt_dofadr[jnt]),
        ee_site=tuple(int(r_[0]) for r_ in rows), ee_body=tuple(int(m.site_bodyid[r_[0]]) for r_ in rows),
        dof=tup([[m.jnt_dofadr[j] for j in r_[3]] for r_ in rows]), qadr=tup([[m.jnt_qposadr[j] for j in r_[3]] for r_ in rows]),
        act=tup([r_[4] for r_ in rows]), names=tuple(names),
    )


def init(rig, dtype):
    """The backend's loop state: (qpos (nq,), qvel (nv,), h_meas (N, 6)) at rest on the grasps."""
    nv = rig.model.nv
    return rig.qpos0, jnp.zeros((nv,), rig.qpos0.dtype), rig.h0.astype(dtype)


def object_state(rig, qpos, qvel, dtype):
    """The object's `ObjectState` (COM, world twist) from the joint state."""
    a, v = rig.obj_qadr, rig.obj_dadr
    q = quat.normalize(qpos[a + 3:a + 7].astype(dtype))
    c = quat.rotate(q, rig.obj_ipos.astype(dtype))
    omega = quat.rotate(q, qvel[v + 3:v + 6].astype(dtype))
    vel = qvel[v:v + 3].astype(dtype) + jnp.cross(omega, c)
    return dynamics.ObjectState(qpos[a:a + 3].astype(dtype) + c, q, jnp.concatenate([vel, omega]))


def _arm_kinematics(rig, d, dof):
    """Per arm: J, J̇ (N, 6, 6) at the end-effector site, A (N, 6, 6), bias (N, 6), site pose."""
    from coopctl.mjxplant import load_mjx

    mjx = load_mjx()
    from mujoco.mjx._src import support  # jac_dot has no public name in mujoco.mjx

    m = rig.model
    sites, bodies = jnp.asarray(rig.ee_site), jnp.asarray(rig.ee_body)
    pos = d.site_xpos[sites]

    def one(p, b, idx, f):
        jp, jr = f(m, d, p, b)
        return jnp.concatenate([jp.T, jr.T])[:, idx]

    jac = jax.vmap(lambda p, b, i: one(p, b, i, support.jac))(pos, bodies, dof)
    jdot = jax.vmap(lambda p, b, i: one(p, b, i, support.jac_dot))(pos, bodies, dof)
    full = mjx.full_m(m, d)
    inertia = full[dof[:, :, None], dof[:, None, :]]
    q_site = quat.mul(d.xquat[bodies], m.site_quat[sites])
    return jac, jdot, inertia, d.qfrc_bias[dof], pos, q_site


LAWS = ("natural", "sensor")


def step(rig, arms, state, targets, w_obj, h_arm, law="natural"):
    """One step of the arms and the object.

    Args:
      rig: `Rig`; arms: the eq. 7 impedances `Arms` (N, 6, 6) or their tuple form (`dynamics.split`),
        diagonal in each grasp frame.
      state: (qpos, qvel, h_meas); targets: `ArmTargets` of the system controller (world).
      w_obj: (6,) wrench on the object at its COM besides the arms' (environment, h̃_o), world.
      h_arm: (N, 6) arm wrench errors h̃_i to inject, or None.
      law: "natural" (Khatib's impedance with the arm's own inertia Λ(q): no force sensing) or
        "sensor" (the flange sensor's wrench, one step late, shapes the inertia to M_i), static.
    Returns:
      (next state, h (N, 6) the welds' wrenches on the object about the grasps, arm_error (N, 6)
      the departure from eq. 7, joint angles (N, 6) rad at the start of the step, joint torques
      (N, 6) N m the law asks for, before the actuators clip them to their limits).
    """
    from coopctl.mjxplant import load_mjx

    mjx = load_mjx()

    m = rig.model
    if not isinstance(arms.M, list):  # arrays (N, 6, 6): the tuple form of their diagonals
        arms = dynamics.split(dynamics.Arms(*arms))
    qpos, qvel, h_meas = state
    dtype = h_meas.dtype
    fd = qpos.dtype
    xfrc = jnp.zeros((m.nbody, 6), fd).at[rig.obj_body].set(w_obj.astype(fd))
    d = mjx.make_data(m).replace(qpos=qpos, qvel=qvel, xfrc_applied=xfrc)
    d = mjx.fwd_velocity(m, mjx.fwd_position(m, d))
    dof = jnp.asarray(rig.dof)
    jac, jdot, inertia, bias, pos, q_ee = (x.astype(dtype) for x in _arm_kinematics(rig, d, dof))
    qv = qvel[dof].astype(dtype)  # (N, 6)
    nu = jnp.einsum("nij,nj->ni", jac, qv)
    want = dynamics.arm_wrenches(arms, q_ee, pos, nu, targets, targets.accel, h_arm)  # eq. 7 with a = a^d
    lam = jnp.linalg.inv(jac @ jnp.linalg.solve(inertia, jnp.swapaxes(jac, -1, -2)))
    jqd = jnp.einsum("nij,nj->ni", jdot, qv)
    if law == "sensor":
        inv_m = 1.0 / la.join(arms.M, "V")
        a_star = targets.accel + dynamics.apply_in_frame(inv_m, q_ee, want - h_meas)
        force = jnp.einsum("nij,nj->ni", lam, a_star - jqd) + h_meas
    else:
        force = jnp.einsum("nij,nj->ni", lam, targets.accel - jqd) + want
    tau = jnp.einsum("nji,nj->ni", jac, force) + bias
    act = jnp.asarray(rig.act)
    lo, hi = (m.actuator_ctrlrange[act, k].astype(dtype) for k in (0, 1))
    d = d.replace(ctrl=jnp.zeros((m.nu,), fd).at[act].set(jnp.clip(tau, lo, hi).astype(fd)))
    d = mjx.solve(m, mjx.fwd_acceleration(m, mjx.fwd_actuation(m, d)))
    qfrc_c = d.qfrc_constraint[dof].astype(dtype)
    h = -jnp.linalg.solve(jnp.swapaxes(jac, -1, -2), qfrc_c[..., None])[..., 0]
    a_ee = jnp.einsum("nij,nj->ni", jac, d.qacc[dof].astype(dtype)) + jqd
    arm_error = h - dynamics.arm_wrenches(arms, q_ee, pos, nu, targets, a_ee)  # what eq. 7 leaves
    d = mjx.euler(m, d)
    return (d.qpos, d.qvel, h), h, arm_error, qpos[jnp.asarray(rig.qadr)].astype(dtype), tau


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Plant:
    """The articulated-arms plant: the `Rig` (static to the step, outside the traced scenario
    parameters) under control law `law`; its state is (qpos, qvel, h_meas) of `init`."""

    rig: Rig
    law: str = dataclasses.field(default="natural", metadata=dict(static=True))
    name = "arms"

    def init(self, params, obj, dtype):
        return init(self.rig, dtype)

    def step(self, params, state, obj, targets, h_env, h_obj, h_arm, dt):
        """One step of the arms and the object (`dynamics.Step`, tuple form)."""
        plants.same_step(self.rig.dt, dt)
        r_t = quat.rotate(obj.quat, params.plant.tool_pos)
        w_obj = la.scale(-1.0, grasp.wrench_to_origin(r_t, h_env))
        if h_obj is not None:
            w_obj = la.vadd(w_obj, h_obj)
        h_arm_a = None if h_arm is None else la.join(h_arm, "V")
        state, h, err, jp, jt = step(self.rig, params.arms, state, dynamics.join(targets), la.join(w_obj, "v"),
                                     h_arm_a, self.law)
        nxt = object_state(self.rig, state[0], state[1], jp.dtype)
        return dynamics.Step(state, dynamics.split(nxt), la.split(h, "V"), la.split(err, "V"), jp, jt)
