"""Tuning the target impedance (M_t, D_t, K_t): multi-start Adam with step control (optax),
Levenberg-Marquardt on the least-squares structure of J (`coopctl.lsq`), CMA-ES (pycma) or
CMA-ES then Adam (`run`), inside a box and a discrete-stability margin (`Bounds`).

The parts live in their own modules and are re-exported here: the problem and its objective
(`coopctl.problem`), the feasible set (`coopctl.feasible`), the searchers and their loop
(`coopctl.search`), the settings (`coopctl.recipe`) and the report (`coopctl.tune_report`).
"""

from __future__ import annotations

import itertools
import math
import time
from typing import Callable, NamedTuple

import numpy as np

from coopctl import gainsched, hic, lsq, search
from coopctl.errors import ConfigError
from coopctl.feasible import Bounds, bounds, margins, project, starts, tangent  # noqa: F401  (re-exported)
from coopctl.problem import (OBJECTIVES, Problem, Settings, Theta, check_start, decode, encode, flat,  # noqa: F401
                             objective_at, plant_drawer, plants, seed_keys, soft_failure, step_function, strict_j,
                             unflat, value_and_grad, value_function)
from coopctl.recipe import METHODS, RECIPE, Options, check_recipe, check_separable, load_recipe, recipe_defaults  # noqa: F401
from coopctl.search import AdamState as Adam, adam_transform  # noqa: F401
from coopctl.tune_report import arm_torques, finer, history_table, report, robustness  # noqa: F401


class Record(NamedTuple):
    """One tuning iteration: its index, the best training J so far (over starts or the
    population), that point's gains, gradient norm (NaN for CMA-ES), the rollouts and seconds
    spent so far, and the steps rejected in this iteration."""

    step: int
    loss: float
    gains: hic.Gains
    grad_norm: float
    rollouts: int
    seconds: float
    rejected: int


class Result(NamedTuple):
    """A finished search: candidates x (K, 18) with training J (K,) (one per start; CMA-ES: its
    best point), the history, rollouts and seconds spent, steps accepted and rejected, and what
    ended it: "steps", "seconds" or "converged" (`Options.ftol`)."""

    x: np.ndarray
    j: np.ndarray
    history: list
    rollouts: int
    seconds: float
    accepted: int
    rejected: int
    stopped: str = "steps"


def _vg(problem: Problem):
    """x (K, 18) -> (J (K,), dJ/dx (K, 18)) as NumPy, on the problem's jitted step; J is NaN
    where any training seed diverged (the mean leaves diverged seeds out, so a search must not
    be rewarded for making seeds diverge)."""
    f = step_function(problem)

    def vg(x):
        j, g, m = f(unflat(x))
        return strict_j(problem.settings, np.asarray(j, np.float64), np.asarray(m.diverged), np), flat(g)

    return vg


def adam_init(problem: Problem, b: Bounds, x0, lr: float, clip: float = 1.0, vg=None) -> Adam:
    """The search at the starts x0 (K, 18), projected onto `b`: one value and gradient."""
    sr = search.adam(b, lr, clip=clip)
    x, s = sr.ask(sr.init(x0))
    return sr.tell(s, x, *(vg or _vg(problem))(x))


def adam_step(b: Bounds, s: Adam, vg, *, clip: float = 1.0, lr_max: float = 0.1, grow: float = 1.2,
              shrink: float = 0.5, tol: float = 0.02) -> Adam:
    """One step of every start (`search.adam`): costs one batched value and gradient."""
    sr = search.adam(b, 0.0, clip=clip, lr_max=lr_max, grow=grow, shrink=shrink, tol=tol)
    x, s = sr.ask(s)
    return sr.tell(s, x, *vg(x))


def searcher(problem: Problem, b: Bounds, opt: Options) -> search.Searcher:
    """The search `run` drives for `opt.method` (checked): Adam, Levenberg-Marquardt, CMA-ES, or CMA-ES
    then Adam."""
    if opt.method not in METHODS:
        raise ConfigError([("tune", "method", f"expected one of {list(METHODS)}, got {opt.method!r}")])
    if opt.method == "hybrid" and not 1 <= opt.cma_steps < opt.steps:
        raise ConfigError([("tune", "cma_steps", f"expected 1 <= cma_steps < steps ({opt.steps}) for the hybrid, "
                                                 f"got {opt.cma_steps}")])
    if problem.draw is not None and (opt.method != "cma" or problem.plants is None):
        raise ConfigError([("tune", "draws", f"fresh draws are built for robust CMA-ES (--method cma --study); "
                                             f"got --method {opt.method}")])
    check_separable(opt.method, opt.separable)
    if opt.method == "lm":
        lsq.check(problem.settings, problem.plants is not None)
        return lsq.lm(b, opt.damping, opt.trust)
    adam = search.adam(b, opt.lr, clip=opt.clip, lr_max=opt.lr_max, tol=opt.tol)
    cma = search.cma(opt.sigma, opt.popsize, opt.seed, b=b, keep=max(opt.starts, 1), means=problem.draw is not None,
                     diagonal=opt.separable)
    return {"adam": adam, "cma": cma, "hybrid": search.sequence(cma, adam, opt.cma_steps)}[opt.method]


def _first(b: Bounds, x0, opt: Options):
    """What the search starts from: `opt.starts` Sobol starts for Adam and LM, else x0 (18,)."""
    return starts(b, x0, opt.starts, opt.spread, opt.seed) if opt.method in ("adam", "lm") else x0


STEPPED = (search.AdamState, lsq.LMState)  # searchers of starts taking steps (else: generations)


def _phase(state):
    """The state of the searcher now running (a sequence's first until the handoff)."""
    if isinstance(state, search.SequenceState):
        return state.second if state.second is not None else state.first
    return state


def check_checkpoint(saved: dict, problem: Problem, b: Bounds, x0, opt: Options, where: str = "tune") -> None:
    """Raises `ConfigError` ((where, "--resume" or "--steps", message)) unless `saved` (the
    arrays a `run` callback gave) resumes `run(problem, b, x0, opt)`: every field this run would
    save, with its shape and dtype, no other, and its step in [0, opt.steps]."""
    x0 = project(b, np.asarray(x0, np.float64))
    _restore(searcher(problem, b, opt), saved, _first(b, x0, opt), opt, where)


def _restore(sr: search.Searcher, saved: dict, first, opt: Options, where: str):
    """(state, history, rollouts, seconds) of a checkpoint, each field checked (`check_checkpoint`)."""
    saved = dict(saved)
    scalars = {"step": np.asarray(0), "rollouts": np.asarray(0), "seconds": np.asarray(0.0)}
    search.check_fields(saved, scalars, where)
    step, rollouts, spent = int(saved["step"]), int(saved["rollouts"]), float(saved["seconds"])
    if step < 0 or rollouts < 0 or not (math.isfinite(spent) and spent >= 0):
        raise search.refuse(where, f"checkpoint fields step/rollouts/seconds: expected counts >= 0 and finite seconds "
                                   f">= 0, got {step}, {rollouts}, {spent}")
    if step > opt.steps:
        raise ConfigError([(where, "--steps", f"the saved run is at step {step}; expected --steps >= {step} to resume "
                                              "it (or run without --resume)")])
    state = sr.restore(saved, first, where)
    if sr.steps(state) != step:
        raise search.refuse(where, f"checkpoint field step: {step}, but its search state has taken {sr.steps(state)} "
                                   "iterations")
    dummy = [Record(0, 0.0, tuple(np.zeros((3, np.shape(first)[-1] // 3))), 0.0, 0, 0.0, 0)] * step
    search.check_fields(saved, _history_arrays(dummy), where)
    extra = sorted(set(saved) - set(sr.save(state)) - set(scalars) - set(_history_arrays(dummy)))
    if extra:
        raise search.refuse(where, f"unexpected checkpoint field {extra[0]}")
    return state, _history_of(saved), rollouts, spent


def _objective(problem: Problem, vg, first_generation: int, gn=None):
    """The search's objective `(x, grad) -> (J, dJ/dx or None, None)`: the strict training J, on
    the generation's own plants for robust CMA-ES with fresh draws; grad "gn": `gn(x)`, (J, (dJ/dx,
    Gauss-Newton matrix))."""
    vf = value_function(problem, plants_arg=True) if problem.draw is not None else value_function(problem)
    generation = itertools.count(first_generation)

    def objective(x, grad):
        if grad == "gn":
            return (*gn(x), None)
        if grad:
            return (*vg(x), None)
        if problem.draw is None:
            return np.asarray(vf(unflat(x)), np.float64), None, None
        return np.asarray(vf(unflat(x), problem.draw(next(generation))), np.float64), None, None

    return objective, vf


def run(problem: Problem, b: Bounds, x0, opt: Options, *, saved: dict | None = None,
        callback: Callable[[Record, dict], None] | None = None) -> Result:
    """Search the log-gains from x0 (18,) within `b` by `opt.method`, `opt.steps` iterations:

    - "adam": `opt.starts` starts (`starts`) each taking `adam_step`s, all in one batch;
    - "lm": `opt.starts` starts each taking Levenberg-Marquardt steps (`lsq.lm`) on J's
      Gauss-Newton matrix (`lsq`), all in one batch;
    - "cma": CMA-ES, a population of `opt.popsize` per generation, one batch each;
    - "hybrid": CMA-ES for `opt.cma_steps` iterations, then Adam from the `opt.starts` best
      distinct points it evaluated.

    `callback(record, arrays)` after each iteration gets the state as arrays (`runs.Run.save`);
    `saved` (those arrays, checked as `check_checkpoint` does) resumes from them, replaying
    CMA-ES's generations without re-running them. Every candidate is feasible; a non-finite J
    is never kept."""
    x0 = project(b, np.asarray(x0, np.float64))
    sr = searcher(problem, b, opt)
    vg = _vg(problem)
    first = _first(b, x0, opt)
    state, history, rollouts, spent = _restore(sr, saved, first, opt, "tune") if saved else (sr.init(first), [], 0, 0.0)
    t0, s, n_cma = time.perf_counter() - spent, problem.keys.shape[0], {"adam": 0, "lm": 0, "hybrid": opt.cma_steps}.get(opt.method, opt.steps)
    gn = lsq.function(problem, b.active) if opt.method == "lm" else None
    objective, vf = _objective(problem, vg, sr.steps(state), gn)
    count = {"rollouts": rollouts}

    def stop(st):
        step, phase = sr.steps(st), _phase(st)
        if isinstance(phase, STEPPED):
            if phase.j is None:
                return None  # the starts are evaluated in any case
            if step >= opt.steps:
                return "steps"
            if _converged(opt, history, step - n_cma):
                return "converged"
        elif step >= opt.steps:
            return "steps"
        return "seconds" if _out_of_time(opt, t0) else None

    def on_tell(before, after, x, j, _):
        count["rollouts"] += len(x) * s
        if sr.steps(after) > sr.steps(before):
            _record(history, sr.steps(after), *_shown(_phase(before), _phase(after), x, j, problem.draw is not None),
                    count["rollouts"], t0, sr.save(after), callback, (b.motion, problem.scenario.gains))

    state, stopped = search.drive(sr, objective, state, stop, on_tell)
    phase = _phase(state)
    if isinstance(phase, STEPPED):
        return Result(phase.best_x, phase.best_j, history, count["rollouts"], time.perf_counter() - t0,
                      int(phase.accepted.sum()), int(phase.rejected.sum()), stopped)
    top_x, top_j = phase.top_x, phase.top_j
    if problem.draw is not None and sr.steps(state):  # the best mean on the fixed training plants
        top_x, top_j = _score_means(vf, problem.plants, phase.means, opt.popsize)
        count["rollouts"] += len(phase.means) * s
    return Result(top_x[:1], top_j[:1], history, count["rollouts"], time.perf_counter() - t0, 0, 0, stopped)


def _shown(before, after, x, j, fresh: bool):
    """(J, x (18,), gradient norm, steps rejected) that an iteration's `Record` shows: Adam's best
    start; CMA-ES's best point so far, or with fresh draws the generation's best on its plants."""
    if isinstance(after, STEPPED):
        (bx,), (bj,) = search.top(after.best_x, after.best_j, 1)
        i = int(np.argmin(after.best_j))
        return bj, bx, float(np.linalg.norm(after.g[i])), int(after.rejected.sum() - before.rejected.sum())
    if fresh:
        i = int(np.argmin(np.where(np.isfinite(j), j, np.inf)))
        return j[i], x[i], math.nan, 0
    return after.top_j[0], after.top_x[0], math.nan, 0


def _score_means(vf, train, means, size: int):
    """The best (x (1, 18), J (1,)) of CMA-ES's means (G, 18) on the plants `train`, scored in batches of
    `size` (padded: the generations' own program)."""
    pad = -len(means) % size
    xs = np.concatenate([means, np.repeat(means[-1:], pad, 0)])
    j = np.concatenate([np.asarray(vf(unflat(c), train), np.float64) for c in np.split(xs, len(xs) // size)])
    return search.top(means, j[:len(means)], 1)


def _out_of_time(opt: Options, t0: float) -> bool:
    return bool(opt.seconds) and time.perf_counter() - t0 >= opt.seconds


def _converged(opt: Options, history: list, taken: int) -> bool:
    """After `taken` gradient steps: the best J fell by at most `ftol` of itself over the last `patience`."""
    if not opt.ftol or taken <= opt.patience:
        return False
    old, new = history[-1 - opt.patience].loss, history[-1].loss
    return bool(np.isfinite(new) and old - new <= opt.ftol * abs(new))


def _record(history, step, j, x, gnorm, rejected, rollouts, t0, arrays, callback, template=None):
    g = np.exp(x).reshape(3, -1)  # (3, 6 m): M, D, K of every knot
    if template is not None:  # K_t on force axes is not a parameter: the template's
        k = np.asarray(gainsched.knots(template[1]).K, np.float64).reshape(-1)
        g[2] = np.where(np.tile(np.asarray(template[0]), g.shape[1] // 6), g[2], k)
    rec = Record(step - 1, float(j), tuple(g), gnorm, rollouts, time.perf_counter() - t0, rejected)
    history.append(rec)
    if callback is not None:
        callback(rec, arrays | _history_arrays(history) | {"step": np.asarray(step), "rollouts": np.asarray(rollouts),
                                                           "seconds": np.asarray(rec.seconds)})


def _history_arrays(history) -> dict:
    return {"hist_" + f: np.asarray([np.stack(r.gains) if f == "gains" else getattr(r, f) for r in history])
            for f in Record._fields}


def _history_of(saved: dict) -> list:
    if "hist_step" not in saved:
        return []
    cols = [saved["hist_" + f] for f in Record._fields]
    return [Record(int(r[0]), float(r[1]), tuple(np.asarray(r[2])), float(r[3]), int(r[4]), float(r[5]), int(r[6]))
            for r in zip(*cols)]


def select(problem: Problem, res: Result) -> tuple[int, np.ndarray]:
    """(index of the best candidate, J (K,) of every candidate) on the problem's seeds (held-out
    ones: the caller's), forward only, one batch."""
    j = np.asarray(value_function(problem)(unflat(res.x)), np.float64)
    return int(np.argmin(np.where(np.isfinite(j), j, np.inf))), j
