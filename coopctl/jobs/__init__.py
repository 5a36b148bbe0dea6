"""coopctl's commands as library jobs: one request in, one result out, the same files written.

    from coopctl import jobs
    res = jobs.sweep(jobs.SweepRequest("peel_off", n_random=64, duration=2.0, out="runs/sw"))
    res.summary["best"], res.out / "results.csv"

Each request checks its numbers when it is made, and each job validates its files before any work
(`ConfigError` naming the option), checks its work estimate against `limits` (`work.Limits`),
reports on `progress` (`runner.Progress`; silent by default) and keeps its state in a `runs.Run`
(identity, lock, checksummed chunks). Sweep and Monte Carlo chunks go through `runner.chunks`
(resume, damaged chunks, stopping replay); simulate's are cut inside `rollout.simulate`, tune's
checkpoint is its search state, the cross-entropy shift is saved once its stages end. The
command line maps its options to the same request and presents the same result.
"""

from coopctl.jobs._falsify import FalsifyRequest, FalsifyResult, falsify
from coopctl.jobs._montecarlo import MonteCarloRequest, MonteCarloResult, montecarlo
from coopctl.jobs._render import RenderRequest, RenderResult, render
from coopctl.jobs._reproduce import ReproduceRequest, reproduce
from coopctl.jobs.runner import Progress, Silent
from coopctl.jobs._simulate import SimulateRequest, SimulateResult, simulate, study_metrics
from coopctl.jobs._sweep import SweepRequest, SweepResult, sweep
from coopctl.jobs._tune import TuneRequest, TuneResult, options as tune_options, tune

__all__ = [
    "FalsifyRequest", "FalsifyResult", "MonteCarloRequest", "MonteCarloResult", "Progress", "RenderRequest",
    "RenderResult", "ReproduceRequest", "Silent", "SimulateRequest", "SimulateResult", "SweepRequest", "SweepResult",
    "TuneRequest", "TuneResult", "falsify", "montecarlo", "render", "reproduce", "simulate", "study_metrics", "sweep",
    "tune", "tune_options",
]
