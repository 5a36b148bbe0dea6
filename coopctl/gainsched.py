"""Gain schedules: the target impedance (M_t, D_t, K_t) varying by the task's phase and over time.

A `Schedule` holds K knots of the 18 gains for each of P phases, leaves (..., P, K, 6) in {C}:
- `by = "phase"`: P is the task schedule's number of phases (raster 4, constant 1); knot times
  count from the start of the current phase;
- `by = "time"`: P = 1; knot times count from t = 0.
Between knots the gains are piecewise linear in the log-gains, g_i (g_{i+1} / g_i)^w, and hold
the last knot after it. The gains applied follow this target through a first-order filter in
the log-gains of time constant `tau` (s), g <- g (g* / g)^(1 - exp(-dt / tau)), from g = g*(0):
a phase switch blends, never jumps. With every knot equal, both steps are exact (x / x = 1 and
1^w = 1), so the run is bit for bit that of the constant gains.

Stability (docs/model.md, "Gain schedules"): the discrete margin on every knot (`hic.stability`),
and Kronander & Billard's condition (IEEE T-RO 2016) for the varying parts (`kb_margin`).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import re
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from coopctl import hic

BY = ("phase", "time")
TAU = 0.1  # s, the default blend time constant


@dataclasses.dataclass(frozen=True)
class Schedule:
    """Knots of the target impedance in {C}: M, D, K leaves (..., P, K, 6) (units as `hic.Gains`);
    `times` (K,) s, increasing from 0 (static); `by` "phase" or "time"; `tau` the blend, s."""

    M: object
    D: object
    K: object
    times: tuple = (0.0,)
    by: str = "phase"
    tau: float = TAU

    def _replace(self, **kw):
        return dataclasses.replace(self, **kw)

    def gains(self) -> hic.Gains:
        """The knots as `hic.Gains` with leaves (..., P, K, 6)."""
        return hic.Gains(self.M, self.D, self.K)

    @property
    def shape(self) -> tuple:
        """(P, K): phases and knots."""
        return tuple(np.shape(self.M)[-3:-1])


jax.tree_util.register_dataclass(Schedule, data_fields=["M", "D", "K"], meta_fields=["times", "by", "tau"])


def is_schedule(g) -> bool:
    return isinstance(g, Schedule)


def as_set(g):
    """A gain set as the engine takes it: a `Schedule` as it is, anything else with M, D, K as `hic.Gains`."""
    return g if is_schedule(g) else hic.Gains(*g)


def knots(g) -> hic.Gains:
    """The gains of a gain set as `hic.Gains`: constants' leaves (..., 6), a schedule's (..., P, K, 6)."""
    return g.gains() if is_schedule(g) else hic.Gains(*g)


def with_knots(g, new: hic.Gains):
    """`new` leaves in the place of g's (a schedule keeps its times, by and tau)."""
    return g._replace(M=new.M, D=new.D, K=new.K) if is_schedule(g) else hic.Gains(*new)


def batch_shape(g) -> tuple:
    """The leading batch shape of a gain set (constants (..., 6), a schedule (..., P, K, 6))."""
    return tuple(np.shape(knots(g).M)[:-3 if is_schedule(g) else -1])


def map_batch(f, g):
    """f applied to every leaf with its batch axes folded into one: f(x (n, ...)) keeps the rest."""
    core = 3 if is_schedule(g) else 1
    return jax.tree.map(lambda x: f(jnp.reshape(x, (-1,) + jnp.shape(x)[jnp.ndim(x) - core:])), g)


def tile(gains, by: str = "phase", k: int = 1, phases: int = 4, horizon: float = 1.0, tau: float = TAU,
         times=None) -> Schedule:
    """Constant gains (leaves (6,)) as a schedule of k knots every `horizon / k` s (phase: P =
    `phases`, time: P = 1), every knot equal."""
    p = n_sets(by, phases)
    times = tuple(float(t) for t in (times if times is not None else np.arange(k) * (horizon / k)))
    return Schedule(*(np.broadcast_to(np.asarray(x, np.float64), (p, len(times), 6)).copy() for x in gains),
                    times=times, by=by, tau=float(tau))


def n_sets(by: str, phases: int) -> int:
    """Gain sets P of a schedule: one a phase by "phase", one by "time"."""
    return phases if by == "phase" else 1


SPEC = re.compile(r"^(phase|time)(?::([1-9][0-9]*))?$")


MAX_KNOTS = 64  # knots a set


def parse_spec(text: str) -> tuple[str, int]:
    """`--schedule` SPEC: "phase", "phase:K" or "time:K" as (by, K); ValueError on anything else."""
    m = SPEC.match(str(text).strip())
    if not m or (m.group(1) == "time" and m.group(2) is None) or int(m.group(2) or 1) > MAX_KNOTS:
        raise ValueError(f"expected phase, phase:K or time:K (K a whole number from 1 to {MAX_KNOTS}), got {text!r}")
    return m.group(1), int(m.group(2) or 1)


def check(pb, sched: Schedule, phases: int, duration: float | None = None, prefix="schedule", dt: float = 0.0) -> None:
    """Add to `pb` what does not fit: `by`, the phase count, knot times (increasing from 0 by at
    least a step `dt`, at most MAX_KNOTS, inside the horizon for "time"), tau (a positive number
    float32 holds), and gains (M, D > 0, K >= 0, finite)."""
    if sched.by not in BY:
        pb.add(f"{prefix}.by", f"expected one of {list(BY)}, got {sched.by!r}")
        return
    t = np.asarray(sched.times, np.float64)
    f32 = tuple(float(x) for x in (np.finfo(np.float32).tiny, np.finfo(np.float32).max))
    if t.ndim != 1 or t.size < 1 or not np.all(np.isfinite(t)) or t[0] != 0 or np.any(np.diff(t) <= 0):
        pb.add(f"{prefix}.times", f"expected knot times in s, strictly increasing from 0, got {t.tolist()}")
    elif t.size > MAX_KNOTS or np.any(np.diff(t) < dt) or t[-1] > f32[1]:
        gap = f", the closest {np.diff(t).min():g} s apart (fewer knots or a longer horizon)" if t.size > 1 else ""
        pb.add(f"{prefix}.times", f"expected at most {MAX_KNOTS} knot times at least a step ({dt:g} s) apart, "
                                  f"got {t.size} from {t[0]:g} to {t[-1]:g} s{gap}")
    elif sched.by == "time" and duration is not None and t[-1] >= duration:
        pb.add(f"{prefix}.times", f"the last knot ({t[-1]:g} s) is at or past the horizon ({duration:g} s)")
    if not (isinstance(sched.tau, (int, float)) and math.isfinite(sched.tau) and f32[0] <= sched.tau <= f32[1]):
        pb.add(f"{prefix}.tau", f"expected a positive number of seconds that float32 holds, got {sched.tau!r}")
    want_p = n_sets(sched.by, phases)
    for name in hic.Gains._fields:
        x = np.asarray(getattr(sched, name), np.float64)
        if x.shape != (want_p, t.size, 6):
            what = f"{phases} phases of the scenario's schedule" if sched.by == "phase" else "1 (by time)"
            pb.add(f"{prefix}.{name}", f"expected shape (phases, knots, 6) = ({want_p}, {t.size}, 6): phases "
                                       f"{what}, one row a knot time; got {x.shape}")
            return
    flat = hic.Gains(*(np.asarray(getattr(sched, n), np.float64).reshape(-1, 6) for n in hic.Gains._fields))
    for i in range(flat.M.shape[0]):
        p, k = divmod(i, t.size)
        hic.check_gains(pb, hic.Gains(*(x[i] for x in flat)), f"{prefix}[phase {p}, knot {k}]")
    vary = np.ptp(flat.K, 0) > 0
    if np.any(vary & np.any(flat.K == 0, 0)):  # log-linear: a zero cannot be left or reached
        pb.add(f"{prefix}.K", f"a K_t that varies over the knots must be > 0 at every knot (axes "
                              f"{np.flatnonzero(vary & np.any(flat.K == 0, 0)).tolist()})")


# -- in the step (tuple form: each of the 18 gains a (P, K) array of one sample) -------------------

class State(NamedTuple):
    """The filter: the gains applied at the last step (M, D, K tuples of 6) and the step at which
    the current phase began."""

    applied: tuple
    start: jax.Array


def _geo(y, v, w):
    """y (v / y)^w as y exp(w (log v - log y)): exactly y where v == y (the log difference is 0),
    with its true gradient (w and 1 - w) there too; 0 where both are 0 (K_t on force axes)."""
    zero = (v == 0) & (y == 0)
    sv, sy = jnp.where(zero, 1.0, v), jnp.where(zero, 1.0, y)
    return jnp.where(zero, 0.0, sy * jnp.exp(w * (jnp.log(sv) - jnp.log(sy))))


def target(sched: Schedule, phase, since, t):
    """The scheduled gains (M, D, K tuples of 6) in phase `phase`, `since` s after its start, at t s:
    piecewise linear in the log, g_i (g_{i+1} / g_i)^w on the segment [t_i, t_{i+1}) that holds s,
    the last knot after it. The segment is found once and its two knots gathered for all 18 gains,
    so a step's program does not grow with the knots."""
    n, s = (jnp.shape(sched.M[0])[0], since) if sched.by == "phase" else (1, t)
    x = jnp.stack([v for leaf in (sched.M, sched.D, sched.K) for v in leaf], -1)  # (P, K, 18)
    p = jnp.where((phase >= 0) & (phase < n), phase, 0) if n > 1 else 0
    times = np.asarray(sched.times, np.float64)
    if len(times) == 1:
        v = x[p, 0]
    else:
        f = lambda a: jnp.asarray(a, jnp.result_type(s, float))
        i = jnp.clip(jnp.sum(s >= f(times[1:-1])), 0, len(times) - 2)
        w = (s - f(times[:-1])[i]) / f(np.diff(times))[i]  # the widths in float64, as Python floats were
        v = _geo(x[p, i], x[p, i + 1], jnp.clip(w, 0.0, 1.0))
        v = jnp.where(s >= f(times[-1]), x[p, -1], v)
    return tuple(tuple(v[6 * g + j] for j in range(6)) for g in range(3))


def blend(dt: float, tau: float) -> float:
    """The filter's step gain 1 - exp(-dt / tau)."""
    return -math.expm1(-dt / tau)


def init(sched: Schedule, dtype) -> State:
    """The filter at the first knot of phase 0."""
    g = target(sched, 0, 0.0, 0.0)
    return State(jax.tree.map(lambda x: jnp.asarray(x, dtype), g), jnp.zeros((), jnp.int32))


def applied(sched: Schedule, st: State, phase, step, dt: float):
    """The gains applied at `step` (M, D, K tuples of 6): the filter one step toward the target."""
    a = blend(dt, sched.tau)
    u = target(sched, phase, (step - st.start).astype(st.applied[0][0].dtype) * dt, step.astype(st.applied[0][0].dtype) * dt)
    return jax.tree.map(lambda y, v: _geo(y, v, a), st.applied, u)


def advance(st: State, gains, old_phase, new_phase, step) -> State:
    """The filter after a step that applied `gains`; the phase start moves where the phase switched."""
    return State(gains, jnp.where(new_phase != old_phase, step + 1, st.start).astype(st.start.dtype))


# -- after a run: the gains applied, and the stability condition ------------------------------------

def series(sched: Schedule, phase, dt: float, every: int = 1) -> np.ndarray:
    """The gains applied (T, 18) (M, D, K) of a logged run, from its phase (T,) logged every
    `every` steps, by the step's own filter (`applied`, `advance`) in the run's dtype: exact for
    `every` = 1; otherwise each phase is taken as held between two logged rows."""
    steps = np.repeat(np.asarray(phase, np.int32), every)
    return np.asarray(_series(split(sched), jnp.asarray(steps), jnp.asarray(np.append(steps[1:], steps[-1:])), dt),
                      np.float64)[::every]


@functools.partial(jax.jit, static_argnames=("dt",))
def _series(sched, phase, nxt, dt):
    dtype = jnp.result_type(float)

    def one(st, x):
        k, p, q = x
        g = applied(sched, st, p, k, dt)
        return advance(st, g, p, q, k), jnp.concatenate([jnp.stack(v) for v in g])

    return jax.lax.scan(one, init(sched, dtype), (jnp.arange(phase.shape[0], dtype=jnp.int32), phase, nxt))[1]


def _alpha(ld):
    """Kronander-Billard's alpha (..., 6): half the least D/M of the knots, from log(D/M) (..., m, 6)."""
    return 0.5 * np.exp(np.min(ld, -2))


def kb_logs(ld, lk, tau: float):
    """Kronander & Billard's margin (..., 6) from log(D/M) and log(K/M) of the knots (..., m, 6)
    (`kb_margin`)."""
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        alpha = _alpha(ld)
        s_d, s_k = np.ptp(ld, -2), np.ptp(lk, -2)
        ratio = np.exp((ld - lk).max(-2))
        return 1 - (s_k + alpha * ratio * s_d) / (2 * alpha * tau)


def kb_margin(sched: Schedule, selection, dt: float) -> np.ndarray:
    """Kronander & Billard's margin (6,) on each motion axis (NaN on force axes), from the knots.

    Per motion axis, with d = D/M and k = K/M, the schedule is stable if for some alpha > 0 and
    every t: d(t) > alpha and k' + alpha d' - 2 alpha k < 0 (V = (v + alpha x)^2 / 2 + (k + alpha d
    - alpha^2) x^2 / 2 decreases). The filter's log-rates are at most S / tau, S the spread of
    log d or log k over the knots, and d / k at most its largest knot value; with alpha half the
    least d, the margin is 1 - (S_k + alpha (d/k)_max S_d) / (2 alpha tau): > 0 means stable for
    any timing of the phases, 1 for constant gains.
    """
    m, d, k = (np.asarray(x, np.float64).reshape(-1, 6) for x in (sched.M, sched.D, sched.K))
    with np.errstate(divide="ignore", invalid="ignore"):
        out = kb_logs(np.log(d / m), np.log(k / m), sched.tau)
    return np.where(np.asarray(selection) > 0.5, out, np.nan)


def stability(sched: Schedule, selection, dt: float) -> dict:
    """The schedule's checks as Python values: every knot discretely stable and Hurwitz, and the
    least Kronander-Billard margin over motion axes (> 0 stable)."""
    st = hic.stability(hic.Gains(*(np.asarray(x, np.float64) for x in (sched.M, sched.D, sched.K))),
                       np.asarray(selection), dt)
    kb = kb_margin(sched, selection, dt)
    least = float(np.nanmin(kb)) if np.any(np.isfinite(kb)) else 1.0
    flags = {"hurwitz": bool(np.all(st.hurwitz)), "discrete_stable": bool(np.all(st.discrete)), "kb_stable": least > 0}
    return flags | {"stable": all(flags.values()), "kb_margin": least}


def split(g):
    """A gain set in the step's tuple form: each leaf's last axis (the 6 axes) as a tuple."""
    from coopctl import linalg as la

    return with_knots(g, hic.Gains(*(la.split(x, "v") for x in knots(g))))


def kb_series(sched: Schedule, gains, selection, dt: float) -> np.ndarray:
    """Kronander & Billard's margin over time (T,) of the gains applied (T, 18) (`series`, rows dt
    apart): the least over motion axes of 1 - (k'/k + alpha (d/k) d'/d) / (2 alpha), alpha half the
    least d of the knots (`kb_margin`'s); 1 where nothing varies."""
    g = np.asarray(gains, np.float64)
    m, d, k = g[:, :6], g[:, 6:12], g[:, 12:]
    motion = np.asarray(selection) > 0.5
    if not motion.any() or len(g) < 2:
        return np.ones(len(g))
    with np.errstate(divide="ignore", invalid="ignore"):
        alpha = _alpha(np.log(np.asarray(sched.D, np.float64).reshape(-1, 6) / np.asarray(sched.M, np.float64).reshape(-1, 6)))
        ld, lk = np.log(d / m), np.log(k / m)
        rd, rk = np.gradient(ld, dt, axis=0), np.gradient(lk, dt, axis=0)
        mu = 1 - (rk + alpha * np.exp(ld - lk) * rd) / (2 * alpha)
    return np.min(np.where(motion, mu, np.inf), 1)


def unstable_text(check: dict) -> str:
    """Which of `stability`'s checks fail, for a person."""
    out = [] if check["discrete_stable"] else ["a knot is not discretely stable (dt D/M, dt^2 K/M)"]
    return "; ".join(out + ([] if check["kb_stable"] else [f"Kronander-Billard margin {check['kb_margin']:.3g} <= 0"]))


def static(sched: Schedule) -> list:
    """A schedule's static part as JSON, [times, by, tau] (a run's identity records it)."""
    return [list(sched.times), sched.by, sched.tau]


def record(g) -> dict:
    """A gain set as JSON: {"M", "D", "K"} lists, and a schedule's times, by and tau."""
    rec = {k: np.asarray(v).tolist() for k, v in knots(g)._asdict().items()}
    return rec | ({"times": list(g.times), "by": g.by, "tau": g.tau} if is_schedule(g) else {})


def from_record(rec: dict) -> Schedule:
    """The schedule of a `record` (unchecked: `check` it); TypeError, KeyError or ValueError where
    it is not one."""
    return Schedule(*(np.asarray(rec[k], np.float64) for k in hic.Gains._fields),
                    times=tuple(float(t) for t in rec["times"]), by=rec["by"], tau=rec["tau"])


def batched(g):
    """A gain set with one leading batch axis: (1, ...) where it had none, its batch axes folded."""
    return map_batch(lambda x: x, g)


def stack(sets, where: str = "--gains"):
    """Gain sets (constants (6,) leaves, or schedules of one form) stacked on a new axis 0;
    constants beside a schedule are tiled into its form (equal knots: the constants' runs, bit
    for bit). Schedules of different forms raise `ConfigError` naming `where`."""
    from coopctl.errors import ConfigError

    forms = {(s.shape, s.times, s.by, s.tau) for s in sets if is_schedule(s)}
    if len(forms) > 1:
        raise ConfigError([("gains", where, "the schedules given have different phases, knots, times or tau; "
                                            "expected one form for every gain set")])
    if forms:
        (p, k), times, by, tau = forms.pop()
        sets = [s if is_schedule(s) else tile(s, by, k, p, times=times, tau=tau) for s in sets]
        return jax.tree.map(lambda *xs: np.stack([np.asarray(x, np.float64) for x in xs]), *sets)
    return hic.Gains(*(np.stack([np.asarray(x, np.float64) for x in f]) for f in zip(*sets)))


def stable(g, selection, dt: float) -> dict:
    """The stability flags (Python booleans) of one gain set: `hic.stable` of constants, and of a
    schedule `stability`'s hurwitz, discrete_stable and kb_stable."""
    if not is_schedule(g):
        return hic.stable(g, selection, dt)
    st = stability(g, selection, dt)
    return {k: st[k] for k in ("hurwitz", "discrete_stable", "kb_stable")}


def check_set(scenario, gains, where: str = "simulate", duration=None) -> None:
    """Validate concrete gains, constants (6,) or a `Schedule` that fits the scenario's
    task schedule and horizon, at the API boundary (traced ones are the caller's business)."""
    from coopctl import schedule
    from coopctl.errors import ConfigError, Problems

    if is_schedule(gains):
        try:
            jax.tree.map(lambda x: np.asarray(x, np.float64), gains)
        except jax.errors.TracerArrayConversionError:
            return
        pb = Problems(where)
        check(pb, gains, schedule.phases(scenario.config.schedule, scenario.params.plan), scenario.duration if duration is None else duration,
              dt=scenario.config.dt)
        if pb:
            raise pb.error()
        return
    try:
        concrete = [np.asarray(g, np.float64) for g in gains]
    except jax.errors.TracerArrayConversionError:
        return
    if any(g.shape != (6,) for g in concrete):
        raise ConfigError([(where, "gains", f"expected M, D, K of shape (6,), got {[g.shape for g in concrete]}")])
    pb = Problems(where)
    hic.check_gains(pb, concrete)
    if pb:
        raise pb.error()
