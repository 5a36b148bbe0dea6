"""The drivers of the one step (`kernel`): Pallas against XLA, constants against traced
parameters, per-sample plants against one plant at a time, refusals, gradients."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from coopctl import dynamics, hic, kernel, loss, rollout
from coopctl.errors import ConfigError

PLANT = dynamics.Plant()


def _batch(scenario, b, seed=0):
    g = np.stack([np.asarray(x) for x in scenario.gains])
    gb = np.repeat(g[None], b, 0) * np.exp(np.random.default_rng(seed).normal(0, 0.15, (b, 3, 6)))
    return rollout.cast(hic.Gains(*np.moveaxis(gb, 1, 0))), jax.random.split(jax.random.key(seed), b)


# Absolute floors: float32 rounding of the ~100 N wrenches the sums are made of (an internal force
# that is zero in exact arithmetic comes out near 1e-5 N, so rtol alone cannot compare it).
FLOOR = {"objective": 1e-4, "rms_force": 1e-4, "rms_depth": 1e-8, "internal_max": 1e-4}


def _close(a, b, rtol):
    for f in ("objective", "rms_force", "rms_depth", "internal_max"):
        np.testing.assert_allclose(np.asarray(getattr(a, f)), np.asarray(getattr(b, f)), rtol=rtol, atol=FLOOR[f],
                                   err_msg=f)
    np.testing.assert_array_equal(np.asarray(a.result), np.asarray(b.result))


def test_per_sample_plants_match_one_plant_at_a_time(scenario):
    """Per-sample plants (mass, grasp offsets, sensor bias, COM offset, arm noise) in one batch
    (traced parameters with a batch axis) against each plant compiled in alone (`Const`), noise
    on, a settling time, a horizon ending inside a noise hold. Sample 1 (negative target mass)
    diverges: flagged, its sums finite, the others untouched."""
    b, n = 5, 305
    gains, keys = _batch(scenario, b)
    gains = gains._replace(M=gains.M.at[1].set(-gains.M[1]))
    base = rollout.cast(scenario.params)
    rng = np.random.default_rng(1)
    rep = lambda x: jnp.broadcast_to(x, (b,) + jnp.shape(x))
    params = jax.tree.map(rep, base)
    plant = params.plant._replace(
        mass=params.plant.mass * jnp.asarray(rng.uniform(0.8, 1.3, b), jnp.float32),
        grasp_pos=params.plant.grasp_pos + jnp.asarray(rng.normal(0, 0.01, (b, 3, 3)), jnp.float32))
    params = params._replace(
        plant=plant, sensor_bias=jnp.asarray(rng.normal(0, 2.0, (b, 6)), jnp.float32),
        meas_offset=jnp.asarray(rng.normal(0, 0.01, (b, 3)), jnp.float32),
        noise=params.noise._replace(arm=jnp.full((b,), 0.05, jnp.float32)))
    w = loss.default_weights(scenario)
    batched = kernel.metrics(scenario.config, PLANT, params, gains, keys, w, n, skip=50, impl="xla")
    # each plant alone runs its sample twice (a batch of one compiles 2.5x slower on a CPU); one compile for all
    one = [kernel.metrics(scenario.config, PLANT, jax.tree.map(lambda x: x[i], params), jax.tree.map(
        lambda x: x[np.array([i, i])], gains), keys[np.array([i, i])], w, n, skip=50, impl="xla") for i in range(b)]
    alone = loss.Metrics(*(np.concatenate([np.asarray(getattr(m, f))[:1] for m in one]) for f in loss.Metrics._fields))
    assert np.asarray(batched.diverged).tolist() == [False, True, False, False, False]
    assert np.all(np.isfinite(np.asarray(batched.objective)))
    _close(batched, alone, 2e-4)
    assert len(set(np.round(np.asarray(batched.rms_force), 3))) == b  # the samples really differ


def test_pallas_kernel_and_constants_match_xla_path(scenario):
    """The Pallas kernel (interpreted on the CPU) with the scene compiled in (`Const`, zeros folded
    while tracing) against the XLA path with traced parameters: a batch that is not a multiple of
    the block, a horizon that ends inside a noise hold; the wall with friction. (The cutting model
    runs through Pallas against XLA in test_montecarlo's Pallas test; `none` is checked against
    the NumPy loop on XLA in test_reference: 30 s a model here.)"""
    gains, keys = _batch(scenario, 5, seed=2)
    cfg = dataclasses.replace(scenario.config, environment="wall")
    params = rollout.cast(scenario.params._replace(material=scenario.params.material._replace(mu=np.float64(0.3))))
    w = loss.default_weights(scenario)
    xla = kernel.metrics(cfg, PLANT, params, gains, keys, w, 23, impl="xla")
    pal = kernel.metrics(cfg, PLANT, kernel.Const(params, w), gains, keys, n_steps=23, impl="pallas", block=4)
    _close(pal, xla, 1e-4)
    assert kernel.Const(params, w) == kernel.Const(params, w) and hash(kernel.Const(params, w))
    assert kernel.Const(params, w) != kernel.Const(params, w * 2)


def test_constants_fold_isotropy_only_where_it_holds(scenario):
    """`Const` drops R diag(d) R^T and w x (J w) where the scene's arms and bodies are isotropic
    (the paper's scene); there, and with an anisotropic inertia (off-diagonal terms in the plant's)
    and one arm's anisotropic damping, the compiled-in step equals the traced-parameter step."""
    gains, keys = _batch(scenario, 3, seed=3)
    base = rollout.cast(scenario.params)
    w = loss.default_weights(scenario)
    aniso = base._replace(
        plant=base.plant._replace(inertia=jnp.asarray([[6.0, 0.4, 0.0], [0.4, 8.0, 0.2], [0.0, 0.2, 9.0]], jnp.float32)),
        model=base.model._replace(inertia=jnp.diag(jnp.asarray([7.0, 8.0, 9.0], jnp.float32))),
        arms=base.arms._replace(D=base.arms.D.at[1].set(jnp.diag(jnp.asarray([9.0, 12.0, 15.0, 8.0, 10.0, 12.0])))))
    objective = []
    for params in (base, aniso):
        traced = kernel.metrics(scenario.config, PLANT, params, gains, keys, w, 120, impl="xla")
        const = kernel.metrics(scenario.config, PLANT, kernel.Const(params, w), gains, keys, n_steps=120, impl="xla")
        _close(const, traced, 1e-4)
        objective.append(np.asarray(const.objective))
    assert not np.allclose(*objective, rtol=1e-3)  # the anisotropy changes the run


def test_unsupported_configurations_are_refused(scenario):
    params = rollout.cast(scenario.params)
    full = params.arms.M.at[0, 0, 1].set(0.1)
    gains, keys = _batch(scenario, 2)
    w = loss.default_weights(scenario)
    with pytest.raises(ValueError, match="diagonal"):
        kernel.metrics(scenario.config, PLANT, params._replace(arms=params.arms._replace(M=full)), gains, keys, w, 5)
    with pytest.raises(ConfigError, match="analytic"):
        kernel.check(scenario.config, type("P", (), {"name": "mjx"})(), "pallas")
    for field in ("environment", "schedule", "feedback"):  # a model nobody wrote: refused, never approximated
        with pytest.raises(ConfigError, match=field):
            kernel.check(dataclasses.replace(scenario.config, **{field: "something_new"}), PLANT, "xla")
    with pytest.raises(ValueError, match="impl"):
        kernel.metrics(scenario.config, PLANT, params, gains, keys, w, 5, impl="cuda")


def test_checkpointed_gradient_matches_finite_differences(scenario):
    """Reverse mode through the XLA driver with per-step remat (what `tune` runs) against central
    differences (float64; a horizon ending inside a hold)."""
    with jax.enable_x64(True):
        params = rollout.cast(scenario.params)
        w = loss.default_weights(scenario)
        const = kernel.Const(params, w)
        gains, keys = _batch(scenario, 2, seed=6)
        gains = rollout.cast(gains)
        f = lambda g, **kw: jnp.sum(kernel.metrics(scenario.config, PLANT, const, g, keys, n_steps=57, impl="xla",
                                                   **kw).objective)
        plain = jax.grad(lambda g: f(g, checkpoint=True))(gains)
        h = 1e-5
        for part, j in ((1, 0), (2, 1), (0, 3)):
            e = jnp.zeros_like(gains[part]).at[0, j].set(h * gains[part][0, j])
            up, dn = (f(gains._replace(**{gains._fields[part]: gains[part] + s * e})) for s in (1, -1))
            np.testing.assert_allclose(float(plain[part][0, j]), float((up - dn) / (2 * h * gains[part][0, j])),
                                       rtol=1e-4)  # central differences across the contact's kink: ~2e-5
        assert float(jnp.abs(plain.D).max()) > 0


@pytest.mark.slow
@pytest.mark.skipif(jax.default_backend() == "cpu", reason="interpreted on a CPU its compile does not finish in 25 min")
def test_pallas_gradient_matches_finite_differences(scenario):
    """Reverse mode through the Pallas kernel (its custom VJP) against central differences of
    its own forward pass, float64, on a GPU: per-sample gains, four noise holds in segments,
    the last one short. Passed on an H100 (25 s); `benchmarks/throughput.py --check` compares
    the float32 gradient there with the reference path's."""
    with jax.enable_x64(True):
        params = rollout.cast(scenario.params)
        w = loss.default_weights(scenario)
        const = kernel.Const(params, w)
        g32, keys = _batch(scenario, 2, seed=3)
        gains = rollout.cast(hic.Gains(*(np.asarray(x, np.float64) for x in g32)))
        run = lambda g, k: kernel.metrics(scenario.config, PLANT, const, g, k, n_steps=33, impl="pallas", block=32).objective
        grad = jax.jit(jax.grad(lambda g: jnp.sum(run(g, keys))))(gains)
        coords = [(0, 1), (1, 0), (1, 2), (2, 1), (2, 3)]  # (M, D or K; axis): force and motion axes
        h = 1e-4
        rows = []
        for part, j in coords:
            for sign in (1.0, -1.0):
                g = [np.asarray(x[0]).copy() for x in gains]
                g[part][j] *= 1.0 + sign * h
                rows.append(g)
        batch = hic.Gains(*(jnp.asarray(np.stack([r[i] for r in rows])) for i in range(3)))
        obj = np.asarray(jax.jit(run)(batch, jnp.repeat(keys[:1], len(rows))))
        for n, (part, j) in enumerate(coords):
            fd = (obj[2 * n] - obj[2 * n + 1]) / (2 * h * float(gains[part][0, j]))
            np.testing.assert_allclose(float(grad[part][0, j]), fd, rtol=1e-5, atol=1e-9 * abs(obj[0]))
        assert np.all(np.isfinite(np.asarray(grad.M))) and float(np.abs(np.asarray(grad.D)).max()) > 0

