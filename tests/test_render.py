"""`coopctl render`: frames drawn headless (EGL or OSMesa) are not blank; bad input exits 2."""

import os
import shutil
import subprocess
import sys

import numpy as np
import pytest
from click.testing import CliRunner
from PIL import Image

from coopctl import render, rollout
from coopctl.cli import main


def _gl_available():
    for gl in render.PLATFORMS:
        p = subprocess.run([sys.executable, "-c", "import mujoco; mujoco.Renderer(mujoco.MjModel.from_xml_string('<mujoco/>'), 8, 8)"],
                           env=dict(os.environ, MUJOCO_GL=gl), capture_output=True)
        if p.returncode == 0:
            return True
    return False


def _fake_run(scenario, path, rows=5):
    """A run whose object sits at its initial pose while the tool path walks along -x in {C}."""
    p = rollout.cast(scenario.params)
    tool = np.zeros((rows, 3))
    tool[:, 0] = -np.linspace(0, 1, rows)
    np.savez(path, obj_pos=np.repeat(np.asarray(p.init.pos)[None], rows, 0),
             obj_quat=np.repeat(np.asarray(p.init.quat)[None], rows, 0), tool_pos_c=tool)


@pytest.mark.skipif(not _gl_available(), reason="no headless OpenGL (neither EGL nor OSMesa) can be started here")
def test_render_writes_non_blank_frames(tmp_path, scenario):
    run = tmp_path / "run.npz"
    _fake_run(scenario, run)
    r = CliRunner().invoke(main, ["render", str(run), "--out", str(tmp_path / "f"), "--width", "160", "--height", "90"])
    assert r.exit_code == 0, r.output
    frames = sorted((tmp_path / "f").glob("frame_*.png"))
    assert len(frames) == 5
    img = np.asarray(Image.open(tmp_path / "f" / "final.png"))
    assert img.shape == (90, 160, 3)
    assert img.std() > 10 and (img.max(-1) > 40).mean() > 0.05  # something lit fills part of the frame
    first = np.asarray(Image.open(frames[0]))
    assert np.any(first != img)  # the trail grows


def test_render_bad_input_exits_2(tmp_path, scenario):
    bad = tmp_path / "bad.npz"
    np.savez(bad, obj_pos=np.zeros((3, 3)))
    r = CliRunner().invoke(main, ["render", str(bad)])
    assert r.exit_code == 2 and "obj_quat" in r.output
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip")
    r = CliRunner().invoke(main, ["render", str(junk)])
    assert r.exit_code == 2 and "RUN.npz" in r.output
    if shutil.which("ffmpeg") is None:
        good = tmp_path / "run.npz"
        _fake_run(scenario, good)
        r = CliRunner().invoke(main, ["render", str(good), "--out", str(tmp_path / "v.mp4")])
        assert r.exit_code == 2 and "ffmpeg" in r.output


@pytest.mark.skipif(not _gl_available(), reason="no headless OpenGL (neither EGL nor OSMesa) can be started here")
def test_render_draws_the_arms_and_takes_another_scene(tmp_path):
    import coopctl
    from coopctl.scenario import SCENE_DIRS

    sc = coopctl.load_scenario("peel_off_arms")
    run = tmp_path / "run.npz"
    _fake_run(sc, run, rows=2)
    rig = sc.plant.rig
    with np.load(run) as z:
        arrays = dict(z)
    q = np.asarray(rig.qpos0)[np.asarray(rig.qadr)]
    np.savez(run, **arrays, joint_pos=np.repeat(q[None], 2, 0))
    bare = next(d for d in SCENE_DIRS if (d / "peel_off.xml").is_file()) / "peel_off.xml"
    imgs = []
    for extra, out in (([], "arms"), (["--scene", str(bare)], "bare")):
        r = CliRunner().invoke(main, ["render", str(run), "--scenario", "peel_off_arms", *extra, "--out",
                                      str(tmp_path / out), "--width", "160", "--height", "90"])
        assert r.exit_code == 0, r.output
        imgs.append(np.asarray(Image.open(tmp_path / out / "final.png"), float))
    assert "not the run's scene" in r.output
    assert np.abs(imgs[0] - imgs[1]).mean() > 1.0  # the arms are drawn in one and not the other
