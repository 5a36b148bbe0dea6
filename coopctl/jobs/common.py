"""What every job shares: loading a scenario on a backend, choosing and naming the driver, renaming
a field in a refusal, the output folder's default."""

from __future__ import annotations

import math
from pathlib import Path

from coopctl.errors import ConfigError
from coopctl.rollout import INT32_MAX
OPTION = {"n_random": "--random", "n_lhs": "--lhs", "index": "--sample"}  # fields whose option is named otherwise


def ranges(req, **rules) -> None:
    """Refuse a request's numbers outside their ranges, as the command line does: `rules` maps a
    field to (lo, hi) (None: unbounded; lo given as (lo,) is open: the value must exceed it); a
    field left None is not checked. Counts and seeds must be whole numbers below 2^31."""
    problems = []
    for f, (lo, hi) in rules.items():
        v = getattr(req, f)
        if v is None:
            continue
        opened = isinstance(lo, tuple)
        low = lo[0] if opened else lo
        whole = isinstance(low, int) and not opened and isinstance(hi, (int, type(None)))
        bad = (isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v)
               or (whole and (v != int(v) or v > INT32_MAX)) or (low is not None and (v <= low if opened else v < low))
               or (hi is not None and v > hi))
        if bad:
            what = "a whole number" if whole else "a finite number"
            span = f"{'>' if opened else '>='} {low}" if hi is None else f"in {'(' if opened else '['}{low}, {hi}]"
            problems.append((type(req).__name__, OPTION.get(f, "--" + f.replace("_", "-")), f"expected {what} {span}, "
                                                                                         f"got {v!r}"))
    if problems:
        raise ConfigError(problems)


def load(name, backend: str | None = None):
    """A scenario (a TOML path or a bundled name) on `backend` (None: the scenario's)."""
    from coopctl import scenario as scn

    sc = scn.load_scenario(name)
    return scn.with_backend(sc, backend) if backend and backend != sc.plant.name else sc


def driver(sc, impl: str, progress, needs: str = "", grad: str = "reverse") -> str:
    """The driver a job runs (`policy.driver` of `impl`), said on `progress`."""
    import jax

    from coopctl import policy

    chosen, why = policy.driver(impl, sc.plant.name, grad, needs)
    dev = jax.devices()[0]
    progress.note(f"driver: {chosen} on {dev.platform} ({getattr(dev, 'device_kind', dev.platform)})"
                  + (f"; Pallas cannot run {why}" if why and policy.gpu() else ""))
    return chosen


def renamed(e: ConfigError, old: str, new: str) -> ConfigError:
    """`e` with the field `old` named `new` (a loader's default flag, where another option gave the file)."""
    return ConfigError([(f, new if k == old else k, m) for f, k, m in e.problems])


def out_folder(out, sc, command: str) -> Path:
    """`out`, or runs/SCENARIO/COMMAND."""
    return Path(out or Path("runs") / sc.name / command)


def bounds_text() -> str:
    """The divergence bounds, for a person."""
    from coopctl import loss

    return f"the documented bounds ({loss.BOUND_POS:g} m from its start, or {loss.BOUND_SPEED:g} m/s or rad/s)"


def gains(path, sc, duration=None):
    """A gains file (constants or a schedule) for scenario `sc`: a schedule must fit its task
    schedule's phases and the horizon (`duration` s, default the scenario's)."""
    from coopctl import gainfile, schedule

    return gainfile.load_gains(path, schedule.phases(sc.config.schedule, sc.params.plan), sc.duration if duration is None else duration,
                               sc.config.dt)


def schedule_settings(g) -> dict:
    """A schedule's static part for a run's identity ({} for constant gains)."""
    from coopctl import gainsched

    return {"schedule": gainsched.static(g)} if gainsched.is_schedule(g) else {}
