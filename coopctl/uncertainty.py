"""The uncertainty model: which plant parameters may be perturbed, how they are drawn, and how
one sample's values change a scenario's `rollout.Params`. No file IO here (`study` parses files).

Every name, its unit and its shape are in `PARAMS`; every distribution, its fields and its
transform in `DISTRIBUTIONS`. A distribution maps a base variate onto its values once
(`Distribution.value`); the base variate comes from a PRNG key (`draw`, what plain Monte Carlo
samples) or from a standard-normal z (`from_normal`, smooth in z, what falsification and
importance sampling search). Draws are element-wise i.i.d.; a distribution field is one number or
one per element of the parameter's last axis.

Sample i's draws come from `fold_in(key(seed), i)` (`sample_keys`, streams `SAMPLE_DRAW` and
`SAMPLE_NOISE`), and each name has its own fold of that key (its place in `PARAMS`), so a
sample's values depend neither on the chunk size, the device count nor the other perturbations.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.special import ndtr, ndtri

from coopctl import quat, rollout, streams


class Param(NamedTuple):
    """An uncertain quantity: unit, shape (`N` = number of arms), support, meaning."""

    unit: str
    shape: tuple
    support: str  # "pos" (> 0), "nonneg" (>= 0) or "real"
    doc: str
    model_too: bool = False  # may also (or only) change the controller's model


# The order fixes each name's random stream: append, never reorder.
PARAMS: dict[str, Param] = {
    "mass_scale": Param("1", (), "pos", "object mass, as a factor on the scene's", True),
    "inertia_scale": Param("1", (), "pos", "object inertia about the COM, as a factor", True),
    "com_offset": Param("m", (3,), "real", "centre of mass moved by this vector in {O}; grasp and tool points stay", True),
    "grasp_pos_error": Param("m", ("N", 3), "real", "each grasp point moved by this vector in {O}", True),
    "grasp_rot_error": Param("rad", ("N", 3), "real", "each grasp frame turned by this rotation vector (grasp frame)", True),
    "arm_M_scale": Param("1", ("N",), "pos", "each arm's M_i (linear and angular), as a factor"),
    "arm_D_scale": Param("1", ("N",), "nonneg", "each arm's D_i, as a factor"),
    "arm_K_scale": Param("1", ("N",), "nonneg", "each arm's K_i, as a factor"),
    "A_f_scale": Param("1", (), "nonneg", "cutting force coefficient A_f, as a factor"),
    "A_tau_scale": Param("1", (), "nonneg", "cutting torque coefficient A_tau, as a factor"),
    "sensor_bias": Param("N, N m", (6,), "real", "constant bias added to the wrench sensor's reading, {C}"),
    "sensor_noise_power": Param("N^2 s", (), "nonneg", "wrench sensor noise power P (replaces the scenario's)"),
    "model_noise_power": Param("N^2 s", (), "nonneg", "object model noise power P of h~_o (replaces the scenario's)"),
    "arm_noise_power": Param("N^2 s", (), "nonneg", "arm linearisation noise power P of h~_i (replaces the scenario's)"),
    "init_pos_error": Param("m", (3,), "real", "initial object position error, world"),
    "init_rot_error": Param("rad", (3,), "real", "initial object orientation error, rotation vector, world"),
    "k_w_scale": Param("1", (), "nonneg", "wall contact stiffness k_w, as a factor"),
    "c_w_scale": Param("1", (), "nonneg", "wall contact damping c_w, as a factor"),
    "mu_scale": Param("1", (), "nonneg", "wall friction coefficient mu, as a factor"),
}
APPLY = ("plant", "model", "both")
# The physics backends other than "analytic" build these from the scene: they cannot be perturbed there.
BODY_DRAWS = ("mass_scale", "inertia_scale", "com_offset", "grasp_pos_error", "grasp_rot_error", "arm_M_scale")


class Draw(NamedTuple):
    """One perturbation, hashable (static under jit): name, distribution, its fields, target."""

    name: str
    dist: str
    args: tuple  # one tuple of floats per field, each of length 1 or the last axis
    apply: str


def _bounds(a):
    """A truncnormal's bounds in standard units."""
    return (a[2] - a[0]) / a[1], (a[3] - a[0]) / a[1]


def _trunc_from_z(e, a):
    """The standard normal's quantile of u, u uniform between its CDF at the bounds, u = ndtr(e)."""
    lo, hi = (ndtr(b) for b in _bounds(a))
    return ndtri(lo + (hi - lo) * ndtr(e))


class Distribution(NamedTuple):
    """Fields (in order, all required); the base variate from a key `(key, a, shape, dtype)` and
    from a standard normal `(e, a)`; and `value(base, a, shape)`, the one transform onto the draw."""

    fields: tuple
    from_key: Callable | None
    from_z: Callable | None
    value: Callable


_normal = lambda key, a, shape, dtype: jax.random.normal(key, shape, dtype)
DISTRIBUTIONS: dict[str, Distribution] = {
    "uniform": Distribution(("low", "high"), lambda key, a, shape, dtype: jax.random.uniform(key, shape, dtype),
                            lambda e, a: ndtr(e), lambda u, a, shape: a[0] + (a[1] - a[0]) * u),
    "normal": Distribution(("mean", "std"), _normal, lambda e, a: e, lambda e, a, shape: a[0] + a[1] * e),
    "lognormal": Distribution(("median", "sigma"), _normal, lambda e, a: e,  # x = median * exp(sigma z)
                              lambda e, a, shape: a[0] * jnp.exp(a[1] * e)),
    "truncnormal": Distribution(  # normal(mean, std) restricted to [low, high]
        ("mean", "std", "low", "high"),
        lambda key, a, shape, dtype: jax.random.truncated_normal(key, *_bounds(a), shape, dtype),
        _trunc_from_z, lambda t, a, shape: jnp.clip(a[0] + a[1] * t, a[2], a[3])),
    "constant": Distribution(("value",), None, None, lambda _, a, shape: jnp.broadcast_to(a[0], shape)),
}
DISTS: dict[str, tuple[str, ...]] = {name: d.fields for name, d in DISTRIBUTIONS.items()}  # name -> fields


def shape_of(name: str, n_arms: int) -> tuple:
    """The concrete shape of a parameter for `n_arms` arms."""
    return tuple(n_arms if d == "N" else d for d in PARAMS[name].shape)


def dims(draws, n_arms: int) -> int:
    """Length of the standard-normal vector z that `from_normal` maps onto the draws (a
    constant takes none)."""
    return sum(int(np.prod(shape_of(d.name, n_arms), dtype=int)) for d in draws if d.dist != "constant")


def _args(d: Draw, dtype) -> list:
    """A draw's fields as arrays of `dtype`: a scalar or the last axis each."""
    return [jnp.asarray(x if len(x) > 1 else x[0], dtype) for x in d.args]


def draw(draws, key, n_arms: int, dtype) -> dict:
    """Every perturbation of one sample from its key: {name: array of `shape_of(name)`}."""
    order, out = list(PARAMS), {}
    for d in draws:
        k = jax.random.fold_in(key, order.index(d.name))
        shape, a, dist = shape_of(d.name, n_arms), _args(d, dtype), DISTRIBUTIONS[d.dist]
        base = None if dist.from_key is None else dist.from_key(k, a, shape, dtype)
        out[d.name] = dist.value(base, a, shape)
    return out


def from_normal(draws, z, n_arms: int) -> dict:
    """Every perturbation from a standard-normal vector z (`dims`,): {name: array}, each with its
    study distribution when z ~ N(0, I) (uniform and truncnormal through the normal CDF). Smooth
    in z, so falsification and importance sampling work in z (`montecarlo.evaluate_z`)."""
    out, at = {}, 0
    for d in draws:
        shape, a, dist = shape_of(d.name, n_arms), _args(d, z.dtype), DISTRIBUTIONS[d.dist]
        if dist.from_z is None:
            out[d.name] = dist.value(None, a, shape)
            continue
        size = int(np.prod(shape, dtype=int))
        e = jnp.reshape(z[at:at + size], shape)
        at += size
        out[d.name] = dist.value(dist.from_z(e, a), a, shape)
    return out


def invalid(draws, values: dict):
    """Whether a sample's drawn values leave their support in the dtype they ran in (a positive
    parameter that rounded to 0, a value that overflowed): such a sample is not a valid plant."""
    bad = jnp.zeros((), bool)
    for d in draws:
        v, support = values[d.name], PARAMS[d.name].support
        ok = jnp.isfinite(v) & (v > 0 if support == "pos" else v >= 0 if support == "nonneg" else True)
        bad = bad | ~jnp.all(ok)
    return bad


ARM_SCALES = (("arm_M_scale", "M"), ("arm_D_scale", "D"), ("arm_K_scale", "K"))  # each a factor of an arm's whole matrix
MATERIAL_SCALES = tuple((f"{f}_scale", f) for f in ("A_f", "A_tau", "k_w", "c_w", "mu"))  # each a factor of a `Material` field


def perturb(params: rollout.Params, values: dict, draws: tuple[Draw, ...]) -> rollout.Params:
    """Params with one sample's drawn `values` ({name: array}, see `PARAMS`) applied."""
    where = {d.name: d.apply for d in draws}
    bodies = {"plant": params.plant, "model": params.model}

    def body(name, fn):
        """Apply `fn(body, value)` of draw `name` to the bodies its `apply` names."""
        if name in values:
            for side in ("plant", "model"):
                if where[name] in (side, "both"):
                    bodies[side] = fn(bodies[side], values[name])

    body("mass_scale", lambda b, s: b._replace(mass=b.mass * s))
    body("inertia_scale", lambda b, s: b._replace(inertia=b.inertia * s))
    body("grasp_pos_error", lambda b, d: b._replace(grasp_pos=b.grasp_pos + d))
    body("grasp_rot_error", lambda b, d: b._replace(grasp_quat=quat.mul(b.grasp_quat, quat.exp(d))))
    init, offset = params.init, params.meas_offset
    if "com_offset" in values:  # the COM moves on the body; grasp and tool points stay
        d = values["com_offset"]
        body("com_offset", lambda b, d: b._replace(grasp_pos=b.grasp_pos - d, tool_pos=b.tool_pos - d))
        on_plant, on_model = where["com_offset"] in ("plant", "both"), where["com_offset"] in ("model", "both")
        if on_plant:
            init = init._replace(pos=init.pos + quat.rotate(init.quat, d))
        offset = offset + (d if on_model else 0.0) - (d if on_plant else 0.0)
    if "init_pos_error" in values:
        init = init._replace(pos=init.pos + values["init_pos_error"])
    if "init_rot_error" in values:
        init = init._replace(quat=quat.mul(quat.exp(values["init_rot_error"]), init.quat))
    arms = params.arms
    for name, field in ARM_SCALES:
        if name in values:
            arms = arms._replace(**{field: getattr(arms, field) * values[name][:, None, None]})
    mat = params.material
    for name, field in MATERIAL_SCALES:
        if name in values:
            mat = mat._replace(**{field: getattr(mat, field) * values[name]})
    power = params.noise
    for name, field in (("sensor_noise_power", "sensor"), ("model_noise_power", "model"), ("arm_noise_power", "arm")):
        if name in values:
            power = power._replace(**{field: values[name]})
    bias = params.sensor_bias + values["sensor_bias"] if "sensor_bias" in values else params.sensor_bias
    return params._replace(plant=bodies["plant"], model=bodies["model"], arms=arms, material=mat, noise=power,
                           init=init, sensor_bias=bias, meas_offset=offset)


def sample_keys(seed, i):
    """(draw key, noise key) of sample `i` of a study with `seed`."""
    k = jax.random.fold_in(jax.random.key(seed), i)
    return jax.random.fold_in(k, streams.SAMPLE_DRAW), jax.random.fold_in(k, streams.SAMPLE_NOISE)


def draw_sample(draws, params, seed, i):
    """One sample's (drawn values {name: array}, perturbed `Params`, noise key, invalid flag)."""
    kd, kn = sample_keys(seed, i)
    values = draw(draws, kd, params.plant.grasp_pos.shape[0], params.gravity.dtype)
    return values, perturb(params, values, draws), kn, invalid(draws, values)


def sample_params(scenario, st, i: int):
    """(perturbed `Params`, noise key, drawn values) of sample `i` of study `st` (its `seed` and
    `draws`) on `scenario`, exactly as the study ran it."""
    params = rollout.cast(scenario.params)
    kd, kn = sample_keys(np.int32(st.seed), np.int32(i))
    values = draw(st.draws, kd, params.plant.grasp_pos.shape[0], params.gravity.dtype)
    return perturb(params, values, st.draws), kn, values
