"""Tool-environment interaction: the wrench h_e the tool exerts on the material, in {C}.

{C} is fixed in the world; its y axis is the surface normal and material fills `y > 0`.
Depth of cut `d = max(0, y_t)`; `v_tau` is the tool velocity with its normal part removed.

- `cutting` (paper eq. 36): `f = A_f d v_tau + A_n d |v_tau|_eps n`, `tau = A_tau d |v_tau|_eps n`.
- `wall`, a compliant unilateral contact on the plane `y = 0` of {C}: a Kelvin-Voigt normal force
  `f_n = max(0, k_w d + c_w d')` along n (it pushes, never pulls), smoothed Coulomb friction
  `mu f_n v_tau / sqrt(|v_tau|^2 + v_s^2)`, no torque.
- `none`: free space, `h_e = 0`.
The object feels `-h_e`.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from coopctl import linalg as la
from coopctl import quat

MODELS = ("cutting", "wall", "none")
MIN_SLIP = 1e-6  # m/s, the least v_s: below it the friction at rest chatters at any usual dt (docs/model.md)


class Material(NamedTuple):
    """Coefficients: cutting A_f (N s/m^2), A_tau (N s/m), A_n (N s/m^2); wall k_w (N/m), c_w (N s/m),
    mu, and v_s (m/s), the sliding speed below which its friction fades linearly to zero."""

    A_f: jax.Array
    A_tau: jax.Array
    A_n: jax.Array
    k_w: jax.Array
    c_w: jax.Array
    mu: jax.Array
    v_s: jax.Array


def check(model: str) -> None:
    """Raise ValueError for a model this module does not define (a static choice)."""
    if model not in MODELS:
        raise ValueError(f"environment model must be one of {MODELS}, got {model!r}")


@la.lift("..vv->v")
def wrench(model: str, mat: Material, pos_c, vel_c):
    """h_e (6) in {C} from the tool position (3) m and linear velocity (3) m/s in {C}."""
    check(model)
    if model == "none":
        z = jnp.zeros_like(pos_c[1])
        return (z,) * 6
    depth = jnp.maximum(pos_c[1], 0.0)
    vx, vz = vel_c[0], vel_c[2]
    if model == "cutting":
        speed = quat.eps_norm((vx, 0.0, vz))
        ad = la.mul(mat.A_f, depth)
        return ((la.mul(ad, vx), la.mul(la.mul(mat.A_n, depth), speed), la.mul(ad, vz))
                + (0.0, la.mul(la.mul(mat.A_tau, depth), speed), 0.0))
    fn = jnp.where(depth > 0, jnp.maximum(la.add(la.mul(mat.k_w, depth), la.mul(mat.c_w, vel_c[1])), 0.0), 0.0)
    fr = la.mul(mat.mu, fn) / jnp.sqrt(la.add(la.dot((vx, vz), (vx, vz)), la.mul(mat.v_s, mat.v_s)))
    return (la.mul(fr, vx), fn, la.mul(fr, vz), 0.0, 0.0, 0.0)
