"""The objective as least squares: J's gradient and Gauss-Newton matrix in the log-gains, from
forward-mode sensitivities carried along the scan. Nothing of the trajectory is stored.

J is a sum of two RMS terms (`loss`): f_k = sqrt(S_k / c_k), k = force axes and weighted motion
axes, S_k the sum of the squared residuals r over steps and axes, c_k their count. Each step
carries the tangents dr of its residuals along n directions of the log-gains (one `jax.jvp`
per direction, `vmap`ped: the primal step is computed once), and the scan sums
g_k = sum r dr (n) and A_k = sum dr dr^T (n, n). Then

    grad f_k = g_k / (c_k f_k),        H_k = A_k / (c_k f_k) - grad f_k grad f_k^T / f_k,

the exact gradient and the Gauss-Newton matrix of the RMS itself, its own curvature kept (not
of a squared surrogate). H_k is positive semi-definite: (v^T g_k)^2 <= |A_k^1/2 v|^2 S_k.

A sample steps through the one guard (`loss.guard`): once diverged its state, sums and tangents
stop where they were, and its result code says why.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from coopctl import engine, gainsched, hic, kernel, loss, policy, problem as pb, rollout
from coopctl import linalg as la
from coopctl.errors import ConfigError
from coopctl.feasible import Bounds, newton_step, project
from coopctl.search import Searcher, check_fields, refuse


class Sums(NamedTuple):
    """Per sample and RMS term (force, motion): g (2, n) = sum r dr, a (2, n, n) = sum dr dr^T."""

    g: jax.Array
    a: jax.Array


class Derivatives(NamedTuple):
    """J's gradient (..., n) and Gauss-Newton matrix (..., n, n) in the log-gains x = (log M,
    log D, log K) of `problem.flat` (zero outside the directions taken)."""

    grad: np.ndarray
    gn: np.ndarray


def _residual_sums(selection, res, dres, won):
    """This step's (g (2, n), a (2, n, n)) of the residuals `res` (force 6, motion 6) and their
    tangents `dres` ((n,) each); an axis the step's selection (6) rules out while tracing is skipped."""
    gs, as_ = [], []
    for k, (r, dr) in enumerate(zip(res, dres)):
        g = a = 0.0
        for j in range(6):
            sel = selection[j]
            if la.known(sel) and (float(sel) > 0.5) == (k == 0):  # a motion axis of the force term, or back
                continue
            g = g + r[j] * dr[j]
            a = a + dr[j][:, None] * dr[j][None, :]
        n = dres[0][0].shape[0]
        gs.append(jnp.broadcast_to(g, (n,)))
        as_.append(jnp.broadcast_to(a, (n, n)))
    return la.mul(won, jnp.stack(gs)), la.mul(won, jnp.stack(as_))


def gain_tangents(gains, dirs):
    """d gains / d log-gains along `dirs` (n, 3N), x = `problem.flat`'s order: gains (tuple form,
    constants or a schedule's knots) of (n,)-leading tangents, one a direction."""
    kn = [jnp.stack([jnp.asarray(v) for v in third], -1) for third in gainsched.knots(gains)]  # (..., 6) each
    dg = dirs * jnp.concatenate([v.reshape(-1) for v in kn])
    n, size = dirs.shape[0], kn[0].size
    thirds = [dg[:, i * size:(i + 1) * size].reshape((n,) + kn[0].shape) for i in range(3)]
    return gainsched.with_knots(gains, hic.Gains(*(tuple(t[..., j] for j in range(6)) for t in thirds)))


def tangent_step(cfg, plant, p, gains, dgains, weights, skip: int, held, carry):
    """One guarded step (`loss.guard`) of one sample that also carries the tangents of its state's
    floats along the directions of `dgains` (`gain_tangents`), and adds to the `Sums`. Tuple form;
    `carry` is (state, `loss.Acc`, tangents (a leaf (n,) + the state leaf's shape, its dtype), `Sums`)."""
    s, acc, ds, sums = carry
    leaves, tree = jax.tree.flatten(s)
    mask = kernel.float_mask([jnp.result_type(x) for x in leaves])

    def f(x, g):
        s2, row = rollout.step(cfg, plant, p, g, jax.tree.unflatten(tree, kernel.with_floats(leaves, x, mask)), held)
        res = loss.residuals(weights, row)
        return (kernel.floats(jax.tree.leaves(s2), mask), res[:2]), (s2, row, res)

    (_, res), (ds2, dres), (s2, row, full) = jax.vmap(lambda dx, dgi: jax.jvp(
        f, (kernel.floats(leaves, mask), gains), (dx, dgi), has_aux=True), out_axes=(None, 0, None))(ds, dgains)
    on = True if not skip else s.step >= skip
    acc2 = loss.add(acc, weights, row, on, full)
    won = 1.0 if on is True else jnp.where(on, 1.0, 0.0)
    g, a = _residual_sums(row.selection, res, dres, won)
    st, acc3, stop = loss.guard(p, (s, acc), (s2, acc2))
    return st, acc3, loss.hold(stop, ds2, ds), loss.hold(stop, Sums(sums.g + g, sums.a + a), sums)


def finish(acc: loss.Acc, sums: Sums, plan):
    """(`loss.Metrics`, dJ/dx (n,), Gauss-Newton matrix (n, n)) of one sample's sums."""
    m = loss.finish(acc, plan)
    steps = jnp.maximum(acc.steps, 1).astype(acc.force_sq.dtype)
    c = steps * jnp.stack(loss.counts(plan)).astype(steps.dtype)
    f = jnp.sqrt(jnp.stack([acc.force_sq, acc.motion_sq]) / c)
    pos = f > 0
    inv = jnp.where(pos, 1.0 / jnp.where(pos, c * f, 1.0), 0.0)  # a term of zero residuals adds nothing
    grad = sums.g * inv[:, None]
    h = sums.a * inv[:, None, None] - grad[:, :, None] * grad[:, None, :] * jnp.where(pos, 1.0 / jnp.where(pos, f, 1.0),
                                                                                        0.0)[:, None, None]
    return m, jnp.sum(grad, 0), jnp.sum(h, 0)


@functools.cache
def _compiled():
    """`_derivatives` jitted with `policy.tangent_options`."""
    return jax.jit(_derivatives, static_argnames=("cfg", "const", "n_steps", "skip", "active", "size"),
                   compiler_options=policy.tangent_options() or None)


def _derivatives(cfg, plant, const, gains, keys, *, n_steps, skip, active, size):
    dtype = rollout.float_dtype()
    p, w = const.scene
    plan = rollout.cast(const.params.plan)
    dirs = jnp.asarray(np.eye(size)[list(active)], dtype)

    def one(gi, key):
        s, acc = kernel.start(plant, p, dtype, gi)
        n, dgi = len(active), gain_tangents(gi, dirs)
        mask = kernel.float_mask([x.dtype for x in jax.tree.leaves(s)])
        start = lambda g: kernel.floats(jax.tree.leaves(rollout.init(plant, p, dtype, g)), mask)
        ds = jax.vmap(lambda d: jax.jvp(start, (gi,), (d,))[1])(dgi)  # a schedule's filter starts at its knots
        carry = (s, acc, ds, Sums(jnp.zeros((2, n), dtype), jnp.zeros((2, n, n), dtype)))
        step = functools.partial(tangent_step, cfg, plant, p, gi, dgi, w, skip)  # once, not a step
        _, acc, _, sums = kernel.run(cfg, plant, p, gi, w, key, carry, n_steps, skip=skip, advance=step)
        return finish(acc, sums, plan)

    return jax.vmap(one)(gainsched.split(gains), keys)


def derivatives(scenario, gains, keys, active, *, duration=None, weights=None, skip: int = 0):
    """Per-sample (`loss.Metrics` (B, S), dJ/dx (B, S, n), Gauss-Newton matrix (B, S, n, n)) of gains
    ({C}): constants with leaves (B, 6) (n = 18) or a `gainsched.Schedule` with leaves (B, P, K, 6)
    (n = 18 P K), over the seeds `keys` (S,), on the XLA driver with the scenario's plant compiled
    in (`kernel.Const`); x the log-gains (`problem.flat`), `active` (n,) bool the directions taken
    (the rest: zero). Every gain set sees the same seeds, as `engine.metrics`. The cost grows with
    the directions: each step carries a tangent a direction and an (n, n) sum a sample."""
    size = len(np.asarray(active))
    active = tuple(int(i) for i in np.flatnonzero(np.asarray(active, bool)))
    if not active:
        raise ConfigError([("tune", "active", "expected at least one tuned gain")])
    n = rollout.n_steps_of(scenario, duration)
    cfg = scenario.config
    kernel.check(cfg, scenario.plant, "xla")
    gains = rollout.cast(gains if gainsched.is_schedule(gains) else hic.Gains(*gains))
    want = 3 * np.size(gainsched.knots(gains).M[0])
    if want != size:
        raise ConfigError([("tune", "active", f"expected {want} entries, one a log-gain, got {size}")])
    b, s = gainsched.batch_shape(gains)[0], keys.shape[0]
    flat, ks = engine.cross(gains, keys)
    const = kernel.Const(scenario.params, engine.weights_of(scenario, weights))
    m, g, h = _compiled()(cfg, scenario.plant, const, flat, ks, n_steps=n, skip=skip, active=active, size=size)
    idx = np.asarray(active)
    full_g = jnp.zeros((b * s, size), g.dtype).at[:, idx].set(g)
    full_h = jnp.zeros((b * s, size, size), h.dtype).at[:, idx[:, None], idx[None, :]].set(h)
    return (loss.shaped(m, (b, s)), full_g.reshape(b, s, size), full_h.reshape(b, s, size, size))


def mean(m: loss.Metrics, grad, gn):
    """J (B,) and its `Derivatives` as the mean over the seeds (last axis of `m`), NaN where any seed
    diverged (`problem.strict_j`: a search must not be rewarded for making seeds diverge)."""
    j = pb.strict_j(pb.Settings(), np.mean(np.asarray(m.objective, np.float64), -1), np.asarray(m.diverged), np)
    return j, Derivatives(np.mean(np.asarray(grad, np.float64), 1), np.mean(np.asarray(gn, np.float64), 1))


def check(settings, robust: bool = False) -> None:
    """Least squares serves the mean of J (a sum of RMS terms) on the scenario's plant; else
    `ConfigError` naming the option (`robust`: per-sample plants, `tune --study`)."""
    if robust:
        raise ConfigError([("tune", "--study", "lm tunes on the scenario's plant; robust tuning keeps --method adam "
                                               "or cma")])
    if settings.objective != "mean":
        raise ConfigError([("tune", "--objective", "lm tunes the mean of J (a sum of RMS terms), not a failure rate; "
                                                   "use --method adam or cma")])
    if settings.alpha:
        raise ConfigError([("tune", "--alpha", f"lm tunes the mean of J (a sum of RMS terms), not its CVaR "
                                               f"(--alpha {settings.alpha:g}); use --method adam or cma, or --alpha 0")])


def function(problem, active):
    """x (K, n) -> (J (K,), `Derivatives`) as NumPy for a tuning `problem` (`problem.Problem`, its
    seeds, weights, horizon and settle; `check`ed): the strict mean J (`mean`) and its derivatives in
    the log-gains x of the scenario's gains (constants, or the schedule tune starts from), `active`
    (n,) the tuned entries."""
    check(problem.settings, problem.plants is not None)
    sc, st = problem.scenario, problem.settings
    sel, template = sc.params.plan.selection, rollout.cast(sc.gains)

    def f(x):
        gains = pb.decode(pb.unflat(np.asarray(x)), sel, template)
        return mean(*derivatives(sc, gains, problem.keys, active, duration=st.duration, weights=problem.weights,
                                 skip=st.skip))

    return f


# -- Levenberg-Marquardt ----------------------------------------------------------------------------

class LMState(NamedTuple):
    """Multi-start Levenberg-Marquardt: K points x (K, n) with their J (K,), gradient g (K, n) and
    Gauss-Newton matrix h (K, n, n) (None until the starts are told), damping lam (K,) and its
    growth nu (K,), counts of accepted and rejected steps (K,), each start's best point so far,
    best_x (K, n), best_j (K,), `stale` (K,): the starts whose g and h are not yet x's (a step just
    taken), and the reductions of J predicted for the steps asked (`pending`; None: derivatives)."""

    x: np.ndarray
    j: np.ndarray | None
    g: np.ndarray | None
    h: np.ndarray | None
    lam: np.ndarray
    nu: np.ndarray
    accepted: np.ndarray
    rejected: np.ndarray
    best_x: np.ndarray
    best_j: np.ndarray | None
    stale: np.ndarray | None = None
    pending: np.ndarray | None = None


def lm_step(b: Bounds, x, g, h, lam: float, trust: float):
    """The damped Gauss-Newton step (n,) of one start at x (n,) (`feasible.newton_step`): minimise
    g . d + d^T (h + lam diag(h)) d / 2 (Marquardt's scaling, the diagonal floored at 1e-9 of its
    largest entry) with x + d inside `b` and no entry moving more than `trust` (a factor e^trust
    in a gain)."""
    diag = np.diag(h)
    floor = 1e-9 * max(float(np.max(np.abs(diag))), 1e-300)
    return newton_step(b, x, g, h + lam * np.diag(np.maximum(diag, floor)), trust)


def lm(b: Bounds, damping: float, trust: float, *, lam_min: float = 1e-9, lam_max: float = 1e9) -> Searcher:
    """Multi-start Levenberg-Marquardt over rows x (K, n) (Nielsen's damping rule): from x, the step
    `lm_step` inside `b`, asked for its J alone (`grad` False); a start whose J there is finite and
    lower takes it, relaxes its damping by max(1/3, 1 - (2 rho - 1)^3) (rho: the actual reduction
    over the model's) and asks for the derivatives there next (`grad` "gn"); else it keeps x and
    multiplies its damping by nu, doubled each rejection in a row. A rejected step costs a forward,
    and its J never enters: a run cannot end in NaN. The first ask: the starts, with derivatives,
    at damping `damping`; each start's best point is kept (`best`: all K, in start order)."""

    def init(x0) -> LMState:
        x = project(b, x0)
        k = len(x)
        return LMState(x, None, None, None, np.full(k, float(damping)), np.full(k, 2.0), np.zeros(k, int),
                       np.zeros(k, int), x, None)

    def ask(s: LMState):
        if s.j is None or np.any(s.stale):
            return s.x, s._replace(pending=None)
        prop = project(b, s.x + np.stack([lm_step(b, s.x[k], s.g[k], s.h[k], s.lam[k], trust) for k in range(len(s.x))]))
        d = prop - s.x
        pred = -(np.einsum("ki,ki->k", s.g, d) + 0.5 * np.einsum("ki,kij,kj->k", d, s.h, d))
        return prop, s._replace(pending=pred)

    def tell(s: LMState, x, j, derivs) -> LMState:
        if s.pending is None:  # derivatives: at the starts, or where a step was just taken
            g, h = (np.asarray(v, np.float64) for v in derivs)
            if s.j is None:
                return s._replace(j=j, g=g, h=h, best_x=x, best_j=np.where(np.isfinite(j), j, np.inf),
                                  stale=np.zeros(len(x), bool))
            ok = s.stale & np.all(np.isfinite(g), -1) & np.all(np.isfinite(h), (-2, -1))  # else: the last ones
            keep = lambda new, old: np.where(ok.reshape((-1,) + (1,) * (np.ndim(old) - 1)), new, old)
            return s._replace(g=keep(g, s.g), h=keep(h, s.h), stale=np.zeros(len(x), bool))
        ref = np.where(np.isfinite(s.j), s.j, np.inf)  # a start at a non-finite J takes any finite step
        ok = np.isfinite(j) & (j < ref)
        rho = np.where(ok & np.isfinite(ref), (ref - np.where(ok, j, 0.0)) / np.maximum(s.pending, 1e-300), 1.0)
        lam = np.where(ok, s.lam * np.maximum(1 / 3, 1 - (2 * np.minimum(rho, 1.0) - 1) ** 3), s.lam * s.nu)
        better = ok & (j < s.best_j)
        return s._replace(x=np.where(ok[:, None], x, s.x), j=np.where(ok, j, s.j), lam=np.clip(lam, lam_min, lam_max),
                          nu=np.where(ok, 2.0, s.nu * 2), accepted=s.accepted + ok, rejected=s.rejected + ~ok,
                          best_x=np.where(better[:, None], x, s.best_x), best_j=np.where(better, j, s.best_j),
                          stale=ok, pending=None)

    fields = ("x", "j", "g", "h", "lam", "nu", "accepted", "rejected", "best_x", "best_j", "stale")

    def save(s: LMState) -> dict:
        return {} if s.j is None else {f"lm_{f}": np.asarray(getattr(s, f)) for f in fields}

    def restore(saved: dict, x0, where: str) -> LMState:
        like = init(x0)
        k, n = like.x.shape
        like = tell(like, like.x, np.zeros(k), (np.zeros((k, n)), np.zeros((k, n, n))))
        check_fields(saved, save(like), where)
        steps = saved["lm_accepted"] + saved["lm_rejected"]
        if np.any(saved["lm_accepted"] < 0) or np.any(saved["lm_rejected"] < 0) or np.any(steps != steps[0]):
            raise refuse(where, "checkpoint fields lm_accepted/lm_rejected: expected counts >= 0, "
                                "the same number of steps for every start")
        if not (np.all(np.isfinite(saved["lm_x"])) and np.all(saved["lm_lam"] > 0) and np.all(saved["lm_nu"] > 0)):
            raise refuse(where, "checkpoint fields lm_x/lm_lam/lm_nu: expected finite points and dampings > 0")
        return LMState(*(np.asarray(saved[f"lm_{f}"]) for f in fields))

    steps = lambda s: 0 if s.j is None else int(s.accepted[0] + s.rejected[0])
    return Searcher(init, ask, tell, lambda s: (s.best_x, s.best_j), steps,
                    lambda s: False if s.pending is not None else "gn", save, restore, "lm_")
