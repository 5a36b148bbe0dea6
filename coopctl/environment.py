"""Tool-environment interaction: the wrench h_e the tool exerts on the material, in {C}.

{C} is fixed in the world; its y axis is the surface normal and material fills `y > 0`.
Depth of cut `d = max(0, y_t)`; `v_tau` is the tool velocity with its normal part removed.

- `cutting` (paper eq. 36): `f = A_f d v_tau + A_n d |v_tau|_eps n`, `tau = A_tau d |v_tau|_eps n`.
- `wall`: `f_n = max(0, k_w d + c_w d')` along n, friction `mu f_n v_tau / |v_tau|_eps`.
The object feels `-h_e`.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from coopctl import quat

MODELS = ("cutting", "wall")


class Material(NamedTuple):
    """Coefficients: cutting A_f (N s/m^2), A_tau (N s/m), A_n (N s/m^2); wall k_w (N/m), c_w (N s/m), mu."""

    A_f: jax.Array
    A_tau: jax.Array
    A_n: jax.Array
    k_w: jax.Array
    c_w: jax.Array
    mu: jax.Array


def wrench(model: str, mat: Material, pos_c, vel_c):
    """h_e (6,) in {C} from the tool position (3,) m and linear velocity (3,) m/s in {C}."""
    depth = jnp.maximum(pos_c[1], 0.0)
    n = jnp.array([0.0, 1.0, 0.0], pos_c.dtype)
    v_tau = vel_c * (1.0 - n)
    speed = quat.eps_norm(v_tau)
    if model == "cutting":
        f = mat.A_f * depth * v_tau + mat.A_n * depth * speed * n
        t = mat.A_tau * depth * speed * n
    elif model == "wall":
        fn = jnp.where(depth > 0, jnp.maximum(mat.k_w * depth + mat.c_w * vel_c[1], 0.0), 0.0)
        f = fn * n + mat.mu * fn * v_tau / speed
        t = jnp.zeros_like(f)
    else:
        raise ValueError(f"environment model must be one of {MODELS}, got {model!r}")
    return jnp.concatenate([f, t])
