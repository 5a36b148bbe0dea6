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
    values, p, kn, bad = jax.vmap(lambda i: draw_sample(draws, params, seed, i))(idx)
    c, g = idx.shape[0], gains.M.shape[0]
    rep = lambda x: jnp.repeat(x, g, 0)  # sample-major: (C * G,)
    p = rollout.split(jax.tree.map(rep, p))
    if impl == "pallas":  # the parameters no draw touches stay one value for the batch (fewer kernel rows)
        moved = _depends(lambda i: jax.tree.leaves(rollout.split(draw_sample(draws, params, seed, i)[1])), idx[0])
        leaves, tree = jax.tree.flatten(p)
        p = jax.tree.unflatten(tree, [x if d else b for x, d, b in zip(leaves, moved, jax.tree.leaves(rollout.split(params)))])
    scene = (p, la.split(weights, "v"))
    flat = hic.Gains(*(jnp.tile(x, (c, 1)) for x in gains))
    met = kernel.evaluate(cfg, plant, scene, True, params.plan, flat, rep(kn), n_steps=n_steps, skip=skip, impl=impl)
    met = loss.Metrics(*(x.reshape(c, g) for x in met))
    bad = bad[:, None]  # counted as a failure of its own kind (non-finite), never as a valid plant
    return values, met._replace(diverged=met.diverged | bad, nonfinite=met.nonfinite | bad)


def _depends(f, x) -> list[bool]:
    """Which outputs of `f(x)` (a list of arrays) depend on `x`, from the jaxpr (static)."""
    from jax.extend import core

    jaxpr = jax.make_jaxpr(f)(x).jaxpr
    dep = set(jaxpr.invars)
    for eqn in jaxpr.eqns:
        if any(not isinstance(v, core.Literal) and v in dep for v in eqn.invars):
            dep.update(eqn.outvars)
    return [not isinstance(v, core.Literal) and v in dep for v in jaxpr.outvars]


@functools.partial(jax.jit, static_argnames=("cfg", "draws", "n_steps", "skip", "impl"))
def _chunk(cfg, plant, draws, n_steps, skip, params, gains, weights, seed, idx, impl="xla"):
    return evaluate(cfg, plant, draws, n_steps, skip, params, gains, weights, seed, idx, impl)


def mesh():
    """A one-axis mesh (`samples`) over every device of every process."""
    return jax.sharding.Mesh(np.array(jax.devices()), ("samples",))


def run_blocks(scenario, st: study.Study, gains: hic.Gains, blocks: list[np.ndarray], impl: str = "xla"):
    """Evaluate blocks of sample indices (each at most `st.chunk` long) for gain sets `gains` (leaves (G, 6)).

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
        out = _chunk(cfg, scenario.plant, st.draws, n_steps, skip, params, g, w, np.int32(st.seed), arr, impl)
        if jax.process_count() > 1:
            from jax.experimental import multihost_utils

            out = multihost_utils.process_allgather(out, tiled=True)
        out = jax.tree.map(np.asarray, out)
        for k, x in enumerate(blocks[start:start + n_dev]):
            values, met = jax.tree.map(lambda a: a[k * b:k * b + len(x)], out)
            results.append((values, met))
    return results


def run_chunk(scenario, st: study.Study, gains: hic.Gains, idx):
    """Samples `idx` (C,) in blocks of `st.chunk`: ({name: (C, ...)}, `loss.Metrics` of (C, G))."""
    idx = np.asarray(idx)
    st = st._replace(chunk=min(st.chunk or len(idx), len(idx)))  # chunk 0: the study leaves it to the device
    parts = run_blocks(scenario, st, gains, [idx[i:i + st.chunk] for i in range(0, len(idx), st.chunk)])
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


def summarize(scenario, st: study.Study, sets, values: list, metrics: list) -> Study:
    """Statistics of a study from its chunks: `sets` [(label, Gains)], per chunk drawn `values`
    ({name: (C, ...)}) and `metrics` (Metrics of (C, G)); the first gain set is the base of paired differences."""
    labels = [x for x, _ in sets]
    n = st.samples
    names = study.columns(st.draws, scenario.n_arms)
    table = (np.concatenate([np.concatenate([v[d.name].reshape(len(v[d.name]), -1) for d in st.draws], 1) for v in values])
             if st.draws else np.zeros((n, 0)))
    met = loss.Metrics(*(np.concatenate(x) for x in zip(*metrics)))  # leaves (S, G)
    by = {l: loss.Metrics(*(x[:, j] for x in met)) for j, l in enumerate(labels)}
    per = {l: {"metrics": metric_stats(m), "failures": failures(m, st.limits)} for l, m in by.items()}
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
    return Study(by, per, table, names, summary)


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
    return header, np.concatenate(cols, 1), ints


def worst(res: Study, k: int) -> list[int]:
    """Indices of the `k` worst samples of the base gain set by J (diverged ones first)."""
    m = next(iter(res.by.values()))
    j_all = np.where(np.asarray(m.diverged, bool), np.inf, np.asarray(m.objective))
    return [int(i) for i in np.argsort(-np.nan_to_num(j_all, nan=np.inf), kind="stable")[:k]]
