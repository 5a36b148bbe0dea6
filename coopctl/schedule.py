"""Scenario schedules in {C}: desired tool pose, the desired-wrench phase machine and its filter.

`raster` (the paper's peel-off): phase 0 pushes with `h^d_x = -F` until `x_t <= x_start - L`;
phase 1 `h^d_z = -F` until the tool has gone `step` down in z; phase 2 `h^d_x = +F` until
`x_t >= x_start`; phase 3 as phase 1; then phase 0 again. Phases switch on the measured tool
position. `constant` holds a fixed desired wrench. The desired wrench passes a first-order
filter, `hd <- hd + (1 - exp(-dt / tau_h)) (target - hd)`, starting from zero.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

KINDS = ("raster", "constant")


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
    """Schedule state: raster phase (0-3), z where the current down-step began, filtered h^d."""

    phase: jax.Array
    z_mark: jax.Array
    hd: jax.Array


def init(plan, pos_c):
    """Phase 0 at the initial tool position pos_c (3,), the filter at zero."""
    return Phase(jnp.zeros((), jnp.int32), pos_c[2], jnp.zeros_like(plan.wrench))


def target(kind: str, plan, phase):
    """The unfiltered desired wrench (6,) in {C} of a phase."""
    if kind == "constant":
        return plan.wrench
    f = plan.force
    zero = jnp.zeros_like(f)
    fx = jnp.where(phase == 0, -f, jnp.where(phase == 2, f, zero))
    fz = jnp.where((phase == 1) | (phase == 3), -f, zero)
    return jnp.stack([fx, zero, fz, zero, zero, zero])


def advance(kind: str, plan, ph, pos_c, dt: float):
    """Next schedule state: filter toward this phase's target, then switch on the tool position."""
    alpha = 1.0 - jnp.exp(-dt / plan.tau_h)
    hd = ph.hd + alpha * (target(kind, plan, ph.phase) - ph.hd)
    if kind == "constant":
        return Phase(ph.phase, ph.z_mark, hd)
    x, z = pos_c[0], pos_c[2]
    p = ph.phase
    done = jnp.select(
        [p == 0, p == 2],
        [x <= plan.x_start - plan.pass_length, x >= plan.x_start],
        z <= ph.z_mark - plan.step,
    )
    new = jnp.where(done, (p + 1) % 4, p)
    z_mark = jnp.where(done & ((p == 0) | (p == 2)), z, ph.z_mark)
    return Phase(new.astype(p.dtype), z_mark, hd)
