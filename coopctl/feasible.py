"""The feasible set of a tuning search, in log-gains x (..., 18) = (log M, log D, log K): a box
about the start and the discrete-stability margins (`Bounds`), the projection onto it, the
projected gradient on its faces, and Sobol starting points."""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from coopctl.errors import ConfigError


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


def faces(b: Bounds) -> tuple[np.ndarray, np.ndarray]:
    """The set as linear inequalities rows @ x <= c: box faces, then the margins (motion axes' K)."""
    eye = np.eye(18)
    rows = np.concatenate([-eye, eye, eye[6:12] - eye[:6], (eye[12:] - eye[:6])[b.motion]])
    return rows, np.concatenate([-b.lo, b.hi, np.full(6, b.log_d), np.full(int(b.motion.sum()), b.log_k)])


def newton_step(b: Bounds, x, g, a, trust: float) -> np.ndarray:
    """The step d (18,) from a feasible x (18,) that minimises g . d + d^T a d / 2 (g (18,), a
    (18, 18) positive definite on the tuned entries) with x + d in the set and |d_i| <= trust:
    a convex quadratic program on the tuned entries: the free minimiser where it is inside, else
    SLSQP from d = 0 (a linear constraint set, so its steps stay feasible up to round-off;
    `project` after it)."""
    from scipy.optimize import minimize

    act = b.active
    rows, c = faces(b)
    ga, aa = g[act], a[np.ix_(act, act)]
    ra, slack = rows[:, act], c - rows @ x
    with np.errstate(all="ignore"):
        free = np.linalg.lstsq(aa, -ga, rcond=None)[0]
    if np.all(np.isfinite(free)) and np.max(np.abs(free), initial=0.0) <= trust and np.all(ra @ free <= slack + 1e-12):
        d = np.zeros(18)
        d[act] = free
        return d
    keep = np.any(ra != 0, 1)  # faces of the untuned entries only: nothing to keep
    ra, slack = ra[keep], slack[keep]
    res = minimize(lambda d: ga @ d + 0.5 * d @ aa @ d, np.zeros(act.sum()), jac=lambda d: ga + aa @ d,
                   method="SLSQP", bounds=[(-trust, trust)] * int(act.sum()),
                   constraints=[{"type": "ineq", "fun": lambda d: slack - ra @ d, "jac": lambda d: -ra}],
                   options={"maxiter": 200, "ftol": 1e-12})
    d = np.zeros(18)
    if np.all(np.isfinite(res.x)):
        d[act] = res.x
    return d


def tangent(b: Bounds, x, g, eps: float = 1e-9) -> np.ndarray:
    """The projected gradient t (..., 18) of a finite g at a feasible x (the same shape): -t is
    the feasible direction nearest -g (Moreau: t = g + A^T lam, lam >= 0 the NNLS multipliers of
    the faces A active at x, box faces and margins, linear in log-gains), so a small step against
    t stays in the set; g . t >= 0, and t = g inside it. `search.adam` feeds t to Adam, whose
    moments then never build up the part of the gradient that presses into an active face."""
    from scipy.optimize import nnls

    x, g = np.asarray(x, np.float64), np.asarray(g, np.float64)
    if x.shape != g.shape or not np.all(np.isfinite(g)):
        raise ValueError(f"tangent: x and g must have one shape and g be finite; got {x.shape} and {g.shape}")
    rows, c = faces(b)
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

