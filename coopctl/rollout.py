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

from coopctl import allocation, dynamics, environment, gainsched, grasp, hic, noise, quat, schedule
from coopctl import linalg as la
from coopctl.errors import ConfigError

FEEDBACK = ("measured", "reference")
ARM_LAWS = ("natural", "sensor")  # see `coopctl.arms`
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
    arm_law: str = "natural"  # backend "arms": "natural" or "sensor" (see `coopctl.arms`)
    requirements: tuple = ()  # `coopctl.requirements.Requirement`s: their worst margins ride in `loss.Acc`
    # The physics backend is the plant object (`coopctl.plants`), chosen once: its `name` says which.

    @property
    def noise_hold(self) -> int:
        """Steps each noise sample is held for."""
        return max(1, round(self.noise_sample_time / self.dt))


class Params(NamedTuple):
    """Every traced number of a scenario. `plant` is what happens, `model` what the controller believes.
    Arrays as listed, or the tuple form of `split` that the step runs on."""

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




def split(params: Params) -> Params:
    """`Params` of arrays (leaves unbatched, or with leading batch axes) in the tuple form the step
    runs on (`coopctl.linalg`): vectors as tuples of scalars, grasps and arms as lists."""
    dynamics.check_diagonal(params.arms)
    v = lambda x: la.split(x, "v")
    return Params(
        dynamics.split(params.plant), dynamics.split(params.model), dynamics.split(params.arms), v(params.gravity),
        v(params.surface_pos), v(params.surface_quat), params.material, params.noise,
        schedule.split(params.plan), dynamics.split(params.init),
        v(params.sensor_bias), v(params.meas_offset))


class State(NamedTuple):
    """Loop state (tuple form): the plant object, the controller's reference object, the schedule,
    the step count, the plant backend's own state (`()`, an `mjx.Data`, the arms' joints) and a
    gain schedule's filter (`gainsched.State`; `()` for constant gains)."""

    plant: dynamics.ObjectState
    ref: dynamics.ObjectState
    phase: schedule.Phase
    step: jax.Array
    backend: object = ()
    gains: object = ()


class Log(NamedTuple):
    """One logged row; see `Trajectory` for units and frames (tuple form inside the step)."""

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
    tool_pos_des_c: jax.Array
    tool_quat_des_c: jax.Array
    selection: jax.Array


_LOG = Log("v", "v", "v", "v", "v", "v", "V", "s", "s", "v", "v", "v", "s", "V", ".", ".", "v", "v", "v")


def join_log(row: Log) -> Log:
    """A tuple-form `Log` row as arrays."""
    return Log(*(la.join(x, k) for x, k in zip(row, _LOG)))


def _to_world(p, h_c):
    """A (6) vector pair given in {C}, in world coordinates."""
    return quat.rotate(p.surface_quat, h_c[:3]) + quat.rotate(p.surface_quat, h_c[3:])


def tool_in_surface(p, body, state):
    """Tool pose and twist in {C} for an object state: (pos (3), quat (4), twist (6), r_t (3) world)."""
    pos, q, nu, r_t = grasp.frames(state.pos, state.quat, state.twist, body.tool_pos, body.tool_quat)
    qc = quat.conj(p.surface_quat)
    pos_c = quat.rotate(qc, la.vsub(pos, p.surface_pos))
    return pos_c, quat.mul(qc, q), quat.rotate(qc, nu[:3]) + quat.rotate(qc, nu[3:]), r_t


def measure(p, obj):
    """The controller's measurement of the object: the plant's state at `meas_offset` from its COM."""
    if not la.is_tuple_form(obj.pos):  # arrays
        return dynamics.join(measure(p._replace(meas_offset=la.split(p.meas_offset, "v")), dynamics.split(obj)))
    o = quat.rotate(obj.quat, p.meas_offset)
    w = obj.twist[3:]
    return dynamics.ObjectState(la.vadd(obj.pos, o), obj.quat, la.vadd(obj.twist[:3], la.cross(w, o)) + tuple(w))


def _array(x, dtype):
    return jnp.asarray(x, dtype)


def init(plant, p: Params, dtype=None, gains=None) -> State:
    """Initial loop state: the plant at the initial state, the reference at its measurement, phase 0,
    a gain schedule's filter at its first knot (`gains` a `gainsched.Schedule`). `p` in tuple form
    (`split`); components take the shape of the parameters'."""
    dtype = dtype or float_dtype()
    obj = jax.tree.map(lambda x: _array(x, dtype), p.init)
    ref = jax.tree.map(lambda x: _array(x, dtype), measure(p, p.init))
    pos_c = tool_in_surface(p, p.model, ref)[0]
    backend = plant.init(p, dynamics.join(obj), dtype)
    gs = gainsched.init(gains, dtype) if gainsched.is_schedule(gains) else ()
    return State(obj, ref, schedule.init(p.plan, pos_c, dtype), jnp.zeros((), jnp.int32), backend, gs)


def check(cfg: Config) -> None:
    """Raise ValueError where a static choice names no model (environment, schedule, feedback)."""
    environment.check(cfg.environment)
    schedule.check(cfg.schedule)
    if cfg.feedback not in FEEDBACK:
        raise ValueError(f"feedback must be one of {FEEDBACK}, got {cfg.feedback!r}")


def step(cfg: Config, plant, p: Params, gains, s: State, held):
    """One closed-loop step (MODEL.md, "Time stepping"): returns (next `State`, this step's `Log` row).

    Tuple form throughout: `p` from `split`, gains (M, D, K) tuples of 6 scalars (or a
    `gainsched.Schedule` of them, each a (P, K) array, whose filter `s.gains` carries), `held` the
    noise over this step (`noise.draw`: n_s, h~_o, N x h~_i) or None with noise off. Every
    scalar may be one sample's (), a batch's (B,) or a known float; the plant backend (`plant`)
    was chosen when the scenario was loaded.
    """
    check(cfg)
    dt = cfg.dt
    plan = p.plan
    meas = measure(p, s.plant)  # exact, at the point the model takes for the COM
    # Environment on the true tool; the sensor reads it with noise.
    tpos, tquat, ttwist, _ = tool_in_surface(p, p.plant, s.plant)
    h_env_c = environment.wrench(cfg.environment, p.material, tpos, ttwist[:3])
    h_obj = h_arm = None
    h_meas_c = la.vadd(h_env_c, p.sensor_bias)
    if held is not None:
        n_s, h_obj, h_arm = held
        h_meas_c = la.vadd(la.vadd(h_env_c, n_s), p.sensor_bias)
    h_meas = _to_world(p, h_meas_c)
    # HIC on the measured (or reference) tool state, with the controller's model of the tool.
    src = meas if cfg.feedback == "measured" else s.ref
    mpos, mquat, mtwist, r_t_src = tool_in_surface(p, p.model, src)
    sched = gainsched.is_schedule(gains)
    if sched and not isinstance(s.gains, gainsched.State):
        raise ValueError("a gain schedule needs its filter in the state: start from init(plant, p, dtype, gains)")
    if sched:
        gains = gainsched.applied(gains, s.gains, s.phase.phase, s.step, dt)
    ref_c = schedule.reference(cfg.schedule, plan, s.phase, s.step, dt)
    a_tool_c = hic.accel(gains, ref_c.selection, mpos, mquat, mtwist, ref_c.pos, ref_c.quat, s.phase.hd, h_meas_c,
                         ref_c.twist, ref_c.accel)
    a_obj = hic.tool_to_object(_to_world(p, a_tool_c), src.twist[3:], r_t_src)
    # Inverse dynamics (eq. 22) and allocation (eq. 23) on the measured state and the model.
    model = p.model
    jw = dynamics.inertia_world(dynamics.rotation_of(meas.quat), model.inertia)
    h_obj_des = (la.vsub(la.scale(model.mass, a_obj[:3]), la.scale(model.mass, p.gravity))
                 + la.vadd(la.mv(jw, a_obj[3:]), dynamics.gyro(meas.twist[3:], jw)))
    h_obj_des = la.vadd(h_obj_des, grasp.wrench_to_origin(quat.rotate(meas.quat, model.tool_pos), h_meas))
    h_des = allocation.split([quat.rotate(meas.quat, g) for g in model.grasp_pos], h_obj_des)
    # Arm references from the reference object (eq. 24), then the plant.
    targets = dynamics.arm_targets(model, s.ref, a_obj, h_des)
    out = plant.step(p, s.backend, s.plant, targets, _to_world(p, h_env_c), h_obj, h_arm, dt)
    f_int, t_int = allocation.internal_norms([quat.rotate(s.plant.quat, g) for g in p.plant.grasp_pos], out.arm_wrench)
    ref = dynamics.integrate(s.ref, a_obj, dt)
    new_pos_c = tool_in_surface(p, model, measure(p, out.obj))[0]
    phase = schedule.advance(cfg.schedule, plan, s.phase, new_pos_c, s.step, dt)
    log = Log(tpos, tquat, ttwist, h_env_c, h_meas_c, s.phase.hd, out.arm_wrench, f_int, t_int,
              s.plant.pos, s.plant.quat, s.plant.twist, s.phase.phase, out.arm_error, out.joint_pos, out.joint_torque,
              ref_c.pos, ref_c.quat, ref_c.selection)
    gs = gainsched.advance(s.gains, gains, s.phase.phase, phase.phase, s.step) if sched else s.gains
    return State(out.obj, ref, phase, s.step + 1, out.state, gs), log


def holds(cfg: Config, n_steps: int, stretch: int | None = None) -> tuple[int, int, int]:
    """The one noise-hold schedule of `n_steps` steps: (steps a hold, whole holds, steps of a last
    short hold). Hold k covers steps [k hold, (k + 1) hold) and holds the noise of index k
    (`hold_noise`). With noise off the holds are stretches of `stretch` steps (all of them if
    None) that a driver uses only to cut its loops."""
    hold = cfg.noise_hold if cfg.noise else max(1, min(stretch or n_steps, n_steps))
    return (hold, *divmod(n_steps, hold))


def hold_noise(cfg: Config, p: Params, key, index, dtype):
    """The noise held over hold `index` (`noise.draw`) of one sample's key, or None with noise off."""
    if not cfg.noise:
        return None
    return noise.draw(key, index, cfg.noise_sample_time, p.noise, len(p.plant.grasp_pos), dtype)


def run(cfg: Config, plant, p: Params, gains, key, state: State, n_steps: int, log_every: int = 1):
    """Scan `n_steps` steps of one sample from `state` (tuple form); log every `log_every`-th row
    (arrays). Returns (final state, stacked `Log`)."""
    if n_steps % log_every:
        raise ValueError(f"n_steps ({n_steps}) must be a multiple of log_every ({log_every})")
    dtype = state.phase.z_mark.dtype
    hold = holds(cfg, n_steps)[0]

    def one(s):
        held = hold_noise(cfg, p, key, s.step // hold, dtype)
        s2, row = step(cfg, plant, p, gains, s, held)
        return _like(s2, s), row

    def block(s, _):
        s1, row = one(s)
        if log_every > 1:
            s1 = jax.lax.scan(lambda c, _: (one(c)[0], None), s1, None, length=log_every - 1)[0]
        return s1, join_log(row)

    return jax.lax.scan(block, state, None, length=n_steps // log_every)


def _like(new, old):
    """`new` with every leaf an array of its leaf's dtype in `old` (known floats made arrays)."""
    return jax.tree.map(lambda a, b: jnp.asarray(a, jnp.result_type(b)) if jnp.ndim(a) == jnp.ndim(b) else
                        jnp.broadcast_to(jnp.asarray(a, jnp.result_type(b)), jnp.shape(b)), new, old)


Trajectory = NamedTuple("Trajectory", [("t", jax.Array)] + [(f, jax.Array) for f in Log._fields])  # t, then a Log's
Trajectory.__doc__ = """A logged run; time on the leading axis (T rows), row k the state at t_k and the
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
    (T, 0) otherwise); tool_pos_des_c (T, 3) m, tool_quat_des_c (T, 4), selection (T, 6): the
    desired tool pose in {C} and the axes' selection (1 motion) the HIC used at that step.
    """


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

    return jax.tree.map(one, tree)


class Known:
    """A scenario's parameters compiled in as constants: NumPy floats in the tuple form of
    `split`, hashable (a static argument). Products with their zeros and ones fold away while
    tracing, as do the rotations of isotropic impedances and inertias."""

    def __init__(self, params: Params):
        dt = np.dtype(float_dtype())
        floating = lambda x: np.issubdtype(np.asarray(x).dtype, np.floating)
        self.params = jax.tree.map(lambda x: np.asarray(x, dt) if floating(x) else np.asarray(x), params)
        self.p = jax.tree.map(float, split(self.params))  # NumPy only: under a trace, jnp would stage these
        leaves, tree = jax.tree.flatten(self.p)
        self._key = (tuple(leaves), str(tree))

    def __hash__(self):
        return hash(self._key)

    def __eq__(self, other):
        return isinstance(other, Known) and self._key == other._key


def _scene(known, params):
    """The parameters in tuple form: `known.p` (compiled in) or, without it, the traced `params`."""
    return known.p if known is not None else split(params)


@functools.partial(jax.jit, static_argnames=("cfg", "known", "n_steps", "log_every"))
def _run(cfg, plant, known, params, gains, key, state, n_steps, log_every):
    g = gainsched.split(gains)
    return run(cfg, plant, _scene(known, params), g, key, state, n_steps, log_every)


@functools.partial(jax.jit, static_argnames=("known",))
def _init(plant, known, params, gains=None):
    dtype = float_dtype() if known is not None else params.gravity.dtype
    return init(plant, _scene(known, params), dtype, None if gains is None else gainsched.split(gains))


def initial_state(scenario, gains=None) -> State:
    """`init` of a scenario's plant and parameters (and gains, a schedule's filter), as `simulate`
    starts (its dtype)."""
    return _init(scenario.plant, Known(scenario.params), None, None if gains is None else cast(gains))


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
    log = jax.eval_shape(lambda p, g: _run(scenario.config, scenario.plant, None, p, g, jax.random.key(0),
                                           _init(scenario.plant, None, p, g), log_every, log_every)[1], params, gains)
    return int(sum(np.prod(x.shape) * x.dtype.itemsize for x in jax.tree.leaves(log))) + np.dtype(float_dtype()).itemsize


def simulate(scenario, gains=None, key=None, *, duration=None, noise=True, log_every=1, progress=None,
             chunk_steps=10_000, on_chunk=None, resume=None):
    """Run one closed-loop rollout of a scenario and log it.

    Args:
      scenario: a `Scenario` (see `load_scenario`).
      gains: `Gains` of (6,) diagonals in {C}, or a `gainsched.Schedule`; default the scenario's.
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
    gains = scenario.gains if gains is None else gains
    gains = gainsched.as_set(gains)
    gainsched.check_set(scenario, gains, duration=duration)
    gains = cast(gains)
    key = jax.random.key(0) if key is None else jax.random.key(key) if isinstance(key, int) else key
    plant = scenario.plant
    try:  # the scene compiled in: a third of the compile time, and faster steps
        known, traced = Known(scenario.params), None
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
        known, traced = None, params
    state = _init(plant, known, traced, gains)
    _step = lambda st, m: _run(cfg, plant, known, traced, gains, key, st, m, log_every)
    if progress is None and on_chunk is None and resume is None:
        _, log = _step(state, n)
    else:
        chunk = max(log_every, (min(n, chunk_steps) // log_every) * log_every)
        done, parts = 0, []
        if resume is not None:
            done, state, parts = resume
            parts = list(parts)
        while done < n:
            m = min(chunk, n - done)
            state, part = jax.block_until_ready(_step(state, m))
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
