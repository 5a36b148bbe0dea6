"""Device policy: the one place that asks "is this a GPU?", and every default that depends on it.

Each default is what won a benchmark on that device (benchmarks/README.md says which and how):
- a batch of 65,536 sample runs on a GPU keeps it busy; 1,024 on a CPU;
- `tune --method auto`: CMA-ES on a GPU (population 96), multi-start-free Adam on a CPU
  (population 12 where CMA-ES is asked for);
- 64 gradient starts in one batch on a GPU, 1 on a CPU;
- a robustness report of 10,000 samples on a GPU, 1,000 on a CPU.
"""

from __future__ import annotations

import os
from pathlib import Path

import jax


def gpu() -> bool:
    """Whether JAX's default backend is a GPU."""
    return jax.default_backend() == "gpu"


def cpu() -> bool:
    """Whether JAX's default backend is the host CPU."""
    return jax.default_backend() == "cpu"


def default_batch() -> int:
    """Samples per launch that keep the device busy: 65,536 on a GPU, 1,024 elsewhere."""
    return 65536 if gpu() else 1024


def batch(per: int) -> int:
    """A chunk of items (gain sets, samples) of `per` sample runs each that fills `default_batch`."""
    return max(1, default_batch() // max(1, per))


def driver() -> str:
    """The closed loop's driver where none is asked for: Pallas on a GPU, XLA elsewhere."""
    return "pallas" if gpu() else "xla"


def tune_method(robust: bool) -> str:
    """`tune --method auto`: CMA-ES on a GPU or with per-sample plants (a gradient through them
    is slow), Adam on a CPU (benchmarks/compare_tuners.py)."""
    return "cma" if gpu() or robust else "adam"


def tune_starts() -> int:
    """`tune --starts 0`: gradient starts in one batch."""
    return 64 if gpu() else 1


def tune_popsize() -> int:
    """`tune --popsize 0`: the CMA-ES population (the budget benchmark's best of 12, 48, 96 on an H100)."""
    return 96 if gpu() else 12


def robust_samples() -> int:
    """`tune --robust-samples 0`: the robustness report's Monte Carlo samples."""
    return 10_000 if gpu() else 1_000


def compile_cache() -> None:
    """JAX's persistent compilation cache in the user cache folder (a second run skips compiling)."""
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "coopctl" / "jax"
    try:
        base.mkdir(parents=True, exist_ok=True)
    except OSError:
        return  # no cache folder: compile every time
    jax.config.update("jax_compilation_cache_dir", str(base))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
