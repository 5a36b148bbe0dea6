"""Band-limited white noise, as Simulink's block: i.i.d. normal, variance P / T_n, held T_n seconds.

The value over step k is a pure function of (key, k // hold), so a seed reproduces a run
bit for bit and any chunk of a run can be regenerated without carried state.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp


class Power(NamedTuple):
    """Noise powers P (units^2 s): wrench sensor n_s, object model h~_o, arm linearisation h~_i."""

    sensor: jax.Array
    model: jax.Array
    arm: jax.Array


def sample(key, step, hold: int, sample_time: float, power: Power, n_arms: int):
    """Noise over step `step`: (n_s (6,) in {C}, h~_o (6,) world, h~_i (N, 6) world)."""
    z = jax.random.normal(jax.random.fold_in(key, step // hold), (12 + 6 * n_arms,))
    z = z.astype(jnp.result_type(power.sensor))
    scale = lambda p: jnp.sqrt(p / sample_time)
    return (
        scale(power.sensor) * z[:6],
        scale(power.model) * z[6:12],
        scale(power.arm) * z[12:].reshape(n_arms, 6),
    )
