"""The tuning objective, accumulated along a rollout without storing it.

MODEL.md, "Tuning objective", measured on the true h_e (never the sensor's reading):

    J = RMS_t,force axes (h^d - h_e) + RMS_t,motion axes (w_j e_j)

with `e` the true tool pose error in {C} and `w_j` per-axis weights in N/m or N/rad (all
`w_m = 1e3` by default: a millimetre of depth error weighs as a newton). With equal weights
the second term is `w_m * RMS(e)` over the motion axes.

A sample whose state leaves documented bounds (`BOUND_POS` metres from the origin of {C},
`BOUND_SPEED` m/s or rad/s) or stops being finite is *diverged*: from that step on its state
is frozen (so nothing downstream turns into NaN) and its objective is flagged.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from coopctl import hic, linalg, quat, rollout

BOUND_POS = 100.0
BOUND_SPEED = 100.0
W_MOTION = 1e3
GRAD_MODES = ("reverse", "forward", "truncated")


class Acc(NamedTuple):
    """Running sums over a rollout: squared force errors (force axes), squared weighted
    motion errors (motion axes), squared depth error (y of {C}), max internal force, the number
    of steps summed, whether the sample diverged, and whether it did so by turning non-finite
    (else it left the documented bounds)."""

    force_sq: jax.Array
    motion_sq: jax.Array
    depth_sq: jax.Array
    internal_max: jax.Array
    steps: jax.Array
    diverged: jax.Array
    nonfinite: jax.Array


class Metrics(NamedTuple):
    """Per-sample results: objective J, RMS force error (N), RMS depth error (m), max internal
    force (N), diverged flag, and (of a diverged sample) whether its state turned non-finite;
    `diverged & ~nonfinite` is a sample that left the documented bounds."""

    objective: jax.Array
    rms_force: jax.Array
    rms_depth: jax.Array
    internal_max: jax.Array
    diverged: jax.Array
    nonfinite: jax.Array


def faults(m: Metrics) -> dict:
    """Counts of diverged samples (host side), split into non-finite and out-of-bounds ones."""
    div, nonfin = np.asarray(m.diverged, bool), np.asarray(m.nonfinite, bool)
    return {"diverged": int(div.sum()), "nonfinite": int((div & nonfin).sum()), "out_of_bounds": int((div & ~nonfin).sum())}


def zeros(dtype) -> Acc:
    z = jnp.zeros((), dtype)
    f = jnp.zeros((), bool)
    return Acc(z, z, z, z, jnp.zeros((), jnp.int32), f, f)


def motion_error(plan, pos_c, quat_c):
    """Tool pose error (6,) in {C}: (position - desired, e_R(q, q_d))."""
    return jnp.concatenate([pos_c - plan.pos, quat.error(quat_c, plan.quat)], -1)


def add(acc: Acc, plan, weights, row: rollout.Log, on=True) -> Acc:
    """Add one logged step to the sums (unless `on` is false: a step inside the settling time)."""
    sel = plan.selection > 0.5
    ferr = jnp.where(sel, 0.0, row.wrench_des_c - row.wrench_env_c)
    e = motion_error(plan, row.tool_pos_c, row.tool_quat_c)
    merr = jnp.where(sel, weights * e, 0.0)
    w = jnp.asarray(on, acc.force_sq.dtype)
    return Acc(
        acc.force_sq + w * linalg.total(ferr * ferr),
        acc.motion_sq + w * linalg.total(merr * merr),
        acc.depth_sq + w * (e[1] * e[1]),
        jnp.where(on, jnp.maximum(acc.internal_max, row.internal_force), acc.internal_max),
        acc.steps + jnp.asarray(on, jnp.int32),
        acc.diverged,
        acc.nonfinite,
    )


def _sqrt(x):
    """sqrt with a finite gradient at 0."""
    pos = x > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)


def finish(acc: Acc, plan) -> Metrics:
    """Metrics from the sums."""
    sel = plan.selection > 0.5
    n = jnp.maximum(acc.steps, 1).astype(acc.force_sq.dtype)
    n_force = jnp.maximum(jnp.sum(~sel), 1)
    n_motion = jnp.maximum(jnp.sum(sel), 1)
    rms_force = _sqrt(acc.force_sq / (n * n_force))
    j = rms_force + _sqrt(acc.motion_sq / (n * n_motion))
    return Metrics(j, rms_force, _sqrt(acc.depth_sq / n), acc.internal_max, acc.diverged, acc.nonfinite)


def _bad(state: rollout.State, params) -> tuple[jax.Array, jax.Array]:
    """(non-finite, outside the documented bounds)."""
    leaves = jax.tree.leaves((state.plant, state.ref))
    finite = jnp.isfinite(sum(linalg.total(0.0 * x) for x in leaves))  # 0 x is NaN where x is not finite
    largest = lambda x: functools.reduce(jnp.maximum, [jnp.abs(x[i]) for i in range(x.shape[0])])
    far = largest(state.plant.pos - params.init.pos) > BOUND_POS
    fast = largest(state.plant.twist) > BOUND_SPEED
    return ~finite, far | fast


def guarded_step(cfg, params, gains, weights, key, carry, skip=0):
    """One step that adds to the sums (from step `skip` on) and freezes a diverged sample."""
    s, acc = carry
    s2, row = rollout.step(cfg, params, gains, s, key)
    nonfinite, out = _bad(s2, params)
    dead = acc.diverged | nonfinite | out
    acc2 = add(acc, params.plan, weights, row, True if not skip else s.step >= skip)
    keep = lambda new, old: jax.tree.map(lambda a, b: jnp.where(dead, b, a), new, old)
    # The step count advances regardless, so that it stays one number for the whole batch.
    return keep(s2, s)._replace(step=s2.step), keep(acc2, acc)._replace(
        diverged=dead, nonfinite=acc.nonfinite | (~acc.diverged & nonfinite))


def _segment_length(n: int) -> int:
    """About sqrt(n), a divisor of n where one is near (a remainder segment doubles compile time)."""
    root = n ** 0.5
    divisors = [d for d in range(max(1, int(root / 4)), int(4 * root) + 1) if n % d == 0]
    return min(divisors, key=lambda d: abs(d - root)) if divisors else max(1, round(root))


def evaluate(cfg, params, gains, key, n_steps: int, weights, *, segment: int | None = None, window: int | None = None,
             skip: int = 0):
    """Metrics of one rollout of `n_steps` from the initial state, without storing it.

    The first `skip` steps (a settling time) run but are not counted in the metrics.
    The scan runs in checkpointed segments of `segment` steps (default ~sqrt(n_steps)), so a
    reverse-mode gradient keeps one state per segment plus one segment's residuals. With
    `window`, the gradient is stopped at the first segment start of every `window` steps
    (truncated backpropagation through time).
    """
    seg = min(segment or _segment_length(n_steps), n_steps)
    state = rollout.init(params)
    carry = (state, zeros(params.gravity.dtype))

    def body(c, _):
        return guarded_step(cfg, params, gains, weights, key, c, skip), None

    def block(c, start, length):
        if window:
            cut = (start % window) < seg
            s = jax.tree.map(lambda x: jnp.where(cut, jax.lax.stop_gradient(x), x), c[0])
            c = (s, c[1])
        return jax.lax.scan(body, c, None, length=length)[0]

    full = jax.checkpoint(lambda c, start: block(c, start, seg), prevent_cse=False)
    starts = jnp.arange(n_steps // seg) * seg
    carry = jax.lax.scan(lambda c, start: (full(c, start), None), carry, starts)[0]
    rem = n_steps % seg
    if rem:
        carry = jax.checkpoint(lambda c: block(c, n_steps - rem, rem), prevent_cse=False)(carry)
    return finish(carry[1], params.plan)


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


@functools.partial(jax.jit, static_argnames=("cfg", "n_steps", "segment", "window"))
def _metrics(cfg, params, gains, keys, weights, n_steps, segment=None, window=None):
    def one(g, k):
        return evaluate(cfg, params, g, k, n_steps, weights, segment=segment, window=window)

    over_seeds = jax.vmap(one, in_axes=(None, 0))
    if gains.M.ndim == 2:
        return jax.vmap(over_seeds, in_axes=(0, None))(gains, keys)
    return over_seeds(gains, keys)


def metrics(scenario, gains, keys, *, duration=None, weights=None, noise=True, segment=None, window=None,
            fast=False) -> Metrics:
    """Per-sample `Metrics` of gains (leaves (6,) or (B, 6)) over seeds `keys` (S,): shape (S,) or (B, S).

    Every gain set sees the same S seeds (common random numbers). `fast`: run the elementwise
    step of `coopctl.kernel` with the scene compiled in, where it applies (analytic backend,
    diagonal arm impedances; not differentiable in reverse mode); equal to float32 rounding.
    """
    n = rollout.n_steps_of(scenario, duration)
    cfg = dataclasses.replace(scenario.config, noise=bool(noise))
    params = rollout.cast(scenario.params)
    gains = rollout.cast(hic.Gains(*gains))
    w = default_weights(scenario) if weights is None else rollout.cast(jnp.broadcast_to(jnp.asarray(weights, float), (6,)))
    if fast and fast_applies(cfg, params):
        from coopctl import kernel

        b = gains.M.shape[:-1]
        s = keys.shape[0]
        flat = hic.Gains(*(jnp.repeat(jnp.reshape(x, (-1, 6)), s, 0) for x in gains))
        ks = jnp.tile(keys, int(np.prod(b, dtype=int)))
        m = kernel.metrics(cfg, kernel.Const(params, w), flat, ks, n_steps=n)
        return Metrics(*(x.reshape(b + (s,)) for x in m))
    return _metrics(cfg, params, gains, keys, w, n, segment, window)


def fast_applies(cfg, params) -> bool:
    """Whether `coopctl.kernel` covers a configuration (analytic backend, diagonal arms)."""
    from coopctl import kernel
    from coopctl.errors import ConfigError

    try:
        kernel.check(cfg, params)
    except ConfigError:
        return False
    return True


def reduce(m: Metrics, alpha: float | None = None):
    """Objective over seeds (last axis), diverged samples left out: the mean, or CVaR_alpha."""
    ok = ~m.diverged
    count = jnp.sum(ok, -1)
    if alpha:
        val = cvar(jnp.where(ok, m.objective, 0.0), alpha, ok)
    else:
        val = jnp.sum(jnp.where(ok, m.objective, 0.0), -1) / jnp.maximum(count, 1)
    return jnp.where(count > 0, val, jnp.nan)


def objective(scenario, gains, keys, *, duration=None, weights=None, alpha=None, noise=True):
    """The tuning objective J: (B,) for gains leaves (B, 6), a scalar for (6,).

    Each value is the mean over the same S seeds `keys` (S,) (or CVaR at level `alpha`),
    leaving diverged samples out (NaN if every seed diverged). Differentiable in the gains.
    `weights` (6,) or a scalar: motion-axis weights, N/m or N/rad (default 1e3).
    """
    return reduce(metrics(scenario, gains, keys, duration=duration, weights=weights, noise=noise), alpha)
