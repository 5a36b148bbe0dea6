"""`waypoints` tasks (`coopctl.task`, `schedule.reference`): the path, its end conditions, the
file formats and their refusals, and the raster's numbers unchanged."""

import numpy as np
import pytest

import coopctl
from coopctl import schedule
from coopctl.errors import ConfigError

FREE = """extends = "peel_off"
[environment]
model = "none"
[schedule]
kind = "waypoints"
{segments}
[gains]
K = [200.0, 200.0, 200.0, 45.0, 45.0, 45.0]
"""
TABLES = """[[schedule.segments]]
t = 2.0
pos = [0.3, -0.05, 0.0]
[[schedule.segments]]
t = 4.0
pos = [0.3, -0.05, 0.2]
rot = [0.0, 0.2, 0.0]
[[schedule.segments]]
t = 6.0
pos = [0.0, 0.0, 0.0]
"""
CSV = """t,x,y,z,rx,ry,rz
2.0,0.3,-0.05,0.0,0,0,0
4.0,0.3,-0.05,0.2,0,0.2,0
6.0,0.0,0.0,0.0,,,
"""
WIPE_CSV = """t,x,y,z,fx,fy,fz,mx,my,mz,sx,sy,sz,srx,sry,srz,px,py,pz,nx,ny,nz
1.0,0.0,-0.01,0.0,0,0,0,0,0,0,1,1,1,1,1,1,,,,,,
2.0,0.0,0.0,0.0,0,20,0,0,0,0,1,0,1,1,1,1,,,,,,
4.0,0.2,0.0,0.0,0,20,0,0,0,0,1,0,1,1,1,1,,,,,,
5.0,0.3,0.0,0.0,-10,20,0,0,0,0,0,0,1,1,1,1,0.1,0,0,-1,0,0
6.0,0.0,-0.02,0.0,0,0,0,0,0,0,1,1,1,1,1,1,,,,,,
"""


def _scenario(tmp_path, segments, csv=None, env=None):
    if csv is not None:
        (tmp_path / "task.csv").write_text(csv)
    text = FREE.format(segments=segments)
    if env:
        text = text.replace('model = "none"', env)
    (tmp_path / "task.toml").write_text(text)
    return coopctl.load_scenario(tmp_path / "task.toml")


def _l1(m, d, k, dt=1e-4, t_end=20.0):
    """The L1 norm of the impulse response of 1 / (m s^2 + d s + k) (numerically)."""
    t = np.arange(0.0, t_end, dt)
    r = np.roots([m, d, k])
    if abs(r[0] - r[1]) < 1e-9:
        h = t * np.exp(r[0].real * t) / m
    else:
        h = np.real((np.exp(r[0] * t) - np.exp(r[1] * t)) / (m * (r[0] - r[1])))
    return float(np.sum(np.abs(h)) * dt)


def test_tables_and_csv_give_the_same_task(tmp_path):
    a = _scenario(tmp_path, TABLES).params.plan.segments
    b = _scenario(tmp_path, 'segments = "task.csv"', CSV).params.plan.segments
    for f in schedule.Segments._fields:
        np.testing.assert_allclose(getattr(a, f), getattr(b, f), rtol=0, atol=1e-15, err_msg=f)
    np.testing.assert_allclose(a.duration, [2.0, 2.0, 2.0])
    np.testing.assert_allclose(np.linalg.norm(a.rot, axis=1), [0.0, 0.2, 0.2], atol=1e-12)  # turn there, turn back


def test_transport_tracks_its_path_within_the_impedance_bound():
    """The bundled `transport` scene, noise off, the model the plant, every axis a motion axis:
    with the profile's velocity and acceleration fed forward, a motion axis's error obeys
    M e'' + D e' + K e = f, f from holding the reference over a step, to first order in dt
    |f| <= dt (M max|jerk| + D max|a^d| + K max|v^d|); so |e_j| <= ||h_j||_1 |f_j|, h_j the impulse
    response of 1 / (M_j s^2 + D_j s + K_j). A minimum-jerk step of delta over T has max|v| =
    1.875 |delta| / T, max|a| = 5.7735 |delta| / T^2, max|jerk| = 60 |delta| / T^3."""
    import jax

    sc = coopctl.load_scenario("transport")
    with jax.enable_x64(True):
        tr = coopctl.simulate(sc, sc.gains, duration=sc.duration, noise=False)
    err = np.abs(np.asarray(tr.tool_pos_c) - np.asarray(tr.tool_pos_des_c)).max(0)
    seg = sc.params.plan.segments
    start = np.vstack([np.asarray(tr.tool_pos_c)[0], seg.target[:-1]])
    step, t = np.abs(seg.target - start), seg.duration[:, None]
    jerk, acc, vel = ((c * step / t ** n).max(0) for c, n in ((60.0, 3), (5.7735, 2), (1.875, 1)))
    m, d, k = (np.asarray(g)[:3] for g in sc.gains)
    bound = np.array([_l1(m[j], d[j], k[j]) for j in range(3)]) * sc.config.dt * (m * jerk + d * acc + k * vel)
    assert np.all(err <= bound), (err, bound)
    assert np.all(err > 0.05 * bound)  # the bound is the error's scale, not a loose ceiling
    ends = np.round(np.cumsum(seg.duration) / sc.config.dt).astype(int)
    np.testing.assert_allclose(np.asarray(tr.tool_pos_des_c)[ends[:3]], seg.target[:3], atol=1e-12)
    q = np.asarray(tr.tool_quat_des_c)[ends[1]]
    np.testing.assert_allclose(2 * np.arccos(min(1.0, abs(q[0]))), 0.5236, atol=1e-9)  # the 30 degree turn


def test_segments_end_on_time_and_on_their_plane(tmp_path):
    """Time-ended segments switch at their t; the force-driven one ends the step the measured tool
    crosses its plane (x <= 0.1); the wall is pressed with the segment's force."""
    sc = _scenario(tmp_path, 'segments = "task.csv"', WIPE_CSV, 'model = "wall"\nk_w = 2.0e4\nc_w = 300.0\nmu = 0.3')
    tr = coopctl.simulate(sc, sc.gains, duration=7.0, noise=False)
    phase, x = np.asarray(tr.phase), np.asarray(tr.tool_pos_c)[:, 0]
    switch = np.nonzero(np.diff(phase))[0] + 1
    assert phase[-1] == 4 and list(phase[switch]) == [1, 2, 3, 4]
    assert list(switch[:3]) == [1000, 2000, 4000]
    assert x[switch[3] - 1] > 0.1 >= x[switch[3]] or x[switch[3] - 2] > 0.1 >= x[switch[3] - 1]
    fy = np.asarray(tr.wrench_env_c)[3500:3999, 1]
    np.testing.assert_allclose(fy, 20.0, rtol=0.02)
    sel = np.asarray(tr.selection)
    assert sel[3000].tolist() == [1, 0, 1, 1, 1, 1] and sel[4500].tolist() == [0, 0, 1, 1, 1, 1]


@pytest.mark.parametrize("csv, words", [
    ("t,x,y,z\n2.0,0,0,0\n1.0,0,0,0\n", "row 2.t"),
    ("t,x,y,z,fx,fy,fz,mx,my,mz\n2.0,0,0,0,5,0,0,0,0,0\n", "row 1.wrench"),
    ("t,x,y\n2.0,0,0\n", "missing column(s) ['z']"),
    ("t,x,y,z\n2.0,0,abc,0\n", "row 1 column y"),
    ("t,x,y,z\n2.0,0,nan,0\n", "row 1 column y"),
    ("t,x,y,z,px,py,pz,nx,ny,nz\n2.0,0,0,0,0,0,0,0,0,0\n", "row 1.plane_normal"),
    ("t,x,y,z,q\n2.0,0,0,0,1\n", "column 'q'"),
    ("t,x,y,z,sx,sy,sz,srx,sry,srz\n2.0,0,0,0,1,2,1,1,1,1\n", "row 1.selection"),
    ("t,x,y,z,x\n2.0,0,0,0,0\n", "appear more than once"),
    ("t,x,y,z\n2.0,0,0\n3.0,0,0,0\n2.5,0,0,0\n", "row 3.t"),  # rows keep their own numbers past a bad one
    ("t,x,y,z\n2.0,0,0,0\n2.0004,0,0,0\n", "at least one step"),
    ("t,x,y,z,rx,ry,rz,px,py,pz,nx,ny,nz\n2.0,0,0,0,0,0.1,0,0,0,0,1,0,0\n", "row 1.rot"),
    ("t,x,y,z\n2.0,0,1e300,0\n", "row 1 column y"),
    ("t,x,y,z\n", "at least one segment"),
])
def test_bad_task_files_name_the_field_and_row(tmp_path, csv, words):
    with pytest.raises(ConfigError) as e:
        _scenario(tmp_path, 'segments = "task.csv"', csv)
    assert any(words in f"{f} {m}" for _, f, m in e.value.problems), e.value.problems


def test_bad_task_tables_and_kinds(tmp_path):
    with pytest.raises(ConfigError, match=r"segments\[1\]\.t"):
        _scenario(tmp_path, TABLES.replace("t = 4.0", "t = 1.0"))
    with pytest.raises(ConfigError, match=r"segments\[0\]\.t: expected a number, got '2.0'"):
        _scenario(tmp_path, TABLES.replace("t = 2.0", 't = "2.0"'))
    with pytest.raises(ConfigError, match="needs a CSV file name"):
        _scenario(tmp_path, "")
    (tmp_path / "r.toml").write_text('extends = "peel_off"\n[schedule]\nsegments = "task.csv"\n')
    with pytest.raises(ConfigError, match='segments are read for kind = "waypoints" only'):
        coopctl.load_scenario(tmp_path / "r.toml")


def test_the_task_file_is_an_input_of_the_run(tmp_path):
    """A CSV task is in the run's inputs and provenance: editing it changes the identity."""
    from coopctl import files, runs

    sc = _scenario(tmp_path, 'segments = "task.csv"', CSV)
    assert runs.scenario_files(sc)["task"] == str((tmp_path / "task.csv").resolve())
    assert files.provenance(sc)["task_sha256"] == files.sha256(tmp_path / "task.csv")
    ident = lambda s: runs.identity("simulate", inputs=runs.scenario_files(s), arrays={}, settings={})
    before = ident(sc)
    sc2 = _scenario(tmp_path, 'segments = "task.csv"', CSV.replace("2.0,0.3", "2.0,0.9"))
    assert ident(sc2) != before and ident(_scenario(tmp_path, 'segments = "task.csv"', CSV)) == before


def test_a_segment_ending_early_on_its_plane_hands_over_without_a_jump(tmp_path):
    """A segment whose motion axis z is still moving when its force axis x crosses the plane: the
    next segment's desired z starts where the profile had got to (no step at the switch)."""
    task = ("t,x,y,z,fx,fy,fz,mx,my,mz,sx,sy,sz,srx,sry,srz,px,py,pz,nx,ny,nz\n"
            "2.0,0.0,0.0,0.1,-20,0,0,0,0,0,0,1,1,1,1,1,-0.02,0,0,-1,0,0\n"
            "3.0,0.0,0.0,0.0,0,0,0,0,0,0,1,1,1,1,1,1,,,,,,\n")
    sc = _scenario(tmp_path, 'segments = "task.csv"', task)
    tr = coopctl.simulate(sc, sc.gains, duration=2.5, noise=False)
    phase, des = np.asarray(tr.phase), np.asarray(tr.tool_pos_des_c)
    k = int(np.argmax(phase == 1))
    assert 0 < k < 1900  # it ended on the plane, before its 2 s
    assert 0.005 < des[k - 1, 2] < 0.095  # mid-profile
    assert abs(des[k, 2] - des[k - 1, 2]) < 1e-3  # one step of the profile, not a jump to 0.1
    assert abs(des[k, 0] - np.asarray(tr.tool_pos_c)[k - 1, 0]) < 1e-3  # x starts from where the tool went


def test_cli_refuses_a_bad_task_with_exit_2(tmp_path):
    from click.testing import CliRunner

    from coopctl.cli import main

    (tmp_path / "task.csv").write_text("t,x,y,z\n2.0,0,0,0\n2.0,0,0,0\n")
    (tmp_path / "task.toml").write_text(FREE.format(segments='segments = "task.csv"'))
    r = CliRunner().invoke(main, ["simulate", str(tmp_path / "task.toml"), "--duration", "0.1"])
    assert r.exit_code == 2 and "row 2" in r.output and "out of order" in r.output, r.output


USER_CSV = """t,x,y,z,fx,fy,fz,mx,my,mz,sx,sy,sz,srx,sry,srz,px,py,pz,nx,ny,nz
0.05,0.0,-0.002,0.0,0,0,0,0,0,0,1,1,1,1,1,1,,,,,,
0.10,0.0,0.0,0.0,0,15,0,0,0,0,1,0,1,1,1,1,,,,,,
0.15,0.01,0.0,0.0,0,15,0,0,0,0,1,0,1,1,1,1,,,,,,
0.20,0.01,0.0,0.01,0,15,0,0,0,0,1,0,1,1,1,1,,,,,,
0.25,0.02,0.0,0.01,-5,15,0,0,0,0,0,0,1,1,1,1,0.005,0,0,-1,0,0
0.30,0.0,-0.003,0.01,0,0,0,0,0,0,1,1,1,1,1,1,,,,,,
0.35,0.0,-0.003,0.0,0,0,0,0,0,0,1,1,1,1,1,1,,,,,,
0.40,0.0,0.0,0.0,0,10,0,0,0,0,1,0,1,1,1,1,,,,,,
0.45,0.0,0.0,-0.01,0,10,0,0,0,0,1,0,1,1,1,1,,,,,,
0.50,0.0,-0.002,0.0,0,0,0,0,0,0,1,1,1,1,1,1,,,,,,
"""


@pytest.mark.slow
def test_a_users_task_file_runs_through_every_command(tmp_path):
    """A 10-waypoint CSV (free motion, pressing, a force-driven segment ending on its plane)
    through simulate, sweep, tune, montecarlo and falsify, no code for it, with requirements on
    it for simulate, tune, montecarlo and falsify: each exits 0 and writes its files. (Tune by CMA-ES: the gradient through a task is checked above, and its
    compile would double this test's time.)"""
    from click.testing import CliRunner

    from coopctl.cli import main

    (tmp_path / "user.csv").write_text(USER_CSV)
    (tmp_path / "user.toml").write_text('extends = "peel_off"\n[environment]\nmodel = "wall"\nk_w = 2.0e4\nc_w = 300.0\n'
                                        'mu = 0.3\n[schedule]\nkind = "waypoints"\nsegments = "user.csv"\n'
                                        '[gains]\nK = [200.0, 200.0, 200.0, 45.0, 45.0, 45.0]\n')
    (tmp_path / "study.toml").write_text('[study]\nscenario = "user.toml"\nsamples = 16\nseed = 0\nduration = 0.5\n'
                                         'noise = true\n[limits]\nrms_force = 4.0\n[perturb]\n'
                                         'mass_scale = { dist = "lognormal", median = 1.0, sigma = 0.1 }\n'
                                         'k_w_scale = { dist = "uniform", low = 0.5, high = 1.5 }\n')
    (tmp_path / "req.toml").write_text('[requirements.press]\nsignal = "force_error_y"\nupper = [[0.2, 30.0], [0.4, 30.0]]\n'
                                       'lower = [[0.2, -30.0], [0.4, -30.0]]\n[requirements.grip]\nsignal = "internal_force"\n'
                                       'peak = 1.0e-3\n')
    sc, out, req = str(tmp_path / "user.toml"), tmp_path / "runs", str(tmp_path / "req.toml")
    run = lambda *a: CliRunner().invoke(main, list(a), catch_exceptions=False)
    r = run("simulate", sc, "--duration", "0.5", "--out", str(out / "sim" / "run.npz"), "--requirements", req)
    assert r.exit_code == 0, r.output
    assert (out / "sim" / "task_pose.png").is_file() and "rms_position_error" in r.output
    assert (out / "sim" / "requirements.png").is_file() and "BROKEN" in r.output  # the 1 mN grip
    doc = __import__("json").loads((out / "sim" / "summary.json").read_text())
    summary = doc["metrics"]
    assert summary["phase_switches"] == 9 and summary["rms_force_error_y"] < 15.0
    assert [(q["name"], q["passed"]) for q in doc["requirements"]] == [("press", True), ("grip", False)]
    r = run("sweep", sc, "--random", "4", "--seeds", "2", "--duration", "0.5", "--out", str(out / "sweep"))
    assert r.exit_code == 0 and (out / "sweep" / "best_gains.toml").is_file(), r.output
    r = run("tune", sc, "--duration", "0.5", "--seeds", "2", "--eval-seeds", "2", "--robustness", "none", "--steps", "1",
            "--method", "cma", "--popsize", "4", "--requirements", req,
            "--out", str(out / "tune"))
    assert r.exit_code == 0 and (out / "tune" / "gains.toml").is_file(), r.output
    shares = __import__("json").loads((out / "tune" / "report.json").read_text())["requirements"]
    assert set(shares) == {"press", "grip", "all"} and shares["grip"]["train_before"] == 0.0
    r = run("montecarlo", "--study", str(tmp_path / "study.toml"), "--out", str(out / "mc"), "--requirements", req)
    assert r.exit_code == 0 and (out / "mc" / "summary.json").is_file(), r.output
    fails = __import__("json").loads((out / "mc" / "summary.json").read_text())["failures"]
    assert fails["requirements"]["count"] == 16  # every sample squeezes past 1 mN
    r = run("falsify", "--study", str(tmp_path / "study.toml"), "--gains", str(out / "tune" / "gains.toml"),
            "--budget", "16", "--restarts", "2", "--out", str(out / "fz"), "--requirements", req, "--target", "requirements")
    assert r.exit_code == 0 and (out / "fz" / "worst.toml").is_file(), r.output
    assert coopctl.load_scenario(out / "fz" / "worst.toml").config.schedule == "waypoints"  # the task's file found from there


def test_gradient_through_a_task_matches_central_differences(tmp_path):
    """d J / d (D_x, K_z) through the moving reference, a pressing segment with friction and a
    force axis, float64, noise on, against central differences."""
    import jax
    import jax.numpy as jnp

    sc = _scenario(tmp_path, 'segments = "task.csv"', USER_CSV, 'model = "wall"\nk_w = 2.0e4\nc_w = 300.0\nmu = 0.3')
    keys = jax.random.split(jax.random.key(5), 2)
    with jax.enable_x64(True):
        base = jax.tree.map(lambda x: jnp.asarray(x, jnp.float64), sc.gains)

        def j(u):
            g = base._replace(D=base.D.at[0].multiply(jnp.exp(u[0])), K=base.K.at[2].multiply(jnp.exp(u[1])))
            return coopctl.objective(sc, g, keys, duration=0.3).mean()

        grad = np.asarray(jax.grad(j)(jnp.zeros(2)))
        h = 1e-5
        fd = np.array([(j(h * e) - j(-h * e)) / (2 * h) for e in np.eye(2)])
    np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-9)
    assert np.all(np.abs(grad) > 1e-6)


@pytest.mark.parametrize("name, force_axes", [("transport", []), ("wipe", [1])])
def test_bundled_scenes_their_recipes_and_studies(name, force_axes):
    """Each bundled task scene loads with its recipe and study, and runs (noise off, 0.3 s)."""
    from pathlib import Path

    from coopctl import recipe, study

    sc = coopctl.load_scenario(name)
    assert sc.config.schedule == "waypoints"
    used = np.nonzero((sc.params.plan.segments.selection < 0.5).any(0))[0].tolist()
    assert used == force_axes
    tuning = Path(__file__).parents[1] / "tuning"
    rec = recipe.load_recipe(tuning / f"{name}.toml")
    assert rec["scenario"] == name and rec["robustness"] == f"{name}_robustness"  # the report's study is its own
    st = study.load(tuning / f"{name}_robustness.toml", sc.n_arms)
    assert st.draws and st.limits and study.scenario_of(tuning / f"{name}_robustness.toml") == name
    tr = coopctl.simulate(sc, sc.gains, duration=0.3, noise=False)
    assert np.all(np.isfinite(np.asarray(tr.obj_pos)))
