"""coopctl: cooperative manipulation with hybrid impedance control, in JAX.

The closed loop of AzizZadeh, Menhaj & Talebi (Automatika 2019) as pure, jittable,
differentiable functions; see docs/model.md for the model.
"""

from coopctl.dynamics import Arms, ArmTargets, Body, ObjectState
from coopctl.environment import Material
from coopctl.errors import ConfigError
from coopctl.gainfile import load_gains, save_gains
from coopctl.gainsched import Schedule
from coopctl.hic import Gains
from coopctl.engine import objective
from coopctl.loss import RESULTS, Metrics
from coopctl.plants import Plant
from coopctl.requirements import Requirement
from coopctl.noise import Power
from coopctl.rollout import Config, Log, Params, State, Trajectory, init, run, simulate, step
from coopctl.scenario import Scenario, default_gains, load_scenario
from coopctl.schedule import Phase, Plan, Segments
from coopctl.tune import Theta

from coopctl import (  # noqa: E402  (submodules as attributes)
    engine, falsify, gainsched, jobs, kernel, loss, lsq, montecarlo, plants, policy, reliability, requirements, search, stats,
    streams, study, sweep, task, tune, uncertainty, work,
)
from coopctl.version import __version__  # noqa: E402

__all__ = [
    # the model: parameters, state, one step, rollouts (array form)
    "Arms", "ArmTargets", "Body", "Config", "Gains", "Log", "Material", "Metrics", "ObjectState", "Params", "Phase",
    "Plan", "Plant", "Power", "RESULTS", "Segments", "State", "Trajectory", "init", "objective", "run", "simulate", "step",
    # scenarios and gains files
    "ConfigError", "Requirement", "Scenario", "Schedule", "default_gains", "load_gains", "load_scenario", "save_gains", "Theta",
    # the layers around the step: commands as jobs, searchers, statistics, uncertainty, PRNG streams
    "engine", "falsify", "gainsched", "jobs", "kernel", "loss", "lsq", "montecarlo", "plants", "policy", "reliability", "requirements", "search",
    "stats", "streams", "study", "sweep", "task", "tune", "uncertainty", "work",
    "__version__",
]
