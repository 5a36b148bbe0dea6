"""Gradient-based tuning of the target impedance (M_t, D_t, K_t) with optax.

Parameterisation: `theta = (log M_t, log D_t, log K_t)`, so every gain stays positive. K_t
only acts on motion axes; on force axes it is held at the starting value (its gradient is
zero), and on motion axes it must start positive.

Gradient modes (`grad`):
- `reverse`: reverse mode; the XLA driver keeps each step's carry and recomputes the step
  (memory ~ T carries of a few dozen scalars), the Pallas driver runs its custom VJP;
- `forward`: forward-mode sensitivities, one `jvp` per parameter (memory flat in T);
- `truncated`: reverse mode with the gradient stopped every `window` steps (biased; it keeps
  long horizons from exploding the gradient).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from pathlib import Path
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.flatten_util import ravel_pytree

from coopctl import engine, hic, kernel, loss, rollout
from coopctl.errors import ConfigError


class Theta(NamedTuple):
    """Log-gains (6,) each."""

    log_M: jax.Array
    log_D: jax.Array
    log_K: jax.Array


def encode(gains: hic.Gains, selection) -> Theta:
    """Log-gains; K_t on force axes (unused by the HIC) is encoded as 0."""
    sel = jnp.asarray(selection) > 0.5
    gains = hic.Gains(*(jnp.asarray(g) for g in gains))
    return Theta(jnp.log(gains.M), jnp.log(gains.D), jnp.log(jnp.where(sel, gains.K, 1.0)))


def decode(theta: Theta, selection, template: hic.Gains) -> hic.Gains:
    """Gains from log-gains; K_t on force axes taken from `template`."""
    sel = jnp.asarray(selection) > 0.5
    return hic.Gains(jnp.exp(theta.log_M), jnp.exp(theta.log_D), jnp.where(sel, jnp.exp(theta.log_K), template.K))


def check_start(gains: hic.Gains, selection, where="--init") -> None:
    """Tuning needs M_t, D_t > 0 everywhere and K_t > 0 on motion axes."""
    g = [np.asarray(x, float) for x in gains]
    sel = np.asarray(selection) > 0.5
    bad = []
    if not (np.all(g[0] > 0) and np.all(g[1] > 0)):
        bad.append((where, "gains.M/D", "expected every axis > 0 to take logarithms"))
    if not np.all(g[2][sel] > 0):
        bad.append((where, "gains.K", "expected K_t > 0 on every motion axis (log parameterisation)"))
    if bad:
        raise ConfigError(bad)


@dataclasses.dataclass(frozen=True)
class Settings:
    """The static part of a tuning problem."""

    duration: float | None = None
    alpha: float | None = None
    grad: str = "reverse"
    window: int = 1000  # truncated mode: gradient stopped every `window` steps
    impl: str | None = None  # driver (`kernel.choose`); forward and truncated modes run "xla"

    def driver(self) -> str:
        """The driver this gradient mode runs on (`kernel.driver`: Pallas only for reverse mode)."""
        return kernel.driver(self.impl, grad=self.grad)[0]


@dataclasses.dataclass(frozen=True)
class Problem:
    """What is tuned: a scenario, training seeds `keys` (S,), motion weights, and `Settings`."""

    scenario: object
    keys: jax.Array
    weights: object = None
    settings: Settings = Settings()


def objective_at(settings: Settings, scenario, keys, weights, theta: Theta):
    """(J, per-seed Metrics) at log-gains theta, on the engine (`engine.metrics`)."""
    gains = decode(theta, scenario.params.plan.selection, rollout.cast(scenario.gains))
    m = engine.metrics(scenario, gains, keys, duration=settings.duration, weights=weights, impl=settings.driver(),
                       checkpoint=settings.grad != "forward",
                       window=settings.window if settings.grad == "truncated" else None)
    return loss.reduce(m, settings.alpha), m


def value_and_grad(problem: Problem, theta: Theta):
    """(J, dJ/dtheta as a Theta, per-seed Metrics) with the problem's gradient mode."""
    return step_function(problem)(theta)


def step_function(problem: Problem):
    """`theta -> (J, dJ/dtheta, per-seed Metrics)`, jitted once for the problem: the scenario is
    compiled in as constants (`kernel.Const`)."""
    st = problem.settings
    if st.grad not in loss.GRAD_MODES:
        raise ConfigError([("tune", "grad", f"expected one of {list(loss.GRAD_MODES)}, got {st.grad!r}")])
    w = engine.weights_of(problem.scenario, problem.weights)
    f = functools.partial(objective_at, st, problem.scenario, problem.keys, w)
    return jax.jit(functools.partial(_value_and_grad, st.grad, f))


def _value_and_grad(grad: str, f, theta: Theta):
    if grad == "forward":
        flat, unravel = ravel_pytree(theta)
        basis = jnp.eye(flat.size, dtype=flat.dtype)
        jvp = lambda v: jax.jvp(lambda x: f(unravel(x)), (flat,), (v,), has_aux=True)
        val, tangents, m = jax.vmap(jvp, out_axes=(None, 0, None))(basis)
        return val, unravel(tangents), m
    (val, m), g = jax.value_and_grad(f, has_aux=True)(theta)
    return val, g, m


def optimizer(lr: float = 0.05, clip: float = 1.0) -> optax.GradientTransformation:
    """Adam on log-gains after clipping the gradient's global norm."""
    return optax.chain(optax.clip_by_global_norm(clip), optax.adam(lr))


class Record(NamedTuple):
    """One tuning step: step index, objective before the update, gradient norm, gains."""

    step: int
    loss: float
    grad_norm: float
    gains: hic.Gains


def run(problem: Problem, theta: Theta, steps: int, opt: optax.GradientTransformation, *,
        opt_state=None, start: int = 0, callback: Callable[[Record, Theta, object], None] | None = None):
    """Run `steps - start` optimiser steps from theta. A step whose gradient is not finite (a
    diverged sample) leaves theta unchanged. Returns (theta, opt_state, [Record])."""
    opt_state = opt.init(theta) if opt_state is None else opt_state
    update = jax.jit(lambda g, s, t: _apply(opt, g, s, t))
    vg = step_function(problem)
    sel, template = problem.scenario.params.plan.selection, rollout.cast(problem.scenario.gains)
    history = []
    for k in range(start, steps):
        val, g, _ = vg(theta)
        gnorm = float(jnp.sqrt(sum(jnp.sum(x * x) for x in jax.tree.leaves(g))))
        rec = Record(k, float(val), gnorm, jax.tree.map(np.asarray, decode(theta, sel, template)))
        if np.isfinite(gnorm) and np.isfinite(rec.loss):
            theta, opt_state = update(g, opt_state, theta)
        history.append(rec)
        if callback is not None:
            callback(rec, theta, opt_state)
    return theta, opt_state, history


def _apply(opt, g, state, theta):
    updates, state = opt.update(g, state, theta)
    return optax.apply_updates(theta, updates), state


def checkpoint_arrays(step: int, theta: Theta, opt_state, history) -> dict:
    """Tuning state as arrays (for `runs.Run.save`): theta, optimiser leaves, history."""
    arrays = {f"opt_{i}": np.asarray(x) for i, x in enumerate(jax.tree.leaves(opt_state))}
    arrays.update({f"theta_{k}": np.asarray(v) for k, v in theta._asdict().items()})
    arrays["step"] = np.asarray(step)
    arrays["hist_loss"] = np.asarray([r.loss for r in history])
    arrays["hist_grad_norm"] = np.asarray([r.grad_norm for r in history])
    arrays["hist_gains"] = np.asarray([np.stack(r.gains) for r in history]).reshape(len(history), 3, 6)
    return arrays


def from_checkpoint(z: dict, theta_like: Theta, opt):
    """(step, theta, opt_state, history) from `checkpoint_arrays`' arrays."""
    theta = Theta(*(jnp.asarray(z[f"theta_{k}"]) for k in Theta._fields))
    treedef = jax.tree.structure(opt.init(theta_like))
    opt_state = jax.tree.unflatten(treedef, [jnp.asarray(z[f"opt_{i}"]) for i in range(treedef.num_leaves)])
    hist = [Record(i, float(l), float(gn), hic.Gains(*g))
            for i, (l, gn, g) in enumerate(zip(z["hist_loss"], z["hist_grad_norm"], z["hist_gains"]))]
    return int(z["step"]), theta, opt_state, hist


def report(scenario, settings: dict, theta0: Theta, theta: Theta, keys, fresh, weights) -> tuple[dict, hic.Gains, hic.Gains]:
    """The tuning report: the objective of the start and tuned gains on the training `keys` and on
    `fresh` seeds, both gain sets and the tuned gains' stability; and (start, tuned) `Gains`."""
    sel = scenario.params.plan.selection
    start, tuned = (jax.tree.map(np.asarray, decode(t, sel, rollout.cast(scenario.gains))) for t in (theta0, theta))
    alpha = settings["alpha"] or None
    ev = lambda g, k: float(engine.objective(scenario, g, k, duration=settings["duration"], weights=weights, alpha=alpha,
                                             impl=settings.get("impl")))
    rep = {"train_before": ev(start, keys), "train_after": ev(tuned, keys),
           "fresh_before": ev(start, fresh), "fresh_after": ev(tuned, fresh),
           "steps": settings["steps"], "settings": dict(settings),
           "gains_before": {k: np.asarray(v).tolist() for k, v in start._asdict().items()},
           "gains_after": {k: np.asarray(v).tolist() for k, v in tuned._asdict().items()},
           "stability_after": hic.stable(tuned, sel, scenario.config.dt)}
    return rep, start, tuned


def history_table(history) -> tuple[list, np.ndarray, list[int]]:
    """CSV header, table and whole-number columns (`files.save_csv`) of a tuning history: step,
    loss, gradient norm, the 18 gains."""
    header = ["step", "loss", "grad_norm", *[f"{g}_{a}" for g in "MDK" for a in ("x", "y", "z", "rx", "ry", "rz")]]
    body = np.asarray([[r.step, r.loss, r.grad_norm, *np.stack(r.gains).reshape(-1).tolist()] for r in history], np.float64)
    return header, body.reshape(len(history), len(header)), [0]


RECIPE = {  # field: (default, check)
    "scenario": ("peel_off", "str"),
    "duration": (20.0, "pos"),
    "seeds": (16, "count"),
    "eval_seeds": (64, "count"),
    "steps": (100, "count"),
    "lr": (0.05, "pos"),
    "clip": (1.0, "pos"),
    "grad": ("reverse", loss.GRAD_MODES),
    "window": (1000, "count"),
    "seed": (0, "nonneg_int"),
    "alpha": (0.0, "unit"),
    "w_motion": (loss.W_MOTION, "weights"),
    "checkpoint_every": (5, "count"),
}


def recipe_defaults() -> dict:
    return {k: v for k, (v, _) in RECIPE.items()}


def check_recipe(values: dict, where: str) -> dict:
    """Validate tuning settings (from a recipe's [tune] table or the command line)."""
    from coopctl.errors import Problems

    pb = Problems(where)
    out = {}
    for key, v in values.items():
        if key == "segment":
            pb.add("tune.segment", "removed: reverse mode keeps each step's carry (one level of remat); delete the field")
            continue
        if key not in RECIPE:
            pb.add(f"tune.{key}", f"unknown field; expected one of {sorted(RECIPE)}")
            continue
        kind = RECIPE[key][1]
        num = isinstance(v, (int, float)) and not isinstance(v, bool)
        ok = {
            "str": isinstance(v, str) and bool(v),
            "pos": num and math.isfinite(v) and v > 0 and not rollout.out_of_range(float(v)),
            "count": isinstance(v, int) and not isinstance(v, bool) and 1 <= v <= rollout.INT32_MAX,
            "nonneg_int": isinstance(v, int) and not isinstance(v, bool) and 0 <= v <= rollout.INT32_MAX,
            "unit": num and 0 <= v < 1,
            "weights": (num and math.isfinite(v) and v >= 0) or (
                isinstance(v, list) and len(v) == 6 and all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                                            and math.isfinite(x) and x >= 0 for x in v)),
        }.get(kind, v in kind if isinstance(kind, tuple) else False)
        if not ok:
            expect = {
                "str": "a non-empty string", "pos": f"a positive number that {np.dtype(rollout.float_dtype()).name} can hold",
                "count": "a whole number in [1, 2^31 - 1]", "nonneg_int": "a whole number in [0, 2^31 - 1]", "unit": "a number in [0, 1)",
                "weights": "a number >= 0 or a list of 6 (N/m, N/rad)",
            }.get(kind, f"one of {list(kind) if isinstance(kind, tuple) else kind}")
            pb.add(f"tune.{key}", f"expected {expect}, got {v!r}")
        out[key] = v
    if pb:
        raise pb.error()
    return out


def load_recipe(path) -> dict:
    """A tuning recipe: TOML with a [tune] table of RECIPE fields (missing ones keep defaults)."""
    from coopctl.scenario import read_toml

    doc = read_toml(Path(path), "recipe")
    extra = [k for k in doc if k != "tune"]
    if extra or not isinstance(doc.get("tune"), dict):
        raise ConfigError([(str(path), extra[0] if extra else "tune", "expected a single [tune] table")])
    values = check_recipe(doc["tune"], str(path))
    scen = values.get("scenario")
    if scen and not Path(scen).is_absolute() and (Path(path).parent / scen).is_file():
        values["scenario"] = str(Path(path).parent / scen)
    return values
