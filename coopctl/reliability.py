"""First- and second-order reliability (FORM, SORM) on any batched limit state in a
standard-normal space: the design point (the failure nearest the origin) by iHL-RF, the
reliability index beta, Phi(-beta) and Breitung's correction from the failure surface's
curvatures (Ditlevsen & Madsen, "Structural Reliability Methods"; Zhang & Der Kiureghian 1995 for
the merit-function line search; Breitung 1984). Host NumPy in float64; the limit state
evaluates a batch of points, e.g. a batch of closed-loop rollouts and their exact gradient
(`falsify.design`)."""

from __future__ import annotations

import math
import time
from typing import NamedTuple

import numpy as np

EPS = 1e-3  # the search aims at score EPS, so that its points break the limit by a hair, not miss it
TOL = 1e-3  # a restart has converged when its full step is shorter than TOL max(1, |u|)
PATIENCE = 4  # ... it has stalled when its nearest failure came no nearer by TOL max(1, |u|) in this many iterations
H_SORM = 0.1  # central-difference step of the gradient along the failure surface (SORM's curvatures)
COS_SAME = 0.95  # two restarts' failures whose directions are closer than this are one design point
SORM_FLOOR = 0.1  # Breitung's value is not given where some 1 + beta kappa_i < this (it blows up at 0), nor where it is >= 1
RUNNING, CONVERGED, STALLED = 0, 1, 2


class Form(NamedTuple):
    """A design-point search (`form`). u (n,): the design point (where nothing failed, the
    highest-scoring point), score: its score; beta = |u| (inf: no failure found); points: the
    distinct design points [(beta, u (n,))], nearest first; pf_form: Phi(-beta) (None: no
    failure); pf_form_sum: sum_k Phi(-beta_k) over the points, the union's first-order
    probability where their regions do not overlap. curvatures (n - 1,): the failure surface's
    principal curvatures at u, positive where it bends away from the origin; pf_sorm: Breitung's
    Phi(-beta) prod (1 + beta kappa)^(-1/2); both None where not defined (no gradient at u, u or
    a difference point at the reach, a neighbour without a score; pf_sorm also where some
    1 + beta kappa < SORM_FLOOR or it is >= 1; on
    one axis there is no curvature and pf_sorm is pf_form); sorm_asymmetry: |A - A^T| / |A| of the
    differenced Hessian (its noise); sorm_evaluations: what SORM cost. alignment: 1 - cos(u,
    gradient) at u (0 at an exact design point). evaluations and curve: the nearest failure's |u|
    after each batch; first: evaluations to the first failure (None: none); spent, seconds;
    stopped: "converged" (the restart that holds u converged), "stalled" (every restart stopped,
    that one without converging) or "budget"."""

    u: np.ndarray
    score: float
    beta: float
    points: list
    pf_form: float | None
    pf_form_sum: float | None
    curvatures: np.ndarray | None
    pf_sorm: float | None
    sorm_asymmetry: float | None
    sorm_evaluations: int
    alignment: float | None
    evaluations: np.ndarray
    curve: np.ndarray
    first: int | None
    spent: int
    seconds: float
    stopped: str


def phi_minus(beta: float) -> float:
    """Phi(-beta), the standard normal's upper tail at beta."""
    return 0.5 * math.erfc(beta / math.sqrt(2.0))


def log_phi_minus(beta: float) -> float:
    """log Phi(-beta), finite where Phi(-beta) underflows float64 (beta > 38.5)."""
    from scipy.special import log_ndtr

    return float(log_ndtr(-beta))


def form(limit_state, u0, reach, budget: int, sorm: bool = True, progress=None) -> Form:
    """FORM's design point: the failing u nearest the origin of a standard-normal space, where
    `limit_state(u (R, n)) -> (score (R,), d score / du (R, n))` is >= 0 on failure (+inf: a
    failure without a gradient, e.g. a divergence). iHL-RF from the R starts `u0` (R, n), each
    |u_i| within `reach` (n,): each restart steps toward the point of its limit state's
    linearisation (aimed at score EPS) nearest the origin, takes the step where the merit
    0.5 |u|^2 + c |score - EPS| does not rise and doubles its length (at most 1), else halves it
    (so a step into a divergence bisects onto its edge); a point that failed without a gradient
    steps halfway back toward the origin. A restart has converged at a failing point within 3 EPS
    of the limit whose full step is shorter than TOL max(1, |u|); it has stalled when its step or
    its nearest failure's progress over PATIENCE iterations fell below that, or its gradient is 0.
    Until every restart has stopped or `budget` evaluations (R an iteration). Every evaluated
    point that fails is a candidate: the search is judged by |u|, never by the score. `sorm`: then
    the curvatures at the nearest (`_curvatures`). `progress(evaluations, nearest |u|)` after each
    batch."""
    t0 = time.perf_counter()
    lim, u = np.asarray(reach, np.float64), np.asarray(u0, np.float64)
    r, dim = u.shape
    seen = _Seen(r, dim, progress)
    near = seen.near
    v, g = limit_state(u)
    seen.add(u, v, g)
    lam, state, stale = np.ones(r), np.full(r, RUNNING), np.zeros(r, int)
    while seen.n + r <= budget:
        was = near.copy()
        gn = np.linalg.norm(g, axis=1)
        fin = np.isfinite(v) & (gn > 0)
        gs = np.where(fin, gn, 1.0)
        t = (np.where(fin, np.sum(g * u, 1) - v + EPS, 0.0) / gs ** 2)[:, None] * g  # HL-RF: the linearisation's nearest point
        d = np.where(fin[:, None], np.clip(t, -lim, lim) - u, -0.5 * u)  # within reach, so that halving the step moves it
        scale = TOL * np.maximum(1.0, np.linalg.norm(u, axis=1))
        run = state == RUNNING
        state[run & fin & (v >= 0) & (v <= 3 * EPS) & (np.linalg.norm(d, axis=1) <= scale)] = CONVERGED
        state[(state == RUNNING) & ((np.isfinite(v) & (gn == 0)) | (lam * np.linalg.norm(d, axis=1) <= scale))] = STALLED
        run = state == RUNNING
        if not run.any():
            break
        cand = np.clip(u + np.where(run, lam, 0.0)[:, None] * d, -lim, lim)
        vc, gc = limit_state(cand)
        seen.add(cand, vc, gc)
        c = 2.0 * np.maximum(np.linalg.norm(u, axis=1), np.linalg.norm(t, axis=1)) / gs  # > |u| / |g|: d descends
        merit = lambda x, w: 0.5 * np.sum(x * x, 1) + c * np.abs(w - EPS)
        ok = run & (~fin | (np.isfinite(vc) & (merit(cand, vc) <= merit(u, v))))
        u, v, g = np.where(ok[:, None], cand, u), np.where(ok, vc, v), np.where(ok[:, None], gc, g)
        lam = np.where(ok, np.minimum(1.0, 2.0 * lam), 0.5 * lam)
        with np.errstate(invalid="ignore"):  # inf - inf (no failure before): NaN, and so "closer"
            closer = ~(near >= was - TOL * np.maximum(1.0, was))
        stale = np.where(np.isfinite(near) & ~closer, stale + 1, 0)
        state[(state == RUNNING) & (stale >= PATIENCE)] = STALLED
    points = _distinct(near, seen.at)
    i0 = int(np.argmin(near))
    failed = bool(np.isfinite(near[i0]))
    z, best, beta = (seen.at[i0], float(seen.at_v[i0]), float(near[i0])) if failed else (seen.top_u, seen.top, math.inf)
    stopped = "converged" if state[i0] == CONVERGED else "stalled" if (state != RUNNING).all() else "budget"
    g0, gn0 = seen.at_g[i0], float(np.linalg.norm(seen.at_g[i0]))
    smooth = failed and math.isfinite(best) and gn0 > 0
    alignment = 1.0 - float(z @ g0) / (beta * gn0) if smooth and beta > 0 else None
    kappa, asym, spent = None, None, 0
    if sorm and smooth and beta > 0 and dim > 1 and not np.any(np.abs(z) >= lim - 1e-9):
        kappa, asym, spent = _curvatures(limit_state, z, g0, r, lim)
    f = None if kappa is None else 1.0 + beta * kappa
    pf = phi_minus(beta) if failed else None
    sorm_pf = (pf if sorm and failed and dim == 1 else
               None if f is None or np.min(f) < SORM_FLOOR else pf / math.sqrt(float(np.prod(f))))
    sorm_pf = None if sorm_pf is not None and sorm_pf >= 1.0 else sorm_pf
    return Form(np.asarray(z, np.float64), best, beta, points, pf, sum(phi_minus(b) for b, _ in points) if failed else None,
                kappa, sorm_pf, asym, spent, alignment, np.asarray(seen.evaluations), np.asarray(seen.curve), seen.first,
                seen.n, time.perf_counter() - t0, stopped)


class _Seen:
    """What a search has evaluated: each restart's nearest failure (|u| `near`, u `at`, score,
    gradient), the highest score and its u, the evaluations to the first failure, and the
    nearest failure's |u| after each batch."""

    def __init__(self, r: int, dim: int, progress):
        self.near, self.at, self.at_v, self.at_g = np.full(r, np.inf), np.zeros((r, dim)), np.zeros(r), np.zeros((r, dim))
        self.top, self.top_u, self.first, self.n, self.evaluations, self.curve = -np.inf, np.zeros(dim), None, 0, [], []
        self.progress = progress

    def add(self, x, v, g):
        """A batch: points x (R, n), scores v (R,), gradients g (R, n)."""
        n = np.linalg.norm(x, axis=1)
        self.n += len(v)
        if self.first is None and np.any(v >= 0):
            self.first = self.n
        b = (v >= 0) & (n < self.near)
        self.near[b], self.at[b], self.at_v[b], self.at_g[b] = n[b], x[b], v[b], g[b]
        if np.max(v) > self.top:
            self.top, self.top_u = float(np.max(v)), x[int(np.argmax(v))]
        self.evaluations.append(self.n)
        self.curve.append(float(self.near.min()))
        if self.progress:
            self.progress(self.n, self.curve[-1])


def _distinct(near, at) -> list:
    """[(|u|, u)] of the restarts' nearest failures (|u| `near` (R,), inf: none; u `at` (R, dim)),
    nearest first, one for each direction: a failure within COS_SAME of a nearer one's is dropped."""
    points = []
    for i in np.argsort(near, kind="stable"):
        if np.isfinite(near[i]) and all(np.dot(at[i], p) < COS_SAME * near[i] * b for b, p in points):
            points.append((float(near[i]), at[i].copy()))
    return points


def _curvatures(limit_state, u, g, r: int, lim) -> tuple:
    """(principal curvatures (dim - 1,), asymmetry, evaluations) of the surface score = const
    through u, whose gradient there is g: the Hessian along an orthonormal basis q of g's
    complement by central differences of the gradient (step H_SORM; 2 (dim - 1) points, in
    batches of r), symmetrised; kappa = eig(-q^T H q / |g|). (None, None, spent) where a
    difference point leaves the reach or has no finite score."""
    n, gn = len(u), float(np.linalg.norm(g))
    q = np.linalg.qr(np.column_stack([g / gn, np.eye(n)]))[0][:, 1:n]  # (n, n - 1), orthogonal to g
    pts = np.concatenate([u + H_SORM * q.T, u - H_SORM * q.T])  # (2 (n - 1), n)
    if np.any(np.abs(pts) > lim):
        return None, None, 0
    vals, grads, spent = [], [], 0
    for a in range(0, len(pts), r):
        chunk = pts[a:a + r]
        v, gr = limit_state(np.concatenate([chunk, np.repeat(u[None], r - len(chunk), 0)]))
        vals.append(v[:len(chunk)])
        grads.append(gr[:len(chunk)])
        spent += r
    if not np.all(np.isfinite(np.concatenate(vals))):
        return None, None, spent
    gp, gm = np.split(np.concatenate(grads), 2)
    a = q.T @ ((gp - gm) / (2 * H_SORM)).T  # a[i, j] = q_i . H q_j
    sym = 0.5 * (a + a.T)
    asym = float(np.linalg.norm(a - a.T) / max(np.linalg.norm(a), 1e-300))
    return np.linalg.eigvalsh(-sym / gn), asym, spent
