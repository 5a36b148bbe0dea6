"""The feasible set of a tuning search, in log-gains x (..., n) = (log M, log D, log K), n = 18
for constant gains or 18 m for a schedule of m knots (each third knot-major, `problem.flat`): a
box about the start and the discrete-stability margins on every knot (`Bounds`), for a schedule
Kronander-Billard's condition (`gainsched.kb_margin`), the projection onto it, the projected
gradient on its faces, and Sobol starting points."""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from coopctl.errors import ConfigError


class Bounds(NamedTuple):
    """The feasible set in log-gains: a box lo <= x <= hi (n,) and the discrete-stability
    margin log D - log M <= log_d and log K - log M <= log_k on motion axes (dt D/M <= margin,
    dt^2 K/M <= margin) of every knot; `active` (n,) marks the tuned entries (K_t on force axes
    is not); `tau` > 0: a schedule's blend, whose Kronander-Billard margin must stay >= KB_MIN."""

    lo: np.ndarray
    hi: np.ndarray
    active: np.ndarray
    motion: np.ndarray
    log_d: float
    log_k: float
    tau: float = 0.0

    @property
    def knots(self) -> int:
        """Knots m of the gain sets searched (1 for constant gains)."""
        return self.lo.shape[-1] // 18

    def thirds(self, x):
        """Views (log M, log D, log K) (..., m, 6) of x (..., n)."""
        n = x.shape[-1] // 3
        return tuple(x[..., i * n:(i + 1) * n].reshape(x.shape[:-1] + (n // 6, 6)) for i in range(3))


KB_MIN = 0.05  # the least Kronander-Billard margin a tuned schedule keeps (1 for constant gains)


def bounds(x0, selection, dt: float, box: float = 100.0, margin: float = 1.0, tau: float = 0.0) -> Bounds:
    """`Bounds` of a box of a factor `box` about the start x0 (n,) and the stability `margin`
    (a schedule's box: about its least and largest knot, the same for every knot, so that the set
    is convex in the knots' mean); raises `ConfigError` if the set is empty."""
    motion = np.asarray(selection) > 0.5
    x0 = np.asarray(x0, np.float64)
    m = x0.shape[-1] // 18
    active = np.concatenate([np.ones(12 * m, bool), np.tile(motion, m)])
    w = math.log(box)
    span = x0.reshape(3, m, 6)
    lo0, hi0 = (np.repeat(f(span, 1, keepdims=True), m, 1).reshape(-1) for f in (np.min, np.max))
    lo, hi = np.where(active, lo0 - w, x0), np.where(active, hi0 + w, x0)
    b = Bounds(lo, hi, active, motion, math.log(margin / dt), math.log(margin / dt ** 2), float(tau) if m > 1 else 0.0)
    lm, ld, lk = b.thirds(lo)
    hm = b.thirds(hi)[0]
    short = [(f"D_t[{i}]", "dt D/M") for i in range(6) if np.any(ld[:, i] - hm[:, i] > b.log_d)] + [
        (f"K_t[{i}]", "dt^2 K/M") for i in range(6) if motion[i] and np.any(lk[:, i] - hm[:, i] > b.log_k)]
    if short:
        raise ConfigError([("tune", "box/margin", f"even the box's lowest {n} over its highest M_t has {what} > "
                            f"margin {margin:g}; widen tune.box or raise tune.margin") for n, what in short])
    return b


def project(b: Bounds, x) -> np.ndarray:
    """The feasible point near x (..., n): clipped to the box, then each margin violation split
    between log M (up) and log D or log K (down), a few rounds, then D and K capped exactly; a
    schedule's knots then drawn toward their mean on each motion axis, as little as keeps its
    Kronander-Billard margin >= KB_MIN (the mean of feasible knots is feasible: the rest holds)."""
    x = np.array(x, np.float64)
    m, d, k = b.thirds(x)
    lo, hi = b.thirds(b.lo), b.thirds(b.hi)
    mot = b.motion
    for _ in range(4):
        x[:] = np.clip(x, b.lo, b.hi)
        m, d, k = b.thirds(x)
        v = np.maximum(d - m - b.log_d, 0.0)
        d -= v / 2
        m += v / 2
        v = np.where(mot, np.maximum(k - m - b.log_k, 0.0), 0.0)
        k -= v / 2
        m += v / 2
        x[:] = _join(b, m, d, k, x.shape)
    x[:] = np.clip(x, b.lo, b.hi)
    m, d, k = b.thirds(x)
    need = np.maximum(lo[1] - b.log_d, np.where(mot, lo[2] - b.log_k, -np.inf))
    m = np.minimum(np.maximum(m, need), hi[0])  # so that D and K can be capped inside their box
    d = np.minimum(d, m + b.log_d)
    k = np.where(mot, np.minimum(k, m + b.log_k), k)
    x[:] = _join(b, m, d, k, x.shape)
    return _kb(b, x) if b.tau > 0 else x


def _join(b: Bounds, m, d, k, shape):
    """x (shape) from its thirds (..., m, 6)."""
    return np.concatenate([y.reshape(shape[:-1] + (-1,)) for y in (m, d, k)], -1)


def kb(b: Bounds, x) -> np.ndarray:
    """The least Kronander-Billard margin over motion axes (...) of x (..., n) (1 without a schedule)."""
    m, d, k = b.thirds(np.asarray(x, np.float64))
    from coopctl import gainsched

    mu = gainsched.kb_logs(d - m, k - m, b.tau) if b.tau > 0 else np.ones(m.shape[:-2] + (6,))
    return np.min(np.where(b.motion, mu, np.inf), -1)


def _kb(b: Bounds, x) -> np.ndarray:
    """x (..., n) with each motion axis's knots drawn toward their mean, log M, D and K alike, by the
    largest factor in [0, 1] (bisection) whose Kronander-Billard margin is >= KB_MIN."""
    from coopctl import gainsched

    m, d, k = b.thirds(x)
    mean = [y.mean(-2, keepdims=True) for y in (m, d, k)]
    shrunk = lambda lam: [c + lam[..., None, :] * (y - c) for y, c in zip((m, d, k), mean)]

    def margin(lam):
        sm, sd, sk = shrunk(lam)
        return gainsched.kb_logs(sd - sm, sk - sm, b.tau)

    lo_, hi_ = np.zeros(m.shape[:-2] + (6,)), np.ones(m.shape[:-2] + (6,))
    ok = margin(hi_) >= KB_MIN
    for _ in range(40):
        mid = (lo_ + hi_) / 2
        good = margin(mid) >= KB_MIN
        lo_, hi_ = np.where(good, mid, lo_), np.where(good, hi_, mid)
    lam = np.where(ok | ~b.motion, 1.0, lo_)
    keep = lam[..., None, :] == 1.0  # untouched axes keep their bits (a projection of a feasible point is itself)
    return _join(b, *(np.where(keep, y, z) for y, z in zip((m, d, k), shrunk(lam))), x.shape)


def faces(b: Bounds) -> tuple[np.ndarray, np.ndarray]:
    """The linear part of the set as inequalities rows @ x <= c: box faces, then the margins
    (motion axes' K) of every knot."""
    n = b.lo.size
    t, eye = n // 3, np.eye(n)
    mot = np.tile(b.motion, b.knots)
    rows = np.concatenate([-eye, eye, eye[t:2 * t] - eye[:t], (eye[2 * t:] - eye[:t])[mot]])
    return rows, np.concatenate([-b.lo, b.hi, np.full(t, b.log_d), np.full(int(mot.sum()), b.log_k)])


def newton_step(b: Bounds, x, g, a, trust: float) -> np.ndarray:
    """The step d (n,) from a feasible x (n,) that minimises g . d + d^T a d / 2 (g (n,), a
    (n, n) positive definite on the tuned entries) with x + d in the set and |d_i| <= trust:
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
        d = np.zeros(x.shape[-1])
        d[act] = free
        return d
    keep = np.any(ra != 0, 1)  # faces of the untuned entries only: nothing to keep
    ra, slack = ra[keep], slack[keep]
    res = minimize(lambda d: ga @ d + 0.5 * d @ aa @ d, np.zeros(act.sum()), jac=lambda d: ga + aa @ d,
                   method="SLSQP", bounds=[(-trust, trust)] * int(act.sum()),
                   constraints=[{"type": "ineq", "fun": lambda d: slack - ra @ d, "jac": lambda d: -ra}],
                   options={"maxiter": 200, "ftol": 1e-12})
    d = np.zeros(x.shape[-1])
    if np.all(np.isfinite(res.x)):
        d[act] = res.x
    return d


def tangent(b: Bounds, x, g, eps: float = 1e-9) -> np.ndarray:
    """The projected gradient t (..., n) of a finite g at a feasible x (the same shape): -t is
    the feasible direction nearest -g (Moreau: t = g + A^T lam, lam >= 0 the NNLS multipliers of
    the faces A active at x, box faces and margins, linear in log-gains), so a small step against
    t stays in the set; g . t >= 0, and t = g inside it. `search.adam` feeds t to Adam, whose
    moments then never build up the part of the gradient that presses into an active face."""
    from scipy.optimize import nnls

    x, g = np.asarray(x, np.float64), np.asarray(g, np.float64)
    if x.shape != g.shape or not np.all(np.isfinite(g)):
        raise ValueError(f"tangent: x and g must have one shape and g be finite; got {x.shape} and {g.shape}")
    rows, c = faces(b)
    flat_x, flat_g = x.reshape(-1, b.lo.size), g.reshape(-1, b.lo.size)
    active = flat_x @ rows.T - c >= -eps
    out = flat_g.copy()
    for i in np.flatnonzero(active.any(-1)):
        a = rows[active[i]]
        out[i] = flat_g[i] + a.T @ nnls(a.T, -flat_g[i])[0]
    return out.reshape(g.shape)


def margins(x, dt: float) -> dict:
    """The largest dt D/M and dt^2 K/M (motion axes with K > 0) of log-gains x (n,), every knot."""
    g = np.exp(np.asarray(x, np.float64))
    t = g.shape[-1] // 3
    m, d, k = g[..., :t], g[..., t:2 * t], g[..., 2 * t:]
    return {"dt_D_over_M": float(np.max(dt * d / m)), "dt2_K_over_M": float(np.max(dt * dt * k / m))}


def starts(b: Bounds, x0, k: int, spread: float = 3.0, seed: int = 0) -> np.ndarray:
    """k starting points (k, n): x0 first, then a scrambled Sobol design over a factor `spread`
    about x0 on the tuned entries, projected onto the feasible set."""
    from scipy.stats import qmc

    x = np.repeat(np.asarray(x0, np.float64)[None], k, 0)
    if k > 1:
        u = qmc.Sobol(int(b.active.sum()), scramble=True, seed=seed).random_base2(max(0, k - 2).bit_length())[:k - 1]
        x[1:, b.active] += (2 * u - 1) * math.log(spread)
    return project(b, x)

