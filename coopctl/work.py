"""Work estimates: the one place that says what a command will cost before it starts, and refuses
work past the user's limits (`--max-steps`, `--max-memory`, `--max-disk`).

Each constant is a measured upper bound, named once; every command's estimate is a sum of them.
"""

from __future__ import annotations

import os
from typing import NamedTuple

from coopctl.errors import ConfigError

GIB = 1 << 30

BASE_MEMORY = 2e8         # bytes: JAX, XLA and the compiled programs of a command
SAMPLE_MEMORY = 20_000    # bytes a batched sample run holds on the device (state, metrics, noise)
TAPE_STEP = 400           # bytes a step of one sample keeps for the reverse pass (checkpointed tape)
LM_SUMS = 40              # bytes an entry of lm's Gauss-Newton sums takes, a sample: 2 terms and a step's outer
                          # product (float32), the scattered matrix and the host's float64 mean
SWEEP_ROW_MEMORY = 400    # bytes a gain set's design row and statistics take in memory
SWEEP_ROW_DISK = 500      # bytes a gain set's row takes in results.csv and its chunk
SWEEP_ROW_REPRODUCE = 200  # bytes a gain set's row of results.csv takes when re-read
MC_SET_MEMORY = 60        # bytes a sample keeps per gain set (its metrics) in memory
MC_COLUMN_MEMORY = 8      # bytes a sample keeps per perturbation number
MC_SET_DISK = 150         # bytes a sample writes per gain set (samples.csv and its chunk)
MC_COLUMN_DISK = 25       # bytes a sample writes per perturbation number
CHUNK_FILE = 4096         # bytes a chunk file takes at least
CE_STAGES = 10            # the cross-entropy search's most stages (importance sampling)
TUNE_DISK = 1e6           # bytes of a tune or falsify folder (gains, history, report, figures)
LOG_COPIES = 3            # a logged run's rows live in up to three copies (device, host, npz) at once
FALSIFY_STEP_COST = 4     # sample-steps a falsify rollout costs (a gradient is ~3 forwards more)


class Limits(NamedTuple):
    """The most work a command may start: sample-steps, resident memory (bytes), disk (bytes)."""

    sample_steps: float = 1e11
    memory: float = 8 * GIB
    disk: float = 4 * GIB


def default_limits() -> Limits:
    """`Limits` with the memory limit at half of this machine's memory (at most 64 GiB)."""
    try:
        ram = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        ram = 16 * GIB
    return Limits(memory=min(0.5 * ram, 64 * GIB))


def limits(sample_steps: float | None = None, memory_gib: float | None = None, disk_gib: float | None = None) -> Limits:
    """`default_limits` with those given replaced (memory and disk in GiB)."""
    given = (("sample_steps", sample_steps), ("memory", memory_gib and memory_gib * GIB), ("disk", disk_gib and disk_gib * GIB))
    return default_limits()._replace(**{k: v for k, v in given if v})


def size(x: float) -> str:
    """Bytes for a person: MiB below a tenth of a GiB, else GiB."""
    return f"{x / GIB:.3g} GiB" if x >= GIB / 10 else f"{x / (1 << 20):.3g} MiB"


class Estimate(NamedTuple):
    """What a command will use: sample-steps, memory (bytes), disk (bytes)."""

    sample_steps: float
    memory: float = 0.0
    disk: float = 0.0

    def __str__(self) -> str:
        return f"{self.sample_steps:,.0f} sample-steps, about {size(self.memory)} of memory and {size(self.disk)} of disk"


def check(limits: Limits, what: str, est: Estimate) -> str:
    """Refuse `est` past `limits` (naming the limit's flag); else the estimate, for the terminal."""
    over = [(n, v, lim, flag) for n, v, lim, flag in (
        ("sample-steps", est.sample_steps, limits.sample_steps, "--max-steps"),
        ("memory", est.memory, limits.memory, "--max-memory"), ("disk", est.disk, limits.disk, "--max-disk"))
        if v > lim]
    if over:
        n, v, lim, flag = over[0]
        shown = (lambda x: f"{x:,.0f}") if n == "sample-steps" else size
        raise ConfigError([(what, n, f"this run needs {est}: {n} {shown(v)} is over the limit of {shown(lim)}; "
                                     f"raise it deliberately with `coopctl {flag} ...` or shorten the run")])
    return str(est)


def batch(samples: int, seeds: int = 1) -> Estimate:
    """Memory of a batch of `samples` sample runs of `seeds` each (no steps counted)."""
    return Estimate(0.0, BASE_MEMORY + samples * seeds * SAMPLE_MEMORY)
