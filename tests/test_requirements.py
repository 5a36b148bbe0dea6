"""Requirements (issue 40): envelopes from their statements, margins against closed forms, the
step's running worst margin equal to the logged run's, the smooth maximum's bounds, the failure
event, the penalty's gradient, and bad input naming the field."""

from __future__ import annotations

import math
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import coopctl
from coopctl import engine, loss, requirements as rq, stats
from coopctl.errors import ConfigError

WIPE_REQS = """
[requirements.press]
signal = "force_error_y"
upper = [[0.1, 30.0], [0.4, 6.0]]
lower = [[0.1, -30.0]]
[requirements.squeeze]
signal = "internal_force"
peak = 0.5
[requirements.contact]
signal = "force_y"
step = {final = 20.0, rise_time = 0.2, settling_time = 0.35, overshoot = 20.0, band = 10.0}
until = 0.45
"""


def _row(**signals):
    """A tuple-form row whose every signal is 0 but those given (values or arrays)."""
    z = 0.0
    vec = lambda *xs: tuple(xs)
    row = SimpleNamespace(wrench_env_c=vec(*[z] * 6), wrench_des_c=vec(*[z] * 6), tool_pos_c=vec(z, z, z),
                          tool_pos_des_c=vec(z, z, z), tool_quat_c=vec(1.0, z, z, z), tool_quat_des_c=vec(1.0, z, z, z),
                          internal_force=z, internal_torque=z)
    for k, v in signals.items():
        setattr(row, k, v)
    return row


def test_envelopes_from_their_statements():
    """Knots become linear pieces (one knot holds to the end); a peak bounds |s|; a step becomes
    Simulink's envelope: overshoot and undershoot until the rise time, the rise level until the
    settling time, the band after it, swapped for a falling step; `until` cuts them."""
    env, peak, step = rq.parse({
        "a": {"signal": "force_error_x", "upper": [[1.0, 4.0], [3.0, 2.0]], "lower": [[2.0, -1.0]]},
        "b": {"signal": "internal_torque", "peak": 3.0, "from": 1.0, "until": 5.0},
        "c": {"signal": "position_y", "step": {"start": 1.0, "initial": 2.0, "final": -2.0, "rise_time": 0.5,
                                               "settling_time": 2.0, "overshoot": 10.0, "band": 5.0}, "until": 4.0},
    }, "t")
    assert env.upper == ((1.0, 3.0, 4.0, 2.0),) and env.lower == ((2.0, math.inf, -1.0, -1.0),)
    assert env.scale == 1.5  # half the narrowest gap between the bounds (at t = 3 s)
    assert peak.upper == ((1.0, 5.0, 3.0, 3.0),) and peak.lower == ((1.0, 5.0, -3.0, -3.0),) and peak.scale == 3.0
    d = -4.0  # a falling step: upper is the undershoot, rise and band side
    assert step.scale == pytest.approx(4.0 * 0.05)  # the settling band's half-width
    np.testing.assert_allclose(step.upper, [(1.0, 1.5, 2.0 - 0.01 * d, 2.0 - 0.01 * d), (1.5, 3.0, 2.0 + 0.8 * d, 2.0 + 0.8 * d),
                                            (3.0, 4.0, -2.0 - 0.05 * d, -2.0 - 0.05 * d)])
    np.testing.assert_allclose(step.lower, [(1.0, 3.0, 2.0 + 1.1 * d, 2.0 + 1.1 * d), (3.0, 4.0, -2.0 + 0.05 * d, -2.0 + 0.05 * d)])


def test_margins_against_closed_forms():
    """The margin at t is min(upper - s, s - lower)/scale over the bounds that hold, inf outside;
    an offset band's scale is its half-width (a [18, 22] band: 2, not 22)."""
    (r,) = rq.parse({"a": {"signal": "force_error_x", "upper": [[1.0, 4.0], [3.0, 2.0]], "lower": [[1.0, -4.0]]}}, "t")
    t = np.array([0.5, 1.0, 2.0, 3.0, 3.5])
    s = np.array([9.0, 1.0, 2.5, -3.0, 0.0])
    row = _row(wrench_des_c=tuple(s if i == 0 else 0.0 * s for i in range(6)))
    want = np.array([np.inf, min(4 - 1, 1 + 4), min(3 - 2.5, 2.5 + 4), min(2 + 3, -3 + 4), 0 + 4]) / 3.0  # scale: 6 / 2
    np.testing.assert_allclose(np.asarray(rq.margin(r, row, t)), want)
    assert rq.parse({"b": {"signal": "force_y", "upper": [[0.0, 22.0]], "lower": [[0.0, 18.0]]}}, "t")[0].scale == 2.0
    (o,) = rq.parse({"o": {"signal": "orientation_error", "peak": 0.1}}, "t")
    half = 0.05 / 2  # a rotation of 0.05 rad about z: |e_R| = 2 sin(0.025)
    q = (math.cos(half), 0.0, 0.0, math.sin(half))
    np.testing.assert_allclose(float(rq.margin(o, _row(tool_quat_c=q), 0.0)), (0.1 - 2 * math.sin(half)) / 0.1, rtol=1e-6)


def test_the_steps_worst_margins_equal_the_logged_runs(tmp_path):
    """On wipe with noise, the running worst margin the step keeps (every driver's `loss.Acc`)
    equals the check of the logged trajectory (`simulate`'s), requirement by requirement."""
    (tmp_path / "r.toml").write_text(WIPE_REQS)
    sc = rq.extend(coopctl.load_scenario("wipe"), rq.load(tmp_path / "r.toml"), "r.toml")
    traj = coopctl.simulate(sc, key=jax.random.key(4), duration=0.5)
    host = rq.check(sc.config.requirements, traj, traj.t)
    m = engine.metrics(sc, sc.gains, jax.random.key(4)[None], duration=0.5, impl="xla")
    got = np.asarray(m.margins)[0] * np.array([r.scale for r in sc.config.requirements])
    np.testing.assert_allclose(got, [c["margin"] for c in host], rtol=1e-4, atol=1e-4)
    assert [c["passed"] for c in host] == list(got >= 0)
    assert not host[1]["passed"] and float(m.requirements[0]) > 0  # the 0.5 N peak is broken there


def test_smooth_maximum_and_the_penalty():
    """The smooth maximum lies within TEMPERATURE log(n) below the maximum and above the mean, is 0
    where everything is; the penalty is 0 exactly where every shortfall is."""
    x = jnp.array([[0.3, 0.0, 0.1], [0.05, 0.1, 0.2]])
    v = float(rq.smooth_max(x, axis=(-2, -1)))
    assert 0.3 - rq.TEMPERATURE * math.log(6) <= v <= 0.3 and v >= float(x.mean())
    assert float(rq.smooth_max(jnp.zeros((4, 3)), axis=(-2, -1))) == 0.0
    assert float(rq.penalized(1.5, jnp.zeros((4, 3)))) == 1.5
    assert float(rq.penalized(1.5, x)) == pytest.approx(1.5 + rq.PENALTY * v)
    assert float(rq.shortfall(jnp.inf)) == 0.0 and float(rq.shortfall(rq.ROOM - 0.5)) == pytest.approx(0.25)


def test_a_broken_requirement_is_a_failure_event():
    """`stats.failures` and `loss.excess` count "requirements" as one event: broken where a margin < 0."""
    margins = np.array([[0.5, 0.1], [0.2, -0.01], [np.inf, 0.3]])
    z = np.zeros(3)
    met = loss.Metrics(z + 1, z, z, z, np.array([0, 0, 1], np.int32), margins, 0 * margins)
    f = stats.failure_flags(met, {"requirements": 0.0})
    assert f["requirements"].tolist() == [False, True, True]  # the third diverged
    np.testing.assert_allclose(loss.excess(met, {"requirements": 0.0}, np), [-0.1, 0.01, np.inf])
    never = met._replace(margins=np.full((3, 2), np.inf), result=np.zeros(3, np.int32))  # no bound ever held
    assert np.all(loss.excess(never, {"requirements": 0.0}, np) == -np.inf) and not stats.failure_flags(
        never, {"requirements": 0.0})["any"].any()


def test_penalty_gradient_matches_central_differences():
    """d (J + penalty) / d log D_x through a broken envelope, float64, noise on, against central
    differences."""
    sc = rq.extend(coopctl.load_scenario("peel_off"), rq.parse(
        {"e": {"signal": "force_error_x", "upper": [[0.05, 0.5]], "lower": [[0.05, -0.5]]}}, "t"), "t")
    keys = jax.random.split(jax.random.key(2), 2)
    with jax.enable_x64(True):
        base = jax.tree.map(lambda x: jnp.asarray(x, jnp.float64), sc.gains)

        def j(u):
            g = base._replace(D=base.D.at[0].multiply(jnp.exp(u)))
            m = engine.metrics(sc, g, keys, duration=0.2, impl="xla")
            assert m.margins.shape == (2, 1)
            return rq.penalized(loss.reduce(m), m.shortfalls)

        grad = float(jax.grad(j)(0.0))
        h = 1e-6
        fd = (j(h) - j(-h)) / (2 * h)
    assert float(j(0.0)) > 10.0  # broken: the penalty is on
    np.testing.assert_allclose(grad, fd, rtol=1e-4)


@pytest.mark.parametrize("table, field, words", [
    ('[requirements.a]\nsignal = "force_err_y"\npeak = 1.0\n', "requirements.a.signal", "unknown signal"),
    ('[requirements.a]\nsignal = "force_y"\nupper = [[1.0, 2.0], [1.0, 3.0]]\n', "requirements.a.upper[1]", "do not increase"),
    ('[requirements.a]\nsignal = "force_y"\nupper = [[1.0, 2.0], [0.5, 3.0]]\n', "requirements.a.upper[1]", "do not increase"),
    ('[requirements.a]\nsignal = "force_y"\nlower = [[1.0, nan]]\n', "requirements.a.lower[0] value", "finite"),
    ('[requirements.a]\nsignal = "force_y"\npeak = -1.0\n', "requirements.a.peak", "> 0"),
    ('[requirements.a]\nsignal = "force_y"\npeak = 1.0\nupper = [[0.0, 1.0]]\n', "requirements.a", "exactly one"),
    ('[requirements.a]\nsignal = "force_y"\nstep = {final = 1.0, rise_time = 2.0, settling_time = 1.0}\n',
     "requirements.a.step.settling_time", "above rise_time"),
    ('[requirements.a]\nsignal = "force_y"\nstep = {final = 1.0, rise_time = 0.5}\n', "requirements.a.step.settling_time", "missing"),
    ('[requirements.a]\nsignal = "force_y"\nenvelope = 1\npeak = 1.0\n', "requirements.a.envelope", "unknown key"),
    ("[requirements]\n", "requirements", "expected a table of named"),
    ('[requirements.a]\nsignal = ["force_y"]\npeak = 1.0\n', "requirements.a.signal", "unknown signal"),
    ('[requirements.a]\nsignal = "force_y"\nupper = [[0.0, 1.0], [inf, 1.0]]\n', "requirements.a.upper[1] t", "finite"),
])
def test_bad_requirements_name_the_field(tmp_path, table, field, words):
    (tmp_path / "r.toml").write_text(table)
    with pytest.raises(ConfigError) as e:
        rq.load(tmp_path / "r.toml")
    assert any(f == field and words in m for _, f, m in e.value.problems), e.value.problems


def test_requirements_in_scenario_study_and_cli(tmp_path):
    """A scenario's and a study's [requirements] load (the study's adding the failure event),
    a name given twice is refused, and the CLI exits 2 on a bad file, naming the field."""
    from click.testing import CliRunner

    from coopctl import study
    from coopctl.cli import main

    (tmp_path / "s.toml").write_text('extends = "wipe"\n' + WIPE_REQS)
    sc = coopctl.load_scenario(tmp_path / "s.toml")
    assert [r.name for r in sc.config.requirements] == ["press", "squeeze", "contact"]
    (tmp_path / "st.toml").write_text('[study]\nscenario = "wipe"\nsamples = 4\nduration = 0.5\n'
                                      '[requirements.twist]\nsignal = "orientation_error"\npeak = 0.05\n')
    base = coopctl.load_scenario("wipe")
    sc2, st = rq.in_study(base, study.load(tmp_path / "st.toml", base.n_arms))
    assert [r.name for r in sc2.config.requirements] == ["twist"] and st.limits == {"requirements": 0.0}
    with pytest.raises(ConfigError, match="already a requirement"):
        rq.in_study(sc, st._replace(requirements=sc.config.requirements[:1]))
    (tmp_path / "bad.toml").write_text('[requirements.a]\nsignal = "force_y"\nupper = [[2.0, 1.0], [1.0, 1.0]]\n')
    r = CliRunner().invoke(main, ["simulate", "wipe", "--duration", "0.1", "--requirements", str(tmp_path / "bad.toml")])
    assert r.exit_code == 2 and "requirements.a.upper[1]" in r.output and "do not increase" in r.output, r.output
