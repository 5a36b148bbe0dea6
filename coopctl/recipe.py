"""The settings of a tuning run: how it searches (`Options`, the search's defaults written once)
and the recipe of `coopctl tune` (`RECIPE`: every field's default and check; `load_recipe`)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import NamedTuple

import numpy as np

from coopctl import gainsched, loss, rollout
from coopctl.errors import ConfigError
from coopctl.problem import OBJECTIVES

METHODS = ("adam", "cma", "hybrid", "lm")


class Options(NamedTuple):
    """How a tuning run searches (`tune.run`); see RECIPE for each field's meaning."""

    method: str = "adam"
    steps: int = 100
    starts: int = 1
    lr: float = 0.2
    lr_max: float = 0.4
    clip: float = 1.0
    tol: float = 0.02
    spread: float = 3.0
    popsize: int = 12
    sigma: float = 0.3
    separable: bool = False  # cma: a diagonal covariance (sep-CMA-ES), its cost a generation linear in the dimension
    seed: int = 0
    seconds: float = 0.0  # stop after the iteration that passes this many seconds (0: no limit)
    cma_steps: int = 50  # hybrid: CMA-ES generations before the gradient steps
    ftol: float = 1e-3  # gradient steps stop once the best J fell by at most this fraction in `patience` steps (0: never)
    patience: int = 10
    damping: float = 1e-2  # lm: the first damping, relative to the Gauss-Newton matrix's diagonal
    trust: float = 0.3  # lm: the largest change of a log-gain in one step (a factor e^trust in the gain)


_OPT = Options._field_defaults  # the search defaults are written once, in Options
RECIPE = {  # field: (default, check)
    "scenario": ("peel_off", "str"),
    "duration": (20.0, "pos"),
    "seeds": (16, "count"),
    "eval_seeds": (64, "count"),
    "steps": (_OPT["steps"], "count"),
    "method": ("auto", ("auto",) + METHODS),  # auto: `policy.tune_method`
    "starts": (0, "nonneg_int"),  # 0: `policy.tune_starts`
    "lr": (_OPT["lr"], "pos"),
    "lr_max": (_OPT["lr_max"], "pos"),
    "clip": (_OPT["clip"], "pos"),
    "tol": (_OPT["tol"], "nonneg"),
    "spread": (_OPT["spread"], "factor"),
    "popsize": (0, "nonneg_int"),  # 0: `policy.tune_popsize`
    "seconds": (_OPT["seconds"], "nonneg"),
    "cma_steps": (_OPT["cma_steps"], "count"),  # hybrid: CMA-ES generations first
    "ftol": (_OPT["ftol"], "nonneg"),  # gradient steps stop once the best J fell by at most this fraction in `patience` steps
    "patience": (_OPT["patience"], "count"),
    "sigma": (_OPT["sigma"], "pos"),
    "separable": (_OPT["separable"], "bool"),  # cma, hybrid: a diagonal covariance (sep-CMA-ES)
    "damping": (_OPT["damping"], "pos"),  # lm: the first damping (relative to the Gauss-Newton diagonal)
    "trust": (_OPT["trust"], "pos"),  # lm: the largest change of a log-gain in one step
    "box": (100.0, "factor"),
    "margin": (1.0, "margin"),
    "robustness": ("peel_off_robustness", "str"),  # a study (file or bundled name), or "none"
    "robust_samples": (0, "nonneg_int"),  # 0: `policy.robust_samples`
    "study": ("none", "str"),  # robust tuning: a study whose [perturb] plants train beside the seeds, or "none"
    "draws": ("auto", ("auto", "fixed", "fresh")),  # robust tuning's plants: one training set, or fresh ones each CMA-ES
    # generation; auto: fresh for CMA-ES (benchmarks/robust_tuning.py), fixed for the gradient methods
    "objective": ("auto", ("auto",) + OBJECTIVES),  # auto: failure with a study (its [limits]), else mean
    "grad": ("auto", ("auto",) + loss.GRAD_MODES),  # auto: `policy.tune_grad` (forward for Adam and hybrid on a GPU)
    "window": (1000, "count"),
    "seed": (0, "nonneg_int"),
    "alpha": (0.0, "unit"),
    "w_motion": (loss.W_MOTION, "weights"),
    "checkpoint_every": (5, "count"),
    "schedule": ("none", "str"),  # tune a gain schedule: "phase", "phase:K" or "time:K" (`gainsched.parse_spec`), or "none"
    "tau": (gainsched.TAU, "pos"),  # s, a tuned schedule's blend time constant where it is tiled from constants
}


def check_separable(method: str, separable: bool) -> None:
    """A diagonal covariance is CMA-ES's: `ConfigError` for `separable` with another method."""
    if separable and method not in ("cma", "hybrid"):
        raise ConfigError([("tune", "--separable", f"a diagonal covariance is CMA-ES's: expected --method cma or "
                                                   f"hybrid, got {method}")])


def recipe_defaults() -> dict:
    return {k: v for k, (v, _) in RECIPE.items()}


def check_recipe(values: dict, where: str) -> dict:
    """Validate tuning settings (from a recipe's [tune] table or the command line)."""
    from coopctl.errors import Problems

    pb = Problems(where)
    out = {}
    for key, v in values.items():
        if key == "segment":
            pb.add("tune.segment", "removed: reverse mode keeps each step's carry (one level of remat); delete the field")
            continue
        if key not in RECIPE:
            pb.add(f"tune.{key}", f"unknown field; expected one of {sorted(RECIPE)}")
            continue
        kind = RECIPE[key][1]
        num = isinstance(v, (int, float)) and not isinstance(v, bool)
        ok = {
            "str": isinstance(v, str) and bool(v),
            "bool": isinstance(v, bool),
            "pos": num and math.isfinite(v) and v > 0 and not rollout.out_of_range(float(v)),
            "count": isinstance(v, int) and not isinstance(v, bool) and 1 <= v <= rollout.INT32_MAX,
            "nonneg_int": isinstance(v, int) and not isinstance(v, bool) and 0 <= v <= rollout.INT32_MAX,
            "unit": num and 0 <= v < 1,
            "nonneg": num and math.isfinite(v) and v >= 0,
            "factor": num and math.isfinite(v) and v >= 1,
            "margin": num and 0 < v < 4 / 3,
            "weights": (num and math.isfinite(v) and v >= 0) or (
                isinstance(v, list) and len(v) == 6 and all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                                            and math.isfinite(x) and x >= 0 for x in v)),
        }.get(kind, v in kind if isinstance(kind, tuple) else False)
        if not ok:
            expect = {
                "str": "a non-empty string", "bool": "true or false", "pos": f"a positive number that {np.dtype(rollout.float_dtype()).name} can hold",
                "count": "a whole number in [1, 2^31 - 1]", "nonneg_int": "a whole number in [0, 2^31 - 1]", "unit": "a number in [0, 1)",
                "nonneg": "a finite number >= 0", "factor": "a finite factor >= 1",
                "margin": "a number in (0, 4/3): at dt D/M = dt^2 K/M = 4/3 semi-implicit Euler is unstable",
                "weights": "a number >= 0 or a list of 6 (N/m, N/rad)",
            }.get(kind, f"one of {list(kind) if isinstance(kind, tuple) else kind}")
            pb.add(f"tune.{key}", f"expected {expect}, got {v!r}")
        out[key] = v
    if pb:
        raise pb.error()
    return out


def load_recipe(path) -> dict:
    """A tuning recipe: TOML with a [tune] table of RECIPE fields (missing ones keep defaults)."""
    from coopctl.scenario import read_toml

    doc = read_toml(Path(path), "recipe")
    extra = [k for k in doc if k not in ("tune", "requirements")]
    if extra or not isinstance(doc.get("tune"), dict):
        raise ConfigError([(str(path), extra[0] if extra else "tune", "expected a [tune] table (and optionally "
                                                                      "[requirements])")])
    values = check_recipe(doc["tune"], str(path))
    scen = values.get("scenario")
    if scen and not Path(scen).is_absolute() and (Path(path).parent / scen).is_file():
        values["scenario"] = str(Path(path).parent / scen)
    return values
