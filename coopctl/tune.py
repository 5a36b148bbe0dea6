"""Tuning the target impedance (M_t, D_t, K_t): multi-start Adam with step control (optax),
CMA-ES (pycma) or both (`run`), inside a box and a discrete-stability margin (`Bounds`).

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
import time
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
    objective: str = "mean"  # "mean" (or CVaR at alpha) of J, or "failure": a smooth failure rate against `limits`
    limits: tuple = ()  # ((metric, limit), ...) of a study, for objective "failure"
    skip: int = 0  # steps left out of the metrics (a study's settle)
    temperature: float = 0.1  # "failure": a sample past a limit by a factor e^t counts sigmoid(1)

    def driver(self, plants: bool = False) -> str:
        """The driver this gradient mode runs on (`kernel.driver`: Pallas only for reverse mode in
        the gains of one compiled-in plant)."""
        return kernel.driver(self.impl, grad=self.grad, needs="per-sample plants in a gradient" if plants else "")[0]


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
    return (jax.random.split(key, seeds), jax.random.split(jax.random.fold_in(key, 1_000_003), eval_seeds),
            jax.random.split(jax.random.fold_in(key, 2_000_003), eval_seeds))


def soft_failure(m: loss.Metrics, limits: tuple, temperature: float):
    """A smooth stand-in (..., S) for "any failure" of each sample: sigmoid(max log(metric /
    limit) / temperature); 1 where the sample diverged."""
    s = loss.excess(m, dict(limits))
    ok = jnp.isfinite(s)
    return jnp.where(ok, jax.nn.sigmoid(jnp.where(ok, s, 0.0) / temperature), 1.0)


def objective_at(settings: Settings, scenario, keys, weights, theta: Theta, plants=None):
    """(J, per-seed Metrics) at log-gains theta, on the engine (`engine.metrics`)."""
    gains = decode(theta, scenario.params.plan.selection, rollout.cast(scenario.gains))
    m = engine.metrics(scenario, gains, keys, duration=settings.duration, weights=weights,
                       impl=settings.driver(plants is not None), checkpoint=settings.grad != "forward",
                       window=settings.window if settings.grad == "truncated" else None, plants=plants, skip=settings.skip)
    if settings.objective == "failure":
        return jnp.mean(soft_failure(m, settings.limits, settings.temperature), -1), m
    return loss.reduce(m, settings.alpha), m


def _strict(settings: Settings, j, diverged, xp=jnp):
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
    f = functools.partial(objective_at, st, problem.scenario, problem.keys, w, plants=problem.plants)
    # one plant: XLA's defaults, whose steps are faster (benchmarks/tune_step.py --compare 4: 0.25 s
    # against 0.28 s a step; they compile 2.7 s slower)
    opts = kernel.plant_gradient_options() if problem.plants is not None else {}
    return jax.jit(functools.partial(_value_and_grad, st.grad, f), compiler_options=opts or None)


def _value_and_grad(grad: str, f, theta: Theta):
    """(J, dJ/dtheta, m): theta's leaves may carry a leading axis of starts (K, 6), J then (K,);
    the starts are independent, so the gradient of their sum is each one's own."""
    total = lambda th: (lambda j, m: (jnp.sum(j), (j, m)))(*f(th))
    if grad == "forward":
        flat, unravel = ravel_pytree(theta)
        basis = jnp.eye(flat.size, dtype=flat.dtype)
        jvp = lambda v: jax.jvp(lambda x: total(unravel(x)), (flat,), (v,), has_aux=True)
        _, tangents, (val, m) = jax.vmap(jvp, out_axes=(None, 0, None))(basis)
        return val, unravel(tangents), m
    (_, (val, m)), g = jax.value_and_grad(total, has_aux=True)(theta)
    return val, g, m


def value_function(problem: Problem, strict: bool = True, plants_arg: bool = False):
    """`theta -> J` (no gradient; leaves (K, 6) give J (K,)), jitted once for the problem;
    `strict`: NaN where any seed diverged (what the tuners see), else the mean over the rest.
    `plants_arg`: `(theta, plants) -> J`, the plants an argument (one program for every draw)."""
    w = engine.weights_of(problem.scenario, problem.weights)  # (remat marks do nothing without a gradient)

    def f(th, plants):
        j, m = objective_at(problem.settings, problem.scenario, problem.keys, w, th, plants)
        return _strict(problem.settings, j, m.diverged) if strict else j

    return jax.jit(f) if plants_arg else jax.jit(functools.partial(f, plants=problem.plants))


# -- the search space: log-gains as vectors x (..., 18) = (log M, log D, log K) -------------------

def flat(theta: Theta) -> np.ndarray:
    """Log-gains as a vector (..., 18): log M, log D, log K."""
    return np.concatenate([np.asarray(x, np.float64) for x in theta], -1)


def unflat(x) -> Theta:
    """`Theta` from vectors (..., 18) (NumPy arrays are cut in NumPy: no op to compile)."""
    xp = np if isinstance(x, np.ndarray) else jnp
    x = xp.asarray(x, rollout.float_dtype())
    return Theta(*(jnp.asarray(x[..., i:i + 6]) for i in (0, 6, 12)))


class Bounds(NamedTuple):
    """The feasible set in log-gains: a box lo <= x <= hi (18,) and the discrete-stability
    margin log D - log M <= log_d and log K - log M <= log_k on motion axes (dt D/M <= margin,
    dt^2 K/M <= margin); `active` (18,) marks the tuned entries (K_t on force axes is not)."""

    lo: np.ndarray
    hi: np.ndarray
    active: np.ndarray
    motion: np.ndarray
    log_d: float
    log_k: float


def bounds(x0, selection, dt: float, box: float = 100.0, margin: float = 1.0) -> Bounds:
    """`Bounds` of a box of a factor `box` about the start x0 (18,) and the stability `margin`;
    raises `ConfigError` if the set is empty."""
    motion = np.asarray(selection) > 0.5
    active = np.concatenate([np.ones(12, bool), motion])
    x0 = np.asarray(x0, np.float64)
    w = math.log(box)
    lo, hi = np.where(active, x0 - w, x0), np.where(active, x0 + w, x0)
    b = Bounds(lo, hi, active, motion, math.log(margin / dt), math.log(margin / dt ** 2))
    short = [(f"D_t[{i}]", "dt D/M") for i in range(6) if lo[6 + i] - hi[i] > b.log_d] + [
        (f"K_t[{i}]", "dt^2 K/M") for i in range(6) if motion[i] and lo[12 + i] - hi[i] > b.log_k]
    if short:
        raise ConfigError([("tune", "box/margin", f"even the box's lowest {n} over its highest M_t has {what} > "
                            f"margin {margin:g}; widen tune.box or raise tune.margin") for n, what in short])
    return b


def project(b: Bounds, x) -> np.ndarray:
    """The feasible point near x (..., 18): clipped to the box, then each margin violation split
    between log M (up) and log D or log K (down), a few rounds, then D and K capped exactly."""
    x = np.array(x, np.float64)
    m, d, k = x[..., :6], x[..., 6:12], x[..., 12:]
    for _ in range(4):
        x[:] = np.clip(x, b.lo, b.hi)
        v = np.maximum(d - m - b.log_d, 0.0)
        d -= v / 2
        m += v / 2
        v = np.where(b.motion, np.maximum(k - m - b.log_k, 0.0), 0.0)
        k -= v / 2
        m += v / 2
    x[:] = np.clip(x, b.lo, b.hi)
    need = np.maximum(b.lo[6:12] - b.log_d, np.where(b.motion, b.lo[12:] - b.log_k, -np.inf))
    m[:] = np.minimum(np.maximum(m, need), b.hi[:6])  # so that D and K can be capped inside their box
    d[:] = np.minimum(d, m + b.log_d)
    k[:] = np.where(b.motion, np.minimum(k, m + b.log_k), k)
    return x


def tangent(b: Bounds, x, g, eps: float = 1e-9) -> np.ndarray:
    """The projected gradient t (..., 18) of a finite g at a feasible x (the same shape): -t is
    the feasible direction nearest -g (Moreau: t = g + A^T lam, lam >= 0 the NNLS multipliers of
    the faces A active at x, box faces and margins, linear in log-gains), so a small step against
    t stays in the set; g . t >= 0, and t = g inside it. `adam_step` feeds t to Adam, whose
    moments then never build up the part of the gradient that presses into an active face."""
    from scipy.optimize import nnls

    x, g = np.asarray(x, np.float64), np.asarray(g, np.float64)
    if x.shape != g.shape or not np.all(np.isfinite(g)):
        raise ValueError(f"tangent: x and g must have one shape and g be finite; got {x.shape} and {g.shape}")
    eye = np.eye(18)
    rows = np.concatenate([-eye, eye, eye[6:12] - eye[:6], (eye[12:] - eye[:6])[b.motion]])  # the set: rows @ x <= c
    c = np.concatenate([-b.lo, b.hi, np.full(6, b.log_d), np.full(int(b.motion.sum()), b.log_k)])
    flat_x, flat_g = x.reshape(-1, 18), g.reshape(-1, 18)
    active = flat_x @ rows.T - c >= -eps
    out = flat_g.copy()
    for i in np.flatnonzero(active.any(-1)):
        a = rows[active[i]]
        out[i] = flat_g[i] + a.T @ nnls(a.T, -flat_g[i])[0]
    return out.reshape(g.shape)


def margins(x, dt: float) -> dict:
    """The largest dt D/M and dt^2 K/M (motion axes with K > 0) of log-gains x (18,)."""
    g = np.exp(np.asarray(x, np.float64))
    m, d, k = g[:6], g[6:12], g[12:]
    return {"dt_D_over_M": float(np.max(dt * d / m)), "dt2_K_over_M": float(np.max(dt * dt * k / m))}


def starts(b: Bounds, x0, k: int, spread: float = 3.0, seed: int = 0) -> np.ndarray:
    """k starting points (k, 18): x0 first, then a scrambled Sobol design over a factor `spread`
    about x0 on the tuned entries, projected onto the feasible set."""
    from scipy.stats import qmc

    x = np.repeat(np.asarray(x0, np.float64)[None], k, 0)
    if k > 1:
        u = qmc.Sobol(int(b.active.sum()), scramble=True, seed=seed).random_base2(max(0, k - 2).bit_length())[:k - 1]
        x[1:, b.active] += (2 * u - 1) * math.log(spread)
    return project(b, x)


# -- the tuners ----------------------------------------------------------------------------------

class Record(NamedTuple):
    """One tuning iteration: its index, the best training J so far (over starts or the
    population), that point's gains, gradient norm (NaN for CMA-ES), the rollouts and seconds
    spent so far, and the steps rejected in this iteration."""

    step: int
    loss: float
    gains: hic.Gains
    grad_norm: float
    rollouts: int
    seconds: float
    rejected: int


class Adam(NamedTuple):
    """Multi-start Adam with step control: K points x (K, 18) with their training J (K,) and
    gradient (K, 18), optax state (leaves (K, ...)), step sizes lr (K,), counts of accepted
    and rejected steps (K,), and each start's best point so far, best_x (K, 18), best_j (K,)."""

    x: np.ndarray
    j: np.ndarray
    g: np.ndarray
    opt: object
    lr: np.ndarray
    accepted: np.ndarray
    rejected: np.ndarray
    best_x: np.ndarray
    best_j: np.ndarray


def adam_transform(clip: float = 1.0) -> optax.GradientTransformation:
    """The direction of a step (per start): Adam's scaled moments after clipping the gradient's norm."""
    return optax.chain(optax.clip_by_global_norm(clip), optax.scale_by_adam())


@functools.cache
def _adam_ops(clip: float):
    """(init, update, keep) of `adam_transform(clip)` over a leading axis of starts, each one
    program (run eagerly, their few dozen small ops would each compile on the first step)."""
    tx = adam_transform(clip)
    keep = lambda ok, new, old: jax.tree.map(
        lambda a, b: jnp.where(jnp.reshape(ok, (-1,) + (1,) * (jnp.ndim(b) - 1)), a, b), new, old)
    return jax.jit(jax.vmap(tx.init)), jax.jit(jax.vmap(tx.update)), jax.jit(keep)


def _vg(problem: Problem):
    """x (K, 18) -> (J (K,), dJ/dx (K, 18)) as NumPy, on the problem's jitted step; J is NaN
    where any training seed diverged (the mean leaves diverged seeds out, so a search must not
    be rewarded for making seeds diverge)."""
    f = step_function(problem)

    def vg(x):
        j, g, m = f(unflat(x))
        return _strict(problem.settings, np.asarray(j, np.float64), np.asarray(m.diverged), np), flat(g)

    return vg


def adam_init(problem: Problem, b: Bounds, x0, lr: float, clip: float = 1.0, vg=None) -> Adam:
    """The search at the starts x0 (K, 18), projected onto `b`: one value and gradient."""
    x = project(b, x0)
    j, g = (vg or _vg(problem))(x)
    opt = _adam_ops(clip)[0](jnp.asarray(x))
    k = len(x)
    return Adam(x, j, g, opt, np.full(k, lr), np.zeros(k, int), np.zeros(k, int), x, np.where(np.isfinite(j), j, np.inf))


def adam_step(b: Bounds, s: Adam, vg, *, clip: float = 1.0, lr_max: float = 0.1, grow: float = 1.2,
              shrink: float = 0.5, tol: float = 0.02) -> Adam:
    """One step of every start: x' = project(x - lr * Adam direction), Adam fed the projected
    gradient (`tangent`). A start whose J at x' is not finite (or a seed diverged), or above
    (1 + tol) J, keeps x and its Adam state and halves its lr (`shrink`); one that improves takes
    x' and grows its lr by `grow`, up to lr_max. Each start's best point so far is kept beside it.
    Costs one batched value and gradient. A rejected start's J never enters: the run cannot end
    in NaN."""
    g = tangent(b, s.x, np.where(np.isfinite(s.g), s.g, 0.0) * b.active)
    _, update, keep = _adam_ops(clip)
    upd, opt = update(jnp.asarray(g), s.opt)
    prop = project(b, s.x - s.lr[:, None] * np.asarray(upd, np.float64))
    j, g_new = vg(prop)
    ref = np.where(np.isfinite(s.j), s.j, np.inf)  # a start at a non-finite J takes any finite step
    ok = np.isfinite(j) & np.all(np.isfinite(g_new), -1) & (j <= ref + tol * np.abs(np.where(np.isfinite(ref), ref, 0)))
    better = ok & (j < s.best_j)
    return Adam(np.where(ok[:, None], prop, s.x), np.where(ok, j, s.j), np.where(ok[:, None], g_new, s.g),
                keep(ok, opt, s.opt), np.where(ok, np.minimum(s.lr * grow, lr_max), s.lr * shrink),
                s.accepted + ok, s.rejected + ~ok, np.where(better[:, None], prop, s.best_x), np.where(better, j, s.best_j))


class CMA:
    """CMA-ES (pycma) over the tuned entries of x, its samples drawn from an explicit NumPy
    generator (no global state); each generation's candidates are projected onto the feasible
    set and scored there, with the squared projection distance added so the search stays inside."""

    def __init__(self, b: Bounds, x0, sigma: float, popsize: int, seed: int):
        import cma

        self.b, self.x0 = b, np.asarray(x0, np.float64)
        if np.any(b.hi[b.active] <= b.lo[b.active]):
            raise ConfigError([("tune", "box", "CMA-ES needs room: expected a box factor > 1")])
        rng = np.random.default_rng(seed)
        opts = {"popsize": popsize, "bounds": [b.lo[b.active].tolist(), b.hi[b.active].tolist()],
                "verbose": -9, "randn": lambda *shape: rng.standard_normal(shape),
                "tolfun": 0, "tolx": 0, "tolfunhist": 0, "tolflatfitness": 10 ** 9, "tolstagnation": 10 ** 9}
        self.es = cma.CMAEvolutionStrategy(self.x0[b.active], sigma, opts)

    def ask(self):
        """(raw candidates (P, n), their feasible points x (P, 18))."""
        raw = np.asarray(self.es.ask())
        x = np.repeat(self.x0[None], len(raw), 0)
        x[:, self.b.active] = raw
        return raw, project(self.b, x)

    def fitness(self, raw, x, j) -> np.ndarray:
        """What CMA-ES ranks: J at the feasible point (non-finite ones last), plus the squared
        distance the projection moved the candidate."""
        big = 10 * np.nanmax(np.where(np.isfinite(j), j, np.nan)) if np.isfinite(j).any() else 1e30
        return np.where(np.isfinite(j), j, big) + np.sum((x[:, self.b.active] - raw) ** 2, -1)

    def tell(self, raw, f):
        self.es.tell(list(raw), list(np.asarray(f, np.float64)))

    def mean(self):
        """The distribution's mean as a feasible point x (18,): in the box as pycma maps its
        samples there (`result.xfavorite`), then projected like them."""
        x = self.x0.copy()
        x[self.b.active] = self.es.result.xfavorite
        return project(self.b, x)


METHODS = ("adam", "cma", "hybrid")


class Options(NamedTuple):
    """How a tuning run searches (`run`); see RECIPE for each field's meaning."""

    method: str = "adam"
    steps: int = 100
    starts: int = 1
    lr: float = 0.2
    lr_max: float = 0.4
    clip: float = 1.0
    tol: float = 0.02
    spread: float = 3.0
    popsize: int = 12
    sigma: float = 0.3
    seed: int = 0
    seconds: float = 0.0  # stop after the iteration that passes this many seconds (0: no limit)
    cma_steps: int = 50  # hybrid: CMA-ES generations before the gradient steps
    ftol: float = 1e-3  # gradient steps stop once the best J fell by at most this fraction in `patience` steps (0: never)
    patience: int = 10


class Result(NamedTuple):
    """A finished search: candidates x (K, 18) with training J (K,) (one per start; CMA-ES: its
    best point), the history, rollouts and seconds spent, steps accepted and rejected, and what
    ended it: "steps", "seconds" or "converged" (`Options.ftol`)."""

    x: np.ndarray
    j: np.ndarray
    history: list
    rollouts: int
    seconds: float
    accepted: int
    rejected: int
    stopped: str = "steps"


def _top(x, j, k: int):
    """The k distinct points of lowest finite J, best first: (x (k', 18), J (k',)), k' <= k
    (a non-finite J ranks last)."""
    order = np.argsort(np.where(np.isfinite(j), j, np.inf), kind="stable")
    picked = []
    for i in order:
        if not any(np.allclose(x[i], x[p], rtol=0, atol=1e-12) for p in picked):
            picked.append(i)
        if len(picked) == k:
            break
    return x[picked], j[picked]


def run(problem: Problem, b: Bounds, x0, opt: Options, *, saved: dict | None = None,
        callback: Callable[[Record, dict], None] | None = None) -> Result:
    """Search the log-gains from x0 (18,) within `b` by `opt.method`, `opt.steps` iterations:

    - "adam": `opt.starts` starts (`starts`) each taking `adam_step`s, all in one batch;
    - "cma": CMA-ES, a population of `opt.popsize` per generation, one batch each;
    - "hybrid": CMA-ES for `opt.cma_steps` iterations, then Adam from the `opt.starts` best
      distinct points it evaluated.

    `callback(record, arrays)` after each iteration gets the state as arrays (`runs.Run.save`);
    `saved` (those arrays) resumes from them, replaying CMA-ES's generations without
    re-running them. Every candidate is feasible; a non-finite J is never kept."""
    if opt.method not in METHODS:
        raise ConfigError([("tune", "method", f"expected one of {list(METHODS)}, got {opt.method!r}")])
    s = problem.keys.shape[0]
    x0 = project(b, np.asarray(x0, np.float64))
    template = (b.motion, problem.scenario.gains)
    n_cma = 0 if opt.method == "adam" else opt.steps if opt.method == "cma" else opt.cma_steps
    if opt.method == "hybrid" and not 1 <= opt.cma_steps < opt.steps:
        raise ConfigError([("tune", "cma_steps", f"expected 1 <= cma_steps < steps ({opt.steps}) for the hybrid, "
                                                 f"got {opt.cma_steps}")])
    if problem.draw is not None and (opt.method != "cma" or problem.plants is None):
        raise ConfigError([("tune", "draws", f"fresh draws are built for robust CMA-ES (--method cma --study); "
                                             f"got --method {opt.method}")])
    vg = _vg(problem)
    vf = (value_function(problem, plants_arg=True) if problem.draw is not None else value_function(problem)) if n_cma else None
    saved = dict(saved or {})
    history = _history_of(saved)
    step, rollouts, spent = int(saved.get("step", 0)), int(saved.get("rollouts", 0)), float(saved.get("seconds", 0.0))
    t0 = time.perf_counter() - spent
    keep = {k: saved[k] for k in ("cma_f", "cma_last", "cma_top_x", "cma_top_j", "cma_means") if k in saved}  # CMA-ES's
    if n_cma:
        es = CMA(b, x0, opt.sigma, opt.popsize, opt.seed)
        fs = list(keep.get("cma_f", ()))
        raw = None
        for f_g in fs:  # replay the saved generations: the same draws, told the same fitness
            raw, _ = es.ask()
            es.tell(raw, f_g)
        if fs and (raw.shape != keep["cma_last"].shape or not np.allclose(raw, keep["cma_last"], rtol=0, atol=1e-12)):
            raise ConfigError([("tune", "--resume", "the saved CMA-ES generations do not replay; run without --resume")])
        top_x, top_j = keep.get("cma_top_x", x0[None]), keep.get("cma_top_j", np.asarray([np.inf]))
        while step < n_cma and not _out_of_time(opt, t0):
            raw, x = es.ask()
            if problem.draw is None:
                j = np.asarray(vf(unflat(x)), np.float64)
            else:  # this generation's own plants: its J values compare only with each other
                j = np.asarray(vf(unflat(x), problem.draw(step)), np.float64)
            f = es.fitness(raw, x, j)
            es.tell(raw, f)
            fs.append(f)
            if problem.draw is None:
                top_x, top_j = _top(np.concatenate([top_x, x]), np.concatenate([top_j, j]), max(opt.starts, 1))
                keep = {"cma_top_x": top_x, "cma_top_j": top_j}
                shown = top_j[0], top_x[0]
            else:  # keep the distribution's means (the start first); the history shows the generation's best on its plants
                keep = {"cma_means": np.concatenate([keep.get("cma_means", x0[None]), es.mean()[None]])}  # x0: the first mean
                i = int(np.argmin(np.where(np.isfinite(j), j, np.inf)))
                shown = j[i], x[i]
            rollouts += len(x) * s
            step += 1
            keep |= {"cma_f": np.stack(fs), "cma_last": raw}
            _record(history, step, *shown, math.nan, rollouts, t0, 0, keep, callback, template)
        if problem.draw is not None and "cma_means" in keep:  # the best mean on the fixed training plants
            top_x, top_j = _score_means(vf, problem.plants, keep["cma_means"], opt.popsize)
            rollouts += len(keep["cma_means"]) * s
        if opt.method == "cma" or (_out_of_time(opt, t0) and "adam_x" not in saved):
            return Result(top_x[:1], top_j[:1], history, rollouts, time.perf_counter() - t0, 0, 0,
                          "steps" if step >= opt.steps else "seconds")
        x_start = top_x
    else:
        x_start = starts(b, x0, opt.starts, opt.spread, opt.seed)
    if "adam_x" in saved:
        st = Adam(saved["adam_x"], saved["adam_j"], saved["adam_g"], None, saved["adam_lr"],
                  saved["adam_accepted"], saved["adam_rejected"], saved["adam_best_x"], saved["adam_best_j"])
        like = _adam_ops(opt.clip)[0](jnp.asarray(st.x))
        tree = jax.tree.structure(like)
        st = st._replace(opt=jax.tree.unflatten(tree, [jnp.asarray(saved[f"adam_opt_{i}"]) for i in range(tree.num_leaves)]))
    else:
        st = adam_init(problem, b, x_start, opt.lr, opt.clip, vg)
        rollouts += len(st.x) * s
    while step < opt.steps and not _out_of_time(opt, t0) and not _converged(opt, history, step - n_cma):
        before = st.rejected.sum()
        st = adam_step(b, st, vg, clip=opt.clip, lr_max=opt.lr_max, tol=opt.tol)
        rollouts += len(st.x) * s
        step += 1
        (bx,), (bj,) = _top(st.best_x, st.best_j, 1)
        i = int(np.argmin(st.best_j))
        arrays = keep | {"adam_x": st.x, "adam_j": st.j, "adam_g": st.g, "adam_lr": st.lr, "adam_accepted": st.accepted,
                         "adam_rejected": st.rejected, "adam_best_x": st.best_x, "adam_best_j": st.best_j} | {
            f"adam_opt_{k}": np.asarray(v) for k, v in enumerate(jax.tree.leaves(st.opt))}
        _record(history, step, bj, bx, float(np.linalg.norm(st.g[i])), rollouts, t0, int(st.rejected.sum() - before),
                arrays, callback, template)
    stopped = "steps" if step >= opt.steps else "converged" if _converged(opt, history, step - n_cma) else "seconds"
    return Result(st.best_x, st.best_j, history, rollouts, time.perf_counter() - t0, int(st.accepted.sum()),
                  int(st.rejected.sum()), stopped)


def _score_means(vf, plants, means, size: int):
    """The best (x (1, 18), J (1,)) of CMA-ES's means (G, 18) on `plants`, scored in batches of
    `size` (padded: the generations' own program)."""
    pad = -len(means) % size
    xs = np.concatenate([means, np.repeat(means[-1:], pad, 0)])
    j = np.concatenate([np.asarray(vf(unflat(c), plants), np.float64) for c in np.split(xs, len(xs) // size)])
    return _top(means, j[:len(means)], 1)


def _out_of_time(opt: Options, t0: float) -> bool:
    return bool(opt.seconds) and time.perf_counter() - t0 >= opt.seconds


def _converged(opt: Options, history: list, taken: int) -> bool:
    """After `taken` gradient steps: the best J fell by at most `ftol` of itself over the last `patience`."""
    if not opt.ftol or taken <= opt.patience:
        return False
    old, new = history[-1 - opt.patience].loss, history[-1].loss
    return bool(np.isfinite(new) and old - new <= opt.ftol * abs(new))


def _record(history, step, j, x, gnorm, rollouts, t0, rejected, arrays, callback, template=None):
    g = np.exp(x).reshape(3, 6)
    if template is not None:  # K_t on force axes is not a parameter: the template's
        g[2] = np.where(np.asarray(template[0]), g[2], np.asarray(template[1].K, np.float64))
    rec = Record(step - 1, float(j), tuple(g), gnorm, rollouts, time.perf_counter() - t0, rejected)
    history.append(rec)
    if callback is not None:
        callback(rec, arrays | _history_arrays(history) | {"step": np.asarray(step), "rollouts": np.asarray(rollouts),
                                                           "seconds": np.asarray(rec.seconds)})


def _history_arrays(history) -> dict:
    return {"hist_" + f: np.asarray([np.stack(r.gains) if f == "gains" else getattr(r, f) for r in history])
            for f in Record._fields}


def _history_of(saved: dict) -> list:
    if "hist_step" not in saved:
        return []
    cols = [saved["hist_" + f] for f in Record._fields]
    return [Record(int(r[0]), float(r[1]), tuple(np.asarray(r[2])), float(r[3]), int(r[4]), float(r[5]), int(r[6]))
            for r in zip(*cols)]


def select(problem: Problem, res: Result) -> tuple[int, np.ndarray]:
    """(index of the best candidate, J (K,) of every candidate) on the problem's seeds (held-out
    ones: the caller's), forward only, one batch."""
    j = np.asarray(value_function(problem)(unflat(res.x)), np.float64)
    return int(np.argmin(np.where(np.isfinite(j), j, np.inf))), j


def report(scenario, settings: dict, x0, x, keys, fresh, weights, res: Result | None = None) -> tuple[dict, hic.Gains, hic.Gains]:
    """The tuning report: the objective of the start and tuned gains (log-gains x0, x (18,)) on
    the training `keys` and on `fresh` seeds, and at dt/2 on the fresh seeds (`dt_half`: both J,
    their relative changes and diverged seeds; flagged where the tuned gains' J changes past 5 %
    or is not finite, or a seed diverges), both gain sets, their stability margins, and what the
    search spent; and (start, tuned) `Gains`."""
    sel = scenario.params.plan.selection
    start, tuned = (jax.tree.map(np.asarray, decode(unflat(v), sel, rollout.cast(scenario.gains))) for v in (x0, x))
    alpha = settings["alpha"] or None
    def ev(sc, *sets):  # for each seed set: (J of start and tuned, their diverged seeds), every set in one batch
        m = engine.metrics(sc, both, jnp.concatenate(sets), duration=settings["duration"], weights=weights,
                           impl=settings.get("impl"))
        cut = tuple(int(c) for c in np.cumsum([0] + [len(k) for k in sets]))
        return [(np.asarray(j, np.float64).tolist(), np.asarray(n).tolist()) for j, n in _per_set(m, cut, alpha)]

    both = hic.Gains(*(np.stack([a, b]) for a, b in zip(start, tuned)))
    half = finer(scenario)
    ((train_before, train_after), _), ((fresh_before, fresh_after), _) = ev(scenario, keys, fresh)
    rep = {"train_before": train_before, "train_after": train_after,
           "fresh_before": fresh_before, "fresh_after": fresh_after,
           "steps": settings["steps"], "settings": dict(settings),
           "gains_before": {k: np.asarray(v).tolist() for k, v in start._asdict().items()},
           "gains_after": {k: np.asarray(v).tolist() for k, v in tuned._asdict().items()},
           "stability_after": hic.stable(tuned, sel, scenario.config.dt),
           "margins_before": margins(x0, scenario.config.dt), "margins_after": margins(x, scenario.config.dt)}
    [((half_before, half_after), div)] = ev(half, fresh)
    h = rep["dt_half"] = {"dt": half.config.dt, "fresh_before": half_before, "fresh_after": half_after,
                          "change_before": half_before / fresh_before - 1, "change": half_after / fresh_after - 1,
                          "diverged_before": int(div[0]), "diverged_after": int(div[1])}
    h["flagged"] = not abs(h["change"]) <= 0.05 or h["diverged_after"] > 0
    if res is not None:
        rep["search"] = {"rollouts": res.rollouts, "seconds": res.seconds, "accepted_steps": res.accepted,
                         "rejected_steps": res.rejected, "candidates": len(res.x),
                         "steps_taken": len(res.history), "stopped": res.stopped}
    return rep, start, tuned


@functools.partial(jax.jit, static_argnames=("cut", "alpha"))
def _per_set(m: loss.Metrics, cut: tuple, alpha):
    """(J (B,), diverged seeds (B,)) of each seed set, columns cut[i]:cut[i + 1] of per-sample
    metrics (B, S), as `loss.reduce`: one small program (eagerly, each op would compile)."""
    parts = [loss.Metrics(*(x[:, a:b] for x in m)) for a, b in zip(cut, cut[1:])]
    return [(loss.reduce(p, alpha), jnp.sum(p.diverged, -1)) for p in parts]


def robustness(study_path, start: hic.Gains, tuned: hic.Gains, samples: int) -> dict:
    """Monte Carlo failure rates of the start and the tuned gains on the same `samples` draws of
    a study (its own scenario, duration and limits), with Wilson 95 % intervals, and the paired
    counts (failures only one of them has)."""
    from coopctl import montecarlo as mc, scenario as scn, study

    study_path = study.resolve(study_path)
    sc = scn.load_scenario(study.scenario_of(study_path))
    st = study.load(study_path, sc.n_arms)._replace(samples=samples, chunk=0)
    study.steps(st, sc)
    g = hic.Gains(*(np.stack([np.asarray(getattr(x, f), np.float64) for x in (start, tuned)]) for f in hic.Gains._fields))
    _, m = mc.run_chunk(sc, st, g, np.arange(samples))
    a, b = (loss.Metrics(*(np.asarray(x)[:, i] for x in m)) for i in (0, 1))
    ra, rb = mc.failures(a, st.limits), mc.failures(b, st.limits)
    return {"study": str(study_path), "samples": samples, "limits": dict(st.limits),
            "start": ra, "tuned": rb, "paired": mc.paired(a, b, st.limits)["failures"]}


def arm_torques(scenario, start: hic.Gains, tuned: hic.Gains, key, duration) -> dict | None:
    """Peak joint torque (N m) of each joint, arms x joints flattened, on the articulated-arms
    backend (one rollout each of the start and tuned gains) against the actuators' limits, over
    the steps before the run diverged (`metrics.divergence`, also recorded), with the time of the
    largest peak / limit and the fraction of those steps where a joint asks past its limit (the
    motors clip it); None where the scene has no arms."""
    from coopctl import metrics
    from coopctl import scenario as scn

    try:
        sa = scn.with_backend(scenario, "arms")
    except ConfigError:
        return None
    lim = np.abs(np.asarray(sa.plant.rig.model.actuator_ctrlrange)[np.asarray(sa.plant.rig.act)]).max(-1).reshape(-1)
    out = {"limit": lim.tolist()}
    for name, g in (("start", start), ("tuned", tuned)):
        traj = rollout.simulate(sa, g, key, duration=duration)
        div = metrics.divergence(traj, sa.params.init.pos)
        t = np.asarray(traj.t, np.float64)
        r = np.abs(np.asarray(traj.joint_torque, np.float64).reshape(len(t), -1)) / lim
        if div["diverged"]:
            r = r[:int(np.argmax(t >= div["diverged_at"]))]
        out[name] = {"peak": None, "peak_over_limit": None, "peak_at": None, "clipped_fraction": None,
                     "diverged": div["diverged"], "diverged_at": div["diverged_at"]}  # None: diverged at the first step
        if len(r):
            worst = r.max(1)
            out[name] |= {"peak": (r.max(0) * lim).tolist(), "peak_over_limit": float(worst.max()),
                          "peak_at": float(t[np.argmax(worst)]), "clipped_fraction": float(np.mean(worst > 1))}
    return out


def plants(scenario, st, seed: int, n: int):
    """n perturbed plants of study `st` (`rollout.Params` with leaves (n, ...)), sample i of a
    study seeded `seed` (`montecarlo.draw_sample`); refuses a draw that is not a valid plant."""
    return plant_drawer(scenario, st, n)(seed)


def plant_drawer(scenario, st, n: int):
    """`seed -> plants(scenario, st, seed, n)`, compiled once for every seed."""
    from coopctl import montecarlo as mc

    params = rollout.cast(scenario.params)
    f = jax.jit(lambda seed: jax.vmap(lambda i: mc.draw_sample(st.draws, params, seed, i))(jnp.arange(n)))

    def draw(seed: int, tries: int = 1):
        """Plants of `seed`; with `tries` > 1, a set with an invalid plant is replaced by that of
        seed + 2^30 k (k = 1, 2, ...), so a stream never ends a run midway."""
        for k in range(tries):
            _, p, _, bad = f(np.int32((seed + k * 2 ** 30) % 2 ** 31))
            if not bool(np.any(bad)):
                return p
        raise ConfigError([(st.source, "perturb", f"a drawn plant of seed {seed} leaves its support in "
                                                  f"{np.dtype(rollout.float_dtype()).name}; use a different tune seed")])

    return draw


def finer(scenario, n: int = 2):
    """The scenario stepped at dt/n, plant and controller alike (the noise held for the same time;
    a MuJoCo plant rebuilt with the smaller timestep)."""
    from coopctl import scenario as scn

    sc = dataclasses.replace(scenario, config=dataclasses.replace(scenario.config, dt=scenario.config.dt / n))
    return sc if scenario.config.backend == "analytic" else scn.with_backend(sc, scenario.config.backend)


def history_table(history) -> tuple[list, np.ndarray, list[int]]:
    """CSV header, table and whole-number columns (`files.save_csv`) of a tuning history: step,
    best training J, gradient norm, rollouts, seconds, rejected steps, the 18 gains."""
    header = ["step", "loss", "grad_norm", "rollouts", "seconds", "rejected",
              *[f"{g}_{a}" for g in "MDK" for a in ("x", "y", "z", "rx", "ry", "rz")]]
    body = np.asarray([[r.step, r.loss, r.grad_norm, r.rollouts, r.seconds, r.rejected,
                        *np.stack(r.gains).reshape(-1).tolist()] for r in history], np.float64)
    return header, body.reshape(len(history), len(header)), [0, 3, 5]


_OPT = Options._field_defaults  # the search defaults are written once, in Options
RECIPE = {  # field: (default, check)
    "scenario": ("peel_off", "str"),
    "duration": (20.0, "pos"),
    "seeds": (16, "count"),
    "eval_seeds": (64, "count"),
    "steps": (_OPT["steps"], "count"),
    "method": ("auto", ("auto",) + METHODS),  # auto: adam on a CPU, cma on a GPU (benchmarks/compare_tuners.py)
    "starts": (0, "nonneg_int"),  # 0: 64 on a GPU, 1 on a CPU
    "lr": (_OPT["lr"], "pos"),
    "lr_max": (_OPT["lr_max"], "pos"),
    "clip": (_OPT["clip"], "pos"),
    "tol": (_OPT["tol"], "nonneg"),
    "spread": (_OPT["spread"], "factor"),
    "popsize": (0, "nonneg_int"),  # 0: 48 on a GPU, 12 on a CPU
    "seconds": (_OPT["seconds"], "nonneg"),
    "cma_steps": (_OPT["cma_steps"], "count"),  # hybrid: CMA-ES generations first
    "ftol": (_OPT["ftol"], "nonneg"),  # gradient steps stop once the best J fell by at most this fraction in `patience` steps
    "patience": (_OPT["patience"], "count"),
    "sigma": (_OPT["sigma"], "pos"),
    "box": (100.0, "factor"),
    "margin": (1.0, "margin"),
    "robustness": ("peel_off_robustness", "str"),  # a study (file or bundled name), or "none"
    "robust_samples": (0, "nonneg_int"),  # 0: 10,000 on a GPU, 1,000 on a CPU
    "study": ("none", "str"),  # robust tuning: a study whose [perturb] plants train beside the seeds, or "none"
    "draws": ("auto", ("auto", "fixed", "fresh")),  # robust tuning's plants: one training set, or fresh ones each CMA-ES
    # generation; auto: fresh for CMA-ES (benchmarks/robust_tuning.py), fixed for the gradient methods
    "objective": ("auto", ("auto",) + OBJECTIVES),  # auto: failure with a study (its [limits]), else mean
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
            "nonneg": num and math.isfinite(v) and v >= 0,
            "factor": num and math.isfinite(v) and v >= 1,
            "margin": num and 0 < v < 4 / 3,
            "weights": (num and math.isfinite(v) and v >= 0) or (
                isinstance(v, list) and len(v) == 6 and all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                                            and math.isfinite(x) and x >= 0 for x in v)),
        }.get(kind, v in kind if isinstance(kind, tuple) else False)
        if not ok:
            expect = {
                "str": "a non-empty string", "pos": f"a positive number that {np.dtype(rollout.float_dtype()).name} can hold",
                "count": "a whole number in [1, 2^31 - 1]", "nonneg_int": "a whole number in [0, 2^31 - 1]", "unit": "a number in [0, 1)",
                "nonneg": "a finite number >= 0", "factor": "a finite factor >= 1",
                "margin": "a number in (0, 4/3): at dt D/M = dt^2 K/M = 4/3 semi-implicit Euler is unstable",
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
