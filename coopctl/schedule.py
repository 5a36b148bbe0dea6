"""Scenario schedules in {C}: desired tool pose, the desired-wrench phase machine and its filter.

`raster` (the paper's peel-off): phase 0 pushes with `h^d_x = -F` until `x_t <= x_start - L`;
phase 1 `h^d_z = -F` until the tool has gone `step` down in z; phase 2 `h^d_x = +F` until
`x_t >= x_start`; phase 3 as phase 1; then phase 0 again. Phases switch on the measured tool
position. `constant` holds a fixed desired wrench. The desired wrench passes a first-order
filter, `hd <- hd + (1 - exp(-dt / tau_h)) (target - hd)`, starting from zero.
Written on tuples (`coopctl.linalg`): `pos_c` and `hd` are tuples of scalars.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from coopctl import linalg as la

KINDS = ("raster", "constant")
PHASES = {"raster": 4, "constant": 1}  # phases of each kind (a gain schedule by phase has one set each)


class Plan(NamedTuple):
    """Schedule parameters; poses and wrenches in {C}."""

    pos: jax.Array  # (3,) desired tool position, m (y is the desired depth)
    quat: jax.Array  # (4,) desired tool orientation
    selection: jax.Array  # (6,) 1 motion axis, 0 force axis
    force: jax.Array  # () raster force magnitude F, N
    pass_length: jax.Array  # () raster pass length L, m
    step: jax.Array  # () raster down-step, m
    x_start: jax.Array  # () raster start x, m
    wrench: jax.Array  # (6,) desired wrench of a `constant` schedule
    tau_h: jax.Array  # () desired-wrench filter time constant, s


class Phase(NamedTuple):
    """Schedule state: raster phase (0-3), z where the current down-step began, filtered h^d (6)."""

    phase: jax.Array
    z_mark: jax.Array
    hd: tuple


def check(kind: str) -> None:
    """Raise ValueError for a schedule this module does not define (a static choice)."""
    if kind not in KINDS:
        raise ValueError(f"schedule must be one of {KINDS}, got {kind!r}")


def init(plan, pos_c, dtype):
    """Phase 0 at the initial tool position pos_c (3), the filter at zero."""
    z = jnp.zeros(jnp.shape(pos_c[2]), dtype)
    return Phase(jnp.zeros(jnp.shape(pos_c[2]), jnp.int32), jnp.asarray(pos_c[2], dtype), (z,) * 6)


def target(kind: str, plan, phase):
    """The unfiltered desired wrench (6) in {C} of a phase."""
    check(kind)
    if kind == "constant":
        return tuple(plan.wrench)
    f = plan.force
    fx = jnp.where(phase == 0, -f, jnp.where(phase == 2, f, 0.0))
    fz = jnp.where((phase == 1) | (phase == 3), -f, 0.0)
    return (fx, 0.0, fz, 0.0, 0.0, 0.0)


def gain(plan, dt: float, dtype):
    """The filter's step gain 1 - exp(-dt / tau_h) (folded to a number when tau_h is known)."""
    tau = plan.tau_h
    if la.known(tau):  # evaluated now, in the run's dtype (Pallas lowers exp of a 0-d f64 as f32)
        with jax.ensure_compile_time_eval():
            return float(1.0 - jnp.exp(jnp.asarray(-dt, dtype) / tau))
    return 1.0 - jnp.exp(-dt / tau)


def advance(kind: str, plan, ph: Phase, pos_c, dt: float) -> Phase:
    """Next schedule state: filter toward this phase's target, then switch on the tool position."""
    alpha = gain(plan, dt, ph.hd[0].dtype)
    hd = tuple(la.add(h, la.mul(alpha, la.sub(t, h))) for h, t in zip(ph.hd, target(kind, plan, ph.phase)))
    if kind == "constant":
        return Phase(ph.phase, ph.z_mark, hd)
    x, z = pos_c[0], pos_c[2]
    p = ph.phase
    done = jnp.where(p == 0, x <= plan.x_start - plan.pass_length,
                     jnp.where(p == 2, x >= plan.x_start, z <= ph.z_mark - plan.step))
    new = jnp.where(done, (p + 1) % 4, p)
    z_mark = jnp.where(done & ((p == 0) | (p == 2)), z, ph.z_mark)
    return Phase(new.astype(p.dtype), z_mark, hd)
