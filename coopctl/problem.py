"""The tuning problem: the target impedance (M_t, D_t, K_t) as log-gains `Theta`, a scenario's
training seeds and settings (`Problem`), and its objective J with its gradient.

Parameterisation: `theta = (log M_t, log D_t, log K_t)`, so every gain stays positive. K_t
only acts on motion axes; on force axes it is held at the starting value (its gradient is
zero), and on motion axes it must start positive.

Gradient modes (`grad`):
- `reverse`: reverse mode; the XLA driver keeps each step's carry and recomputes the step
  (memory ~ T carries of a few dozen scalars), the Pallas driver runs its custom VJP;
- `forward`: forward-mode sensitivities, one tangent a sample (`_lanes`: each start's gains
  repeated once per tuned log-gain; on the Pallas driver the tangents ride in the kernel's
  lanes), memory flat in T;
- `truncated`: reverse mode with the gradient stopped every `window` steps (biased; it keeps
  long horizons from exploding the gradient).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from coopctl import engine, gainsched, hic, loss, policy, requirements, rollout, streams
from coopctl.errors import ConfigError


class Theta(NamedTuple):
    """Log-gains (..., 6) each; for a gain schedule (..., P K 6), knot-major (knot i, axis j at 6 i + j)."""

    log_M: jax.Array
    log_D: jax.Array
    log_K: jax.Array


def encode(gains, selection) -> Theta:
    """Log-gains of constants or a `gainsched.Schedule` (leaves (P, K, 6) laid out as (P K 6));
    K_t on force axes (unused by the HIC) is encoded as 0."""
    sel = jnp.asarray(selection) > 0.5
    g = gainsched.knots(gains)
    g = hic.Gains(*(jnp.asarray(x) for x in g))
    th = Theta(jnp.log(g.M), jnp.log(g.D), jnp.log(jnp.where(sel, g.K, 1.0)))
    return Theta(*(x.reshape(x.shape[:-3] + (-1,)) for x in th)) if gainsched.is_schedule(gains) else th


def decode(theta: Theta, selection, template):
    """Gains from log-gains, of `template`'s kind (constants or a schedule, whose times, by and
    tau it keeps); K_t on force axes taken from `template`."""
    sel = jnp.asarray(selection) > 0.5
    t = gainsched.knots(template)
    if gainsched.is_schedule(template):
        core = jnp.shape(t.M)[-3:]
        theta = Theta(*(x.reshape(x.shape[:-1] + core) for x in theta))
    g = hic.Gains(jnp.exp(theta.log_M), jnp.exp(theta.log_D), jnp.where(sel, jnp.exp(theta.log_K), t.K))
    return gainsched.with_knots(template, g)


def check_start(gains, selection, where="--init") -> None:
    """Tuning needs M_t, D_t > 0 everywhere and K_t > 0 on motion axes (every knot of a schedule)."""
    g = [np.asarray(x, float) for x in gainsched.knots(gains)]
    sel = np.asarray(selection) > 0.5
    bad = []
    if not (np.all(g[0] > 0) and np.all(g[1] > 0)):
        bad.append((where, "gains.M/D", "expected every axis > 0 to take logarithms"))
    if not np.all(g[2][..., sel] > 0):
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
    impl: str | None = None  # driver (`policy.choose`); truncated mode runs "xla"
    objective: str = "mean"  # "mean" (or CVaR at alpha) of J, or "failure": a smooth failure rate against `limits`
    limits: tuple = ()  # ((metric, limit), ...) of a study, for objective "failure"
    skip: int = 0  # steps left out of the metrics (a study's settle)
    temperature: float = 0.1  # "failure": a sample past a limit by a factor e^t counts sigmoid(1)

    @staticmethod
    def needs(plants: bool = False, schedule: bool = False) -> str:
        """What of a problem the Pallas driver cannot run (`policy.driver`'s `needs`), or ""."""
        return "per-sample plants in a gradient" if plants else "gain schedules" if schedule else ""

    def driver(self, plants: bool = False, schedule: bool = False) -> str:
        """The driver this problem runs on (`policy.driver`: Pallas for the constant gains of one
        compiled-in plant, in reverse or forward mode)."""
        return policy.driver(self.impl, grad=self.grad, needs=self.needs(plants, schedule))[0]


OBJECTIVES = ("mean", "failure")


@dataclasses.dataclass(frozen=True)
class Problem:
    """What is tuned: a scenario, training seeds `keys` (S,), motion weights, `Settings`, and
    optionally one perturbed plant per seed (`plants`: `rollout.Params` with leaves (S, ...)).
    `draw` (robust CMA-ES with fresh draws): generation g -> its own S plants, common to the
    generation's candidates; `plants` then score the final point."""

    scenario: object
    keys: jax.Array
    weights: object = None
    settings: Settings = Settings()
    plants: object = None
    draw: object = None


def seed_keys(seed: int, seeds: int, eval_seeds: int) -> tuple[jax.Array, jax.Array, jax.Array]:
    """`coopctl tune --seed`'s noise seeds: (training (seeds,), fresh (eval_seeds,) for the
    report, held-out (eval_seeds,) for choosing among starts), PRNG keys, disjoint streams."""
    key = jax.random.key(seed)
    return (jax.random.split(key, seeds), jax.random.split(jax.random.fold_in(key, streams.TUNE_FRESH), eval_seeds),
            jax.random.split(jax.random.fold_in(key, streams.TUNE_HELD), eval_seeds))


def soft_failure(m: loss.Metrics, limits: tuple, temperature: float):
    """A smooth stand-in (..., S) for "any failure" of each sample: sigmoid(max log(metric /
    limit) / temperature); 1 where the sample diverged."""
    s = loss.excess(m, dict(limits))
    ok = s < jnp.inf  # -inf: no requirement's bound held
    return jnp.where(ok, jax.nn.sigmoid(jnp.where(ok, s, 0.0) / temperature), 1.0)


def objective_at(settings: Settings, scenario, keys, weights, theta: Theta, plants=None, forward: bool = False):
    """(J, per-seed Metrics) at log-gains theta, on the engine (`engine.metrics`); `forward`: under
    a forward-mode derivative (the Pallas driver then runs without its custom VJP)."""
    gains = decode(theta, scenario.params.plan.selection, rollout.cast(scenario.gains))
    m = engine.metrics(scenario, gains, keys, duration=settings.duration, weights=weights,
                       impl=settings.driver(plants is not None, gainsched.is_schedule(gains)),
                       checkpoint=settings.grad != "forward",
                       window=settings.window if settings.grad == "truncated" else None, plants=plants, skip=settings.skip,
                       forward=forward)
    if settings.objective == "failure":
        j = jnp.mean(soft_failure(m, settings.limits, settings.temperature), -1)
    else:
        j = loss.reduce(m, settings.alpha)
    return (requirements.penalized(j, m.shortfalls) if scenario.config.requirements else j), m


def strict_j(settings: Settings, j, diverged, xp=jnp):
    """J as the tuners see it: NaN where a seed diverged, except for the failure objective (which
    counts it); `xp` NumPy for values already on the host."""
    return j if settings.objective == "failure" else xp.where(xp.any(diverged, -1), xp.nan, j)


def value_and_grad(problem: Problem, theta: Theta):
    """(J, dJ/dtheta as a Theta, per-seed Metrics) with the problem's gradient mode."""
    return step_function(problem)(theta)


def step_function(problem: Problem):
    """`theta -> (J, dJ/dtheta, per-seed Metrics)`, jitted once for the problem: the scenario is
    compiled in as constants (`kernel.Const`)."""
    st = problem.settings
    if st.grad not in loss.GRAD_MODES:
        raise ConfigError([("tune", "grad", f"expected one of {list(loss.GRAD_MODES)}, got {st.grad!r}")])
    if st.objective not in OBJECTIVES or (st.objective == "failure" and not st.limits):
        raise ConfigError([("tune", "objective", f"expected one of {list(OBJECTIVES)} (failure needs a study's limits), "
                                                 f"got {st.objective!r}")])
    w = engine.weights_of(problem.scenario, problem.weights)
    forward = st.grad == "forward"
    f = functools.partial(objective_at, st, problem.scenario, problem.keys, w, plants=problem.plants, forward=forward)
    # one plant: XLA's defaults, whose steps are faster (benchmarks/tune_step.py --compare 4: 0.25 s
    # against 0.28 s a step; they compile 2.7 s slower)
    opts = policy.plant_gradient_options() if problem.plants is not None else {}
    sel = np.asarray(problem.scenario.params.plan.selection) > 0.5
    vg = functools.partial(_lanes, sel) if forward else _value_and_grad
    return jax.jit(functools.partial(vg, f), compiler_options=opts or None)


def _lanes(selection, f, theta: Theta):
    """`_value_and_grad` in forward mode, one tangent a sample: each start's point is repeated once
    per tuned log-gain (K on the force axes of `selection` (6,) is not one), lane i carrying the
    unit tangent e_i, so that one jvp of one batch of gain sets gives every start's gradient (0
    where not tuned); on the Pallas driver the tangents ride in the kernel's lanes."""
    x = jnp.concatenate(theta, -1)
    lead, n = x.shape[:-1], x.shape[-1]
    third = n // 3
    active = np.concatenate([np.ones(2 * third, bool), np.tile(np.asarray(selection, bool), third // 6)])
    dirs = np.eye(n)[active]  # (a, n)
    a = dirs.shape[0]
    xs = jnp.repeat(x.reshape(-1, n), a, 0)
    vs = jnp.tile(jnp.asarray(dirs, x.dtype), (xs.shape[0] // a, 1))
    j, dj, m = jax.jvp(lambda z: f(unflat(z)), (xs,), (vs,), has_aux=True)
    first = lambda v: v[::a].reshape(lead + v.shape[1:])
    return first(j), unflat((dj.reshape(lead + (a,)) @ jnp.asarray(dirs, dj.dtype))), jax.tree.map(first, m)


def _value_and_grad(f, theta: Theta):
    """(J, dJ/dtheta, m) in reverse mode: theta's leaves may carry a leading axis of starts (K, 6),
    J then (K,); the starts are independent, so the gradient of their sum is each one's own."""
    total = lambda th: (lambda j, m: (jnp.sum(j), (j, m)))(*f(th))
    (_, (val, m)), g = jax.value_and_grad(total, has_aux=True)(theta)
    return val, g, m


def value_function(problem: Problem, strict: bool = True, plants_arg: bool = False):
    """`theta -> J` (no gradient; leaves (K, 6) give J (K,)), jitted once for the problem;
    `strict`: NaN where any seed diverged (what the tuners see), else the mean over the rest.
    `plants_arg`: `(theta, plants) -> J`, the plants an argument (one program for every draw)."""
    w = engine.weights_of(problem.scenario, problem.weights)  # (remat marks do nothing without a gradient)

    def f(th, plants):
        j, m = objective_at(problem.settings, problem.scenario, problem.keys, w, th, plants)
        return strict_j(problem.settings, j, m.diverged) if strict else j

    return jax.jit(f) if plants_arg else jax.jit(functools.partial(f, plants=problem.plants))


# -- the search space: log-gains as vectors x (..., n) = (log M, log D, log K), n = 18 (constants)
# or 18 P K (a schedule: each third knot-major) ---------------------------------------------------

def flat(theta: Theta) -> np.ndarray:
    """Log-gains as a vector (..., n): log M, log D, log K."""
    return np.concatenate([np.asarray(x, np.float64) for x in theta], -1)


def unflat(x) -> Theta:
    """`Theta` from vectors (..., n), its thirds (NumPy arrays are cut in NumPy: no op to compile)."""
    xp = np if isinstance(x, np.ndarray) else jnp
    x = xp.asarray(x, rollout.float_dtype())
    n = x.shape[-1] // 3
    return Theta(*(jnp.asarray(x[..., i:i + n]) for i in (0, n, 2 * n)))


def plants(scenario, st, seed: int, n: int):
    """n perturbed plants of study `st` (`rollout.Params` with leaves (n, ...)), sample i of a
    study seeded `seed` (`montecarlo.draw_sample`); refuses a draw that is not a valid plant."""
    return plant_drawer(scenario, st, n)(seed)


def plant_drawer(scenario, st, n: int):
    """`seed -> plants(scenario, st, seed, n)`, compiled once for every seed."""
    from coopctl import uncertainty

    params = rollout.cast(scenario.params)
    f = jax.jit(lambda seed: jax.vmap(lambda i: uncertainty.draw_sample(st.draws, params, seed, i))(jnp.arange(n)))

    def draw(seed: int, tries: int = 1):
        """Plants of `seed`; with `tries` > 1, a set with an invalid plant is replaced by that of
        seed + 2^30 k (k = 1, 2, ...), so a stream never ends a run midway."""
        for k in range(tries):
            _, p, _, bad = f(np.int32(streams.wrap(seed + k * streams.PLANT_RETRY)))
            if not bool(np.any(bad)):
                return p
        raise ConfigError([(st.source, "perturb", f"a drawn plant of seed {seed} leaves its support in "
                                                  f"{np.dtype(rollout.float_dtype()).name}; use a different tune seed")])

    return draw

