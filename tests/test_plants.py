"""The plant protocol, the one noise-hold schedule and the result codes of the one guard."""

import numpy as np
import pytest

from coopctl import dynamics, loss, plants, rollout
from coopctl import scenario as scn


def test_every_backend_is_a_plant_and_a_mujoco_plant_refuses_another_step(scenario):
    assert isinstance(dynamics.Plant(), plants.Plant)
    mjx = scn.with_backend(scenario, "mjx").plant
    assert isinstance(mjx, plants.Plant) and mjx.dt == pytest.approx(scenario.config.dt, rel=1e-7)
    with pytest.raises(ValueError, match="sim.dt"):
        mjx.step(None, None, None, None, None, None, None, 2 * scenario.config.dt)


@pytest.mark.parametrize("n", [1, 9, 10, 25, 100])
def test_hold_schedule_covers_every_step_once(n):
    on = rollout.Config(dt=1e-3, noise_sample_time=0.01)
    hold, full, rem = rollout.holds(on, n)
    assert hold == 10 and full * hold + rem == n and 0 <= rem < hold
    off = rollout.Config(noise=False)
    for stretch in (None, 4, 1000):
        hold, full, rem = rollout.holds(off, n, stretch)
        assert hold == min(stretch or n, n) and full * hold + rem == n


def test_result_codes_name_each_fault_and_count_it_once():
    r = np.array([loss.OK, loss.NONFINITE, loss.OUT_OF_BOUNDS, loss.INVALID_PLANT, loss.OK])
    m = loss.Metrics(*(np.zeros(5) for _ in range(4)), r, np.zeros((5, 0)), np.zeros((5, 0)))
    np.testing.assert_array_equal(m.diverged, [False, True, True, True, False])
    assert loss.faults(m) == {"diverged": 3, "nonfinite": 1, "out_of_bounds": 1, "invalid_plant": 1}
    assert "invalid_plant" not in loss.faults(m._replace(result=np.where(m.invalid_plant, loss.OK, r)))
    back = loss.from_columns(loss.columns(m))  # a table's two flags keep non-finite and out of bounds apart
    np.testing.assert_array_equal(back.result, np.where(m.invalid_plant, loss.OUT_OF_BOUNDS, r))
