"""`coopctl reproduce` as a library job: one recorded sample re-run, in the dtype it was recorded in."""

from __future__ import annotations

import dataclasses

from coopctl import work
from coopctl.jobs import common, runner


@dataclasses.dataclass(frozen=True)
class ReproduceRequest:
    """Re-run sample (Monte Carlo) or gain set (sweep) `index` of the folder (or its summary.json)
    `result`, accepting differences within `atol + rtol |recorded|` (SI units of each quantity)."""

    result: str
    index: int = 0
    rtol: float = 1e-5
    atol: float = 1e-9

    def __post_init__(self):
        common.ranges(self, index=(0, None), rtol=(0.0, None), atol=(0.0, None))


def reproduce(req: ReproduceRequest, *, limits: work.Limits | None = None, progress: runner.Progress = runner.SILENT):
    """The re-run's `reproduce.Outcome` (rows of recorded and re-run numbers, `same`, `ok`), computed
    in the recorded dtype (float64 where the run was; the caller's setting is left as it was)."""
    import jax

    from coopctl import reproduce as rp

    with jax.enable_x64(rp.recorded_dtype(req.result) == "float64" or bool(jax.config.jax_enable_x64)):
        plan = rp.prepare(req.result, req.index, limits=limits or work.default_limits())
        progress.note(f"re-running {plan.what}: {plan.estimate}")
        return rp.run(plan, req.rtol, req.atol)
