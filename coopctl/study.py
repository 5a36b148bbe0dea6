"""Monte Carlo study files: which plant parameters are uncertain, how they are drawn, the limits.

A study TOML has a `[study]` table (samples, seed, duration, chunk, noise, settle, w_motion,
scenario), a `[limits]` table (a failure is a metric above its limit) and a `[perturb]` table
of `name = {dist = ..., ...}`. Every name, its unit and its shape are in `PARAMS`; every
distribution and its fields in `DISTS`. Draws are element-wise i.i.d.; a distribution field may
be a number or a list as long as the parameter's last axis (per axis or per arm values).

Sample i's draws come from `fold_in(key(seed), i)`, so they do not depend on the chunk size,
the device count or the other perturbations (each name has its own fixed stream).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from coopctl import rollout
from coopctl.errors import ConfigError, Problems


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
}

# name -> fields (in draw order); every field is required.
DISTS: dict[str, tuple[str, ...]] = {
    "uniform": ("low", "high"),
    "normal": ("mean", "std"),
    "lognormal": ("median", "sigma"),  # x = median * exp(sigma z)
    "truncnormal": ("mean", "std", "low", "high"),  # normal(mean, std) restricted to [low, high]
    "constant": ("value",),
}
APPLY = ("plant", "model", "both")
METRICS = ("objective", "rms_force", "rms_depth", "internal_max")
LIMIT_UNITS = {"objective": "1", "rms_force": "N", "rms_depth": "m", "internal_max": "N"}
STUDY_FIELDS = {  # field -> (default, kind)
    "scenario": ("peel_off", "str"),
    "samples": (1000, "count"),
    "seed": (0, "seed"),
    "duration": (10.0, "pos"),
    "chunk": (0, "seed"),  # samples per batch; 0: `kernel.default_batch` for the device
    "noise": (True, "bool"),
    "settle": (0.0, "nonneg"),
    "w_motion": (1e3, "nonneg"),
}


class Draw(NamedTuple):
    """One perturbation, hashable (static under jit): name, distribution, its fields, target."""

    name: str
    dist: str
    args: tuple  # one tuple of floats per field, each of length 1 or the last axis
    apply: str


class Study(NamedTuple):
    """A validated study: settings, limits {metric: value}, draws, and where it came from."""

    scenario: str
    samples: int
    seed: int
    duration: float
    chunk: int
    noise: bool
    settle: float
    w_motion: float
    limits: dict
    draws: tuple
    source: str = ""


def shape_of(name: str, n_arms: int) -> tuple:
    """The concrete shape of a parameter for `n_arms` arms."""
    return tuple(n_arms if d == "N" else d for d in PARAMS[name].shape)


def columns(draws, n_arms: int) -> list[str]:
    """Flat column names of the drawn values, e.g. `com_offset.x`, `arm_M_scale.1`, `grasp_pos_error.0.z`."""
    axes = {3: "xyz", 6: ("fx", "fy", "fz", "tx", "ty", "tz")}
    out = []
    for d in draws:
        shape = shape_of(d.name, n_arms)
        if not shape:
            out.append(d.name)
            continue
        for idx in np.ndindex(*shape):
            parts = [str(i) for i in idx[:-1]]
            last = shape[-1]
            is_arm = PARAMS[d.name].shape[-1] == "N"
            parts.append(str(idx[-1]) if is_arm or last not in axes else axes[last][idx[-1]])
            out.append(".".join([d.name, *parts]))
    return out


def _num(pb, field, v):
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)):
        pb.add(field, f"expected a finite number, got {v!r}")
        return None
    if rollout.out_of_range(float(v)):
        pb.add(field, rollout.out_of_range(float(v)))
        return None
    return float(v)


def _args(pb, field, v, length):
    """A distribution field: a number or a list of `length` numbers -> tuple of floats, or None."""
    if isinstance(v, list):
        if len(v) != length:
            pb.add(field, f"expected a number or a list of {length} numbers, got a list of {len(v)}")
            return None
        vals = [_num(pb, f"{field}[{i}]", x) for i, x in enumerate(v)]
        return None if None in vals else tuple(vals)
    x = _num(pb, field, v)
    return None if x is None else (x,)


def _lowest(dist, a) -> float:
    """The smallest value a distribution can take (lognormal: above 0, never 0)."""
    if dist in ("uniform", "truncnormal"):
        return min(a["low"])
    if dist == "constant":
        return min(a["value"])
    return 0.0 if dist == "lognormal" else -math.inf


def _draw_spec(pb, name, spec, n_arms):
    field = f"perturb.{name}"
    if name not in PARAMS:
        pb.add(field, f"unknown parameter; expected one of {sorted(PARAMS)}")
        return None
    if not isinstance(spec, dict):
        pb.add(field, f"expected a table such as {{dist = \"normal\", mean = 0.0, std = 0.01}}, got {spec!r}")
        return None
    p = PARAMS[name]
    dist = spec.get("dist")
    if dist not in DISTS:
        pb.add(f"{field}.dist", f"expected one of {list(DISTS)}, got {dist!r}")
        return None
    apply = spec.get("apply", "plant")
    if apply not in APPLY:
        pb.add(f"{field}.apply", f"expected one of {list(APPLY)}, got {apply!r}")
        return None
    if apply != "plant" and not p.model_too:
        pb.add(f"{field}.apply", f"{name} is a property of the plant only; expected \"plant\", got {apply!r}")
        return None
    unknown = set(spec) - {"dist", "apply", *DISTS[dist]}
    if unknown:
        pb.add(field, f"unknown field(s) {sorted(unknown)} for dist = {dist!r}; expected {list(DISTS[dist])} (and apply)")
    missing = [f for f in DISTS[dist] if f not in spec]
    if missing:
        pb.add(field, f"dist = {dist!r} needs {list(DISTS[dist])}; missing {missing}")
        return None
    shape = shape_of(name, n_arms)
    length = shape[-1] if shape else 1
    a = {f: _args(pb, f"{field}.{f}", spec[f], length) for f in DISTS[dist]}
    if any(v is None for v in a.values()):
        return None
    bad = len(pb.items)
    for f in ("std", "sigma"):
        if f in a and min(a[f]) <= 0:
            pb.add(f"{field}.{f}", f"expected a positive {f}, got {min(a[f])}")
    if "low" in a and any(lo >= hi for lo, hi in zip(np.broadcast_to(a["low"], length), np.broadcast_to(a["high"], length))):
        pb.add(f"{field}.low", f"expected low < high, got low = {list(a['low'])}, high = {list(a['high'])}")
    if dist == "lognormal" and min(a["median"]) <= 0:
        pb.add(f"{field}.median", f"expected a positive median, got {min(a['median'])}")
    if len(pb.items) > bad:
        return None
    lo = _lowest(dist, a)
    if p.support == "pos" and lo <= 0 and dist != "lognormal":
        pb.add(field, f"{name} must stay > 0, but dist = {dist!r} can reach {lo:g}; use a lognormal or bound it above 0 (uniform or truncnormal low > 0)")
        return None
    if p.support == "nonneg" and lo < 0:
        pb.add(field, f"{name} must stay >= 0, but dist = {dist!r} can reach {lo:g}; use a lognormal or bound it (low >= 0)")
        return None
    return Draw(name, dist, tuple(a[f] for f in DISTS[dist]), apply)


def _setting(pb, field, v, kind):
    if kind == "str":
        if not isinstance(v, str) or not v:
            pb.add(field, f"expected a scenario name or path, got {v!r}")
        return v
    if kind == "bool":
        if not isinstance(v, bool):
            pb.add(field, f"expected true or false, got {v!r}")
        return v
    if kind in ("count", "seed"):
        ok = isinstance(v, int) and not isinstance(v, bool) and (v >= 1 if kind == "count" else v >= 0) and v <= rollout.INT32_MAX
        if not ok:
            pb.add(field, f"expected an integer {'>= 1' if kind == 'count' else '>= 0'} and <= {rollout.INT32_MAX:,}, got {v!r}")
        return v
    x = _num(pb, field, v)
    if x is not None and ((kind == "pos" and x <= 0) or (kind == "nonneg" and x < 0)):
        pb.add(field, f"expected a number {'> 0' if kind == 'pos' else '>= 0'}, got {x:g}")
    return x


def parse(doc: dict, n_arms: int, source: str = "study") -> Study:
    """Validate a parsed study TOML for a scene of `n_arms` arms; `ConfigError` lists every problem."""
    pb = Problems(source)
    for sec in set(doc) - {"study", "limits", "perturb"}:
        pb.add(sec, "unknown section; expected [study], [limits] and [perturb]")
    st = doc.get("study", {})
    if not isinstance(st, dict):
        pb.add("study", "expected a table")
        st = {}
    for k in set(st) - set(STUDY_FIELDS):
        pb.add(f"study.{k}", f"unknown field; expected one of {sorted(STUDY_FIELDS)}")
    vals = {k: _setting(pb, f"study.{k}", st.get(k, d), kind) for k, (d, kind) in STUDY_FIELDS.items()}
    limits = doc.get("limits", {})
    lim = {}
    if not isinstance(limits, dict):
        pb.add("limits", "expected a table of metric = limit")
        limits = {}
    for k, v in limits.items():
        if k not in METRICS:
            pb.add(f"limits.{k}", f"unknown metric; expected one of {list(METRICS)} (divergence is always a failure)")
            continue
        x = _num(pb, f"limits.{k}", v)
        if x is not None and x <= 0:
            pb.add(f"limits.{k}", f"expected a positive limit in {LIMIT_UNITS[k]}, got {x:g}")
        lim[k] = x
    per = doc.get("perturb", {})
    if not isinstance(per, dict):
        pb.add("perturb", "expected a table of name = {dist = ..., ...}")
        per = {}
    draws = [_draw_spec(pb, name, spec, n_arms) for name, spec in per.items()]
    if isinstance(vals["settle"], float) and isinstance(vals["duration"], float) and vals["settle"] >= vals["duration"]:
        pb.add("study.settle", f"expected less than study.duration ({vals['duration']:g} s), got {vals['settle']:g}")
    if pb:
        raise pb.error()
    order = list(PARAMS)
    draws = tuple(sorted(draws, key=lambda d: order.index(d.name)))
    return Study(limits=lim, draws=draws, source=source, **vals)


def steps(st: Study, scenario) -> tuple[int, int]:
    """(steps, settling steps) of the study's horizon at the scenario's dt; refuses a duration
    that is no whole step or a settle that leaves no step to measure."""
    dt = scenario.config.dt
    try:
        n = rollout.n_steps_of(scenario, st.duration)
    except ConfigError as e:
        raise ConfigError([(st.source, "study.duration", m) for _, _, m in e.problems]) from None
    skip = round(st.settle / dt)
    if skip >= n:
        raise ConfigError([(st.source, "study.settle", f"{st.settle:g} s rounds to {skip:,} steps of {dt:g} s, and study.duration "
                                                        f"to {n:,}: expected at least one step after the settle")])
    return n, skip


STUDY_DIRS = (Path(__file__).parent / "tuning", Path(__file__).parent.parent / "tuning")


def resolve(name_or_path) -> Path:
    """A study file: an existing path, or the name of a bundled one (`peel_off_robustness`)."""
    p = Path(name_or_path)
    if p.is_file():
        return p
    for d in STUDY_DIRS:
        cand = d / f"{name_or_path}.toml"
        if cand.is_file():
            return cand
    known = sorted({f.stem for d in STUDY_DIRS if d.is_dir() for f in d.glob("*.toml")})
    raise ConfigError([(str(name_or_path), "--study", f"no such file or bundled study; bundled: {known}")])


def load(path, n_arms: int) -> Study:
    """Read and validate a study TOML file."""
    from coopctl.scenario import read_toml

    path = Path(path)
    if not path.is_file():
        raise ConfigError([(str(path), "--study", "no such file")])
    doc = read_toml(path, "study")
    if not doc:
        raise ConfigError([(str(path), "study", "the file is empty; expected [study], [limits] and [perturb] tables")])
    return parse(doc, n_arms, str(path))


def scenario_of(path) -> str:
    """The `study.scenario` of a study file, resolved next to it when it is a relative path."""
    from coopctl.scenario import read_toml

    path = Path(path)
    if not path.is_file():
        raise ConfigError([(str(path), "--study", "no such file")])
    st = read_toml(path, "study").get("study", {})
    name = st.get("scenario", STUDY_FIELDS["scenario"][0]) if isinstance(st, dict) else "peel_off"
    if not isinstance(name, str):
        raise ConfigError([(str(path), "study.scenario", f"expected a scenario name or a scenario TOML path, got {name!r}")])
    if isinstance(name, str) and (name.endswith(".toml") or "/" in name) and not Path(name).is_absolute():
        cand = path.parent / name
        if cand.is_file():
            return str(cand)
    return name


def _one(key, d: Draw, shape, dtype):
    """Values of one perturbation for one sample."""
    a = [jnp.asarray(x if len(x) > 1 else x[0], dtype) for x in d.args]  # a scalar or the last axis
    if d.dist == "uniform":
        return a[0] + (a[1] - a[0]) * jax.random.uniform(key, shape, dtype)
    if d.dist == "normal":
        return a[0] + a[1] * jax.random.normal(key, shape, dtype)
    if d.dist == "lognormal":
        return a[0] * jnp.exp(a[1] * jax.random.normal(key, shape, dtype))
    if d.dist == "truncnormal":
        lo, hi = (a[2] - a[0]) / a[1], (a[3] - a[0]) / a[1]
        z = jax.random.truncated_normal(key, lo, hi, shape, dtype)
        return jnp.clip(a[0] + a[1] * z, a[2], a[3])
    return jnp.broadcast_to(a[0], shape)


def invalid(draws, values: dict):
    """Whether a sample's drawn values leave their support in the dtype they ran in (a positive
    parameter that rounded to 0, a value that overflowed): such a sample is not a valid plant."""
    bad = jnp.zeros((), bool)
    for d in draws:
        v, support = values[d.name], PARAMS[d.name].support
        ok = jnp.isfinite(v) & (v > 0 if support == "pos" else v >= 0 if support == "nonneg" else True)
        bad = bad | ~jnp.all(ok)
    return bad


def draw(draws, key, n_arms: int, dtype) -> dict:
    """Every perturbation of one sample from its key: {name: array of `shape_of(name)`}."""
    order = list(PARAMS)
    return {d.name: _one(jax.random.fold_in(key, order.index(d.name)), d, shape_of(d.name, n_arms), dtype) for d in draws}


def dims(draws, n_arms: int) -> int:
    """Length of the standard-normal vector z that `from_normal` maps onto the draws (a
    constant takes none)."""
    return sum(int(np.prod(shape_of(d.name, n_arms), dtype=int)) for d in draws if d.dist != "constant")


def from_normal(draws, z, n_arms: int) -> dict:
    """Every perturbation from a standard-normal vector z (`dims`,): {name: array}, each with its
    study distribution when z ~ N(0, I) (uniform and truncnormal through the normal CDF). Smooth
    in z, so falsification and importance sampling work in z (`montecarlo.evaluate_z`)."""
    from jax.scipy.special import ndtr, ndtri

    out, at = {}, 0
    for d in draws:
        shape = shape_of(d.name, n_arms)
        a = [jnp.asarray(x if len(x) > 1 else x[0], z.dtype) for x in d.args]
        if d.dist == "constant":
            out[d.name] = jnp.broadcast_to(a[0], shape)
            continue
        size = int(np.prod(shape, dtype=int))
        e = jnp.reshape(z[at:at + size], shape)
        at += size
        if d.dist == "normal":
            v = a[0] + a[1] * e
        elif d.dist == "lognormal":
            v = a[0] * jnp.exp(a[1] * e)
        elif d.dist == "uniform":
            v = a[0] + (a[1] - a[0]) * ndtr(e)
        else:  # truncnormal: the normal's quantile of u, u uniform between the CDF at the bounds
            lo, hi = ndtr((a[2] - a[0]) / a[1]), ndtr((a[3] - a[0]) / a[1])
            v = jnp.clip(a[0] + a[1] * ndtri(lo + (hi - lo) * ndtr(e)), a[2], a[3])
        out[d.name] = v
    return out
