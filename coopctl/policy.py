"""Device policy: the one place that asks "is this a GPU?", and every default that depends on it.

Each default is what won a benchmark on that device (benchmarks/README.md says which and how):
- a batch of 65,536 sample runs on a GPU keeps it busy; 1,024 on a CPU;
- `tune --method auto`: CMA-ES on a GPU (population 96), Adam on a CPU (population 12 where
  CMA-ES is asked for); Adam for a gain schedule on either;
- 1 gradient start on a CPU; on a GPU 64, or LANES // (tuned log-gains) where each start carries a tangent per log-gain;
- a robustness report of 10,000 samples on a GPU, 1,000 on a CPU.
"""

from __future__ import annotations

import os
from pathlib import Path

import jax

from coopctl.errors import ConfigError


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


def default_driver() -> str:
    """The closed loop's driver where none is asked for: Pallas on a GPU, XLA elsewhere."""
    return "pallas" if gpu() else "xla"


def tune_method(robust: bool, schedule: bool = False, separable: bool = False, requirements: bool = False) -> str:
    """`tune --method auto`: for constant gains, CMA-ES on a GPU or with per-sample plants (a
    gradient through them is slow), Adam on a CPU (benchmarks/compare_tuners.py); for a gain
    schedule (64 or more log-gains) Adam on every device: from tuned constants at 512 log-gains
    its first step passed where CMA-ES ended after about 20,000 rollouts, at 0.12x the time on a
    CPU and, in forward mode, at 0.40x (warm) on an H100, where CMA-ES then stalls and Adam goes
    on falling; at 64 from the paper's gains, fresh J 3.70 against CMA-ES's 9.81 on the same
    rollouts. On the clock from the paper's gains (benchmarks/schedule_scaling.py, 5 s) Adam on a
    CPU reached the target first from 64 log-gains on; on an H100 CMA-ES did at 64 (measured in
    reverse mode, before the knot gather; not re-run), and neither did at 256 in 75 s
    (benchmarks/README.md, "Gain schedules"). `separable` asks for CMA-ES, and so do `requirements`
    for constant gains: from gains that break them the plant often chatters on its contact (lost and
    regained), where a rollout's gradient misses the jumps (on wipe at 3 s, d/d(step) of the penalty
    had the wrong sign against central differences) and Adam stalled where CMA-ES went on."""
    return ("cma" if separable else "adam" if schedule and not robust else
            "cma" if gpu() or robust or requirements else "adam")


def tune_grad(driver: str, method: str) -> str:
    """`tune --grad auto`: forward mode (tangent lanes: each start repeated once per tuned log-gain)
    for Adam and hybrid's Adam on a GPU (or on the Pallas driver), reverse mode on a CPU. On an
    H200 the Pallas gradient of 64 starts x 4 seeds x 5,000 steps took 0.088 s against reverse
    mode's 0.334 s; on an H100 a `phase:8` schedule (512 log-gains, XLA driver, 8 seeds x 20,000
    steps) took 1.5 s a step against 10.7 s, and its first step came 25 s into the search against
    120 s (benchmarks/README.md, "Tangent lanes" and "Gain schedules"). A CPU is bound by
    arithmetic, where lanes cost a forward each. CMA-ES and lm take no gradient of this kind."""
    return "forward" if (driver == "pallas" or gpu()) and method in ("adam", "hybrid") else "reverse"


LANES = 1024  # tangent lanes a batch of gradient starts fills on a GPU: 64 starts x 16 log-gains


def tune_starts(tuned: int = 16, grad: str = "reverse") -> int:
    """`tune --starts 0`: gradient starts in one batch: 1 on a CPU; 64 on a GPU, or in forward
    mode (a tangent per tuned log-gain, as lm carries) LANES // tuned, at least 1 (64 for the
    16 log-gains of constant gains, 2 for a `phase:8` schedule's 512)."""
    return (max(1, LANES // max(1, tuned)) if grad == "forward" else 64) if gpu() else 1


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


IMPLS = ("xla", "pallas")


def choose(impl: str | None = None) -> str:
    """The driver: `impl` if given ("xla" or "pallas"), else Pallas on a GPU and XLA elsewhere."""
    if impl is None or impl == "auto":
        return default_driver()
    if impl not in IMPLS:
        raise ValueError(f"impl must be one of {IMPLS} or 'auto', got {impl!r}")
    return impl


def plant_gradient_options() -> dict:
    """XLA options for a reverse-mode gradient through per-sample plants (falsification, robust
    tuning): on a CPU, the fusion emitters off; so this program compiles about 2.5x faster and a
    call takes 0.8 s, where the default's first call had not ended after 6 minutes
    (`python benchmarks/plant_gradient.py`)."""
    return {"xla_cpu_use_fusion_emitters": False} if cpu() else {}


def tangent_options() -> dict:
    """XLA options for forward-mode sensitivities along the scan (`lsq`): on a CPU, the fusion
    emitters off; the program compiles in 19-22 s against 27 s, its steps as fast or faster
    (benchmarks/README.md, "Least squares")."""
    return {"xla_cpu_use_fusion_emitters": False} if cpu() else {}


def driver(asked: str | None = None, backend: str = "analytic", grad: str = "reverse", needs: str = "") -> tuple[str, str]:
    """(driver, why not Pallas): the one place a command's driver is decided. `choose(asked)`,
    except that Pallas runs the analytic plant only and differentiates in reverse or forward
    mode, not truncated (`needs`: another thing it cannot run). Where Pallas cannot, "auto"
    takes XLA and says why; an explicit "pallas" is refused."""
    impl = choose(asked)
    why = (f"the {backend} backend" if backend != "analytic" else needs
           or ("truncated gradients (the Pallas VJP runs whole)" if grad == "truncated" else ""))
    if impl == "pallas" and why:
        if asked == "pallas":
            raise ConfigError([("--impl", "--impl", f"the Pallas driver cannot run {why}; use --impl xla or auto")])
        return "xla", why
    return impl, ""
