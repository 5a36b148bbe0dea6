"""The one engine every command runs on: a scenario's per-sample metrics and objective over
gain sets and seeds, through the driver of `coopctl.kernel` chosen once (Pallas on a GPU, XLA
on a CPU, or `impl`), with one plant compiled in as constants where the batch shares it.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from coopctl import gainsched, kernel, loss, policy, rollout


def weights_of(scenario, weights=None):
    """Motion weights (6,) in the run's dtype (default `loss.W_MOTION` on every axis)."""
    dt = np.dtype(rollout.float_dtype())
    if weights is None:
        return np.full((6,), loss.W_MOTION, dt)
    try:  # NumPy while concrete, so that the scene can be compiled in under a trace of the gains
        return np.broadcast_to(np.asarray(weights, dt), (6,))
    except jax.errors.TracerArrayConversionError:
        return jnp.broadcast_to(jnp.asarray(weights, dt), (6,))


def cross(gains, keys):
    """Every gain set (constants' leaves (..., 6), a schedule's (..., P, K, 6)) against every seed of
    `keys` (S,), gain-major: (the gain sets with one batch axis B * S, keys (B * S,)), B the gain
    sets (common random numbers)."""
    s = keys.shape[0]
    flat = gainsched.map_batch(lambda x: jnp.repeat(x, s, 0), gains)
    return flat, jnp.tile(keys, int(np.prod(gainsched.batch_shape(gains), dtype=int)))


def needs(gains) -> str:
    """What of these gains the Pallas driver cannot run (`policy.driver`'s `needs`), or ""."""
    return "gain schedules" if gainsched.is_schedule(gains) else ""


def metrics(scenario, gains, keys, *, duration=None, weights=None, noise=True, impl=None, skip: int = 0,
            checkpoint: bool = False, window: int | None = None, plants=None, forward: bool = False) -> loss.Metrics:
    """Per-sample `loss.Metrics` of gains (leaves (6,) or (B, 6), {C}, or a `gainsched.Schedule`
    with leaves (P, K, 6) or (B, P, K, 6)) over seeds `keys` (S,): shape (S,) or (B, S). Every
    gain set sees the same S seeds (common random numbers), and with `plants` (`rollout.Params`
    with leaves (S, ...), e.g. perturbed plants of a study) seed i runs on plant i.

    impl: "xla", "pallas" or None (`policy.choose`: Pallas on a GPU). The scenario's plant is
    compiled in (`kernel.Const`) where the parameters are concrete; under a trace of the
    parameters (e.g. a gradient in them) they travel as arrays. `checkpoint` and `window`:
    reverse-mode memory and truncation (`kernel.run`); `forward`: the gains' derivative is taken
    in forward mode (Pallas kernels then carry the tangents). Differentiable in the gains. A schedule
    runs on the XLA driver (`policy.driver`).
    """
    n = rollout.n_steps_of(scenario, duration)
    cfg = dataclasses.replace(scenario.config, noise=bool(noise))
    gains = rollout.cast(gainsched.as_set(gains))
    impl = policy.driver(impl, needs=needs(gains))[0]
    w = weights_of(scenario, weights)
    b = gainsched.batch_shape(gains)
    s = keys.shape[0]
    flat, ks = cross(gains, keys)
    if plants is not None:  # one plant a seed, the same for every gain set
        nb = int(np.prod(b, dtype=int))
        params = jax.tree.map(lambda x: jnp.tile(jnp.asarray(x), (nb,) + (1,) * (jnp.ndim(x) - 1)), rollout.cast(plants))
    else:
        try:  # concrete parameters (even under a trace of the gains): compiled in
            params = kernel.Const(scenario.params, np.asarray(w))
        except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
            params = rollout.cast(scenario.params)
    opts = dict(n_steps=n, skip=skip, impl=impl, checkpoint=checkpoint and impl == "xla", window=window,
                forward=forward and impl == "pallas")
    m = kernel.metrics(cfg, scenario.plant, params, flat, ks, w, **opts)
    return loss.shaped(m, b + (s,))


def objective(scenario, gains, keys, *, duration=None, weights=None, alpha=None, noise=True, impl=None):
    """The tuning objective J: (B,) for gains leaves (B, 6), a scalar for (6,).

    Each value is the mean over the same S seeds `keys` (S,) (or CVaR at level `alpha`),
    leaving diverged samples out (NaN if every seed diverged). Differentiable in the gains.
    `weights` (6,) or a scalar: motion-axis weights, N/m or N/rad (default 1e3).
    """
    m = metrics(scenario, gains, keys, duration=duration, weights=weights, noise=noise, impl=impl)
    return loss.reduce(m, alpha)
