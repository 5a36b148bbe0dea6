"""Scenario schedules in {C}: the desired tool pose and twist, the selection, the desired-wrench
phase machine and its filter.

`raster` (the paper's peel-off): phase 0 pushes with `h^d_x = -F` until `x_t <= x_start - L`;
phase 1 `h^d_z = -F` until the tool has gone `step` down in z; phase 2 `h^d_x = +F` until
`x_t >= x_start`; phase 3 as phase 1; then phase 0 again. Phases switch on the measured tool
position. `constant` holds a fixed desired wrench. Both regulate one pose (`nu^d = a^d = 0`).
`waypoints`: S segments (`Segments`), one phase each. Segment k moves the desired pose to its
target by a minimum-jerk profile over its duration `T_k`, starting on segment k-1's motion axes
from where its profile ended (its target, unless it ended early on its plane) and on its force
axes from where the tool was (the orientation from the target before: a segment that ends on a
plane keeps the orientation), with its own desired wrench and selection; it ends after `T_k` or,
where it has a plane, when the measured tool crosses it (`(p - c) . n >= 0`); the last one holds
its pose.
The desired wrench passes a first-order filter, `hd <- hd + (1 - exp(-dt / tau_h)) (target - hd)`,
starting from zero. Written on tuples (`coopctl.linalg`): `pos_c` and `hd` are tuples of scalars.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from coopctl import linalg as la
from coopctl import quat

KINDS = ("raster", "constant", "waypoints")
PHASES = {"raster": 4, "constant": 1}  # phases of the fixed kinds; `phases` counts a plan's


class Segments(NamedTuple):
    """A `waypoints` task of S segments in {C} (leaves with S = 0 for the other kinds)."""

    duration: jax.Array  # (S,) s, T_k: the profile's time, and the segment's unless it has a plane
    target: jax.Array  # (S, 3) m, its target position
    quat: jax.Array  # (S, 4) the orientation it starts from (the one before's target)
    rot: jax.Array  # (S, 3) rad, rotation vector in {C} from `quat` to its target orientation
    wrench: jax.Array  # (S, 6) desired wrench on its force axes, N and N m
    selection: jax.Array  # (S, 6) 1 motion axis, 0 force axis
    point: jax.Array  # (S, 3) m, a point of its end plane
    normal: jax.Array  # (S, 3) unit normal of its end plane; zero where it ends at T_k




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
    segments: Segments  # a `waypoints` task's (S = 0 for the other kinds)


_KINDS = Plan("v", "v", "v", "s", "s", "s", "s", "v", "s", Segments("v", "V", "V", "V", "V", "V", "V", "V"))


def split(plan: Plan) -> Plan:
    """A plan of arrays in the tuple form the step runs on (`linalg.split`, its segments field by field)."""
    one = lambda x, k: Segments(*map(la.split, x, k)) if isinstance(k, Segments) else la.split(x, k)
    return Plan(*(one(x, k) for x, k in zip(plan, _KINDS)))


class Phase(NamedTuple):
    """Schedule state: the phase (raster 0-3, a waypoints segment), z where the current raster
    down-step began, filtered h^d (6), the step where the phase began, and the position (3) in
    {C} a waypoints segment's profile starts from."""

    phase: jax.Array
    z_mark: jax.Array
    hd: tuple
    start: jax.Array
    origin: tuple


class Reference(NamedTuple):
    """The desired tool motion of one step in {C}: pose (3, 4), twist (6), acceleration (6), selection (6)."""

    pos: tuple
    quat: tuple
    twist: tuple
    accel: tuple
    selection: tuple


def depth(kind: str, plan):
    """The desired tool y in {C} (m) that the raster and constant schedules hold, None for waypoints."""
    return None if kind == "waypoints" else float(np.asarray(plan.pos)[1])


def phases(kind: str, plan) -> int:
    """The number of phases of a plan's schedule (a gain schedule by phase has one set each)."""
    return int(np.shape(plan.segments.duration)[-1]) if kind == "waypoints" else PHASES[kind]


def check(kind: str) -> None:
    """Raise ValueError for a schedule this module does not define (a static choice)."""
    if kind not in KINDS:
        raise ValueError(f"schedule must be one of {KINDS}, got {kind!r}")


def init(plan, pos_c, dtype):
    """Phase 0 at the initial tool position pos_c (3), the filter at zero."""
    z = jnp.zeros(jnp.shape(pos_c[2]), dtype)
    i = jnp.zeros(jnp.shape(pos_c[2]), jnp.int32)
    return Phase(i, jnp.asarray(pos_c[2], dtype), (z,) * 6, i, tuple(jnp.asarray(x, dtype) for x in pos_c))


def _pick(k, rows):
    """rows[k] for a traced segment index k (a chain of selects, so that known rows stay numbers)."""
    out = rows[0]
    for i in range(1, len(rows)):
        out = tuple(jnp.where(k == i, a, b) for a, b in zip(rows[i], out)) if isinstance(out, tuple) \
            else jnp.where(k == i, rows[i], out)
    return out


def minimum_jerk(tau):
    """(s, ds/dtau, d2s/dtau2) of s = 10 tau^3 - 15 tau^4 + 6 tau^5 at tau clipped to [0, 1]."""
    inside = (tau > 0) & (tau < 1)
    t = jnp.clip(tau, 0.0, 1.0)
    t2 = t * t
    s = t2 * t * (10.0 + t * (-15.0 + 6.0 * t))
    ds = jnp.where(inside, 30.0 * t2 * (1.0 - t) * (1.0 - t), 0.0)
    dds = jnp.where(inside, 60.0 * t * (1.0 - t) * (1.0 - 2.0 * t), 0.0)
    return s, ds, dds


def reference(kind: str, plan, ph: Phase, step, dt: float) -> Reference:
    """The desired tool motion (`Reference`) at `step` in phase state `ph`, tuple form."""
    zero = (0.0,) * 6
    if kind != "waypoints":
        return Reference(tuple(plan.pos), tuple(plan.quat), zero, zero, tuple(plan.selection))
    seg, k = plan.segments, ph.phase
    rows = lambda field: _pick(k, list(getattr(seg, field)))
    length = _pick(k, list(seg.duration))
    elapsed = (step - ph.start).astype(ph.hd[0].dtype) * dt
    s, ds, dds = minimum_jerk(elapsed / length)
    ds, dds = ds / length, dds / (length * length)
    rot = rows("rot")
    delta = la.vsub(rows("target"), ph.origin)
    pos = la.vadd(ph.origin, la.scale(s, delta))
    q = quat.mul(quat.exp(la.scale(s, rot)), rows("quat"))
    twist = la.scale(ds, delta) + la.scale(ds, rot)
    acc = la.scale(dds, delta) + la.scale(dds, rot)
    return Reference(pos, q, twist, acc, rows("selection"))


def target(kind: str, plan, phase):
    """The unfiltered desired wrench (6) in {C} of a phase."""
    check(kind)
    if kind == "constant":
        return tuple(plan.wrench)
    if kind == "waypoints":
        return _pick(phase, list(plan.segments.wrench))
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


def advance(kind: str, plan, ph: Phase, pos_c, step, dt: float) -> Phase:
    """Next schedule state after `step`: filter toward this phase's target, then switch on the
    tool position pos_c (3) (or, a waypoints segment without a plane, on its time)."""
    alpha = gain(plan, dt, ph.hd[0].dtype)
    hd = tuple(la.add(h, la.mul(alpha, la.sub(t, h))) for h, t in zip(ph.hd, target(kind, plan, ph.phase)))
    if kind == "constant":
        return ph._replace(hd=hd)
    p = ph.phase
    if kind == "waypoints":
        seg = plan.segments
        normal, aim, length = _pick(p, list(seg.normal)), _pick(p, list(seg.target)), _pick(p, list(seg.duration))
        plane = la.dot(normal, normal) > 0.5
        crossed = la.dot(la.vsub(pos_c, _pick(p, list(seg.point))), normal) >= 0
        elapsed = (step + 1 - ph.start).astype(hd[0].dtype) * dt
        done = jnp.where(plane, crossed, elapsed >= length - 0.5 * dt) & (p < len(seg.duration) - 1)
        # the next profile starts, on this one's motion axes, from its target (ended on time) or from
        # where its profile had got to (ended on its plane), and on its force axes from the tool
        reached = la.vadd(ph.origin, la.scale(minimum_jerk(elapsed / length)[0], la.vsub(aim, ph.origin)))
        here = tuple(jnp.where(m > 0.5, jnp.where(plane, r, g), x)
                     for m, r, g, x in zip(_pick(p, list(seg.selection)), reached, aim, pos_c))
        origin = tuple(jnp.where(done, h, o).astype(o.dtype) for h, o in zip(here, ph.origin))
        return Phase(jnp.where(done, p + 1, p).astype(p.dtype), ph.z_mark, hd,
                     jnp.where(done, step + 1, ph.start).astype(ph.start.dtype), origin)
    x, z = pos_c[0], pos_c[2]
    done = jnp.where(p == 0, x <= plan.x_start - plan.pass_length,
                     jnp.where(p == 2, x >= plan.x_start, z <= ph.z_mark - plan.step))
    new = jnp.where(done, (p + 1) % 4, p)
    z_mark = jnp.where(done & ((p == 0) | (p == 2)), z, ph.z_mark)
    return Phase(new.astype(p.dtype), z_mark, hd, jnp.where(done, step + 1, ph.start).astype(ph.start.dtype), ph.origin)
