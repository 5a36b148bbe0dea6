"""Monte Carlo robustness studies: perturbed plants, sharded over devices, summarised.

`perturb` applies one sample's draws to the scenario's parameters (the plant only, unless a
draw says `apply = "model"` or `"both"`). `run_chunk` evaluates samples `idx` for every gain
set (the same draws and noise for each: common random numbers), with the batch sharded over
all devices of every process (`jax.sharding`); each sample depends only on the study seed and
its index, so the numbers do not depend on the device count or the chunk size. The estimators
follow: plain (`summarize`), importance sampling (`shifted_sample`, `cross_entropy`) and the
sequential stopping rule (`widest`, `stopped`); the statistics themselves are `coopctl.stats`.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from coopctl import gainsched, hic, kernel, loss, rollout, search, stats, streams, study
from coopctl import linalg as la
from coopctl.uncertainty import draw_sample, perturb


def evaluate(cfg, plant, draws, n_steps, skip, params, gains, weights, seed, idx, impl="xla"):
    """Samples `idx` (C,): (drawn values {name: (C, ...)}, `loss.Metrics` (C, G)) for gain sets
    (G, 6), on the engine's driver (`kernel.evaluate`) with one perturbed plant per sample."""
    values, _, kn, bad = jax.vmap(lambda i: draw_sample(draws, params, seed, i))(idx)
    return values, _metrics(cfg, plant, draws, n_steps, skip, params, gains, weights, values, kn, bad, impl)


def evaluate_z(cfg, plant, draws, n_steps, skip, params, gains, weights, z, keys, impl="xla", checkpoint=False):
    """Plants from standard-normal vectors z (C, `study.dims`) (`study.from_normal`) and noise
    `keys` (C,): (values {name: (C, ...)}, `loss.Metrics` (C, G)). Differentiable in z on the
    XLA driver (`checkpoint`: recompute each step in reverse mode). `params` may be a
    `rollout.Known` (static): on XLA what no draw moves is then compiled in."""
    n_arms = (params.params if isinstance(params, rollout.Known) else params).plant.grasp_pos.shape[0]
    values = jax.vmap(lambda x: study.from_normal(draws, x, n_arms))(z)
    bad = jax.vmap(lambda v: study.invalid(draws, v), axis_size=z.shape[0])(values)
    return values, _metrics(cfg, plant, draws, n_steps, skip, params, gains, weights, values, keys, bad, impl, checkpoint)


def _metrics(cfg, plant, draws, n_steps, skip, params, gains, weights, values, kn, bad, impl, checkpoint=False):
    """`loss.Metrics` (C, G) of gain sets (G, 6) on the plants of per-sample `values`."""
    c, g = kn.shape[0], gainsched.batch_shape(gains)[0]
    rep = lambda x: jnp.repeat(x, g, 0)  # sample-major: (C * G,)
    if isinstance(params, rollout.Known) and impl == "xla":  # what no draw moves stays compiled in
        p = _mixed(params.params, values, draws, rep, c)
    else:
        p = rollout.split(jax.tree.map(rep, jax.vmap(lambda v: perturb(params, v, draws), axis_size=c)(values)))
    if impl == "pallas":  # the parameters no draw touches stay one value for the batch (fewer kernel rows)
        one = jax.tree.map(lambda x: x[0], values)
        moved = _depends(lambda v: jax.tree.leaves(rollout.split(perturb(params, v, draws))), one)
        leaves, tree = jax.tree.flatten(p)
        p = jax.tree.unflatten(tree, [x if d else b for x, d, b in zip(leaves, moved, jax.tree.leaves(rollout.split(params)))])
    scene = (p, la.split(weights, "v"))
    flat = gainsched.map_batch(lambda x: jnp.tile(x, (c,) + (1,) * (x.ndim - 1)), gains)
    plan = params.params.plan if isinstance(params, rollout.Known) else params.plan
    met = kernel.evaluate(cfg, plant, scene, True, plan, flat, rep(kn), n_steps=n_steps, skip=skip, impl=impl,
                          checkpoint=checkpoint)
    met = loss.shaped(met, (c, g))
    return met._replace(result=jnp.where(bad[:, None], loss.INVALID_PLANT, met.result))  # never a valid plant


def _mixed(params, values, draws, rep, c: int):
    """The perturbed plants in tuple form: Python floats where no draw moves a parameter (they
    fold while tracing, as `kernel.Const`), arrays (C * G,) where one does."""
    one = jax.tree.map(lambda x: x[0], values)
    moved = _depends(lambda v: jax.tree.leaves(perturb(params, v, draws)), one)
    pick = lambda v: [x for x, d in zip(jax.tree.leaves(perturb(params, v, draws)), moved) if d]
    it = iter(jax.vmap(pick, axis_size=c)(values))
    leaves, tree = jax.tree.flatten(params)
    p = rollout.split(jax.tree.unflatten(tree, [rep(next(it)) if d else x for x, d in zip(leaves, moved)]))
    # The draws on the arms and on the inertia are factors of a whole matrix (`uncertainty.perturb`):
    # what is zero or equal in the scene stays so, and folds as it does there (`la.share`).
    nominal = [np.diagonal(np.asarray(m), axis1=-2, axis2=-1) for m in params.arms]
    p = p._replace(arms=type(p.arms)(*([la.share(d, n) for d, n in zip(ds, nom)] for ds, nom in zip(p.arms, nominal))),
                   **{side: getattr(p, side)._replace(inertia=la.share(getattr(p, side).inertia, getattr(params, side).inertia))
                      for side in ("plant", "model")})
    return jax.tree.map(lambda x: float(x) if isinstance(x, (np.ndarray, np.generic)) and np.ndim(x) == 0 else x, p)


def _depends(f, x) -> list[bool]:
    """Which outputs of `f(x)` (a list of arrays) depend on `x`, from the jaxpr (static)."""
    from jax.extend import core

    jaxpr = jax.make_jaxpr(f)(x).jaxpr
    dep = set(jaxpr.invars)
    for eqn in jaxpr.eqns:
        if any(not isinstance(v, core.Literal) and v in dep for v in eqn.invars):
            dep.update(eqn.outvars)
    return [not isinstance(v, core.Literal) and v in dep for v in jaxpr.outvars]


DEFENSIVE = 0.1  # the share of importance samples drawn from the study itself (bounds every weight by 10)


def shifted_sample(draws, params, seed, i, shift):
    """Sample `i` of the importance-sampling stream (keys fold 2 and 3 of the sample's): z from
    the defensive mixture (1 - DEFENSIVE) N(shift, I) + DEFENSIVE N(0, I), its noise key (as
    plain sampling's), and log w = log N(z; 0, I) - log(mixture density at z), w <= 1 / DEFENSIVE.
    `shift` a pair (centres (K, dim), log pi (K,), pi summing to 1; design points):
    (1 - DEFENSIVE) sum_k pi_k N(centre_k, I) + DEFENSIVE N(0, I), the centre drawn by pi (fold 4)."""
    k = jax.random.fold_in(jax.random.key(seed), i)
    mus = shift[0] if isinstance(shift, tuple) else shift
    e = jax.random.normal(jax.random.fold_in(k, streams.SAMPLE_SHIFTED), mus.shape[-1:], mus.dtype)
    near = jax.random.uniform(jax.random.fold_in(k, streams.SAMPLE_DEFENSIVE), (), mus.dtype) < DEFENSIVE
    if isinstance(shift, tuple):
        log_pi = shift[1]
        pick = jax.random.categorical(jax.random.fold_in(k, streams.SAMPLE_CENTRE), log_pi)
        z = jnp.where(near, e, mus[pick] + e)
        lr = jax.nn.logsumexp(log_pi + mus @ z - 0.5 * jnp.sum(mus * mus, 1))  # log sum_k pi_k N(z; mu_k, I) / N(z; 0, I)
    else:
        z = jnp.where(near, e, shift + e)
        lr = jnp.dot(shift, z) - 0.5 * jnp.dot(shift, shift)  # log N(z; shift, I) / N(z; 0, I)
    return z, jax.random.fold_in(k, streams.SAMPLE_NOISE), -jnp.logaddexp(jnp.log1p(-DEFENSIVE) + lr, jnp.log(DEFENSIVE))


@functools.partial(jax.jit, static_argnames=("cfg", "draws", "n_steps", "skip", "impl"))
def _chunk(cfg, plant, draws, n_steps, skip, params, gains, weights, seed, idx, impl="xla", shift=None):
    if shift is None:
        return evaluate(cfg, plant, draws, n_steps, skip, params, gains, weights, seed, idx, impl)
    z, kn, lw = jax.vmap(lambda i: shifted_sample(draws, params, seed, i, shift))(idx)
    values, met = evaluate_z(cfg, plant, draws, n_steps, skip, params, gains, weights, z, kn, impl)
    return values | {"log_weight": lw, "z": z}, met


def mesh():
    """A one-axis mesh (`samples`) over every device of every process."""
    return jax.sharding.Mesh(np.array(jax.devices()), ("samples",))


def run_blocks(scenario, st: study.Study, gains: hic.Gains, blocks: list[np.ndarray], impl: str = "xla", shift=None):
    """Evaluate blocks of sample indices (each at most `st.chunk` long) for gain sets `gains` (leaves (G, 6)).

    `shift` (`study.dims`,), or (centres (K, `study.dims`), log weights (K,)): draw from the
    importance-sampling proposal N(shift, I) in z instead, or its mixture over K centres
    (`shifted_sample`); the values then carry each sample's `log_weight`.

    Every device evaluates one block of exactly `st.chunk` samples per call (short blocks and a
    short group are padded), so a sample is computed by the same compiled program at the same
    position whatever the device or process count: the numbers agree bit for bit. Returns, per
    block, host NumPy ({name: (C_k, ...)} drawn values, `loss.Metrics` of (C_k, G)), the same in
    every process.
    """
    cfg = dataclasses.replace(scenario.config, noise=st.noise)
    n_steps = rollout.n_steps_of(scenario, st.duration)
    skip = round(st.settle / scenario.config.dt)
    params = rollout.cast(scenario.params)
    g = rollout.cast(gainsched.batched(gainsched.as_set(gains)))
    w = rollout.cast(jnp.full((6,), st.w_motion))
    m = mesh()
    n_dev, b = m.devices.size, st.chunk
    if b < 1:
        raise ValueError(f"run_blocks needs a chunk of at least 1 sample, got {b}")
    sharding = jax.sharding.NamedSharding(m, jax.sharding.PartitionSpec("samples"))
    results = []
    for start in range(0, len(blocks), n_dev):
        group = list(blocks[start:start + n_dev])
        group += [group[-1]] * (n_dev - len(group))
        pad = np.concatenate([np.concatenate([x, np.repeat(x[-1:], b - len(x))]) for x in group]).astype(np.int32)
        arr = jax.make_array_from_callback(pad.shape, sharding, lambda s: pad[s])
        mu = None if shift is None else jax.tree.map(lambda x: jnp.asarray(x, rollout.float_dtype()), shift)
        out = _chunk(cfg, scenario.plant, st.draws, n_steps, skip, params, g, w, np.int32(st.seed), arr, impl, mu)
        if jax.process_count() > 1:
            from jax.experimental import multihost_utils

            out = multihost_utils.process_allgather(out, tiled=True)
        out = jax.tree.map(np.asarray, out)
        for k, x in enumerate(blocks[start:start + n_dev]):
            values, met = jax.tree.map(lambda a: a[k * b:k * b + len(x)], out)
            results.append((values, met))
    return results


def run_chunk(scenario, st: study.Study, gains: hic.Gains, idx, impl: str = "xla", shift=None):
    """Samples `idx` (C,) in blocks of `st.chunk`: ({name: (C, ...)}, `loss.Metrics` of (C, G))."""
    idx = np.asarray(idx)
    st = st._replace(chunk=min(st.chunk or len(idx), len(idx)))  # chunk 0: the study leaves it to the device
    parts = run_blocks(scenario, st, gains, [idx[i:i + st.chunk] for i in range(0, len(idx), st.chunk)], impl, shift)
    return jax.tree.map(lambda *xs: np.concatenate(xs), *parts)


# ----------------------------------------------------------------------------- estimators


def scores(met: loss.Metrics, limits: dict, event: str = "any") -> np.ndarray:
    """How far each sample is past the limits of `event` ("any": every limit; else one metric):
    the largest log(metric / limit), so >= 0 where it failed; +inf where it diverged."""
    return loss.excess(met, limits if event == "any" else {event: limits[event]}, np)


def cross_entropy(sample, dim: int, limits: dict, event: str = "any", *, rho: float = 0.1, stages: int = 10,
                  start: search.CEState | None = None, on_stage=None) -> tuple[np.ndarray, list]:
    """A mean shift (dim,) for importance sampling towards the failures of `event`: the proposal
    N(shift, I) in z, found by `search.cross_entropy` from shift 0, its objective a stage's
    samples and their scores (`sample(shift, stage)` -> (z (n, dim), log w (n,), Metrics (n,));
    `scores`). Returns (shift, `search.ce_log`). The searcher's state after each stage goes to
    `on_stage`; `start` resumes from one (each stage's draws depend on its shift and number only,
    so a resumed search ends where an unbroken one does)."""
    sr = search.cross_entropy(dim, rho, stages)

    def objective(x, grad):
        z, lw, met = sample(*x)
        return search.Draws(z, lw, scores(met, limits, event)), None, None

    told = None if on_stage is None else (lambda before, after, x, j, aux: on_stage(after))
    state, _ = search.drive(sr, objective, sr.init() if start is None else start, search.ce_stop(stages), told)
    return state.shift, search.ce_log(state)


# ----------------------------------------------------------------------------- sequential stopping


def _intervals(vals, mets, limits, have, event) -> list[tuple[str, dict]]:
    """[(kind, rate)] of every gain set's failure rates over the finished chunks (importance: `event` only)."""
    ks = [k for k in range(len(have)) if have[k]]
    if not ks:
        return []
    m = loss.Metrics(*(np.concatenate(x) for x in zip(*[mets[k] for k in ks])))
    out = []
    for j in range(m.objective.shape[1]):
        mj = loss.gain_set(m, j)
        if "log_weight" in vals[ks[0]]:
            r = stats.weighted_failures(mj, limits, np.concatenate([vals[k]["log_weight"] for k in ks]))
            r = {event: r[event]}
        else:
            r = stats.failures(mj, limits)
        out += list(r.items())
    return out


def _widths(rates) -> dict:
    """{kind: the widest interval} of [(kind, rate)]."""
    out = {}
    for kind, d in rates:
        out[kind] = max(out.get(kind, 0.0), stats.width(d["ci95"]))
    return out


def widest(vals, mets, limits, have, event=None) -> dict:
    """{kind: the widest 95 % interval over the gain sets} of the finished chunks' failure rates.

    `vals`: per chunk the drawn values {name: (C_k, ...)} (with `log_weight` (C_k,) where the
    chunks are importance samples); `mets`: per chunk `loss.Metrics` of (C_k, G); `have` (K,)
    bool: which chunks are finished; `event`: the kind importance samples aim at (only that one
    is counted for them). An unreliable weighted rate (`stats.weighted_failures`) counts width 1."""
    return _widths(_intervals(vals, mets, limits, have, event))


def stopped(vals, mets, limits, until_ci, have, event=None) -> dict | None:
    """The interval widths (`widest`) where every one is below `until_ci` (the run stops), else
    None: also where `until_ci` is None, no chunk is finished, or an importance-weighted rate is
    not yet reliable (fewer than `stats.MIN_SAMPLES` samples or `stats.MIN_ESS`)."""
    if until_ci is None:
        return None
    rates = _intervals(vals, mets, limits, have, event)
    if not all(d.get("reliable", True) for _, d in rates):
        return None
    w = _widths(rates)
    return w if w and max(w.values()) < until_ci else None


class StudyResult(NamedTuple):
    """A finished study: per gain-set metrics `by` ({label: Metrics (S,)}), their statistics `per`,
    the drawn values as a table (S, columns) with column `names`, and `summary` (JSON-ready)."""

    by: dict
    per: dict
    table: np.ndarray
    names: list
    summary: dict
    log_w: np.ndarray | None = None  # importance-sampling log weights (S,)


def summarize(scenario, st: study.Study, sets, values: list, metrics: list, log_w=None) -> StudyResult:
    """Statistics of a study from its chunks: `sets` [(label, Gains)], per chunk drawn `values`
    ({name: (C, ...)}) and `metrics` (Metrics of (C, G)); the first gain set is the base of paired
    differences. `log_w` (S,): importance-sampling log weights; the failure rates are then
    weighted estimates (`stats.weighted_failures`), the metric statistics those of the proposal."""
    labels = [x for x, _ in sets]
    n = st.samples
    names = study.columns(st.draws, scenario.n_arms)
    table = (np.concatenate([np.concatenate([v[d.name].reshape(len(v[d.name]), -1) for d in st.draws], 1) for v in values])
             if st.draws else np.zeros((n, 0)))
    met = loss.Metrics(*(np.concatenate(x) for x in zip(*metrics)))  # leaves (S, G)
    by = {l: loss.gain_set(met, j) for j, l in enumerate(labels)}
    rates = ((lambda m: stats.failures(m, st.limits)) if log_w is None
             else (lambda m: stats.weighted_failures(m, st.limits, log_w)))
    per = {l: {"metrics": stats.metric_stats(m), "failures": rates(m)} for l, m in by.items()}
    base = labels[0]
    stab = lambda g: gainsched.stable(g, scenario.params.plan.selection, scenario.config.dt)
    summary = {"samples": n, "gains": labels, "limits": st.limits, "seed": st.seed,
               "gain_values": {l: np.stack(gainsched.knots(g)).tolist() for l, g in sets},
               **({"gain_schedules": {l: gainsched.record(g) for l, g in sets if gainsched.is_schedule(g)}}
                  if any(gainsched.is_schedule(g) for _, g in sets) else {}),
               "metrics": per[base]["metrics"], "failures": per[base]["failures"],
               "gain_stability": {l: stab(g) for l, g in sets}, "faults": loss.faults(by[base]),
               "sensitivity": stats.sensitivity(table, names, by[base]), "units": dict(study.LIMIT_UNITS)}
    if len(labels) > 1:
        summary["by_gains"] = per
        summary["paired"] = {f"{l} - {base}": stats.paired(by[base], by[l], st.limits) for l in labels[1:]}
    return StudyResult(by, per, table, names, summary, None if log_w is None else np.asarray(log_w, np.float64))


def samples_table(res: StudyResult) -> tuple[list, np.ndarray, list[int]]:
    """CSV header, table and whole-number columns (`files.save_csv`) of a study: index, drawn
    values, each gain set's metrics (flags as 0/1)."""
    labels = list(res.by)
    suffix = (lambda l: "") if len(labels) == 1 else (lambda l: f"@{l}")
    header = ["index", *res.names, *[f"{f}{suffix(l)}" for l in labels for f in loss.COLUMNS]]
    n = len(res.table)
    cols = [np.arange(n)[:, None], np.asarray(res.table, np.float64).reshape(n, -1)] + [
        np.stack([np.asarray(x, np.float64) for x in loss.columns(res.by[l]).values()], 1) for l in labels]
    nf = len(loss.COLUMNS)
    flag_at = [loss.COLUMNS.index(f) for f in ("diverged", "nonfinite")]
    ints = [0] + [len(res.names) + 1 + j * nf + k for j in range(len(labels)) for k in flag_at]
    if res.log_w is not None:
        header, cols = header + ["log_weight"], cols + [res.log_w[:, None]]
    return header, np.concatenate(cols, 1), ints


def worst(res: StudyResult, k: int) -> list[int]:
    """Indices of the `k` worst samples of the base gain set by J (diverged ones first)."""
    m = next(iter(res.by.values()))
    j_all = np.where(np.asarray(m.diverged, bool), np.inf, np.asarray(m.objective))
    return [int(i) for i in np.argsort(-np.nan_to_num(j_all, nan=np.inf), kind="stable")[:k]]
