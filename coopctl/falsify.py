"""Falsification of a gain set on a study's support, in the study's standard-normal coordinates
u (`study.from_normal`: u ~ N(0, I) is the study's distribution; uniform and truncated normal
through the normal CDF). The score of a sample is `violation`: >= 0 where a limit is broken
(the limit state; a divergence scores +inf and always fails).

Two questions, two modes:
- `design` (`--mode probable`): the most probable failure, FORM's design point: the failing u
  nearest the origin, by the Hasofer-Lind-Rackwitz-Fiessler iteration on the exact gradient with
  a merit-function line search (iHL-RF), from batched restarts. Its distance beta is the
  reliability index, Phi(-beta) the first-order failure probability, and Breitung's SORM
  corrects it with the failure surface's curvatures there (`reliability`).
- `gradient`, `montecarlo`, `cma` (`--mode worst`): the plant that does the most harm, held within
  `K_SIGMA` of the centre by the smooth map u = K_SIGMA tanh(y), y free: a normal draw stays
  within 4 standard deviations of its mean, a lognormal within exp(+-4 sigma) of its median.
"""
from __future__ import annotations

import dataclasses
import functools
import math
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from coopctl import gainsched, hic, loss, montecarlo as mc, policy, reliability, rollout, search, streams, study
from coopctl.errors import ConfigError

K_SIGMA = 4.0
METHODS = ("gradient", "montecarlo", "cma")
MODES = ("probable", "worst")
BUDGET = {"probable": 200, "worst": 2000}  # rollouts of a search (`--budget` unset)
RESTARTS = 8  # restarts of a design search in one batch (`--restarts`)
LR = 0.3  # the worst-case gradient search's Adam step on y (`--lr`)
REACH = (8.0, 7.0, 6.0, 5.0, K_SIGMA)  # the design search's farthest |u_i|: the first its draw's support allows
REACH_GRID, REACH_JUMP = 0.1, 10.0  # `_reach`'s grid of u and the largest ratio of a step of a draw's value to the one before


def violation(met: loss.Metrics, limits: tuple, target: str):
    """Per-sample score (C,) of `loss.Metrics` (C,): log(metric / limit) of the target metric
    ("any": the largest over `limits`, ((name, limit), ...)); a metric without a limit scores
    log(metric). A diverged sample scores +inf (divergence is always a failure)."""
    lim = dict(limits)
    return loss.excess(met, lim if target == "any" else {target: lim.get(target, 1.0)})


class Setup(NamedTuple):
    """What one search evaluates: the study's static configuration and the arrays it runs on."""

    cfg: object
    plant: object
    draws: tuple
    n_steps: int
    skip: int
    params: rollout.Known  # compiled in: what no draw moves folds while tracing
    gains: hic.Gains
    weights: object
    limits: tuple
    target: str
    dim: int
    reach: tuple  # (dim,) the design search's bound on each |u_i|


def setup(scenario, st: study.Study, gains: hic.Gains, target: str = "any") -> Setup:
    """A search of study `st` against one gain set (leaves (6,)) for `target` ("any" or a metric)."""
    if target != "any" and target not in (*study.METRICS, *st.limits):
        raise ConfigError([("falsify", "--target", f"expected 'any' or one of {list(study.METRICS)} (or requirements, "
                                                   f"where the run has some), got {target!r}")])
    if target == "any" and not st.limits:
        raise ConfigError([(st.source, "limits", "--target any needs at least one limit; give one or name a metric")])
    dim = study.dims(st.draws, scenario.n_arms)
    if dim == 0:
        raise ConfigError([(st.source, "perturb", "expected at least one random perturbation to search over")])
    dt = rollout.float_dtype()
    edge = [study.from_normal(st.draws, jnp.full((dim,), k, dt), scenario.n_arms) for k in (-K_SIGMA, K_SIGMA)]
    for d in st.draws:  # from_normal is monotone in each z: the box's corners bound every value searched
        if any(bool(study.invalid([d], e)) for e in edge):
            vals = [np.asarray(e[d.name]).ravel().tolist()[:3] for e in edge]
            raise ConfigError([(st.source, f"perturb.{d.name}", f"at -{K_SIGMA:g} and +{K_SIGMA:g} standard deviations (the edges "
                                                                  f"of the search) it gives {vals[0]} and {vals[1]} in {np.dtype(dt)}; "
                                                                  "expected finite values inside its support (a smaller spread)")])
    cfg = dataclasses.replace(scenario.config, noise=st.noise)
    g = rollout.cast(gainsched.batched(gainsched.as_set(gains)))
    return Setup(cfg, scenario.plant, st.draws, rollout.n_steps_of(scenario, st.duration),
                 round(st.settle / scenario.config.dt), rollout.Known(scenario.params), g,
                 rollout.cast(jnp.full((6,), st.w_motion)), tuple(sorted(st.limits.items())), target, dim,
                 _reach(st.draws, scenario.n_arms, dt))


def reach_text(reach) -> str:
    """The design search's reach (n,) in words: |u_i| <= its largest, and how many axes have less."""
    r = np.asarray(reach, float)
    less = ", ".join(f"{k:g} on {int(np.sum(r == k))}" for k in np.unique(r)[::-1][1:])
    return f"|u_i| <= {r.max():g}" + (f" ({less} axes, whose support or float32 transform ends sooner)" if less else "")


def _reach(draws, n_arms: int, dt) -> tuple:
    """Each coordinate's bound in the design search: the first of `REACH` up to which its draw's
    values, on a grid of REACH_GRID at both signs, stay in their support and move smoothly: each
    step nonzero and at most REACH_JUMP times the one before (in float32 a uniform's CDF goes flat
    near u = 5.3, and there a truncated normal with a far bound jumps to it)."""
    grid = jnp.arange(0.0, REACH[0] + REACH_GRID / 2, REACH_GRID, dtype=dt)
    out = []
    for d in (d for d in draws if d.dist != "constant"):
        n = study.dims([d], n_arms)
        good = np.ones(grid.shape[0], bool)  # good[j]: the draw behaves on [0, grid[j]] at both signs
        for s in (-1.0, 1.0):
            vals = jax.vmap(lambda u: study.from_normal([d], jnp.full((n,), s * u, dt), n_arms))(grid)
            bad = np.asarray(jax.vmap(lambda v: study.invalid([d], v))(vals))
            x = np.concatenate([np.asarray(v, np.float64).reshape(grid.shape[0], -1) for v in jax.tree.leaves(vals)], 1)
            with np.errstate(invalid="ignore", over="ignore"):  # past an overflow: inf - inf, not smooth
                step = np.abs(np.diff(x, axis=0))
                smooth = np.all((step > 0) & (step[np.r_[0, :len(step) - 1]] * REACH_JUMP >= step), 1)
            good &= np.cumprod(~bad & np.r_[True, smooth]).astype(bool)
        top = float(np.asarray(grid)[good].max())
        out += [next((k for k in REACH if k <= top + 1e-6), max(top, REACH_GRID))] * n
    return tuple(out)


_STATIC = ("cfg", "draws", "n_steps", "skip", "params", "limits", "target", "impl")


@functools.partial(jax.jit, static_argnames=_STATIC)
def _score(cfg, plant, draws, n_steps, skip, params, gains, weights, limits, target, z, seeds, impl="xla"):
    keys = jax.vmap(jax.random.key)(seeds)
    _, m = mc.evaluate_z(cfg, plant, draws, n_steps, skip, params, gains, weights, z, keys, impl)
    m = loss.gain_set(m)
    return violation(m, limits, target), m


def _ascent(cfg, plant, draws, n_steps, skip, params, gains, weights, limits, target, y, seeds, squash=True):
    """(scores (R,), d score / dy (R, dim), z (R, dim)) of restarts y (z = K_SIGMA tanh y; `squash`
    False: z = y), jitted with the XLA options of a gradient through per-sample plants
    (`policy.plant_gradient_options`)."""
    return _ascent_jit(tuple(policy.plant_gradient_options().items()))(
        cfg, plant, draws, n_steps, skip, params, gains, weights, limits, target, y, seeds, squash)


@functools.cache
def _ascent_jit(options: tuple):
    return jax.jit(_ascent_step, static_argnames=_STATIC[:-1] + ("squash",), compiler_options=dict(options) or None)


def _ascent_step(cfg, plant, draws, n_steps, skip, params, gains, weights, limits, target, y, seeds, squash):
    z_of = (lambda y: K_SIGMA * jnp.tanh(y)) if squash else (lambda y: y)

    def total(y):
        keys = jax.vmap(jax.random.key)(seeds)
        _, m = mc.evaluate_z(cfg, plant, draws, n_steps, skip, params, gains, weights, z_of(y), keys, "xla", checkpoint=True)
        v = violation(loss.gain_set(m), limits, target)
        return jnp.sum(jnp.where(jnp.isfinite(v), v, 0.0)), v

    g, v = jax.grad(total, has_aux=True)(y)
    return v, jnp.where(jnp.isfinite(g), g, 0.0), z_of(y)


def score(s: Setup, z, seeds, impl: str = "xla", size: int = 0) -> tuple[np.ndarray, loss.Metrics]:
    """Scores (C,) and `loss.Metrics` (C,) of plants z (C, dim) with noise seeds (C,) (`jax.random.key(seed)`),
    evaluated as a batch of `size` (padded; one compiled program for every batch of a search)."""
    c = len(z)
    pad = max(size - c, 0)
    z = np.concatenate([np.asarray(z, np.float64), np.zeros((pad, s.dim))])
    seeds = np.concatenate([np.asarray(seeds), np.zeros(pad, int)])
    v, m = _score(s.cfg, s.plant, s.draws, s.n_steps, s.skip, s.params, s.gains, s.weights, s.limits, s.target,
                  jnp.asarray(z, rollout.float_dtype()), jnp.asarray(seeds, jnp.int32), impl)
    return np.asarray(v, np.float64)[:c], jax.tree.map(lambda x: np.asarray(x)[:c], m)


class Search(NamedTuple):
    """One method's search: the best score and its z (dim,) and noise seed, the best-so-far
    curve against rollouts, the rollouts to the first violation (None: none found), what it spent,
    and what ended it: "budget", or "diverged" (a rollout diverged: its score is +inf, the most
    any can score, so a worst-case search stops there), or for the design search "converged" or
    "stalled" (`reliability.Form.stopped`)."""

    method: str
    best: float
    z: np.ndarray
    seed: int
    rollouts: np.ndarray
    curve: np.ndarray
    first: int | None
    spent: int
    seconds: float
    stopped: str


class _Best:
    """Best-so-far bookkeeping of a search."""

    def __init__(self, dim):
        self.best, self.z, self.seed, self.first, self.n = -math.inf, np.zeros(dim), 0, None, 0
        self.rollouts, self.curve = [], []

    def add(self, v, z, seeds, limited: bool, batched: bool = False):
        """Scores v of a batch; `batched`: its members ran together (a gradient step, a
        generation), so a violation in it counts the whole batch's rollouts."""
        v = np.asarray(v, np.float64)
        if limited and self.first is None and np.any(v >= 0):
            self.first = self.n + (len(v) if batched else int(np.argmax(v >= 0)) + 1)
        w = np.where(np.isnan(v), -np.inf, v)
        if not batched:  # one rollout at a time: the curve steps at each sample that beats the best so far
            run = np.maximum.accumulate(np.concatenate([[self.best], w]))
            up = np.flatnonzero(run[1:] > run[:-1])
            self.rollouts.extend((self.n + up + 1).tolist())
            self.curve.extend(run[up + 1].tolist())
        i = int(np.argmax(w))
        if v[i] > self.best:
            self.best, self.z, self.seed = float(v[i]), np.asarray(z[i], np.float64), int(seeds[i])
        self.n += len(v)
        if not self.rollouts or self.rollouts[-1] != self.n:  # (a batch's last sample may have just set it)
            self.rollouts.append(self.n)
            self.curve.append(self.best)

    @property
    def done(self) -> bool:
        """A rollout scored +inf (it diverged): no later one can score higher."""
        return self.best == math.inf

    def result(self, method, t0):
        return Search(method, self.best, self.z, self.seed, np.asarray(self.rollouts), np.asarray(self.curve), self.first,
                      self.n, time.perf_counter() - t0, "diverged" if self.done else "budget")


def _limited(s: Setup) -> bool:
    return s.target == "any" or s.target in dict(s.limits)


def gradient(s: Setup, budget: int, restarts: int = RESTARTS, lr: float = LR, seed: int = 0, progress=None) -> Search:
    """Gradient ascent (Adam on y, z = K_SIGMA tanh y: `search.adam` without a set or step control,
    on minus the score) from `restarts` random starts in one batch, each with its own noise seed
    (seed + r), until `budget` rollouts (one per restart per step) or a rollout diverges."""
    t0, b = time.perf_counter(), _Best(s.dim)
    restarts = min(restarts, budget)
    z0 = np.asarray(jax.random.normal(jax.random.key(seed), (restarts, s.dim)), np.float64)
    y = jnp.asarray(np.arctanh(np.clip(z0 / K_SIGMA, -0.95, 0.95)), rollout.float_dtype())
    seeds = jnp.asarray((seed + streams.FALSIFY_RESTART + np.arange(restarts)) % streams.SEED_MOD, jnp.int32)
    adam = search.adam(None, lr, clip=None, control=False, compiled=False)  # op by op: optax.adam's own bits
    evaluations = max(1, budget // restarts)

    def objective(y, grad):
        v, g, z = _ascent(s.cfg, s.plant, s.draws, s.n_steps, s.skip, s.params, s.gains, s.weights, s.limits, s.target, y, seeds)
        return -np.asarray(v), -np.asarray(g), (v, z)

    def on_tell(before, after, y, j, aux):
        b.add(aux[0], aux[1], np.asarray(seeds), _limited(s), batched=True)
        if progress:
            progress(b.n, b.best)

    stop = lambda st: "diverged" if b.done else "budget" if b.n >= evaluations * restarts else None
    search.drive(adam, objective, adam.init(y), stop, on_tell)
    return b.result("gradient", t0)


def montecarlo(s: Setup, budget: int, seed: int = 0, chunk: int = 1024, impl: str = "xla", progress=None) -> Search:
    """Plain Monte Carlo: `budget` plants drawn from the study (z ~ N(0, I)), noise seeds
    seed + 1_000_000 + i, in batches of `chunk`, until `budget` or a batch with a divergence."""
    t0, b = time.perf_counter(), _Best(s.dim)
    key = jax.random.fold_in(jax.random.key(seed), streams.FALSIFY_MC_Z)
    for start in range(0, budget, chunk):
        c = min(chunk, budget - start)
        z = np.asarray(jax.random.normal(jax.random.fold_in(key, start // chunk), (c, s.dim)), np.float64)
        seeds = (seed + streams.FALSIFY_MC + start + np.arange(c)) % streams.SEED_MOD
        v, _ = score(s, z, seeds, impl, chunk)
        b.add(v, z, seeds, _limited(s))
        if progress:
            progress(b.n, b.best)
        if b.done:
            break
    return b.result("montecarlo", t0)


def cma(s: Setup, budget: int, seed: int = 0, popsize: int = 0, impl: str = "xla", progress=None) -> Search:
    """CMA-ES (`search.cma`) over z in [-K_SIGMA, K_SIGMA]^dim from z = 0, step 1, on minus the
    score (a divergence ranks best), a generation per batch, each candidate its own noise seed
    (seed + 2_000_000 + i), until `budget` rollouts or a generation with a divergence."""
    t0, b = time.perf_counter(), _Best(s.dim)
    es = search.cma(1.0, popsize, seed, box=(-K_SIGMA, K_SIGMA), nonfinite="first")
    state = es.init(np.zeros(s.dim))
    size = state.es.popsize

    def objective(z, grad):
        z = z[:budget - b.n]  # the last generation cut to the budget (not told)
        seeds = (seed + streams.FALSIFY_CMA + b.n + np.arange(len(z))) % streams.SEED_MOD
        v, _ = score(s, z, seeds, impl, size)
        return -v, None, (v, z, seeds)

    def on_tell(before, after, x, j, aux):
        b.add(*aux, _limited(s), batched=True)
        if progress and len(aux[1]) == size:
            progress(b.n, b.best)

    search.drive(es, objective, state, lambda st: None if b.n < budget and not b.done else "done", on_tell)
    return b.result("cma", t0)


class Design(NamedTuple):
    """A design-point search of a study (`design`): `search`, its `Search` (method "design"; best:
    the design point's score, z: the point u (dim,), curve: the nearest failure's |u| so far
    against rollouts, stopped: converged, stalled or budget), and `form`, the `reliability.Form`
    (beta, the distinct points, Phi(-beta), SORM; its evaluations are rollouts)."""

    search: Search
    form: reliability.Form


def design(s: Setup, budget: int = BUDGET["probable"], restarts: int = RESTARTS, seed: int = 0, sorm: bool = True,
           progress=None) -> Design:
    """FORM's design point of study setup `s` (`reliability.form` on its limit state, the score,
    and its exact gradient): `restarts` in one batch (the origin, then N(0, I) draws from key(seed) folded with
    FALSIFY_DESIGN_Z), each u_i within its reach, one noise seed for all (seed + FALSIFY_DESIGN:
    one limit state), on `budget` rollouts (one per restart per iteration)."""
    r = max(1, min(restarts, budget))
    lim = np.asarray(s.reach, np.float64)
    key = jax.random.fold_in(jax.random.key(seed), streams.FALSIFY_DESIGN_Z)
    u0 = np.clip(np.asarray(jax.random.normal(key, (r, s.dim)), np.float64), -lim, lim)
    u0[0] = 0.0
    noise = streams.wrap(seed + streams.FALSIFY_DESIGN)
    seeds = jnp.full((r,), noise, jnp.int32)

    def limit_state(x):
        v, g, _ = _ascent(s.cfg, s.plant, s.draws, s.n_steps, s.skip, s.params, s.gains, s.weights, s.limits, s.target,
                          jnp.asarray(x, rollout.float_dtype()), seeds, squash=False)
        return np.asarray(v, np.float64), np.asarray(g, np.float64)

    f = reliability.form(limit_state, u0, lim, budget, sorm, progress)
    return Design(Search("design", f.score, f.u, noise, f.evaluations, f.curve, f.first, f.spent, f.seconds, f.stopped), f)


def values_of(s: Setup, z, n_arms: int) -> dict:
    """The perturbation values {name: NumPy array} of a plant z (dim,)."""
    return {k: np.asarray(v, np.float64) for k, v in study.from_normal(s.draws, jnp.asarray(z, rollout.float_dtype()),
                                                                       n_arms).items()}


def worst_toml(scenario_path: str, st: study.Study, gains: hic.Gains, values: dict, seed: int, header: str) -> str:
    """A scenario TOML of the worst case: it extends the scenario, runs the study's duration,
    holds the gains (a schedule cannot be a scenario's: the file says to give it with --gains), the
    study metrics' settle and w_motion, and the perturbation values."""
    fmt = lambda x: repr(float(x)) if np.ndim(x) == 0 else "[" + ", ".join(fmt(v) for v in x) + "]"
    apply = {d.name: d.apply for d in st.draws}
    held = (["# the gains are a schedule: run this with `coopctl simulate ... --gains` of that schedule's file"]
            if gainsched.is_schedule(gains) else
            ["[gains]", *(f"{f} = {fmt(np.asarray(g, np.float64))}" for f, g in zip("MDK", gains))])
    lines = [*(f"# {h}" for h in header.splitlines()), f"extends = {_q(scenario_path)}", "",
             "[sim]", f"duration = {st.duration!r}", "", "[metrics]", f"settle = {st.settle!r}",
             f"w_motion = {st.w_motion!r}", "", *held, "", "[perturb]"]
    for name, v in values.items():
        val = fmt(v)
        lines.append(f"{name} = {val}" if apply[name] == "plant" else f"{name} = {{ value = {val}, apply = {_q(apply[name])} }}")
    return "\n".join(lines) + "\n"


def _q(s: str) -> str:
    return '"' + str(s).replace("\\", "\\\\").replace('"', '\\"') + '"'
