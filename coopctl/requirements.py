"""Requirements: bounds a run's signals must stay within, as control engineers state them.

A `[requirements]` table (in a scenario, a recipe, a study, or a file of its own for
`--requirements`) names each requirement and bounds one signal (`SIGNALS`, per step, {C}):

    [requirements.press]                  # a piecewise-linear envelope
    signal = "force_error_y"
    upper = [[1.5, 4.0], [9.0, 4.0]]      # [t s, value] knots, times increasing; linear between
    lower = [[1.5, -4.0]]                 # one knot: that value from its time to the end
    [requirements.squeeze]                # a peak: |signal| <= peak over [from, until] (default: always)
    signal = "internal_force"
    peak = 20.0
    [requirements.contact]                # a step response, made into an envelope (Simulink's)
    signal = "force_y"
    step = {start = 0.0, final = 20.0, rise_time = 0.5, settling_time = 1.0, overshoot = 5.0}
    until = 7.0                           # (a peak's or a step's) the bound ends here [the run's end]

A step from `initial` (default 0) to `final` at `start` (s) with `rise_time`, `settling_time`
(s, after `start`), `rise` (% of the step reached by the rise time, default 80), `overshoot`
and `undershoot` (% of the step, defaults 10 and 1) and `band` (the settling band, % of the
step, default 2) bounds the signal below `final + overshoot` until the settling time, above
`initial - undershoot` until the rise time and above `initial + rise` from then on, and inside
`final +- band` from the settling time on (mirrored for a falling step).

At step t_k a bound holds where t_k lies inside its knots' times (closed). The requirement's
margin there is min(upper - s, s - lower) over the bounds that hold (+inf where none does);
its worst margin is the least over the run, in units of its `scale` (an envelope's half
narrowest gap between upper and lower, or its largest |bound value| where it has one side; a
step's settling band, band % of its size; the peak), so >= 0 means met and -0.1 means broken by 10 % of it.
The step keeps each requirement's running worst margin (`loss.Acc.margin`), so every driver
(XLA, Pallas, MJX, arms) evaluates the same function of the same logged row.
"""

from __future__ import annotations

import dataclasses
import math
import types

import jax.numpy as jnp
import numpy as np

from coopctl import linalg as la
from coopctl import quat
from coopctl.errors import ConfigError, Problems

TEMPERATURE = 0.02  # the smooth maximum's temperature, in units of a requirement's scale
PENALTY = 1e3  # N of J per unit of shortfall: feasibility before J (`penalized`)
ROOM = 0.1  # tuning aims at margins of at least this (units of the scale), so fresh seeds pass too
STEP_DEFAULTS = {"start": 0.0, "initial": 0.0, "rise": 80.0, "overshoot": 10.0, "undershoot": 1.0, "band": 2.0}
STEP_KEYS = ("start", "initial", "final", "rise_time", "settling_time", "rise", "overshoot", "undershoot", "band")
KEYS = ("signal", "upper", "lower", "peak", "from", "until", "step")


def _signals() -> dict:
    """{name: (unit, what, row -> value)}: the signals a requirement can bound (tuple-form rows)."""
    out = {}
    for i, a in enumerate("xyz"):
        out |= {
            f"force_error_{a}": ("N", f"h^d - h_e, force on {a} of {{C}}", lambda r, i=i: la.sub(r.wrench_des_c[i], r.wrench_env_c[i])),
            f"torque_error_{a}": ("N m", f"h^d - h_e, torque about {a}", lambda r, i=i: la.sub(r.wrench_des_c[3 + i], r.wrench_env_c[3 + i])),
            f"force_{a}": ("N", f"the contact force h_e on {a}", lambda r, i=i: r.wrench_env_c[i]),
            f"torque_{a}": ("N m", f"the contact torque h_e about {a}", lambda r, i=i: r.wrench_env_c[3 + i]),
            f"position_error_{a}": ("m", f"tool position minus desired on {a} (y: the depth error)",
                                    lambda r, i=i: la.sub(r.tool_pos_c[i], r.tool_pos_des_c[i])),
            f"position_{a}": ("m", f"tool position on {a} of {{C}}", lambda r, i=i: r.tool_pos_c[i]),
        }
    out["orientation_error"] = ("rad", "|e_R(q, q_d)| = 2 sin(angle / 2), the tool's rotation error", _orientation)
    out["internal_force"] = ("N", "largest internal force of an arm", lambda r: r.internal_force)
    out["internal_torque"] = ("N m", "largest internal torque of an arm", lambda r: r.internal_torque)
    return out


def _orientation(row):
    """|e_R| with a finite gradient at 0."""
    return quat.safe_norm(quat.error(row.tool_quat_c, row.tool_quat_des_c))


SIGNALS = _signals()


@dataclasses.dataclass(frozen=True)
class Requirement:
    """One requirement (static): its name, the signal, bound pieces (t0, t1, v0, v1) (s, the
    signal's units; linear from v0 at t0 to v1 at t1), its scale and how it was stated."""

    name: str
    signal: str
    upper: tuple = ()
    lower: tuple = ()
    scale: float = 1.0
    kind: str = "envelope"

    @property
    def unit(self) -> str:
        return SIGNALS[self.signal][0]


def _piece_value(piece, t):
    t0, t1, v0, v1 = piece
    slope = (v1 - v0) / (t1 - t0) if math.isfinite(t1) else 0.0
    return v0 + slope * (t - t0) if slope else v0


def margin(req: Requirement, row, t):
    """The requirement's margin at time t (s; a scalar, or an array with the row's leaves),
    in units of its scale: min(upper - s, s - lower) over the bounds that hold, +inf elsewhere."""
    s = SIGNALS[req.signal][2](row)
    out = None
    for pieces, sign in ((req.upper, 1.0), (req.lower, -1.0)):
        for p in pieces:
            on = (t >= p[0]) & (t <= p[1]) if math.isfinite(p[1]) else t >= p[0]
            m = jnp.where(on, sign * (_piece_value(p, t) - s) / req.scale, jnp.inf)
            out = m if out is None else jnp.minimum(out, m)
    return out


def bound(pieces, t, upper: bool = True):
    """A bound's value at times t (T,) (NumPy), the tightest of its pieces that hold (the least
    of an upper bound's, the largest of a lower's), NaN where none does (for figures)."""
    t = np.asarray(t, np.float64)
    out = np.full(t.shape, np.nan)
    pick = np.fmin if upper else np.fmax
    for p in pieces:
        out = np.where((t >= p[0]) & (t <= p[1]), pick(out, _piece_value(p, t)), out)
    return out


def smooth_max(x, axis=None):
    """The smooth maximum TEMPERATURE log mean exp(x / TEMPERATURE) of x (over `axis`; None: all):
    between the mean and the maximum, within TEMPERATURE log(count) of the maximum, 0 where every
    x is 0."""
    v = jnp.asarray(x) / TEMPERATURE
    top = jnp.max(v, axis=axis, keepdims=True)
    lme = top + jnp.log(jnp.mean(jnp.exp(v - top), axis=axis,
                                 keepdims=True))
    return TEMPERATURE * jnp.squeeze(lme, axis)


def shortfall(m):
    """One step's squared shortfall of a margin m from ROOM: max(0, ROOM - m)^2 (0 where no bound holds)."""
    return jnp.square(jnp.maximum(ROOM - m, 0.0))


def penalized(j, shortfalls):
    """J plus the requirements' penalty, shortfalls (..., S, R) (`loss.Metrics.shortfalls`: each
    requirement's RMS shortfall from ROOM over a training seed's run):

        J + PENALTY smooth_max_{s, r}(shortfall_sr)

    The smooth maximum over every training seed and requirement steers towards the worst of
    them while every step that falls short adds to the gradient (the worst step alone, a max
    over time, steers badly from far off). Feasibility comes first: the penalty outweighs any
    change of J while a requirement is short, and it is 0 exactly where every margin is >= ROOM
    on every training seed."""
    return j + PENALTY * smooth_max(shortfalls, axis=(-2, -1))


# ------------------------------------------------------------------------------------- reading


def _num(pb, field, v, finite=True):
    if isinstance(v, bool) or not isinstance(v, (int, float)) or math.isnan(v) or (finite and not math.isfinite(v)):
        pb.add(field, f"expected a {'finite ' if finite else ''}number, got {v!r}")
        return None
    return float(v)


def _knots(pb, field, v):
    """Pieces of a knot list [[t, value], ...]: times >= 0 and increasing; one knot holds to the end."""
    if not isinstance(v, list) or not v:
        pb.add(field, "expected a list of [t, value] knots, e.g. [[1.0, 4.0], [9.0, 4.0]]")
        return ()
    knots = []
    for k, kv in enumerate(v):
        if not (isinstance(kv, list) and len(kv) == 2):
            pb.add(f"{field}[{k}]", f"expected a knot [t, value] (s, signal units), got {kv!r}")
            return ()
        t, x = _num(pb, f"{field}[{k}] t", kv[0]), _num(pb, f"{field}[{k}] value", kv[1])
        if t is None or x is None:
            return ()
        if t < 0:
            pb.add(f"{field}[{k}]", f"expected a time >= 0 s, got {t:g}")
            return ()
        if knots and t <= knots[-1][0]:
            pb.add(f"{field}[{k}]", f"times do not increase: {t:g} s after {knots[-1][0]:g} s; expected each "
                                    "knot's time above the one before")
            return ()
        knots.append((t, x))
    if len(knots) == 1:
        return ((knots[0][0], math.inf, knots[0][1], knots[0][1]),)
    return tuple((a[0], b[0], a[1], b[1]) for a, b in zip(knots, knots[1:]))


def _step(pb, field, v):
    """(upper, lower, scale: the settling band's half-width) of a step-response table."""
    if not isinstance(v, dict):
        pb.add(field, "expected a table {start, initial, final, rise_time, settling_time, rise, overshoot, band}")
        return None
    for k in set(v) - set(STEP_KEYS):
        pb.add(f"{field}.{k}", f"unknown key; expected {list(STEP_KEYS)}")
    for k in ("final", "rise_time", "settling_time"):
        if k not in v:
            pb.add(f"{field}.{k}", "missing; a step needs final, rise_time and settling_time")
    x = {k: _num(pb, f"{field}.{k}", v.get(k, STEP_DEFAULTS.get(k, 0.0))) for k in STEP_KEYS}
    if pb or any(val is None for val in x.values()):
        return None
    checks = [("start", x["start"] >= 0, ">= 0 s"), ("rise_time", x["rise_time"] > 0, "> 0 s"),
              ("settling_time", x["settling_time"] > x["rise_time"], "above rise_time"),
              ("final", x["final"] != x["initial"], "different from initial (a step of size 0)"),
              ("rise", 0 < x["rise"] < 100, "in (0, 100) %"), ("overshoot", x["overshoot"] >= 0, ">= 0 %"),
              ("undershoot", 0 <= x["undershoot"] < 100, "in [0, 100) %"), ("band", 0 < x["band"] < 100, "in (0, 100) %")]
    for k, ok, want in checks:
        if not ok:
            pb.add(f"{field}.{k}", f"expected {want}, got {x[k]:g}")
    if pb:
        return None
    t0, tr, ts, y0, d = x["start"], x["start"] + x["rise_time"], x["start"] + x["settling_time"], x["initial"], x["final"] - x["initial"]
    hi = [(t0, ts, y0 + d * (1 + x["overshoot"] / 100)), (ts, math.inf, y0 + d * (1 + x["band"] / 100))]
    lo = [(t0, tr, y0 - d * x["undershoot"] / 100), (tr, ts, y0 + d * x["rise"] / 100), (ts, math.inf, y0 + d * (1 - x["band"] / 100))]
    pieces = lambda ps: tuple((a, b, c, c) for a, b, c in ps)
    up, low = (pieces(hi), pieces(lo)) if d > 0 else (pieces(lo), pieces(hi))
    return up, low, abs(d) * x["band"] / 100


def _one(pb, name, v) -> Requirement | None:
    field = f"requirements.{name}"
    if not isinstance(v, dict):
        pb.add(field, "expected a table with a signal and its bounds (upper/lower, peak or step)")
        return None
    for k in set(v) - set(KEYS):
        pb.add(f"{field}.{k}", f"unknown key; expected {list(KEYS)}")
    sig = v.get("signal")
    sig = sig if isinstance(sig, str) else repr(sig)
    if sig not in SIGNALS:
        pb.add(f"{field}.signal", f"unknown signal {sig!r}; expected one of {list(SIGNALS)}")
    ways = [k for k in ("upper", "peak", "step") if k in v or (k == "upper" and "lower" in v)]
    if len(ways) != 1:
        pb.add(field, f"expected exactly one of upper/lower (an envelope), peak or step; got {ways or 'none'}")
        return None
    if ("from" in v and ways != ["peak"]) or ("until" in v and ways == ["upper"]):
        pb.add(field, "from bounds a peak's window and until a peak's or a step's; an envelope's knots give its times")
    until = _num(pb, f"{field}.until", v.get("until", math.inf), finite=False)
    if ways == ["step"]:
        got = _step(pb, f"{field}.step", v["step"])
        if got is None or until is None:
            return None
        if until <= got[0][0][0]:
            pb.add(f"{field}.until", f"expected a time after the step's start ({got[0][0][0]:g} s), got {until:g}")
            return None
        cut = lambda ps: tuple((a, min(b, until), c, d) for a, b, c, d in ps if a < until)
        return Requirement(name, sig, cut(got[0]), cut(got[1]), got[2], "step") if sig in SIGNALS else None
    if ways == ["peak"]:
        p = _num(pb, f"{field}.peak", v["peak"])
        a, b = _num(pb, f"{field}.from", v.get("from", 0.0)), until
        if p is not None and p <= 0:
            pb.add(f"{field}.peak", f"expected a peak > 0, got {p:g}")
        if a is not None and b is not None and not 0 <= a < b:
            pb.add(f"{field}.until", f"expected 0 <= from < until, got from {a:g} and until {b:g}")
        if pb or sig not in SIGNALS:
            return None
        return Requirement(name, sig, ((a, b, p, p),), ((a, b, -p, -p),), p, "peak")
    up = _knots(pb, f"{field}.upper", v["upper"]) if "upper" in v else ()
    low = _knots(pb, f"{field}.lower", v["lower"]) if "lower" in v else ()
    if pb or sig not in SIGNALS:
        return None
    return Requirement(name, sig, up, low, _scale(up, low), "envelope")


def _scale(up, low) -> float:
    """An envelope's scale: half its narrowest gap where upper and lower both hold (at their knots'
    times), else the largest |bound value| (1 where that is 0)."""
    times = np.array(sorted({t for p in up + low for t in p[:2] if math.isfinite(t)}))
    gap = bound(up, times) - bound(low, times, upper=False)
    gap = gap[np.isfinite(gap) & (gap > 0)]
    if gap.size:
        return float(gap.min() / 2)
    return max([abs(x) for p in up + low for x in p[2:]] + [0.0]) or 1.0


def parse(table, source: str) -> tuple:
    """Requirements (a tuple of `Requirement`) of a `[requirements]` table of `source`; raises
    `ConfigError` naming every bad field."""
    pb = Problems(source)
    if not isinstance(table, dict) or not table:
        pb.add("requirements", "expected a table of named requirements, e.g. [requirements.press] signal = ...")
        raise pb.error()
    out = [_one(pb, str(k), v) for k, v in table.items()]
    if pb:
        raise pb.error()
    return tuple(out)


def load(path) -> tuple:
    """The requirements of a TOML file's `[requirements]` table (`--requirements`)."""
    from coopctl.tomlfile import read_toml

    doc = read_toml(path, "--requirements")
    other = set(doc) - {"requirements"}
    if other or "requirements" not in doc:
        raise ConfigError([(str(path), "requirements", f"expected only a [requirements] table, got {sorted(doc) or 'nothing'}")])
    return parse(doc["requirements"], str(path))


def extend(scenario, reqs: tuple, source: str):
    """The scenario with `reqs` added to its configuration's requirements (names unique)."""
    if not reqs:
        return scenario
    have = {r.name for r in scenario.config.requirements}
    twice = [r.name for r in reqs if r.name in have]
    if twice:
        raise ConfigError([(source, f"requirements.{twice[0]}", "is already a requirement of this run "
                                                                 f"({sorted(have)}); expected a new name")])
    cfg = dataclasses.replace(scenario.config, requirements=scenario.config.requirements + tuple(reqs))
    return dataclasses.replace(scenario, config=cfg)


# ------------------------------------------------------------------------------------ checking


def rows_of(traj):
    """A `rollout.Trajectory`'s fields in the tuple form of a row, each entry (T,) (NumPy)."""
    fields = ("wrench_env_c", "wrench_des_c", "tool_pos_c", "tool_pos_des_c", "tool_quat_c", "tool_quat_des_c",
              "internal_force", "internal_torque")
    arrays = {f: np.asarray(getattr(traj, f), np.float64) for f in fields}
    return types.SimpleNamespace(**{f: la.split(x, "v" if x.ndim > 1 else "s") for f, x in arrays.items()})


def check(reqs: tuple, traj, t) -> list[dict]:
    """Each requirement against a logged run (`rollout.Trajectory`, times t (T,) s; its logged rows
    only): its signal (T,), bounds (T,) (NaN where none holds), pass, worst margin (signal units;
    -inf from a diverged row on) and when."""
    row, out = rows_of(traj), []
    t = np.asarray(t, np.float64)
    for r in reqs:
        m = np.asarray(margin(r, row, t), np.float64)
        m = np.where(np.isnan(m), -np.inf, m)  # a diverged run's rows break every bound
        k = int(np.argmin(m))
        worst = float(m[k]) * r.scale
        out.append(dict(name=r.name, signal=r.signal, unit=r.unit, kind=r.kind, passed=bool(m[k] >= 0),
                        margin=worst, at=float(t[k]) if math.isfinite(worst) else math.nan,
                        values=np.asarray(SIGNALS[r.signal][2](row), np.float64),
                        upper=bound(r.upper, t), lower=bound(r.lower, t, upper=False)))
    return out


def in_study(scenario, st, file: str | None = None):
    """(scenario, study) of a study run: the study's requirements (`Study.requirements`) and a
    `--requirements` file's added to the scenario's; where any is in force, "a requirement
    broken" (`loss.REQUIREMENTS`) is one of the study's failure events (limit 0: margin < 0)."""
    scenario = extend(scenario, st.requirements, st.source)
    if file:
        scenario = extend(scenario, load(file), file)
    if scenario.config.requirements:
        st = st._replace(limits=dict(st.limits) | {"requirements": 0.0})
    return scenario, st


def table(checks: list) -> tuple:
    """(title, columns, rows) of `check`'s results, for a command's table."""
    return ("requirements (worst margin >= 0: met)", ("requirement", "signal", "", "worst margin", "at (s)"), [
        (c["name"], c["signal"], "met" if c["passed"] else "BROKEN", f"{c['margin']:.4g} {c['unit']}", f"{c['at']:g}")
        for c in checks])


def shares_table(shares: dict) -> tuple:
    """(title, columns, rows) of a tuning report's shares of seeds meeting each requirement."""
    return ("requirements: share of the seeds meeting each", ("requirement", "training, start", "training, tuned",
            "fresh, start", "fresh, tuned"), [(k, *(f"{100 * v[f'{w}_{b}']:.1f}%" for w in ("train", "fresh")
                                                for b in ("before", "after"))) for k, v in shares.items()])
