"""Searchers in optax's style, and the one loop that drives them.

A `Searcher` is a few functions over a NamedTuple state; a candidate is a row x (n,), and a lower
objective J is better (falsification minimises minus its violation):
- `init(x0) -> state`: nothing evaluated yet (x0: the start (n,), or starts (K, n));
- `ask(state) -> (x (P, n), state)`: the candidates to evaluate next;
- `tell(state, x, j (P,), g (P, n) or None) -> state`: their J (and gradient);
- `best(state) -> (x (k, n), j (k,))`: the points to keep;
- `steps(state) -> int`: iterations told (the evaluation of Adam's starts is none);
- `grad(state) -> bool or "gn"`: whether the candidates asked need a gradient ("gn": g is told as
  (gradient (P, n), Gauss-Newton matrix (P, n, n)));
- `save(state) -> {name: array}` and `restore(saved, x0, where) -> state`: the checkpoint, each
  field checked against the state that `init(x0)` builds (`ConfigError` naming it).

`drive` is the one loop. Built in: `adam` (projected, step-controlled multi-start Adam), `cma`
(the one pycma wrapper: its options and the non-finite fitness rule are written here once),
`cross_entropy` (the multilevel cross-entropy method: a proposal's mean, moved towards an event),
and `sequence` (one searcher, then another from its best points: the hybrid). Multi-start
Levenberg-Marquardt is `coopctl.lsq.lm`, beside the derivatives it needs. Restarts are the starts
axis of `adam` and `lsq.lm` (K starts in one batch), not a searcher of their own.
"""

from __future__ import annotations

import functools
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from coopctl.errors import ConfigError
from coopctl.feasible import Bounds, project, tangent


class Searcher(NamedTuple):
    """The functions of one search (see the module's docstring); `prefix` names its saved fields."""

    init: Callable
    ask: Callable
    tell: Callable
    best: Callable
    steps: Callable
    grad: Callable
    save: Callable
    restore: Callable
    prefix: str = ""


def drive(searcher: Searcher, objective, state, stop, on_tell=None):
    """Ask, evaluate and tell until `stop(state)` gives a reason; returns (state, reason).
    `objective(x (P, n), grad: bool) -> (J (P,), dJ/dx (P, n) or None, aux)` (J may be cut short
    of P: see `cma`); `on_tell(before, after, x, j, aux)` after each tell, `before` the state
    before the ask."""
    while (why := stop(state)) is None:
        x, asked = searcher.ask(state)
        j, g, aux = objective(x, searcher.grad(asked))
        told = searcher.tell(asked, x, j, g)
        if on_tell is not None:
            on_tell(state, told, x, j, aux)
        state = told
    return state, why


def top(x, j, k: int):
    """The k distinct points of lowest finite J, best first: (x (k', n), J (k',)), k' <= k
    (a non-finite J ranks last)."""
    order = np.argsort(np.where(np.isfinite(j), j, np.inf), kind="stable")
    picked = []
    for i in order:
        if not any(np.allclose(x[i], x[p], rtol=0, atol=1e-12) for p in picked):
            picked.append(i)
        if len(picked) == k:
            break
    return x[picked], j[picked]


def refuse(where: str, message: str):
    """The error of a checkpoint that does not fit the run resuming it."""
    return ConfigError([(where, "--resume", f"{message}; run without --resume to start afresh")])


def check_fields(saved: dict, like: dict, where: str) -> None:
    """Every field of `like` ({name: array}) is in `saved` with its shape and dtype."""
    for name, a in like.items():
        if name not in saved:
            raise refuse(where, f"the checkpoint has no field {name}")
        v, a = np.asarray(saved[name]), np.asarray(a)
        if v.shape != a.shape or v.dtype != a.dtype:
            raise refuse(where, f"checkpoint field {name}: expected {a.dtype} of shape {a.shape} for this run, "
                                f"got {v.dtype} of shape {v.shape}")


# -- projected, step-controlled multi-start Adam ----------------------------------------------------

class AdamState(NamedTuple):
    """Multi-start Adam: K points x (K, n) with their J (K,) and gradient (K, n) (None until the
    starts are told), optax state (leaves (K, ...)), step sizes lr (K,), counts of accepted and
    rejected steps (K,), each start's best point so far, best_x (K, n), best_j (K,), and the
    optax state of the steps asked and not yet told (`pending`)."""

    x: np.ndarray
    j: np.ndarray | None
    g: np.ndarray | None
    opt: object
    lr: np.ndarray
    accepted: np.ndarray
    rejected: np.ndarray
    best_x: np.ndarray
    best_j: np.ndarray | None
    pending: object = None


def adam_transform(clip: float | None = 1.0) -> optax.GradientTransformation:
    """The direction of a step (per start): Adam's scaled moments after clipping the gradient's
    norm (`clip` None: no clipping)."""
    if clip is None:
        return optax.scale_by_adam()
    return optax.chain(optax.clip_by_global_norm(clip), optax.scale_by_adam())


@functools.cache
def _adam_ops(clip, compiled: bool = True):
    """(init, update, keep) of `adam_transform(clip)` over a leading axis of starts; `compiled`:
    each one program (run eagerly, their few dozen small ops would each compile on the first
    step), else op by op (bit for bit `optax.adam`'s own eager update)."""
    tx = adam_transform(clip)
    keep = lambda ok, new, old: jax.tree.map(
        lambda a, b: jnp.where(jnp.reshape(ok, (-1,) + (1,) * (jnp.ndim(b) - 1)), a, b), new, old)
    ops = jax.vmap(tx.init), jax.vmap(tx.update), keep
    return tuple(jax.jit(f) for f in ops) if compiled else ops


def adam(b: Bounds | None, lr: float, *, clip: float | None = 1.0, lr_max: float = 0.1, grow: float = 1.2,
         shrink: float = 0.5, tol: float = 0.02, control: bool = True, compiled: bool = True) -> Searcher:
    """Multi-start Adam over rows x (K, n): x' = project(x - lr * Adam direction), Adam fed the
    projected gradient (`feasible.tangent`; `b` None: no set, no projection). With `control`, a
    start whose J at x' is not finite (or its gradient), or above (1 + tol) J, keeps x and its
    Adam state and shrinks its lr by `shrink`; one that improves takes x' and grows its lr by
    `grow`, up to lr_max; a rejected start's J never enters, so a run cannot end in NaN. Without
    it every step is taken at lr. The first ask is the starts themselves; each start's best
    point so far is kept beside it (`best`: all K, in start order)."""
    init_op, update, keep = _adam_ops(clip, compiled)

    def init(x0) -> AdamState:
        x = project(b, x0) if b is not None else np.asarray(x0)
        k = len(x)
        return AdamState(x, None, None, None, np.full(k, lr), np.zeros(k, int), np.zeros(k, int), x, None)

    def ask(s: AdamState):
        if s.j is None:
            return s.x, s
        g = np.where(np.isfinite(s.g), s.g, 0.0)
        if b is not None:
            g = tangent(b, s.x, g * b.active)
        upd, opt = update(jnp.asarray(g), s.opt)
        prop = s.x - s.lr[:, None].astype(s.x.dtype) * np.asarray(upd, s.x.dtype)
        return (project(b, prop) if b is not None else prop), s._replace(pending=opt)

    def tell(s: AdamState, x, j, g) -> AdamState:
        if s.j is None:
            return s._replace(j=j, g=g, opt=init_op(jnp.asarray(x)), best_x=x, best_j=np.where(np.isfinite(j), j, np.inf))
        if control:
            ref = np.where(np.isfinite(s.j), s.j, np.inf)  # a start at a non-finite J takes any finite step
            ok = np.isfinite(j) & np.all(np.isfinite(g), -1) & (j <= ref + tol * np.abs(np.where(np.isfinite(ref), ref, 0)))
            opt, new_lr = keep(ok, s.pending, s.opt), np.where(ok, np.minimum(s.lr * grow, lr_max), s.lr * shrink)
        else:
            ok, opt, new_lr = np.ones(len(x), bool), s.pending, s.lr
        better = ok & (j < s.best_j)
        return AdamState(np.where(ok[:, None], x, s.x), np.where(ok, j, s.j), np.where(ok[:, None], g, s.g), opt, new_lr,
                         s.accepted + ok, s.rejected + ~ok, np.where(better[:, None], x, s.best_x),
                         np.where(better, j, s.best_j))

    def save(s: AdamState) -> dict:
        if s.j is None:
            return {}
        fields = ("x", "j", "g", "lr", "accepted", "rejected", "best_x", "best_j")
        return {f"adam_{f}": getattr(s, f) for f in fields} | {
            f"adam_opt_{k}": np.asarray(v) for k, v in enumerate(jax.tree.leaves(s.opt))}

    def restore(saved: dict, x0, where: str) -> AdamState:
        like = init(x0)
        like = tell(like, like.x, np.zeros(len(like.x)), np.zeros_like(like.x))
        check_fields(saved, save(like), where)
        steps = saved["adam_accepted"] + saved["adam_rejected"]
        if np.any(saved["adam_accepted"] < 0) or np.any(saved["adam_rejected"] < 0) or np.any(steps != steps[0]):
            raise refuse(where, "checkpoint fields adam_accepted/adam_rejected: expected counts >= 0, "
                                "the same number of steps for every start")
        if not (np.all(np.isfinite(saved["adam_x"])) and np.all(saved["adam_lr"] > 0)):
            raise refuse(where, "checkpoint fields adam_x/adam_lr: expected finite points and step sizes > 0")
        tree = jax.tree.structure(like.opt)
        opt = jax.tree.unflatten(tree, [jnp.asarray(saved[f"adam_opt_{i}"]) for i in range(tree.num_leaves)])
        return AdamState(*(saved[f"adam_{f}"] for f in ("x", "j", "g")), opt,
                         *(saved[f"adam_{f}"] for f in ("lr", "accepted", "rejected", "best_x", "best_j")))

    steps = lambda s: 0 if s.j is None else int(s.accepted[0] + s.rejected[0])
    return Searcher(init, ask, tell, lambda s: (s.best_x, s.best_j), steps, lambda s: True, save, restore, "adam_")


# -- CMA-ES (pycma) ---------------------------------------------------------------------------------

class CMAState(NamedTuple):
    """CMA-ES from x0 (n,): the live pycma strategy `es` (never saved: a restore replays `f`), the fitness
    told each generation f (G, P) (the replay log), the raw candidates last asked (P, m), the
    `keep` best distinct points evaluated top_x (k, n) with J top_j (k,), and (`means`) the
    distribution's mean as a feasible point before each generation and after the last, (G + 1, n)."""

    x0: np.ndarray
    es: object
    f: np.ndarray
    last: np.ndarray | None
    top_x: np.ndarray
    top_j: np.ndarray
    means: np.ndarray | None


def fitness(j, nonfinite: str = "last") -> np.ndarray:
    """What CMA-ES ranks for J (P,): a non-finite J becomes 10 times the largest finite J and
    ranks last ("last": a diverged gain set is the worst), or minus 10 times the largest finite
    |J| and ranks first ("first": falsification, J = -violation: a diverged plant is the worst
    case); 1e30 (or -1e30) where none is finite."""
    fin = np.isfinite(j)
    if nonfinite == "last":
        big = 10 * np.nanmax(np.where(fin, j, np.nan)) if fin.any() else 1e30
        return np.where(fin, j, big)
    big = 10 * np.nanmax(np.abs(np.where(fin, j, np.nan))) if fin.any() else 1e30
    return np.where(fin, j, -big)


def cma_options(box: tuple, popsize: int, seed: int, diagonal: bool = False) -> dict:
    """pycma's options: the box (lo, hi), samples from an explicit NumPy generator (no global state), no
    stopping rule of its own (the caller stops), `popsize` (0: pycma's default), `diagonal`: sep-CMA-ES."""
    rng = np.random.default_rng(seed)
    opts = {"bounds": [box[0], box[1]], "verbose": -9, "randn": lambda *shape: rng.standard_normal(shape),
            "tolfun": 0, "tolx": 0, "tolfunhist": 0, "tolflatfitness": 10 ** 9, "tolstagnation": 10 ** 9}
    if popsize:
        opts["popsize"] = popsize
    if diagonal:
        opts["CMA_diagonal"] = True
    return opts


def cma(sigma: float, popsize: int, seed: int, *, b: Bounds | None = None, box: tuple | None = None, keep: int = 1,
        means: bool = False, nonfinite: str = "last", diagonal: bool = False) -> Searcher:
    """CMA-ES from x0 (n,) with step `sigma`, a generation of `popsize` per ask. With a feasible
    set `b`, it searches the tuned entries (`b.active`) in pycma's box [b.lo, b.hi], and each
    generation's candidates are projected onto `b` and ranked by J there plus the squared distance
    the projection moved them (so the search stays inside); else it searches x in `box` (lo, hi).
    Non-finite J ranks by `fitness(j, nonfinite)`. `best` gives the `keep` best distinct points
    evaluated; `means` (with `b`) keeps the distribution's means too. A generation told fewer J
    than it asked (a budget cut it short) is not told to pycma; `diagonal`: sep-CMA-ES."""
    def embed(x0, raw):
        if b is None:
            return raw
        x = np.repeat(np.asarray(x0, np.float64)[None], len(raw), 0)
        x[:, b.active] = raw
        return project(b, x)

    def init(x0) -> CMAState:
        import cma as pycma

        x0 = np.asarray(x0, np.float64)
        if b is not None and np.any(b.hi[b.active] <= b.lo[b.active]):
            raise ConfigError([("tune", "box", "CMA-ES needs room: expected a box factor > 1")])
        lo_hi = (b.lo[b.active].tolist(), b.hi[b.active].tolist()) if b is not None else box
        es = pycma.CMAEvolutionStrategy(x0[b.active] if b is not None else x0, sigma, cma_options(lo_hi, popsize, seed, diagonal))
        return CMAState(x0, es, np.zeros((0, es.popsize)), None, x0[None], np.asarray([np.inf]), x0[None] if means else None)

    def ask(s: CMAState):
        raw = np.asarray(s.es.ask())
        return embed(s.x0, raw), s._replace(last=raw)

    def tell(s: CMAState, x, j, g=None) -> CMAState:
        if len(j) < len(s.last):
            return s
        f = fitness(j, nonfinite)
        if b is not None:
            f = f + np.sum((x[:, b.active] - s.last) ** 2, -1)
        s.es.tell(list(s.last), list(np.asarray(f, np.float64)))
        tx, tj = top(np.concatenate([s.top_x, x]), np.concatenate([s.top_j, j]), keep)
        m = s.means
        if means:
            mean = s.x0.copy()
            mean[b.active] = s.es.result.xfavorite  # the mean as pycma maps its samples into the box, projected like them
            m = np.concatenate([s.means, project(b, mean)[None]])
        return s._replace(f=np.concatenate([s.f, np.asarray(f, np.float64)[None]]), top_x=tx, top_j=tj, means=m)

    def save(s: CMAState) -> dict:
        out = {"cma_f": s.f, "cma_last": s.last, "cma_top_x": s.top_x, "cma_top_j": s.top_j}
        return out | ({"cma_means": s.means} if means else {})

    def restore(saved: dict, x0, where: str) -> CMAState:
        s = init(x0)
        f = np.asarray(saved.get("cma_f", np.zeros((0, 0))))
        n_top = len(np.asarray(saved.get("cma_top_x", ())))
        if f.ndim != 2 or len(f) < 1 or not 1 <= n_top <= keep:
            raise refuse(where, f"checkpoint fields cma_f/cma_top_x: expected (G >= 1, {s.es.popsize}) fitness values "
                                f"and 1 to {keep} points, got shapes {f.shape} and {n_top}")
        g, m = len(f), int(b.active.sum()) if b is not None else len(np.asarray(x0).ravel())
        like = {"cma_f": np.zeros((g, s.es.popsize)), "cma_last": np.zeros((s.es.popsize, m)),
                "cma_top_x": np.zeros((n_top, s.top_x.shape[1])), "cma_top_j": np.zeros(n_top)}
        check_fields(saved, like | ({"cma_means": np.zeros((g + 1, s.top_x.shape[1]))} if means else {}), where)
        raw = None
        for f_g in f:  # replay the saved generations: the same draws, told the same fitness
            raw = np.asarray(s.es.ask())
            s.es.tell(list(raw), list(np.asarray(f_g, np.float64)))
        if not np.allclose(raw, saved["cma_last"], rtol=0, atol=1e-12):
            raise ConfigError([(where, "--resume", "the saved CMA-ES generations do not replay; run without --resume")])
        return s._replace(f=f, last=raw, top_x=saved["cma_top_x"], top_j=saved["cma_top_j"],
                          means=saved["cma_means"] if means else None)

    return Searcher(init, ask, tell, lambda s: (s.top_x, s.top_j), lambda s: len(s.f), lambda s: False, save, restore,
                    "cma_")


# -- the cross-entropy method ----------------------------------------------------------------------

MIN_ELITE = 10  # the fewest samples a cross-entropy stage's elite takes


class CEState(NamedTuple):
    """Multilevel cross-entropy: the proposal's mean shift (dim,) in standard normal space and,
    for each stage told (k,), its level, its failures and |shift| after it."""

    shift: np.ndarray
    level: np.ndarray
    failures: np.ndarray
    norm: np.ndarray


class Draws(NamedTuple):
    """A stage's samples, as told to `cross_entropy`: z (n, dim) drawn from the proposal asked,
    log w = log N(z; 0, I) - log q(z) (n,), and their scores (n,) (>= 0: the event happened)."""

    z: np.ndarray
    log_w: np.ndarray
    score: np.ndarray


def cross_entropy(dim: int, rho: float = 0.1, stages: int = 10) -> Searcher:
    """The multilevel cross-entropy method over a mean shift (dim,). `ask` gives (shift, stage),
    the proposal whose samples the objective draws, scores and returns as `Draws` (J's place in
    `drive`). `tell` takes as elite the samples whose score is at least min(0, its 1 - rho
    quantile) (at least `MIN_ELITE`: the 3-standard-error rule below needs the elite's spread,
    and an elite of 1 or 2 at n = 10 moved the shift by a whole draw, |z| = 4.4 on a 17 % event),
    and moves the shift to their likelihood-weighted mean z, keeping only the entries more than
    3 standard errors from 0 (the rest are noise of a finite elite, which would only spread the
    weights). `ce_stop` ends it at the stage whose level reaches 0 (then the elite are the
    events) or after `stages`. `best`: (shift (1, dim), minus the last level (1,); inf before any)."""

    def init(x0=None) -> CEState:
        shift = np.zeros(dim) if x0 is None else np.asarray(x0, np.float64).reshape(dim)
        return CEState(shift, np.zeros(0), np.zeros(0, np.int64), np.zeros(0))

    def tell(s: CEState, x, d: Draws, g=None) -> CEState:
        sc = np.asarray(d.score, np.float64)
        sc = np.where(np.isnan(sc), np.inf, sc)  # a score that could not be computed: as far past as can be
        level = min(0.0, float(np.quantile(sc, 1 - max(rho, min(1.0, MIN_ELITE / len(sc))))))
        elite = sc >= level
        lw = np.asarray(d.log_w, np.float64)
        w = np.exp(lw - np.max(lw[elite]))[elite]
        w = w / np.sum(w)
        ze = np.asarray(d.z, np.float64)[elite]
        mean = w @ ze
        se = np.sqrt(np.maximum(w @ (ze - mean) ** 2, 0) * np.sum(w * w))  # of the weighted mean, per entry
        shift = np.where(np.abs(mean) > 3 * se, mean, 0.0)  # entries the elite do not move are noise: keep them 0
        return CEState(shift, np.append(s.level, level), np.append(s.failures, int(np.sum(sc >= 0))),
                       np.append(s.norm, float(np.linalg.norm(shift))))

    def save(s: CEState) -> dict:
        return {f"ce_{f}": np.asarray(v) for f, v in s._asdict().items()}

    def restore(saved: dict, x0, where: str) -> CEState:
        first = init(x0)
        if "ce_level" not in saved:
            raise refuse(where, "the checkpoint has no field ce_level")
        k = np.shape(saved["ce_level"])[0] if np.ndim(saved["ce_level"]) == 1 else -1
        if not 0 <= k <= stages:
            raise refuse(where, f"checkpoint field ce_level: expected at most {stages} stages (k,), "
                                f"got shape {np.shape(saved['ce_level'])}")
        check_fields(saved, save(CEState(first.shift, np.zeros(k), np.zeros(k, np.int64), np.zeros(k))), where)
        s = CEState(*(np.asarray(saved[f"ce_{f}"]) for f in CEState._fields))
        one = lambda what: refuse(where, f"checkpoint field ce_{what}")
        if not np.all(np.isfinite(s.shift)) or (k == 0 and not np.array_equal(s.shift, first.shift)):
            raise one("shift: expected finite numbers, the start's before any stage")
        if not (np.all(np.isfinite(s.level) & (s.level <= 0)) and not np.any(s.level[:-1] == 0)):
            raise one("level: expected finite levels <= 0, 0 only at the last stage")
        if np.any(s.failures < 0) or (k and s.level[-1] == 0 and s.failures[-1] < 1):
            raise one("failures: expected counts >= 0, and a failure at a stage whose level is 0")
        if not np.all(np.isfinite(s.norm) & (s.norm >= 0)) or (k and s.norm[-1] != np.linalg.norm(s.shift)):
            raise one("norm: expected |shift| after each stage, the last one the shift's")
        return s

    best = lambda s: (s.shift[None], -s.level[-1:] if len(s.level) else np.array([np.inf]))
    return Searcher(init, lambda s: ((s.shift, len(s.level)), s), tell, best,
                    lambda s: len(s.level), lambda s: False, save, restore, "ce_")


def ce_stop(stages: int):
    """`drive`'s stop for `cross_entropy`: "reached" once a stage's level is 0, "stages" after `stages`."""
    return lambda s: "reached" if len(s.level) and s.level[-1] >= 0 else "stages" if len(s.level) >= stages else None


def ce_log(s: CEState) -> list[dict]:
    """[{stage, level, failures, shift_norm}] of the stages told (the log a study saves)."""
    return [dict(stage=i, level=float(lv), failures=int(f), shift_norm=float(n))
            for i, (lv, f, n) in enumerate(zip(s.level, s.failures, s.norm))]


# -- composition ------------------------------------------------------------------------------------

class SequenceState(NamedTuple):
    """The first searcher's state, and the second's (None until the handoff)."""

    first: object
    second: object = None


def sequence(first: Searcher, second: Searcher, n: int) -> Searcher:
    """`first` for n iterations, then `second` from first's best points (`best`)."""

    def ask(s: SequenceState):
        if s.second is None and first.steps(s.first) < n:
            x, f = first.ask(s.first)
            return x, s._replace(first=f)
        x, sec = second.ask(s.second if s.second is not None else second.init(first.best(s.first)[0]))
        return x, s._replace(second=sec)

    def tell(s: SequenceState, x, j, g) -> SequenceState:
        if s.second is None:
            return s._replace(first=first.tell(s.first, x, j, g))
        return s._replace(second=second.tell(s.second, x, j, g))

    def restore(saved: dict, x0, where: str) -> SequenceState:
        f = first.restore(saved, x0, where)
        if not any(k.startswith(second.prefix) for k in saved):
            return SequenceState(f)
        if first.steps(f) != n:
            raise refuse(where, f"the checkpoint has {second.prefix}* fields after {first.steps(f)} of the first "
                                f"search's {n} iterations")
        return SequenceState(f, second.restore(saved, first.best(f)[0], where))

    active = lambda s: (second, s.second) if s.second is not None else (first, s.first)
    return Searcher(lambda x0: SequenceState(first.init(x0)), ask, tell,
                    lambda s: (lambda sr, st: sr.best(st))(*active(s)),
                    lambda s: first.steps(s.first) + (second.steps(s.second) if s.second is not None else 0),
                    lambda s: second.grad(s.second) if s.second is not None else first.grad(s.first),
                    lambda s: first.save(s.first) | (second.save(s.second) if s.second is not None else {}),
                    restore)
