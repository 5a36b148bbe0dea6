"""Band-limited white noise, as Simulink's block: i.i.d. normal, variance P / T_n, held T_n seconds.

The value over step k is a pure function of (key, k // hold), so a seed reproduces a run
bit for bit and any chunk of a run can be regenerated without carried state.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from coopctl import linalg as la


class Power(NamedTuple):
    """Noise powers P (units^2 s): wrench sensor n_s, object model h~_o, arm linearisation h~_i."""

    sensor: jax.Array
    model: jax.Array
    arm: jax.Array


def draw(key, index, sample_time: float, power: Power, n_arms: int, dtype):
    """Noise of hold `index` for one key: (n_s (6) in {C}, h~_o (6) world, N x h~_i (6) world), tuples."""
    z = jax.random.normal(jax.random.fold_in(key, index), (12 + 6 * n_arms,)).astype(dtype)
    col = lambda p, j: jnp.sqrt(p / sample_time) * z[j]
    return (tuple(col(power.sensor, j) for j in range(6)), tuple(col(power.model, 6 + j) for j in range(6)),
            [tuple(col(power.arm, 12 + 6 * i + j) for j in range(6)) for i in range(n_arms)])


def sample(key, step, hold: int, sample_time: float, power: Power, n_arms: int):
    """Noise over step `step` as arrays: (n_s (6,) in {C}, h~_o (6,) world, h~_i (N, 6) world)."""
    n_s, h_o, h_a = draw(key, step // hold, sample_time, power, n_arms, jnp.result_type(power.sensor))
    return la.join(n_s, "v"), la.join(h_o, "v"), la.join(h_a, "V")
