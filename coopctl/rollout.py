"""The closed loop, one step at a time, and its `lax.scan` rollout.

Within a step (MODEL.md, "Time stepping"): measure, schedule, HIC, inverse dynamics,
allocation, arm references, plant acceleration, integrate plant and reference, update
the phase. Row k of a log holds the state at `t_k` and the wrenches applied over
`[t_k, t_k + dt)`.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from coopctl import allocation, dynamics, environment, grasp, hic, linalg, noise, quat, schedule
from coopctl import arms as articulated
from coopctl.errors import ConfigError

FEEDBACK = ("measured", "reference")
ARM_LAWS = articulated.LAWS
BACKENDS = ("analytic", "mjx", "arms")


@dataclasses.dataclass(frozen=True)
class Config:
    """Static configuration: everything that changes the traced program."""

    dt: float = 1e-3
    noise_sample_time: float = 0.01
    environment: str = "cutting"
    schedule: str = "raster"
    feedback: str = "measured"
    noise: bool = True
    impl: str = "fused"  # "fused" (elementwise kernels) or "reference" (einsum and LAPACK)
    arm_law: str = "natural"  # backend "arms": "natural" or "sensor" (see `coopctl.arms`)
    backend: str = "analytic"  # "analytic" (the solve of `dynamics`), "mjx" (mujoco.mjx steps the plant) or
    # "arms" (mujoco.mjx steps the scene's articulated arms under operational-space control; `coopctl.arms`)

    @property
    def noise_hold(self) -> int:
        """Steps each noise sample is held for."""
        return max(1, round(self.noise_sample_time / self.dt))


class Params(NamedTuple):
    """Every traced number of a scenario. `plant` is what happens, `model` what the controller believes."""

    plant: dynamics.Body
    model: dynamics.Body
    arms: dynamics.Arms
    gravity: jax.Array  # (3,) m/s^2
    surface_pos: jax.Array  # (3,) origin of {C}, world
    surface_quat: jax.Array  # (4,) orientation of {C}, world
    material: environment.Material
    noise: noise.Power
    plan: schedule.Plan
    init: dynamics.ObjectState
    sensor_bias: jax.Array  # (6,) constant wrench-sensor bias, {C}, N and N m
    meas_offset: jax.Array  # (3,) measured point from the plant COM, {O}, m (a COM error)
    mjx: object = None  # backend "mjx": the plant as an `mjx.Model`; "arms": an `arms.Rig` (built at load)


class State(NamedTuple):
    """Loop state: the plant, the controller's reference object, the schedule, the step count,
    and the noise sample being held (n_s (6,), h~_o (6,), h~_i (N, 6); see `noise.sample`)."""

    plant: dynamics.ObjectState
    ref: dynamics.ObjectState
    phase: schedule.Phase
    step: jax.Array
    noise: tuple
    arms: tuple = ()  # backend "arms": (qpos, qvel, h_meas (N, 6)) of `coopctl.arms`


class Log(NamedTuple):
    """One logged row; see `Trajectory` for units and frames."""

    tool_pos_c: jax.Array
    tool_quat_c: jax.Array
    tool_twist_c: jax.Array
    wrench_env_c: jax.Array
    wrench_env_meas_c: jax.Array
    wrench_des_c: jax.Array
    arm_wrench: jax.Array
    internal_force: jax.Array
    internal_torque: jax.Array
    obj_pos: jax.Array
    obj_quat: jax.Array
    obj_twist: jax.Array
    phase: jax.Array
    arm_error: jax.Array
    joint_pos: jax.Array
    joint_torque: jax.Array


def tool_in_surface(params, body, state):
    """Tool pose and twist in {C} for an object state: (pos (3,), quat (4,), twist (6,), r_t (3,) world)."""
    p, q, nu, r_t = grasp.frames(state.pos, state.quat, state.twist, body.tool_pos, body.tool_quat)
    qc = params.surface_quat
    pos_c = quat.rotate(quat.conj(qc), p - params.surface_pos)
    twist_c = jnp.concatenate([quat.rotate(quat.conj(qc), nu[:3]), quat.rotate(quat.conj(qc), nu[3:])])
    return pos_c, quat.mul(quat.conj(qc), q), twist_c, r_t


def _to_world(params, h_c):
    """A (6,) vector pair given in {C}, in world coordinates."""
    qc = params.surface_quat
    return jnp.concatenate([quat.rotate(qc, h_c[:3]), quat.rotate(qc, h_c[3:])])


def measure(params, plant):
    """The controller's measurement of the object: the plant's state at `meas_offset` from its COM."""
    o = quat.rotate(plant.quat, params.meas_offset)
    omega = plant.twist[3:]
    v = plant.twist[:3] + jnp.cross(omega, o)
    return dynamics.ObjectState(plant.pos + o, plant.quat, jnp.concatenate([v, omega]))


def init(params):
    """Initial loop state: the plant at the initial state, the reference at its measurement, phase 0."""
    ref = measure(params, params.init)
    pos_c = tool_in_surface(params, params.model, ref)[0]
    n = params.plant.grasp_pos.shape[0]
    z = jnp.zeros((6,), params.gravity.dtype)
    held = (z, z, jnp.zeros((n, 6), z.dtype))
    arms_state = articulated.init(params.mjx, z.dtype) if isinstance(params.mjx, articulated.Rig) else ()
    return State(params.init, ref, schedule.init(params.plan, pos_c), jnp.zeros((), jnp.int32), held, arms_state)



def step(cfg: Config, params: Params, gains: hic.Gains, state: State, key):
    """One closed-loop step: returns (next state, this step's `Log` row)."""
    n = params.plant.grasp_pos.shape[0]
    ops = linalg.IMPLS[cfg.impl]
    dt = jnp.asarray(cfg.dt, params.gravity.dtype)
    meas = measure(params, state.plant)  # exact, at the point the model takes for the COM
    # Environment on the true tool; the sensor reads it with noise.
    tpos, tquat, ttwist, _ = tool_in_surface(params, params.plant, state.plant)
    h_env_c = environment.wrench(cfg.environment, params.material, tpos, ttwist[:3])
    if cfg.noise:
        # A fresh sample every `noise_hold` steps, else the held one. The step count is the same for
        # every sample of a batch (not batched under vmap), so this stays a real branch.
        draw = lambda: tuple(x.astype(dt.dtype) for x in noise.sample(
            key, state.step, cfg.noise_hold, cfg.noise_sample_time, params.noise, n))
        held = jax.lax.cond(state.step % cfg.noise_hold == 0, draw, lambda: state.noise)
        n_s, h_obj, h_arm = held
    else:
        n_s, h_obj, h_arm = jnp.zeros(6, dt.dtype), None, None
        held = state.noise
    h_meas_c = h_env_c + n_s + params.sensor_bias
    h_meas = _to_world(params, h_meas_c)
    # HIC on the measured (or reference) tool state, with the controller's model of the tool.
    src = meas if cfg.feedback == "measured" else state.ref
    mpos, mquat, mtwist, r_t_src = tool_in_surface(params, params.model, src)
    plan = params.plan
    a_tool_c = hic.accel(gains, plan.selection, mpos, mquat, mtwist, plan.pos, plan.quat, state.phase.hd, h_meas_c)
    a_obj = hic.tool_to_object(_to_world(params, a_tool_c), src.twist[3:], r_t_src)
    # Inverse dynamics (eq. 22) and allocation (eq. 23) on the measured state and the model.
    model = params.model
    r_hat = quat.rotate(meas.quat, model.grasp_pos)
    r_t_hat = quat.rotate(meas.quat, model.tool_pos)
    h_obj_des = (
        ops.mv(dynamics.mass_matrix(model, meas.quat, ops), a_obj)
        + dynamics.bias(model, meas.quat, meas.twist[3:], ops)
        - dynamics.gravity_wrench(model, params.gravity)
        + grasp.wrench_to_origin(r_t_hat, h_meas)
    )
    h_des = allocation.split(r_hat, h_obj_des, ops)
    # Arm references from the reference object (eq. 24), then the plant.
    targets = dynamics.arm_targets(model, state.ref, a_obj, h_des)
    h_env = _to_world(params, h_env_c)
    arm_error = jnp.zeros((n, 6), dt.dtype) if h_arm is None else h_arm
    joint_pos = joint_torque = jnp.zeros((0,), dt.dtype)
    arms_state = state.arms
    if cfg.backend == "arms":
        r_t = quat.rotate(state.plant.quat, params.plant.tool_pos)
        w_obj = -grasp.wrench_to_origin(r_t, h_env)
        if h_obj is not None:
            w_obj = w_obj + h_obj
        arms_state, h_arm_out, arm_error, joint_pos, joint_torque = articulated.step(
            params.mjx, params.arms, state.arms, targets, w_obj, h_arm, cfg.arm_law)
        plant = articulated.object_state(params.mjx, arms_state[0], arms_state[1], dt.dtype)
    elif cfg.backend == "mjx":
        from coopctl import mjxplant

        plant, a_plant, h_arm_out = mjxplant.step(
            params.mjx, params.plant, params.arms, params.gravity, state.plant, targets, h_env, h_obj, h_arm, dt)
    else:
        a_plant, h_arm_out = dynamics.acceleration(
            params.plant, params.arms, params.gravity, state.plant, targets, h_env, h_obj, h_arm, ops
        )
        plant = dynamics.integrate(state.plant, a_plant, dt)
    r_true = quat.rotate(state.plant.quat, params.plant.grasp_pos)
    f_int, t_int = allocation.internal_norms(r_true, h_arm_out, ops)
    ref = dynamics.integrate(state.ref, a_obj, dt)
    new_pos_c = tool_in_surface(params, params.model, measure(params, plant))[0]
    phase = schedule.advance(cfg.schedule, plan, state.phase, new_pos_c, dt)
    log = Log(
        tpos, tquat, ttwist, h_env_c, h_meas_c, state.phase.hd, h_arm_out, f_int, t_int,
        state.plant.pos, state.plant.quat, state.plant.twist, state.phase.phase, arm_error, joint_pos,
        joint_torque,
    )
    return State(plant, ref, phase, state.step + 1, held, arms_state), log


def run(cfg: Config, params: Params, gains: hic.Gains, key, state: State, n_steps: int, log_every: int = 1):
    """Scan `n_steps` steps from `state`; log every `log_every`-th. Returns (final state, stacked `Log`)."""
    if n_steps % log_every:
        raise ValueError(f"n_steps ({n_steps}) must be a multiple of log_every ({log_every})")

    def one(s, _):
        return step(cfg, params, gains, s, key)

    if log_every == 1:
        return jax.lax.scan(one, state, None, length=n_steps)

    def quiet(s, _):
        return step(cfg, params, gains, s, key)[0], None

    def block(s, _):
        s1, row = step(cfg, params, gains, s, key)
        return jax.lax.scan(quiet, s1, None, length=log_every - 1)[0], row

    return jax.lax.scan(block, state, None, length=n_steps // log_every)


class Trajectory(NamedTuple):
    """A logged run; time on the leading axis (T rows), row k the state at t_k and the
    wrenches applied over [t_k, t_k + dt).

    t (T,) s; tool_pos_c (T, 3) m, tool_quat_c (T, 4), tool_twist_c (T, 6): the true tool in {C};
    wrench_env_c (T, 6): true h_e in {C}; wrench_env_meas_c (T, 6): the sensor's reading;
    wrench_des_c (T, 6): the filtered h^d; arm_wrench (T, N, 6): each h_i, world frame, about
    its grasp point; internal_force, internal_torque (T,): norms of (I - G^+ G) h (N, 3N
    components each); obj_pos (T, 3), obj_quat (T, 4, w first), obj_twist (T, 6): the object
    at its COM, world; phase (T,): the schedule phase; arm_error (T, N, 6): h~_i of eq. 7, each
    arm's departure from its ideal impedance, world, about its grasp (the injected arm noise on
    the analytic and mjx backends; what the arm achieves on the arms backend); joint_pos
    (T, N, 6) rad: the arms' joint angles, base to flange, and joint_torque (T, N, 6) N m: the
    torques their law asks for, before the motors clip them at their limits (arms backend;
    (T, 0) otherwise).
    """

    t: jax.Array
    tool_pos_c: jax.Array
    tool_quat_c: jax.Array
    tool_twist_c: jax.Array
    wrench_env_c: jax.Array
    wrench_env_meas_c: jax.Array
    wrench_des_c: jax.Array
    arm_wrench: jax.Array
    internal_force: jax.Array
    internal_torque: jax.Array
    obj_pos: jax.Array
    obj_quat: jax.Array
    obj_twist: jax.Array
    phase: jax.Array
    arm_error: jax.Array
    joint_pos: jax.Array
    joint_torque: jax.Array


INT32_MAX = 2**31 - 1  # step counts, sample indices and seeds are int32 on the device


def float_dtype():
    """float64 when JAX x64 is enabled, else float32."""
    return jax.dtypes.canonicalize_dtype(jnp.float64)


def out_of_range(v: float, dtype=None) -> str | None:
    """Why a finite number cannot be computed in `dtype` (default `float_dtype()`): it would round
    to infinity or, being nonzero, to zero or a subnormal; None if it can."""
    fi = np.finfo(dtype or float_dtype())
    if v != 0 and not float(fi.tiny) <= abs(v) <= float(fi.max):
        return f"{v!r} is outside the range of {fi.dtype} (|x| in [{fi.tiny:.3g}, {fi.max:.3g}], or 0), the dtype it runs in"
    return None


def cast(tree, dtype=None):
    """Every floating leaf of a pytree as a JAX array of `dtype` (default `float_dtype()`)."""
    dtype = dtype or float_dtype()

    def one(x):
        x = jnp.asarray(x)
        return x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x

    if isinstance(tree, Params) and tree.mjx is not None:  # MJX keeps its own dtypes
        return jax.tree.map(one, tree._replace(mjx=None))._replace(mjx=tree.mjx)
    return jax.tree.map(one, tree)


@functools.partial(jax.jit, static_argnames=("cfg", "n_steps", "log_every"))
def _run(cfg, params, gains, key, state, n_steps, log_every):
    return run(cfg, params, gains, key, state, n_steps, log_every)


def n_steps_of(scenario, duration=None) -> int:
    """Steps in `duration` seconds (default: the scenario's)."""
    duration = scenario.duration if duration is None else duration
    if not (isinstance(duration, (int, float)) and math.isfinite(duration) and duration > 0):
        raise ConfigError([("simulate", "duration", f"expected a positive number of seconds, got {duration!r}")])
    n = round(duration / scenario.config.dt)
    if n < 1:
        raise ConfigError([("simulate", "duration", f"expected at least one step ({scenario.config.dt} s), got {duration}")])
    if n > INT32_MAX:
        raise ConfigError([("simulate", "duration", f"{duration:g} s is {n:,} steps of {scenario.config.dt:g} s; "
                                                    f"expected at most {INT32_MAX:,}")])
    return n


def row_bytes(scenario, log_every: int = 1) -> int:
    """Bytes of one logged row of `simulate` (every `Trajectory` field, in the run's dtype)."""
    params, gains = cast(scenario.params), cast(scenario.gains)
    log = jax.eval_shape(lambda p, g: run(scenario.config, p, g, jax.random.key(0), init(p), log_every, log_every)[1],
                         params, gains)
    return int(sum(np.prod(x.shape) * x.dtype.itemsize for x in jax.tree.leaves(log))) + np.dtype(float_dtype()).itemsize


def _check_gains(gains) -> None:
    """Validate concrete gains at the API boundary (traced ones are the caller's business)."""
    from coopctl.errors import Problems

    try:
        concrete = [np.asarray(g, np.float64) for g in gains]
    except jax.errors.TracerArrayConversionError:
        return
    if any(g.shape != (6,) for g in concrete):
        raise ConfigError([("simulate", "gains", f"expected M, D, K of shape (6,), got {[g.shape for g in concrete]}")])
    pb = Problems("simulate")
    hic.check_gains(pb, concrete)
    if pb:
        raise pb.error()


def simulate(scenario, gains=None, key=None, *, duration=None, noise=True, log_every=1, progress=None,
             chunk_steps=10_000, on_chunk=None, resume=None):
    """Run one closed-loop rollout of a scenario and log it.

    Args:
      scenario: a `Scenario` (see `load_scenario`).
      gains: `Gains` of (6,) diagonals in {C}; default the scenario's.
      key: a JAX PRNG key (or an int seed) for the noise; default `jax.random.key(0)`.
      duration: seconds (default the scenario's); noise: False turns every noise source off.
      log_every: keep every k-th step; progress: optional callable(steps_done, n_steps),
        which makes the run go in jitted chunks of about `chunk_steps` and report between them.
      on_chunk: optional callable(steps_done, state, log_part) after each chunk (chunked too);
        resume: (steps_done, state, [log_part, ...]) from earlier chunks, to go on from there.
    Returns:
      a `Trajectory` with T = n_steps // log_every rows.
    """
    n = n_steps_of(scenario, duration)
    if not (isinstance(log_every, int) and log_every >= 1 and n % log_every == 0):
        raise ConfigError([("simulate", "log_every", f"expected a positive divisor of the step count {n}, got {log_every!r}")])
    cfg = dataclasses.replace(scenario.config, noise=bool(noise))
    params = cast(scenario.params)
    gains = hic.Gains(*(scenario.gains if gains is None else gains))
    _check_gains(gains)
    gains = cast(gains)
    key = jax.random.key(0) if key is None else jax.random.key(key) if isinstance(key, int) else key
    state = init(params)
    if progress is None and on_chunk is None and resume is None:
        _, log = _run(cfg, params, gains, key, state, n, log_every)
    else:
        chunk = max(log_every, (min(n, chunk_steps) // log_every) * log_every)
        done, parts = 0, []
        if resume is not None:
            done, state, parts = resume
            parts = list(parts)
        while done < n:
            m = min(chunk, n - done)
            state, part = jax.block_until_ready(_run(cfg, params, gains, key, state, m, log_every))
            parts.append(part)
            done += m
            if on_chunk is not None:
                on_chunk(done, state, part)
            if progress is not None:
                progress(done, n)
        log = jax.tree.map(lambda *xs: jnp.concatenate(xs), *parts)
    rows = log.phase.shape[0]
    t = jnp.arange(rows, dtype=params.gravity.dtype) * (cfg.dt * log_every)
    return Trajectory(t, *log)
