"""Forward and gradient throughput of the batched closed loop, against NumPy in the same run.

    XLA_FLAGS=--xla_force_host_platform_device_count=2 python benchmarks/throughput.py  # CPU, both cores
    python benchmarks/throughput.py --batches 262144 --steps 1000 --impls pallas --grad-batches= \
        --numpy-batch 0 --soa-grad-batches 65536 --soa-grad-impls pallas --check   # GPU: the kernel

Forward: the objective accumulated along the scan (nothing stored) for B different gain sets
(so the batch is real work), one noise seed each: impl "objective" is the public API
(`coopctl.objective`, its driver chosen by `policy.choose`), "xla" and "pallas" `kernel.metrics`
with the scene compiled in (`kernel.Const`), "traced" the XLA driver with the scene's parameters
traced. Gradient: the tuning objective's value and gradient over B seeds (`tune.value_and_grad`)
in each mode; with --soa-grad-batches, the gradient of B gain sets' summed objective through
`kernel.metrics` (--soa-grad-impls xla: per-step remat; pallas: the kernel's custom VJP; --check
compares it per gain set with the XLA driver's gradient on the first 512, --soa-grad-steps sets
horizons). NumPy: the
same noise-free step vectorised over the batch (benchmarks/numpy_step.py), float64 as a user
would write it. Times are the second call (the first is reported as compile + run). Peak
memory is the device's peak (GPU) or the process's peak RSS (CPU, cumulative).
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import coopctl  # noqa: E402
from coopctl import engine, hic, kernel, rollout, tune  # noqa: E402


def _peak():
    d = jax.devices()[0]
    stats = d.memory_stats() if d.platform == "gpu" else None
    if stats:
        return stats.get("peak_bytes_in_use", 0)
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def _timed(f, *a):
    """(first call's seconds, second call's seconds, second call's result)."""
    t0 = time.perf_counter()
    jax.block_until_ready(f(*a))
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    out = jax.block_until_ready(f(*a))
    return first, time.perf_counter() - t0, out


def gains_batch(sc, b, seed=0):
    g = np.stack([np.asarray(x) for x in sc.gains])
    return np.repeat(g[None], b, 0) * np.exp(np.random.default_rng(seed).normal(0, 0.1, (b, 3, 6)))


def _shard(x):
    """Split the batch (leading axis) over every device (e.g. the CPU's cores, with
    XLA_FLAGS=--xla_force_host_platform_device_count=2)."""
    if jax.device_count() == 1:
        return x
    mesh = jax.sharding.Mesh(np.array(jax.devices()), ("b",))
    return jax.device_put(x, jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("b")))


def forward(sc, b, steps, noise, impl="objective", block=128):
    """impl: "objective" (`coopctl.objective`, one seed a gain set), "xla" or "pallas"
    (`kernel.metrics` on `kernel.Const`), "traced" (the XLA driver, parameters traced)."""
    g = _shard(rollout.cast(hic.Gains(*np.moveaxis(gains_batch(sc, b), 1, 0))))
    keys = _shard(jax.random.split(jax.random.key(0), b))
    cfg = sc.config.__class__(**{**sc.config.__dict__, "noise": noise})
    w = engine.weights_of(sc)
    if impl == "objective":
        sc1 = sc.__class__(**{**sc.__dict__, "config": cfg})
        f = lambda g, k: coopctl.objective(sc1, g, k[:1], duration=steps * cfg.dt)  # B gain sets, one shared seed
    elif impl == "traced":
        params = rollout.cast(sc.params)
        f = jax.jit(lambda g, k: kernel.metrics(cfg, sc.plant, params, g, k, w, steps, impl="xla").objective)
    else:
        const = kernel.Const(sc.params, w)  # the scene compiled in as constants
        f = jax.jit(lambda g, k: kernel.metrics(cfg, sc.plant, const, g, k, n_steps=steps, impl=impl, block=block).objective)
    return _timed(f, g, keys)[:2]


def gradient_soa(sc, b, steps, impl="xla", block=128, compile_only=False, check=False):
    """Value and reverse-mode gradient of the summed objective of B gain sets (one seed each)
    through `kernel.metrics` with the scene compiled in: impl "xla" (each step recomputed from
    its kept carry) or "pallas" (the kernel's custom VJP). compile_only: XLA's memory
    estimate, no run. check: also the XLA driver's gradient, as the reference."""
    keys = jax.random.split(jax.random.key(0), b)
    w = engine.weights_of(sc)
    const = kernel.Const(sc.params, w)
    gains = rollout.cast(hic.Gains(*np.moveaxis(gains_batch(sc, b), 1, 0)))

    def value(g, impl=impl):
        m = kernel.metrics(sc.config, sc.plant, const, g, keys, n_steps=steps, impl=impl, block=block,
                           checkpoint=impl == "xla")
        return jnp.sum(m.objective), m.objective

    f = jax.jit(jax.value_and_grad(value, has_aux=True))
    if compile_only:
        t0 = time.perf_counter()
        m = f.lower(gains).compile().memory_analysis()
        return time.perf_counter() - t0, m
    first, secs, out = _timed(f, gains)
    ref = lambda sub, ks: jax.jit(jax.value_and_grad(
        lambda g: (lambda m: (jnp.sum(m.objective), m.objective))(kernel.metrics(
            sc.config, sc.plant, const, g, ks, n_steps=steps, impl="xla", checkpoint=True)), has_aux=True))(sub)
    return (first, secs), (lambda: _check(ref, out, gains, keys)) if check else None


def _check(ref, out, gains, keys, n=512):
    """Relative difference of a kernel gradient `out` ((sum, objectives), grad) from the XLA
    driver's gradient (`ref`), per gain set, on the first `n` gain sets."""
    ((_, obj), grad), peak = out, _peak()
    n = min(n, len(keys))
    sub = jax.tree.map(lambda x: x[:n], gains)
    (_, rv), rg = ref(sub, keys[:n])
    a = np.concatenate([np.asarray(x, float)[:n] for x in grad], -1)
    r = np.concatenate([np.asarray(x, float) for x in rg], -1)
    rel = np.linalg.norm(a - r, axis=-1) / np.maximum(np.linalg.norm(r, axis=-1), 1e-30)
    ok = np.isfinite(rel)
    vrel = np.abs(np.asarray(obj, float)[:n] - np.asarray(rv, float)) / np.maximum(np.abs(np.asarray(rv, float)), 1e-30)
    return dict(checked=n, value_rel_max=float(np.max(vrel)), grad_rel_max=float(np.max(rel[ok])),
                grad_rel_median=float(np.median(rel[ok])), grad_rel_q99=float(np.quantile(rel[ok], 0.99)), nonfinite=int(np.sum(~ok)), peak_bytes=peak)


def gradient(sc, b, steps, mode):
    keys = jax.random.split(jax.random.key(0), b)
    settings = tune.Settings(duration=steps * sc.config.dt, grad=mode, window=max(1, steps // 4))
    problem = tune.Problem(sc, keys, settings=settings)
    theta = tune.encode(rollout.cast(sc.gains), sc.params.plan.selection)
    return _timed(lambda th: tune.value_and_grad(problem, th)[:2], theta)[:2]


def numpy_rate(sc, b, steps):
    from numpy_step import Loop

    loop = Loop(sc, np.moveaxis(gains_batch(sc, b), 1, 0))
    loop.step()
    t0 = time.perf_counter()
    for _ in range(steps):
        loop.step()
    return b * steps / (time.perf_counter() - t0)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="peel_off")
    ap.add_argument("--batches", default="256,1024,4096")
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--grad-batches", default="256")
    ap.add_argument("--grad-steps", type=int, default=1000)
    ap.add_argument("--grad-modes", default="reverse,truncated,forward")
    ap.add_argument("--noise-off", action="store_true", help="Also time the forward pass with noise off.")
    ap.add_argument("--impls", default="objective,xla,traced", help="forward implementations: objective "
                    "(coopctl's engine), xla and pallas (kernel.metrics, scene compiled in), traced (XLA, traced scene)")
    ap.add_argument("--block", type=int, default=128, help="samples per Pallas program")
    ap.add_argument("--soa-grad-batches", default="", help="batches for the gradient through kernel.metrics")
    ap.add_argument("--soa-grad-impls", default="xla", help="xla and/or pallas, for --soa-grad-batches")
    ap.add_argument("--soa-grad-steps", default="", help="horizons for --soa-grad-batches (default --grad-steps)")
    ap.add_argument("--check", action="store_true", help="compare each kernel gradient with the reference gradient")
    ap.add_argument("--soa-grad-memory", default="", help="B:T pairs: compile the kernel.metrics gradient, print "
                    "XLA's memory estimate, do not run")
    ap.add_argument("--numpy-batch", type=int, default=4096, help="0: no NumPy baseline.")
    ap.add_argument("--numpy-steps", type=int, default=100)
    ap.add_argument("--out")
    a = ap.parse_args()
    sc = coopctl.load_scenario(a.scenario)
    dev = jax.devices()[0]
    info = {"device": getattr(dev, "device_kind", dev.platform), "platform": dev.platform, "jax": jax.__version__,
            "devices": jax.device_count(), "cpu": platform.processor() or platform.machine(), "command": " ".join(sys.argv),
            "dtype": str(rollout.float_dtype())}
    print(json.dumps(info), flush=True)
    rows = []

    def report(kind, b, steps, first, run):
        r = dict(kind=kind, batch=b, steps=steps, compile_s=round(first - run, 2), run_s=round(run, 4),
                 rate=b * steps / run, peak_bytes=_peak())
        rows.append(r)
        print(f"{kind:24s} B={b:>8,} T={steps:>6,}  compile {r['compile_s']:7.1f} s  run {run:8.3f} s  "
              f"{r['rate']:10.3g} sample-steps/s  peak {r['peak_bytes'] / 2**20:9.0f} MiB", flush=True)

    if a.numpy_batch:
        rate = numpy_rate(sc, a.numpy_batch, a.numpy_steps)
        rows.append(dict(kind="numpy float64, noise off", batch=a.numpy_batch, steps=a.numpy_steps, rate=rate))
        print(f"{'numpy float64, noise off':24s} B={a.numpy_batch:>8,} T={a.numpy_steps:>6,}  {rate:10.3g} sample-steps/s", flush=True)
    for b in [int(x) for x in a.batches.split(",") if x]:
        for impl in a.impls.split(","):
            for noise in ([True, False] if a.noise_off else [True]):
                report(f"forward {impl}, noise {'on' if noise else 'off'}", b, a.steps,
                       *forward(sc, b, a.steps, noise, impl, a.block))
    for b in [int(x) for x in a.soa_grad_batches.split(",") if x]:
        for impl in a.soa_grad_impls.split(","):
            for t in [int(x) for x in a.soa_grad_steps.split(",")] if a.soa_grad_steps else [a.grad_steps]:
                timed, chk = gradient_soa(sc, b, t, impl, a.block, check=a.check)
                report(f"gradient {impl} (kernel)", b, t, *timed)
                if chk:
                    rows[-1]["check"] = result = chk()
                    print("  against the reference gradient:", json.dumps(result), flush=True)
    for pair in [x for x in a.soa_grad_memory.split(",") if x]:
        b, t = (int(v) for v in pair.split(":"))
        secs, m = gradient_soa(sc, b, t, a.soa_grad_impls.split(",")[0], a.block, compile_only=True)
        est = dict(batch=b, steps=t, kind="gradient (kernel), memory estimate", compile_s=round(secs, 1),
                   temp_bytes=getattr(m, "temp_size_in_bytes", None), argument_bytes=getattr(m, "argument_size_in_bytes", None),
                   output_bytes=getattr(m, "output_size_in_bytes", None))
        rows.append(est)
        print(json.dumps(est), flush=True)
    for b in [int(x) for x in a.grad_batches.split(",") if x]:
        for mode in a.grad_modes.split(","):
            report(f"gradient {mode}", b, a.grad_steps, *gradient(sc, b, a.grad_steps, mode))
    np_rows = [r for r in rows if r["kind"].startswith("numpy")]
    if np_rows:
        for r in rows:
            if r["kind"].startswith("forward") and r["batch"] == np_rows[0]["batch"] and "rate" in r:
                print(f"ratio {r['kind']} / numpy at B = {r['batch']}: {r['rate'] / np_rows[0]['rate']:.1f}x")
    if a.out:
        Path(a.out).write_text(json.dumps({"info": info, "rows": rows}, indent=2) + "\n")


if __name__ == "__main__":
    main()
