"""The tuning objective, accumulated along a rollout without storing it.

MODEL.md, "Tuning objective", measured on the true h_e (never the sensor's reading):

    J = RMS_t,force axes (h^d - h_e) + RMS_t,motion axes (w_j e_j)

with `e` the true tool pose error in {C} and `w_j` per-axis weights in N/m or N/rad (all
`w_m = 1e3` by default: a millimetre of depth error weighs as a newton). With equal weights
the second term is `w_m * RMS(e)` over the motion axes.

A sample whose state leaves documented bounds (`BOUND_POS` metres from its start,
`BOUND_SPEED` m/s or rad/s) or stops being finite is *diverged*: from that step on its state
is frozen (so nothing downstream turns into NaN) and its result code (`RESULTS`) says why.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from coopctl import linalg as la
from coopctl import quat, requirements, rollout

BOUND_POS = 100.0
BOUND_SPEED = 100.0
W_MOTION = 1e3
REQUIREMENTS = "requirements"  # the failure event "a requirement broken" (a limit of a study, `excess`)
GRAD_MODES = ("reverse", "forward", "truncated")


OK, NONFINITE, OUT_OF_BOUNDS, INVALID_PLANT = range(4)
RESULTS = ("ok", "nonfinite", "out_of_bounds", "invalid_plant")  # a sample's result code, by value


class Acc(NamedTuple):
    """Running sums over a rollout: squared force errors (force axes), squared weighted
    motion errors (motion axes), squared depth error (y of {C}), max internal force, the number
    of steps summed, the sample's result code (int32, `RESULTS`: set once, by the guard), and
    each requirement's worst margin so far (a tuple, `coopctl.requirements.margin`; +inf at first)
    its summed squared shortfall from `requirements.ROOM` (`requirements.shortfall`) and the
    steps where one of its bounds held."""

    force_sq: jax.Array
    motion_sq: jax.Array
    depth_sq: jax.Array
    internal_max: jax.Array
    steps: jax.Array
    result: jax.Array
    margin: tuple = ()
    short: tuple = ()
    held: tuple = ()


class Metrics(NamedTuple):
    """Per-sample results: objective J, RMS force error (N), RMS depth error (m), max internal
    force (N), and the result code (`RESULTS`): ok, non-finite, out of the documented bounds
    (the guard's, `guarded_step`), or not a valid plant (a drawn plant outside its support, set
    by `montecarlo` over whatever its rollout gave). Every sample that is not ok is *diverged*:
    left out of the statistics and counted as a failure. `margins` (..., R): each requirement's
    worst margin over the run in units of its scale (`coopctl.requirements`; >= 0: met);
    `shortfalls` (..., R): the RMS, over the steps where one of its bounds holds, of how far its
    margin falls short of `requirements.ROOM` (0 where it never does), what tuning drives to 0."""

    objective: jax.Array
    rms_force: jax.Array
    rms_depth: jax.Array
    internal_max: jax.Array
    result: jax.Array
    margins: jax.Array
    shortfalls: jax.Array

    @property
    def requirements(self):
        """The worst requirement violation (-margin, >0: one is broken; -inf without requirements)."""
        return -self.margins.min(-1, initial=np.inf)

    @property
    def diverged(self):
        return self.result != OK

    @property
    def nonfinite(self):
        return self.result == NONFINITE

    @property
    def out_of_bounds(self):
        return self.result == OUT_OF_BOUNDS

    @property
    def invalid_plant(self):
        return self.result == INVALID_PLANT


COLUMNS = ("objective", "rms_force", "rms_depth", "internal_max", "diverged", "nonfinite")  # of tables and summaries


def columns(m: Metrics) -> dict:
    """{column: array} of `COLUMNS` (the flags as bool), as sample tables and summaries write them."""
    return {c: getattr(m, c) for c in COLUMNS}


def from_columns(cols: dict) -> Metrics:
    """`Metrics` from `columns`' dict (a diverged sample that is not non-finite is out of bounds)."""
    div, nonfin = np.asarray(cols["diverged"], bool), np.asarray(cols["nonfinite"], bool)
    code = np.where(div, np.where(nonfin, NONFINITE, OUT_OF_BOUNDS), OK).astype(np.int32)
    none = np.zeros(code.shape + (0,))
    return Metrics(*(np.asarray(cols[c]) for c in COLUMNS[:4]), code, *(np.asarray(cols.get(k, none))
                                                                        for k in ("margins", "shortfalls")))


def faults(m: Metrics) -> dict:
    """Counts of diverged samples (host side), by result code; `invalid_plant` only where one was."""
    r = np.asarray(m.result)
    out = {"diverged": int((r != OK).sum())} | {k: int((r == c).sum()) for c, k in enumerate(RESULTS) if c}
    return out if out["invalid_plant"] else {k: v for k, v in out.items() if k != "invalid_plant"}


def excess(m: Metrics, limits: dict, xp=jnp):
    """How far each sample is past `limits` ({metric: limit}): the largest log(metric / limit)
    over them (for "requirements" the worst violation, `Metrics.requirements`), so >= 0 where one
    is broken; +inf where the sample diverged. `xp`: jnp (traced, differentiable) or np (host
    side, float64)."""
    dt = xp.float64 if xp is np else None
    tiny = 1e-300 if xp is np else 1e-30
    term = lambda n, v: (xp.asarray(m.requirements, dt) if n == REQUIREMENTS
                         else xp.log(xp.maximum(xp.asarray(getattr(m, n), dt), tiny) / v))
    s = xp.max(xp.stack([term(n, v) for n, v in limits.items()]), 0)
    return xp.where(xp.asarray(m.diverged, bool) | xp.isnan(s) | (s == xp.inf), xp.inf, s)  # -inf: no bound held


def shaped(m: Metrics, shape: tuple) -> Metrics:
    """Metrics of one batch axis (N, ...) with it reshaped to `shape` (prod(shape) = N)."""
    return Metrics(*(x.reshape(tuple(shape) + x.shape[1:]) for x in m))


def gain_set(m: Metrics, i: int = 0) -> Metrics:
    """The i-th gain set's Metrics (C,) of Metrics (C, G)."""
    return Metrics(*(x[:, i] for x in m))


def zeros(dtype, shape=(), requirements: int = 0) -> Acc:
    z = jnp.zeros(shape, dtype)
    i = jnp.zeros(shape, jnp.int32)
    return Acc(z, z, z, z, i, i, tuple(jnp.full(shape, jnp.inf, dtype) for _ in range(requirements)), (z,) * requirements,
               (i,) * requirements)


def motion_error(pos_c, quat_c, pos_des, quat_des):
    """Tool pose error (6) in {C}: (position - desired, e_R(q, q_d)); tuples or arrays (..., k)."""
    if not la.is_tuple_form(pos_c):
        return la.join(motion_error(*(la.split(x, "v") for x in (pos_c, quat_c, pos_des, quat_des))), "v")
    return la.vsub(pos_c, pos_des) + quat.error(quat_c, quat_des)


def residuals(weights, row):
    """One step's residuals (tuple form): force errors h^d - h_e (6, N, 0 on motion axes) and
    weighted motion errors w_j e_j (6, 0 on force axes), and the depth error e_y (m, 0 where y
    is a force axis), against the desired pose and the selection of the row's step."""
    e = motion_error(row.tool_pos_c, row.tool_quat_c, row.tool_pos_des_c, row.tool_quat_des_c)
    force, motion = [], []
    for j in range(6):
        sel = row.selection[j] > 0.5
        force.append(jnp.where(sel, 0.0, la.sub(row.wrench_des_c[j], row.wrench_env_c[j])))
        motion.append(jnp.where(sel, la.mul(weights[j], e[j]), 0.0))
    y = row.selection[1]  # the depth error counts where y is a motion axis (always, for the raster)
    depth = e[1] if la.known(y) and y > 0.5 else jnp.where(y > 0.5, e[1], 0.0)
    return tuple(force), tuple(motion), depth


def axes(plan):
    """(force, motion): (6,) booleans, the axes that are force (motion) axes at some step of a
    plan (arrays; a waypoints plan's over its segments)."""
    seg = jnp.asarray(plan.segments.selection) > 0.5
    if seg.shape[-2]:
        return jnp.any(~seg, -2), jnp.any(seg, -2)
    sel = jnp.asarray(plan.selection) > 0.5
    return ~sel, sel


def add(acc: Acc, weights, row, on=True, res=None, reqs=(), t=None) -> Acc:
    """Add one step's `rollout.Log` row (tuple form) to the sums (unless `on` is false: a step
    inside the settling time). `weights` (6) in tuple form; `res`: the row's `residuals`, where
    the caller has them; `reqs`: requirements whose worst margins take the row at time `t` (s)
    (every step counts: their envelopes give their own times)."""
    force, motion, depth = residuals(weights, row) if res is None else res
    fsq = functools.reduce(lambda a, b: a + b, [f * f for f in force])
    msq = functools.reduce(lambda a, b: a + b, [m * m for m in motion])
    won = 1.0 if on is True else jnp.where(on, 1.0, 0.0)
    internal = jnp.maximum(acc.internal_max, row.internal_force)
    return Acc(
        acc.force_sq + la.mul(won, fsq), acc.motion_sq + la.mul(won, msq), acc.depth_sq + la.mul(won, depth * depth),
        internal if on is True else jnp.where(on, internal, acc.internal_max),
        acc.steps + (1 if on is True else jnp.where(on, 1, 0)), acc.result, *_margins(acc, row, reqs, t))


def _margins(acc: Acc, row, reqs, t) -> tuple:
    """(worst margins, summed squared shortfalls, steps held) of the requirements after a row at t."""
    assert len(acc.margin) == len(reqs), "the sums carry a margin for each requirement (`zeros`)"
    m = [requirements.margin(r, row, t) for r in reqs]
    return (tuple(jnp.minimum(a, x) for a, x in zip(acc.margin, m)),
            tuple(a + requirements.shortfall(x) for a, x in zip(acc.short, m)),
            tuple(a + jnp.where(x < jnp.inf, 1, 0) for a, x in zip(acc.held, m)))


def _sqrt(x):
    """sqrt with a finite gradient at 0."""
    pos = x > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)


def counts(plan):
    """(force, motion) axes of a plan (`axes`), counted (at least 1 each): what the RMS terms divide by."""
    return tuple(jnp.maximum(jnp.sum(a, -1), 1) for a in axes(plan))


def finish(acc: Acc, plan) -> Metrics:
    """Metrics from the sums (plan arrays; sums of any shape)."""
    n = jnp.maximum(acc.steps, 1).astype(acc.force_sq.dtype)
    n_force, n_motion = counts(plan)
    rms_force = _sqrt(acc.force_sq / (n * n_force))
    j = rms_force + _sqrt(acc.motion_sq / (n * n_motion))
    stack = lambda xs: jnp.stack(xs, -1) if xs else jnp.zeros(acc.result.shape + (0,), acc.force_sq.dtype)
    short = _sqrt(stack(acc.short) / jnp.maximum(stack(acc.held), 1).astype(acc.force_sq.dtype))
    return Metrics(j, rms_force, _sqrt(acc.depth_sq / n), acc.internal_max, acc.result, stack(acc.margin), short)


def beyond(offset, speed):
    """Whether a state is out of the documented bounds: its largest position offset from the
    start (m) over `BOUND_POS` or its largest speed (m/s, rad/s) over `BOUND_SPEED` (jnp or np)."""
    return (offset > BOUND_POS) | (speed > BOUND_SPEED)


def code(nonfinite, out, xp=jnp):
    """The result code of a check: non-finite before out of bounds, else ok."""
    return xp.where(nonfinite, NONFINITE, xp.where(out, OUT_OF_BOUNDS, OK)).astype(xp.int32)


def bad(s: rollout.State, init_pos):
    """(non-finite, outside the documented bounds) of a state (tuple form)."""
    leaves = jax.tree.leaves((s.plant, s.ref))
    finite = functools.reduce(lambda a, b: a + b, [0.0 * x for x in leaves]) == 0.0  # 0 x is NaN unless x is finite
    far = functools.reduce(jnp.maximum, [jnp.abs(la.sub(a, b)) for a, b in zip(s.plant.pos, init_pos)])
    fast = functools.reduce(jnp.maximum, [jnp.abs(x) for x in s.plant.twist])
    return ~finite, beyond(far, fast)


def guarded_step(cfg, plant, p, gains, weights, held, carry, skip: int = 0):
    """One step (`rollout.step`) that adds to the sums (from step `skip` on) and freezes a
    diverged sample: its state stops where it was, its sums stop growing and its result code
    is the first fault's, so nothing downstream turns into NaN. This is the one guard: every
    driver steps through it (`guard`). Tuple form; `carry` is (state, `Acc`)."""
    s, acc = carry
    s2, row = rollout.step(cfg, plant, p, gains, s, held)
    acc2 = add(acc, weights, row, True if not skip else s.step >= skip, reqs=cfg.requirements, t=s.step * cfg.dt)
    return guard(p, carry, (s2, acc2))[:2]


def guard(p, before, after):
    """The guard's rule on one step, (state, `Acc`) before and after it: (state, sums, stop), the
    step taken unless the sample is or becomes diverged (then the carry before it, the first
    fault's result code, and `stop` true). The step count advances regardless, so that it stays
    one number for the whole batch."""
    (s, acc), (s2, acc2) = before, after
    dead = acc.result != OK
    result = jnp.where(dead, acc.result, code(*bad(s2, p.init.pos)))
    stop = result != OK
    keep = lambda new, old: hold(stop, new, old)
    return keep(s2, s)._replace(step=s.step + 1), keep(acc2, acc)._replace(result=result), stop


def hold(stop, new, old):
    """`old` where `stop`, else `new` (pytrees of the same structure, `old`'s dtypes)."""
    return jax.tree.map(lambda a, b: jnp.where(stop, b, a).astype(jnp.result_type(b)), new, old)


def segment_length(n: int) -> int:
    """About sqrt(n), a divisor of n where one is near (a remainder segment doubles compile time)."""
    root = n ** 0.5
    divisors = [d for d in range(max(1, int(root / 4)), int(4 * root) + 1) if n % d == 0]
    return min(divisors, key=lambda d: abs(d - root)) if divisors else max(1, round(root))


def default_weights(scenario, w_motion: float = W_MOTION):
    """Per-axis motion weights (6,): w_m on every axis (only motion axes count)."""
    return jnp.full((6,), w_motion, rollout.float_dtype())


def cvar(values, alpha: float, mask=None):
    """Conditional value at risk: mean of the worst (largest) ceil(alpha n) values, over `mask`."""
    values = jnp.asarray(values)
    n = values.shape[-1]
    if mask is not None:
        values = jnp.where(mask, values, -jnp.inf)
        count = jnp.sum(mask, -1)
    else:
        count = jnp.full(values.shape[:-1], n)
    srt = -jnp.sort(-values, axis=-1)  # descending
    k = jnp.maximum(jnp.ceil(alpha * count), 1)
    take = jnp.arange(n) < k[..., None]
    return jnp.sum(jnp.where(take, srt, 0.0), -1) / k


def reduce(m: Metrics, alpha: float | None = None):
    """Objective over seeds (last axis), diverged samples left out: the mean, or CVaR_alpha."""
    ok = ~m.diverged
    count = jnp.sum(ok, -1)
    if alpha:
        val = cvar(jnp.where(ok, m.objective, 0.0), alpha, ok)
    else:
        val = jnp.sum(jnp.where(ok, m.objective, 0.0), -1) / jnp.maximum(count, 1)
    return jnp.where(count > 0, val, jnp.nan)
