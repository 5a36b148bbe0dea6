"""Hybrid impedance control (paper eqs. 2-3) in the constraint frame {C}, and tool to object.

With diagonal positive gains, `e = (p - p^d, e_R(q, q^d))` and `de = nu - nu^d`:

    motion axis j:  a_j = a^d_j - (D_j de_j + K_j e_j + h_e,j) / M_j
    force axis  j:  a_j = (h^d_j - h_e,j - D_j nu_j) / M_j

(the paper's compact eq. 4 has sign errors; these are eqs. 2-3 solved for the acceleration).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from coopctl import linalg as la
from coopctl import quat


class Gains(NamedTuple):
    """Target impedance diagonals (6,) in {C}, axes (x, y, z, rx, ry, rz): M_t (kg, kg m^2),
    D_t (N s/m, N m s/rad), K_t (N/m, N m/rad)."""

    M: jax.Array
    D: jax.Array
    K: jax.Array


def accel(gains, selection, pos, q, twist, plan_pos, plan_quat, h_des, h_meas, plan_twist=None, plan_accel=None):
    """Target tool acceleration (6) in {C}.

    pos (3) m, q (4), twist (6) are the tool's pose and twist in {C}; plan_pos (3), plan_quat (4),
    plan_twist (6) and plan_accel (6) the desired ones (None: zero, a regulation task); h_des (6)
    the filtered desired wrench, h_meas (6) the measured tool wrench on the environment, both {C};
    gains (M, D, K) and selection (6) per axis. Tuples (`coopctl.linalg`), or arrays (..., k).
    """
    zero = (0.0,) * 6
    if not la.is_tuple_form(pos):
        g = tuple(la.split(x, "v") for x in gains)
        args = [la.split(x, "v") for x in (selection, pos, q, twist, plan_pos, plan_quat, h_des, h_meas)]
        ff = [zero if x is None else la.split(x, "v") for x in (plan_twist, plan_accel)]
        return la.join(accel(g, *args, *ff), "v")
    gm, gd, gk = gains
    dnu = la.vsub(twist, plan_twist or zero)
    a_d = plan_accel or zero
    e = la.vsub(pos, plan_pos) + quat.error(q, plan_quat)
    fb = lambda j: -(la.add(la.add(la.mul(gd[j], dnu[j]), la.mul(gk[j], e[j])), h_meas[j])) / gm[j]
    motion = lambda j: la.add(a_d[j], fb(j))
    force = lambda j: la.sub(la.sub(h_des[j], h_meas[j]), la.mul(gd[j], twist[j])) / gm[j]
    return tuple(jnp.where(selection[j] > 0.5, motion(j), force(j)) for j in range(6))


@la.lift("vvv->v")
def tool_to_object(a_tool, omega, r_t):
    """COM acceleration (6) from the tool's (6) (world): (a - alpha x r_t - w x (w x r_t), alpha)."""
    alpha = a_tool[3:]
    lin = la.vsub(la.vsub(a_tool[:3], la.cross(alpha, r_t)), la.cross(omega, la.cross(omega, r_t)))
    return lin + tuple(alpha)


class Stability(NamedTuple):
    """Per gain set: `hurwitz`, every motion axis `M s^2 + D s + K` Hurwitz (M, D, K > 0) and
    every force axis `M, D > 0`; `discrete`, the target impedance of every axis stepped alone by
    semi-implicit Euler at dt is asymptotically stable on motion axes and stable on force axes."""

    hurwitz: jax.Array
    discrete: jax.Array


def stability(gains, selection, dt: float) -> Stability:
    """`Stability` of gains with leaves (..., 6) in {C}; selection (6,) (1 motion, 0 force), dt s.

    Semi-implicit Euler of `M a + D v + K x = 0`, with a = dt D/M and b = dt^2 K/M, has
    characteristic polynomial `z^2 - (2 - a - b) z + (1 - a)`; by Jury's test its roots lie in
    the unit disc iff `0 < a < 2` and `0 < b < 4 - 2a` (force axes: b = 0, the root z = 1 is the
    free drift along the force direction, so only `0 < a < 2` is asked).
    """
    if not all(isinstance(x, np.ndarray) for x in (*gains, selection)):
        return _stability(jnp, gains, selection, dt)
    with np.errstate(divide="ignore", invalid="ignore"):  # NumPy stays on the host, in the run's float dtype
        return _stability(np, [np.asarray(x, jax.dtypes.canonicalize_dtype(np.float64)) for x in gains], selection, dt)


def _stability(xp, gains, selection, dt):
    """`stability` in the array module xp (NumPy or jax.numpy)."""
    m, d, k = (xp.asarray(x) for x in gains)
    motion = xp.asarray(selection) > 0.5
    pos_k = xp.where(motion, k > 0, True)
    hurwitz = xp.all((m > 0) & (d > 0) & pos_k, -1)
    a = dt * d / m
    b = xp.where(motion, dt * dt * k / m, 0.0)
    ok = (a > 0) & (a < 2) & xp.where(motion, (b > 0) & (b < 4 - 2 * a), True)
    return Stability(hurwitz, xp.all(ok, -1))


def stable(gains, selection, dt: float) -> dict:
    """`stability` of one gain set (leaves (6,)) as {"hurwitz", "discrete_stable"} Python booleans."""
    st = stability(Gains(*(np.asarray(x, np.float64) for x in gains)), np.asarray(selection), dt)
    return {"hurwitz": bool(st.hurwitz), "discrete_stable": bool(st.discrete)}


def check_gains(pb, gains, prefix="gains"):
    """M_t and D_t positive, K_t non-negative, all finite."""
    for name, g in zip(("M", "D", "K"), gains):
        g = np.asarray(g, float)
        if g.shape != (6,) or not np.all(np.isfinite(g)):
            pb.add(f"{prefix}.{name}", f"expected 6 finite numbers, got {g.tolist()}")
        elif name in ("M", "D") and not np.all(g > 0):
            pb.add(f"{prefix}.{name}", f"expected every axis > 0 (x y z rx ry rz), got {g.tolist()}")
        elif name == "K" and not np.all(g >= 0):
            pb.add(f"{prefix}.{name}", f"expected every axis >= 0 (x y z rx ry rz), got {g.tolist()}")
