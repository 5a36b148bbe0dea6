"""Monte Carlo robustness studies: perturbed plants, sharded over devices, summarised.

`perturb` applies one sample's draws to the scenario's parameters (the plant only, unless a
draw says `apply = "model"` or `"both"`). `run_chunk` evaluates samples `idx` for every gain
set (the same draws and noise for each: common random numbers), with the batch sharded over
all devices of every process (`jax.sharding`); each sample depends only on the study seed and
its index, so the numbers do not depend on the device count or the chunk size. The rest turns
per-sample metrics into statistics: moments and quantiles, Wilson intervals for failure rates,
Spearman rank correlations, paired differences.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from coopctl import hic, kernel, loss, quat, rollout, study
from coopctl import linalg as la
from coopctl.study import Draw

Z95 = 1.959963984540054  # two-sided 95 % normal quantile


def perturb(params: rollout.Params, values: dict, draws: tuple[Draw, ...]) -> rollout.Params:
    """Params with one sample's drawn `values` ({name: array}, see `study.PARAMS`) applied."""
    where = {d.name: d.apply for d in draws}
    bodies = {"plant": params.plant, "model": params.model}

    def body(name, fn):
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
    for name, field in (("arm_M_scale", "M"), ("arm_D_scale", "D"), ("arm_K_scale", "K")):
        if name in values:
            arms = arms._replace(**{field: getattr(arms, field) * values[name][:, None, None]})
    mat = params.material
    if "A_f_scale" in values:
        mat = mat._replace(A_f=mat.A_f * values["A_f_scale"])
    if "A_tau_scale" in values:
        mat = mat._replace(A_tau=mat.A_tau * values["A_tau_scale"])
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
    return jax.random.fold_in(k, 0), jax.random.fold_in(k, 1)


def draw_sample(draws, params, seed, i):
    """One sample's (drawn values {name: array}, perturbed `Params`, noise key, invalid flag)."""
    kd, kn = sample_keys(seed, i)
    values = study.draw(draws, kd, params.plant.grasp_pos.shape[0], params.gravity.dtype)
    return values, perturb(params, values, draws), kn, study.invalid(draws, values)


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
    c, g = kn.shape[0], gains.M.shape[0]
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
    flat = hic.Gains(*(jnp.tile(x, (c, 1)) for x in gains))
    plan = params.params.plan if isinstance(params, rollout.Known) else params.plan
    met = kernel.evaluate(cfg, plant, scene, True, plan, flat, rep(kn), n_steps=n_steps, skip=skip, impl=impl,
                          checkpoint=checkpoint)
    met = loss.Metrics(*(x.reshape(c, g) for x in met))
    bad = bad[:, None]  # counted as a failure of its own kind (non-finite), never as a valid plant
    return met._replace(diverged=met.diverged | bad, nonfinite=met.nonfinite | bad)


def _mixed(params, values, draws, rep, c: int):
    """The perturbed plants in tuple form: Python floats where no draw moves a parameter (they
    fold while tracing, as `kernel.Const`), arrays (C * G,) where one does."""
    one = jax.tree.map(lambda x: x[0], values)
    moved = _depends(lambda v: jax.tree.leaves(perturb(params, v, draws)), one)
    pick = lambda v: [x for x, d in zip(jax.tree.leaves(perturb(params, v, draws)), moved) if d]
    it = iter(jax.vmap(pick, axis_size=c)(values))
    leaves, tree = jax.tree.flatten(params)
    p = rollout.split(jax.tree.unflatten(tree, [rep(next(it)) if d else x for x, d in zip(leaves, moved)]))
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
    plain sampling's), and log w = log N(z; 0, I) - log(mixture density at z), w <= 1 / DEFENSIVE."""
    k = jax.random.fold_in(jax.random.key(seed), i)
    e = jax.random.normal(jax.random.fold_in(k, 2), shift.shape, shift.dtype)
    near = jax.random.uniform(jax.random.fold_in(k, 3), (), shift.dtype) < DEFENSIVE
    z = jnp.where(near, e, shift + e)
    lr = jnp.dot(shift, z) - 0.5 * jnp.dot(shift, shift)  # log N(z; shift, I) / N(z; 0, I)
    return z, jax.random.fold_in(k, 1), -jnp.logaddexp(jnp.log1p(-DEFENSIVE) + lr, jnp.log(DEFENSIVE))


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

    `shift` (`study.dims`,): draw from the importance-sampling proposal N(shift, I) in z instead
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
    g = rollout.cast(hic.Gains(*(np.atleast_2d(x) for x in gains)))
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
        mu = None if shift is None else jnp.asarray(shift, rollout.float_dtype())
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


# ----------------------------------------------------------------------------- statistics


def wilson(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion k / n (NaNs for n = 0)."""
    if n == 0:
        return (math.nan, math.nan)
    p = k / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z / den * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return (0.0 if k == 0 else max(0.0, centre - half), 1.0 if k == n else min(1.0, centre + half))


def t975(df: int) -> float:
    """The 0.975 quantile of Student's t with `df` degrees of freedom: the Cornish-Fisher series
    in 1/df from 40 on (error below 1e-8 there), SciPy below (importing it takes seconds)."""
    if df < 40:
        from scipy import stats

        return float(stats.t.ppf(0.975, df))
    z, v = Z95, float(df)
    return (z + (z ** 3 + z) / (4 * v) + (5 * z ** 5 + 16 * z ** 3 + 3 * z) / (96 * v ** 2)
            + (3 * z ** 7 + 19 * z ** 5 + 17 * z ** 3 - 15 * z) / (384 * v ** 3)
            + (79 * z ** 9 + 776 * z ** 7 + 1482 * z ** 5 - 1920 * z ** 3 - 945 * z) / (92160 * v ** 4))


def describe(x) -> dict:
    """mean, std, q05, q50, q95 and a 95 % interval of the mean (Student t) of finite values."""
    x = np.asarray(x, np.float64)
    x = x[np.isfinite(x)]
    n = len(x)
    if n == 0:
        nan = math.nan
        return dict(n=0, mean=nan, std=nan, q05=nan, q50=nan, q95=nan, mean_ci95=[nan, nan])
    mean = float(np.mean(x))
    std = float(np.std(x, ddof=1)) if n > 1 else 0.0
    half = t975(n - 1) * std / math.sqrt(n) if n > 1 else math.nan
    q05, q50, q95 = (float(v) for v in np.quantile(x, [0.05, 0.5, 0.95]))
    return dict(n=n, mean=mean, std=std, q05=q05, q50=q50, q95=q95, mean_ci95=[mean - half, mean + half])


def failure_flags(met: loss.Metrics, limits: dict) -> dict:
    """{kind: bool array}: `diverged`, one per limited metric (a diverged sample fails it too),
    and `any`."""
    div = np.asarray(met.diverged, bool)
    flags = {"diverged": div}
    for name, lim in limits.items():
        flags[name] = div | (np.asarray(getattr(met, name)) > lim)
    flags["any"] = np.logical_or.reduce(list(flags.values()))
    return flags


def failures(met: loss.Metrics, limits: dict) -> dict:
    """{kind: {count, n, p, ci95}} with Wilson intervals, over every sample."""
    out = {}
    for kind, f in failure_flags(met, limits).items():
        k, n = int(np.sum(f)), int(f.size)
        out[kind] = dict(count=k, n=n, p=k / n if n else math.nan, ci95=list(wilson(k, n)))
    return out


def width(ci) -> float:
    """Width of an interval [lo, hi] (inf where it is not known)."""
    lo, hi = ci
    return float(hi - lo) if math.isfinite(lo) and math.isfinite(hi) else math.inf


def scores(met: loss.Metrics, limits: dict, event: str = "any") -> np.ndarray:
    """How far each sample is past the limits of `event` ("any": every limit; else one metric):
    the largest log(metric / limit), so >= 0 where it failed; +inf where it diverged."""
    return loss.excess(met, limits if event == "any" else {event: limits[event]}, np)


def weighted_failures(met: loss.Metrics, limits: dict, log_w) -> dict:
    """Importance-sampling estimates {kind: {count, n, p, se, ci95, ess}} of every failure rate
    from samples of a proposal with log-likelihood ratios `log_w` (C,) to the study: p = mean(w f),
    a normal 95 % interval from the sample variance of w f, and the effective sample size of the
    failures (sum w f)^2 / sum (w f)^2."""
    w = np.exp(np.asarray(log_w, np.float64))
    out = {}
    for kind, f in failure_flags(met, limits).items():
        n, wf = int(f.size), w * f
        p = float(np.mean(wf)) if n else math.nan
        se = float(np.std(wf, ddof=1) / math.sqrt(n)) if n > 1 else math.nan
        k = int(np.sum(f))
        ci = [max(0.0, p - Z95 * se), p + Z95 * se] if k else [0.0, math.nan]  # no failure seen: no interval
        ess = float(np.sum(wf) ** 2 / np.sum(wf * wf)) if k else 0.0
        out[kind] = dict(count=k, n=n, p=p, se=se, ci95=ci, ess=ess)
    return out


def cross_entropy(sample, dim: int, limits: dict, event: str = "any", n: int = 1000, rho: float = 0.1,
                  stages: int = 10) -> tuple[np.ndarray, list]:
    """A mean shift (dim,) for importance sampling towards the failures of `event`, by the
    multilevel cross-entropy method: from shift 0, each stage draws `n` samples of N(shift, I)
    (`sample(shift, stage)` -> (z (n, dim), log w (n,), Metrics (n,))), takes as elite the samples
    whose score (`scores`) is at least min(0, its 1 - rho quantile), and moves the shift to their
    likelihood-weighted mean z, keeping only the entries more than 3 standard errors from 0 (the
    rest are noise of a finite elite, which would only spread the weights); it stops at the stage
    whose level reaches 0 (then the elite are the failures). Returns (shift, [{stage, level, failures, shift_norm}])."""
    shift, log = np.zeros(dim), []
    for stage in range(stages):
        z, lw, met = sample(shift, stage)
        s = scores(met, limits, event)
        level = min(0.0, float(np.quantile(s, 1 - rho)))
        elite = s >= level
        w = np.exp(np.asarray(lw, np.float64) - np.max(np.asarray(lw, np.float64)[elite]))[elite]
        w = w / np.sum(w)
        ze = np.asarray(z, np.float64)[elite]
        mean = w @ ze
        se = np.sqrt(np.maximum(w @ (ze - mean) ** 2, 0) * np.sum(w * w))  # of the weighted mean, per entry
        shift = np.where(np.abs(mean) > 3 * se, mean, 0.0)  # entries the elite do not move are noise: keep them 0
        log.append(dict(stage=stage, level=level, failures=int(np.sum(s >= 0)), shift_norm=float(np.linalg.norm(shift))))
        if level >= 0:
            break
    return shift, log


def metric_stats(met: loss.Metrics) -> dict:
    """{metric: describe(...)} over the samples that did not diverge."""
    ok = ~np.asarray(met.diverged, bool)
    return {name: describe(np.asarray(getattr(met, name))[ok]) for name in study.METRICS}


def spearman(x, y) -> np.ndarray:
    """Spearman rank correlations (cx, cy) of each column of x (n, cx) with each of y (n, cy):
    Pearson correlation of average ranks (NaN where a column is constant or n < 3)."""
    from scipy import stats

    x, y = (a if a.ndim == 2 else a.reshape(len(a), -1) for a in (np.asarray(x, np.float64), np.asarray(y, np.float64)))
    if len(x) < 3:
        return np.full((x.shape[1], y.shape[1]), np.nan)
    rx, ry = (stats.rankdata(a, axis=0) for a in (x, y))
    rx, ry = rx - rx.mean(0), ry - ry.mean(0)
    den = np.sqrt(np.outer((rx * rx).sum(0), (ry * ry).sum(0)))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, rx.T @ ry / np.where(den > 0, den, 1.0), np.nan)


def sensitivity(table: np.ndarray, names: list[str], met: loss.Metrics) -> dict:
    """{metric: {column: Spearman rho}} of each drawn column against each metric (samples that did not diverge)."""
    ok = ~np.asarray(met.diverged, bool)
    rho = spearman(table[ok], np.stack([np.asarray(getattr(met, m))[ok] for m in study.METRICS], 1))
    return {m: {c: float(rho[j, i]) for j, c in enumerate(names)} for i, m in enumerate(study.METRICS)}


def paired(a: loss.Metrics, b: loss.Metrics, limits: dict) -> dict:
    """b - a per metric on the samples where neither diverged, and the change in failure counts."""
    ok = ~(np.asarray(a.diverged, bool) | np.asarray(b.diverged, bool))
    out = {}
    for name in study.METRICS:
        d = np.asarray(getattr(b, name))[ok] - np.asarray(getattr(a, name))[ok]
        out[name] = describe(d) | {"p_better": float(np.mean(d < 0)) if d.size else math.nan}
    fa, fb = failure_flags(a, limits), failure_flags(b, limits)
    out["failures"] = {k: dict(a=int(fa[k].sum()), b=int(fb[k].sum()), only_a=int((fa[k] & ~fb[k]).sum()),
                               only_b=int((fb[k] & ~fa[k]).sum())) for k in fa}
    return out


def sample_params(scenario, st: study.Study, i: int):
    """(perturbed `Params`, noise key, drawn values) of sample `i`, exactly as the study ran it."""
    params = rollout.cast(scenario.params)
    kd, kn = sample_keys(np.int32(st.seed), np.int32(i))
    values = study.draw(st.draws, kd, params.plant.grasp_pos.shape[0], params.gravity.dtype)
    return perturb(params, values, st.draws), kn, values


class Study(NamedTuple):
    """A finished study: per gain-set metrics `by` ({label: Metrics (S,)}), their statistics `per`,
    the drawn values as a table (S, columns) with column `names`, and `summary` (JSON-ready)."""

    by: dict
    per: dict
    table: np.ndarray
    names: list
    summary: dict
    log_w: np.ndarray | None = None  # importance-sampling log weights (S,)


def summarize(scenario, st: study.Study, sets, values: list, metrics: list, log_w=None) -> Study:
    """Statistics of a study from its chunks: `sets` [(label, Gains)], per chunk drawn `values`
    ({name: (C, ...)}) and `metrics` (Metrics of (C, G)); the first gain set is the base of paired
    differences. `log_w` (S,): importance-sampling log weights; the failure rates are then
    weighted estimates (`weighted_failures`), the metric statistics those of the proposal."""
    labels = [x for x, _ in sets]
    n = st.samples
    names = study.columns(st.draws, scenario.n_arms)
    table = (np.concatenate([np.concatenate([v[d.name].reshape(len(v[d.name]), -1) for d in st.draws], 1) for v in values])
             if st.draws else np.zeros((n, 0)))
    met = loss.Metrics(*(np.concatenate(x) for x in zip(*metrics)))  # leaves (S, G)
    by = {l: loss.gain_set(met, j) for j, l in enumerate(labels)}
    rates = (lambda m: failures(m, st.limits)) if log_w is None else (lambda m: weighted_failures(m, st.limits, log_w))
    per = {l: {"metrics": metric_stats(m), "failures": rates(m)} for l, m in by.items()}
    base = labels[0]
    stab = lambda g: hic.stable(g, scenario.params.plan.selection, scenario.config.dt)
    summary = {"samples": n, "gains": labels, "limits": st.limits, "seed": st.seed,
               "gain_values": {l: np.stack(g).tolist() for l, g in sets},
               "metrics": per[base]["metrics"], "failures": per[base]["failures"],
               "gain_stability": {l: stab(g) for l, g in sets}, "faults": loss.faults(by[base]),
               "sensitivity": sensitivity(table, names, by[base]), "units": dict(study.LIMIT_UNITS)}
    if len(labels) > 1:
        summary["by_gains"] = per
        summary["paired"] = {f"{l} - {base}": paired(by[base], by[l], st.limits) for l in labels[1:]}
    return Study(by, per, table, names, summary, None if log_w is None else np.asarray(log_w, np.float64))


def samples_table(res: Study) -> tuple[list, np.ndarray, list[int]]:
    """CSV header, table and whole-number columns (`files.save_csv`) of a study: index, drawn
    values, each gain set's metrics (flags as 0/1)."""
    labels = list(res.by)
    suffix = (lambda l: "") if len(labels) == 1 else (lambda l: f"@{l}")
    header = ["index", *res.names, *[f"{f}{suffix(l)}" for l in labels for f in loss.Metrics._fields]]
    n = len(res.table)
    cols = [np.arange(n)[:, None], np.asarray(res.table, np.float64).reshape(n, -1)] + [
        np.stack([np.asarray(getattr(res.by[l], f), np.float64) for f in loss.Metrics._fields], 1) for l in labels]
    nf = len(loss.Metrics._fields)
    flag_at = [loss.Metrics._fields.index(f) for f in ("diverged", "nonfinite")]
    ints = [0] + [len(res.names) + 1 + j * nf + k for j in range(len(labels)) for k in flag_at]
    if res.log_w is not None:
        header, cols = header + ["log_weight"], cols + [res.log_w[:, None]]
    return header, np.concatenate(cols, 1), ints


def worst(res: Study, k: int) -> list[int]:
    """Indices of the `k` worst samples of the base gain set by J (diverged ones first)."""
    m = next(iter(res.by.values()))
    j_all = np.where(np.asarray(m.diverged, bool), np.inf, np.asarray(m.objective))
    return [int(i) for i in np.argsort(-np.nan_to_num(j_all, nan=np.inf), kind="stable")[:k]]
