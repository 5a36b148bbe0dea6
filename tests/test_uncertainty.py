"""The uncertainty model: one transform per distribution, the numbers of the two it replaced, and
a module that reads no files."""

from __future__ import annotations

import ast
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.special import ndtr, ndtri

from coopctl import study, uncertainty as unc

ROOT = Path(__file__).resolve().parents[1]
SPEC = {  # every distribution, scalar and per-axis fields
    "mass_scale": {"dist": "lognormal", "median": 1.0, "sigma": 0.2},
    "inertia_scale": {"dist": "uniform", "low": 0.5, "high": 1.5},
    "com_offset": {"dist": "normal", "mean": 0.0, "std": [0.01, 0.02, 0.03]},
    "grasp_pos_error": {"dist": "truncnormal", "mean": 0.0, "std": 0.01, "low": -0.02, "high": 0.01},
    "arm_M_scale": {"dist": "constant", "value": [1.0, 1.1, 0.9]},
    "sensor_bias": {"dist": "uniform", "low": -1.0, "high": [1.0, 2.0, 3.0, 0.1, 0.2, 0.3]},
    "init_rot_error": {"dist": "truncnormal", "mean": 0.1, "std": [0.1, 0.2, 0.3], "low": 0.0, "high": 0.5},
}


def _old_one(key, d, shape, dtype):
    """The key-based draw as study.py wrote it before the transforms were written once."""
    a = [jnp.asarray(x if len(x) > 1 else x[0], dtype) for x in d.args]
    if d.dist == "uniform":
        return a[0] + (a[1] - a[0]) * jax.random.uniform(key, shape, dtype)
    if d.dist == "normal":
        return a[0] + a[1] * jax.random.normal(key, shape, dtype)
    if d.dist == "lognormal":
        return a[0] * jnp.exp(a[1] * jax.random.normal(key, shape, dtype))
    if d.dist == "truncnormal":
        lo, hi = (a[2] - a[0]) / a[1], (a[3] - a[0]) / a[1]
        z = jax.random.truncated_normal(key, lo, hi, shape, dtype)
        return jnp.clip(a[0] + a[1] * z, a[2], a[3])
    return jnp.broadcast_to(a[0], shape)


def _old_from_normal(draws, z, n_arms):
    """`from_normal` as study.py wrote it before."""
    out, at = {}, 0
    for d in draws:
        shape = unc.shape_of(d.name, n_arms)
        a = [jnp.asarray(x if len(x) > 1 else x[0], z.dtype) for x in d.args]
        if d.dist == "constant":
            out[d.name] = jnp.broadcast_to(a[0], shape)
            continue
        size = int(np.prod(shape, dtype=int))
        e = jnp.reshape(z[at:at + size], shape)
        at += size
        if d.dist == "normal":
            v = a[0] + a[1] * e
        elif d.dist == "lognormal":
            v = a[0] * jnp.exp(a[1] * e)
        elif d.dist == "uniform":
            v = a[0] + (a[1] - a[0]) * ndtr(e)
        else:
            lo, hi = ndtr((a[2] - a[0]) / a[1]), ndtr((a[3] - a[0]) / a[1])
            v = jnp.clip(a[0] + a[1] * ndtri(lo + (hi - lo) * ndtr(e)), a[2], a[3])
        out[d.name] = v
    return out


def _same_bits(a: dict, b: dict):
    assert a.keys() == b.keys()
    for k in a:
        x, y = np.asarray(a[k]), np.asarray(b[k])
        assert x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes(), k


def test_draws_are_the_numbers_of_the_old_two_transforms():
    draws = study.parse({"perturb": SPEC}, 3).draws
    order = list(unc.PARAMS)
    old_draw = lambda k: {d.name: _old_one(jax.random.fold_in(k, order.index(d.name)), d, unc.shape_of(d.name, 3),
                                           jnp.float32) for d in draws}
    new_draw = lambda k: unc.draw(draws, k, 3, jnp.float32)
    keys = jax.jit(jax.vmap(lambda i: unc.sample_keys(5, i)[0]))(jnp.arange(32))
    wrap = jax.jit
    _same_bits(wrap(jax.vmap(new_draw))(keys), wrap(jax.vmap(old_draw))(keys))
    z = 2 * jax.random.normal(jax.random.key(9), (32, unc.dims(draws, 3)), jnp.float32)
    _same_bits(wrap(jax.vmap(lambda x: unc.from_normal(draws, x, 3)))(z),
               wrap(jax.vmap(lambda x: _old_from_normal(draws, x, 3)))(z))


def test_one_table_entry_per_distribution():
    assert unc.DISTS == {k: d.fields for k, d in unc.DISTRIBUTIONS.items()}
    for name, d in unc.DISTRIBUTIONS.items():
        assert (d.from_key is None) == (d.from_z is None) == (name == "constant")
    # the z route has each distribution: a uniform's values are uniform, a truncnormal's stay in bounds
    draws = study.parse({"perturb": SPEC}, 3).draws
    z = jax.random.normal(jax.random.key(1), (20000, unc.dims(draws, 3)))
    v = jax.jit(jax.vmap(lambda x: unc.from_normal(draws, x, 3)))(z)
    u = np.asarray(v["inertia_scale"])
    assert abs(u.mean() - 1.0) < 0.01 and u.min() >= 0.5 and u.max() <= 1.5
    t = np.asarray(v["grasp_pos_error"])
    assert t.min() >= -0.02 and t.max() <= 0.01
    assert not bool(jax.jit(jax.vmap(lambda x: unc.invalid(draws, x)))(v).any())


def test_invalid_flags_values_outside_their_support():
    draws = (unc.Draw("mass_scale", "constant", ((1.0,),), "plant"),)
    assert bool(unc.invalid(draws, {"mass_scale": jnp.float32(0.0)}))
    assert bool(unc.invalid(draws, {"mass_scale": jnp.float32(np.inf)}))
    assert not bool(unc.invalid(draws, {"mass_scale": jnp.float32(1.0)}))


def _imports(path: Path) -> set[str]:
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module == "coopctl":
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith("coopctl."):
            out.add(node.module.split(".")[1])
        elif isinstance(node, ast.Import):
            out |= {a.name.split(".")[1] for a in node.names if a.name.startswith("coopctl.")}
    return out


def test_the_model_reads_no_files_and_closes_no_circle():
    io = {"files", "tomlfile", "scenario", "study", "gainfile", "runs", "reproduce", "montecarlo", "cli", "mjcf"}
    assert not _imports(ROOT / "coopctl" / "uncertainty.py") & io
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        import layout
    finally:
        sys.path.pop(0)
    known = layout.modules(ROOT / "coopctl")
    graph = {m: layout.imports(m, p, ast.parse(p.read_text()), known) - {"coopctl"} for m, p in known.items()}
    mine = {f"coopctl.{m}" for m in ("scenario", "study", "montecarlo", "uncertainty", "tomlfile", "mjcf", "gainfile")}
    for comp in layout.sccs(graph):
        assert len(comp) == 1 or not set(comp) & mine, comp


def test_each_names_stream_stays_where_it_was():
    """A name's random stream is its position in PARAMS (append, never reorder): the positions
    the recorded studies were drawn at."""
    old = ["mass_scale", "inertia_scale", "com_offset", "grasp_pos_error", "grasp_rot_error", "arm_M_scale",
           "arm_D_scale", "arm_K_scale", "A_f_scale", "A_tau_scale", "sensor_bias", "sensor_noise_power",
           "model_noise_power", "arm_noise_power", "init_pos_error", "init_rot_error"]
    assert list(unc.PARAMS)[:len(old)] == old
