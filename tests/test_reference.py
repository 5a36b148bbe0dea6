"""The closed loop against an independent float64 reference: the NumPy loop of
`benchmarks/numpy_step.py`, written without coopctl, on several configurations."""

import dataclasses
import importlib.util
from pathlib import Path

import jax
import numpy as np
import pytest

import coopctl
from coopctl import hic

_spec = importlib.util.spec_from_file_location("numpy_step", Path(__file__).parents[1] / "benchmarks" / "numpy_step.py")
numpy_step = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(numpy_step)

CONFIGS = [("cutting", "raster", "measured"), ("wall", "constant", "reference"), ("cutting", "constant", "reference"),
           ("wall", "raster", "measured"), ("none", "constant", "measured")]


@pytest.mark.parametrize("env,schedule,feedback", CONFIGS)
def test_closed_loop_matches_the_numpy_reference(scenario, env, schedule, feedback):
    """Object pose and twist and the true tool wrench after 400 steps (0.4 s, the tool in contact),
    noise off, float64: equal to the NumPy loop to 1e-9 (a sign or frame error shows at 1e-3)."""
    n = 400
    cfg = dataclasses.replace(scenario.config, environment=env, schedule=schedule, feedback=feedback)
    params = scenario.params._replace(
        plan=scenario.params.plan._replace(wrench=np.array([-40.0, 0.0, -15.0, 0.0, 0.0, 0.0])),
        material=scenario.params.material._replace(k_w=np.float64(2e4), c_w=np.float64(300.0), mu=np.float64(0.3)))
    sc = dataclasses.replace(scenario, config=cfg, params=params)
    g = np.stack([np.asarray(x) for x in sc.gains])
    gains = g[None] * np.exp(np.random.default_rng(4).normal(0, 0.2, (2, 3, 6)))
    loop = numpy_step.Loop(sc, np.moveaxis(gains, 1, 0))
    he = []
    for _ in range(n):
        loop.step()
        he.append(loop.last_he_c)
    with jax.enable_x64(True):
        for b in range(2):
            tr = coopctl.simulate(sc, hic.Gains(*gains[b]), duration=(n + 1) * cfg.dt, noise=False)
            np.testing.assert_allclose(np.asarray(tr.obj_pos[n]), loop.plant[0][b], rtol=0, atol=1e-9)
            np.testing.assert_allclose(np.asarray(tr.obj_quat[n]), loop.plant[1][b], rtol=0, atol=1e-9)
            np.testing.assert_allclose(np.asarray(tr.obj_twist[n]), loop.plant[2][b], rtol=0, atol=1e-8)
            np.testing.assert_allclose(np.asarray(tr.wrench_env_c[:n]), np.stack(he)[:, b], rtol=1e-9, atol=1e-7)
    assert (np.abs(np.stack(he)).max() > 1.0) == (env != "none")  # the tool pushes on any material: exercised
