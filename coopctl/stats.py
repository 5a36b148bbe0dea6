"""Statistics of per-sample results, shared by sweep, tune and Monte Carlo (host side, NumPy).

- Intervals: `wilson` (a binomial rate), `t975` (Student's t quantile), `describe` (moments,
  quantiles and a t interval of the mean), `width`.
- Reductions over the ok samples (the last axis; diverged samples left out, `ok` False):
  `mean_ok`, `std_ok` (population), `max_ok`, `cvar`. Each takes `xp` (np, or jnp where traced).
- Failure rates: `failure_flags`, `failures` (plain sampling, Wilson), `weighted_failures`
  (importance sampling; an interval only once `MIN_SAMPLES` and `MIN_ESS` are reached).
- Comparisons: `spearman`, `sensitivity`, `paired`, `metric_stats`.
"""

from __future__ import annotations

import math

import numpy as np

from coopctl.study import METRICS

Z95 = 1.959963984540054  # two-sided 95 % normal quantile
MIN_SAMPLES = 100  # importance samples before a weighted interval is reported or a stop accepted
MIN_ESS = 10.0  # effective failures (sum w f)^2 / sum (w f)^2 before one is


# ----------------------------------------------------------------------------- intervals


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


def width(ci) -> float:
    """Width of an interval [lo, hi] (inf where it is not known)."""
    lo, hi = ci
    return float(hi - lo) if math.isfinite(lo) and math.isfinite(hi) else math.inf


# ----------------------------------------------------------------------------- reductions over ok samples


def mean_ok(x, ok, xp=np):
    """Mean over the last axis of `x` where `ok` (bool, same shape); 0 where none is ok."""
    return xp.sum(xp.where(ok, x, 0.0), -1) / xp.maximum(xp.sum(ok, -1), 1)


def std_ok(x, ok, xp=np):
    """Population standard deviation (ddof 0; `describe`'s is ddof 1) over the last axis where `ok`."""
    mu = mean_ok(x, ok, xp)
    return xp.sqrt(xp.maximum(mean_ok((x - mu[..., None]) ** 2, ok, xp), 0.0))


def max_ok(x, ok, xp=np):
    """Largest value over the last axis where `ok`; -inf where none is ok."""
    return xp.max(xp.where(ok, x, -xp.inf), -1)


def cvar(x, alpha: float, ok=None, xp=np):
    """Conditional value at risk over the last axis: the mean of the worst (largest)
    max(1, ceil(alpha n_ok)) values where `ok` (every value if None); 0 where none is ok."""
    n = x.shape[-1]
    ok = xp.ones(x.shape, bool) if ok is None else ok
    worst = -xp.sort(-xp.where(ok, x, -xp.inf), axis=-1)  # descending, left-out values last
    k = xp.maximum(xp.ceil(alpha * xp.sum(ok, -1)), 1)
    top = xp.arange(n) < k[..., None]
    return xp.sum(xp.where(top & xp.isfinite(worst), worst, 0.0), -1) / k


# ----------------------------------------------------------------------------- failure rates


def failure_flags(met, limits: dict) -> dict:
    """{kind: bool array}: `diverged`, one per limited metric (a diverged sample fails it too),
    and `any`, of `loss.Metrics` `met`."""
    div = np.asarray(met.diverged, bool)
    flags = {"diverged": div}
    for name, lim in limits.items():
        flags[name] = div | (np.asarray(getattr(met, name)) > lim)
    flags["any"] = np.logical_or.reduce(list(flags.values()))
    return flags


def failures(met, limits: dict) -> dict:
    """{kind: {count, n, p, ci95}} with Wilson intervals, over every sample."""
    out = {}
    for kind, f in failure_flags(met, limits).items():
        k, n = int(np.sum(f)), int(f.size)
        out[kind] = dict(count=k, n=n, p=k / n if n else math.nan, ci95=list(wilson(k, n)))
    return out


def wilson_rate(p: float, n: float, z: float = Z95) -> list[float]:
    """Wilson score interval of a rate `p` in [0, 1] seen on `n` (real, > 0) equivalent samples."""
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z / den * math.sqrt(max(p * (1 - p), 0.0) / n + z * z / (4 * n * n))
    return [max(0.0, centre - half), min(1.0, centre + half)]


def weighted_interval(p: float, se: float, n: int) -> list[float]:
    """95 % interval of an importance-sampling rate `p` with standard error `se` from `n` samples:
    the hull of the normal interval p +- Z95 se and the Wilson interval at the variance-equivalent
    sample size n_eq = p (1 - p) / se^2 (the plain sample count with the same standard error; n
    where se is 0), clipped to [0, 1]. As the failures' effective count falls, a weighted rate is
    more often under than over its true value (the failures not yet drawn), and the Wilson part
    widens the interval upwards as plain sampling's does at few failures; at many, both agree."""
    q = min(max(p, 0.0), 1.0)
    n_eq = q * (1 - q) / (se * se) if se > 0 and 0 < q < 1 else float(n)
    lo, hi = wilson_rate(q, n_eq)
    return [max(0.0, min(lo, p - Z95 * se)), min(1.0, max(hi, p + Z95 * se))]


def weighted_failures(met, limits: dict, log_w) -> dict:
    """Importance-sampling estimates {kind: {count, n, p, se, ci95, ess, reliable}} of every failure
    rate from samples of a proposal with log-likelihood ratios `log_w` (C,) to the study: p = mean(w f),
    se from the sample variance of w f, and ess, the effective number of failures
    (sum w f)^2 / sum (w f)^2. A normal interval is not to be trusted on few samples or few
    effective failures: a far proposal gives a few failures of tiny weight and a tiny sample
    variance (2 samples at ess 1 gave 8.4e-6 [0, 2.5e-5] for a 17 % rate). So below `MIN_SAMPLES`
    samples or `MIN_ESS` the estimate is `reliable` False and its ci95 is [0, 1] (nothing is
    known); from there on it is `weighted_interval`, never narrower than the normal one."""
    w = np.exp(np.asarray(log_w, np.float64))
    out = {}
    for kind, f in failure_flags(met, limits).items():
        n, wf = int(f.size), w * f
        p = float(np.mean(wf)) if n else math.nan
        se = float(np.std(wf, ddof=1) / math.sqrt(n)) if n > 1 else math.nan
        k = int(np.sum(f))
        ess = float(np.sum(wf) ** 2 / np.sum(wf * wf)) if k and np.sum(wf * wf) > 0 else 0.0
        reliable = n >= MIN_SAMPLES and ess >= MIN_ESS
        ci = weighted_interval(p, se, n) if reliable else [0.0, 1.0]
        out[kind] = dict(count=k, n=n, p=p, se=se, ci95=ci, ess=ess, reliable=reliable)
    return out


# ----------------------------------------------------------------------------- comparisons


def metric_stats(met) -> dict:
    """{metric: describe(...)} over the samples that did not diverge."""
    ok = ~np.asarray(met.diverged, bool)
    return {name: describe(np.asarray(getattr(met, name))[ok]) for name in METRICS}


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


def sensitivity(table: np.ndarray, names: list[str], met) -> dict:
    """{metric: {column: Spearman rho}} of each drawn column against each metric (samples that did not diverge)."""
    ok = ~np.asarray(met.diverged, bool)
    rho = spearman(table[ok], np.stack([np.asarray(getattr(met, m))[ok] for m in METRICS], 1))
    return {m: {c: float(rho[j, i]) for j, c in enumerate(names)} for i, m in enumerate(METRICS)}


def paired(a, b, limits: dict) -> dict:
    """b - a per metric on the samples where neither diverged, and the change in failure counts."""
    ok = ~(np.asarray(a.diverged, bool) | np.asarray(b.diverged, bool))
    out = {}
    for name in METRICS:
        d = np.asarray(getattr(b, name))[ok] - np.asarray(getattr(a, name))[ok]
        out[name] = describe(d) | {"p_better": float(np.mean(d < 0)) if d.size else math.nan}
    fa, fb = failure_flags(a, limits), failure_flags(b, limits)
    out["failures"] = {k: dict(a=int(fa[k].sum()), b=int(fb[k].sum()), only_a=int((fa[k] & ~fb[k]).sum()),
                               only_b=int((fb[k] & ~fa[k]).sum())) for k in fa}
    return out
