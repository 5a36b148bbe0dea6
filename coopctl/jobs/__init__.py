"""coopctl's commands as library jobs: one request in, one result out, the same files written.

    from coopctl import jobs
    res = jobs.sweep(jobs.SweepRequest("peel_off", n_random=64, duration=2.0, out="runs/sw"))
    res.summary["best"], res.out / "results.csv"

Each job validates its request before any work (`ConfigError` naming the field), checks its work
estimate against `limits` (`work.Limits`), reports on `progress` (`runner.Progress`; silent by
default) and runs on `runner` (identity, lock, resumable chunks, stopping rules). The command
line maps its options to the same request and presents the same result.
"""

from coopctl.jobs._falsify import FalsifyRequest, FalsifyResult, falsify
from coopctl.jobs._montecarlo import MonteCarloRequest, MonteCarloResult, montecarlo
from coopctl.jobs._render import RenderRequest, RenderResult, render
from coopctl.jobs.runner import Progress, Silent
from coopctl.jobs._simulate import SimulateRequest, SimulateResult, simulate, study_metrics
from coopctl.jobs._sweep import SweepRequest, SweepResult, sweep
from coopctl.jobs._tune import TuneRequest, TuneResult, options as tune_options, tune

__all__ = [
    "FalsifyRequest", "FalsifyResult", "MonteCarloRequest", "MonteCarloResult", "Progress", "RenderRequest",
    "RenderResult", "Silent", "SimulateRequest", "SimulateResult", "SweepRequest", "SweepResult", "TuneRequest",
    "TuneResult", "falsify", "montecarlo", "render", "simulate", "study_metrics", "sweep", "tune", "tune_options",
]
