"""`coopctl render` as a library job: a logged run drawn offscreen in a child process (the first
headless OpenGL that starts), PNG frames or a video through ffmpeg."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from coopctl import work
from coopctl.errors import ConfigError
from coopctl.jobs import common, runner

MAX_FRAMES = 300  # frames drawn when `every` is not given
RENDER_COPIES = 2  # the child holds the run's arrays and their float64 copies


@dataclasses.dataclass(frozen=True)
class RenderRequest:
    """Draw `run_file` (a `simulate` npz) of `scenario` [its summary.json's] on `scene` [the
    scenario's]: frames in the folder `out` [frames/ beside it], or a video where it ends in .mp4."""

    run_file: str
    scenario: str | None = None
    scene: str | None = None
    out: str | None = None
    every: int | None = None
    fps: int = 30
    width: int = 640
    height: int = 360

    def __post_init__(self):
        common.ranges(self, every=(1, None), fps=(1, None), width=(16, 4096), height=(16, 4096))


@dataclasses.dataclass(frozen=True)
class RenderResult:
    """What was drawn: the frames (or the video and its still), with which OpenGL."""

    written: list
    frames: int
    gl: str
    video: Path | None
    folder: Path | None
    estimate: str


def _rows(run_path: Path) -> tuple[int, bool, float]:
    """(logged rows, whether arms were logged, the arrays' bytes) from the npz headers, checked."""
    from coopctl import files

    shapes = files.npz_shapes(run_path, "RUN.npz")
    rows = shapes.get("obj_pos", ((0,), None))[0][0] if shapes.get("obj_pos", ((),))[0] else 0
    for k, w in {"obj_pos": 3, "obj_quat": 4, "tool_pos_c": 3}.items():
        shape, dtype = shapes.get(k, ((), None))
        if dtype is None or dtype.kind != "f" or shape != (rows, w) or rows < 1:
            raise ConfigError([(str(run_path), k, f"expected the trajectory of coopctl simulate: a float array of "
                                                  f"shape (rows, {w}) with rows >= 1, got {shape or 'none'}")])
    jp = shapes.get("joint_pos")
    with_arms = jp is not None and int(np.prod(jp[0])) > 0
    if with_arms and (len(jp[0]) != 3 or jp[0][0] != rows or jp[1].kind != "f"):
        raise ConfigError([(str(run_path), "joint_pos", f"expected a float array of shape ({rows}, arms, joints), "
                                                        f"got {jp[0]}")])
    size = sum(int(np.prod(s)) * 8 for k, (s, _) in shapes.items() if k in ("obj_pos", "obj_quat", "tool_pos_c",
                                                                            "joint_pos"))
    return int(rows), with_arms, float(size)


def _scenario(run_path: Path, name):
    """The run's scenario: `name`, else the one its summary.json names (checked to be this run's)."""
    from coopctl import files, scenario as scn

    if name is None:
        summary = run_path.parent / "summary.json"
        doc = files.read_json(summary, "summary.json") if summary.is_file() else {}
        name = doc.get("scenario", "peel_off")
        if not isinstance(name, str) or not name:
            raise ConfigError([(str(summary), "scenario", f"expected a scenario name or path, got {name!r}")])
        made = doc.get("trajectory", {}).get("sha256") if isinstance(doc.get("trajectory"), dict) else None
        if doc and made != files.sha256(run_path):
            raise ConfigError([(str(summary), "trajectory", f"is the summary of another run than {run_path}; "
                                                            "give its scenario with --scenario")])
    return scn.load_scenario(name)


def _target(req, run_path, scene) -> tuple[bool, Path]:
    """(video, the folder the child draws in), refusing outputs coopctl may not replace."""
    from coopctl import files, runs

    video = req.out is not None and str(req.out).endswith(".mp4")
    if video and not shutil.which("ffmpeg"):
        raise ConfigError([("render", "--out", "writing .mp4 needs ffmpeg on PATH; give a folder to get PNG frames")])
    if video:
        runs.check_outputs([Path(req.out), Path(req.out).with_suffix(".png")], {"RUN.npz": run_path, "scene": scene})
        return True, Path(tempfile.mkdtemp(prefix="frames_", dir=files.mkdir(Path(req.out).parent)))
    frames = Path(req.out or run_path.parent / "frames")
    if frames.exists() and not frames.is_dir():
        raise ConfigError([(str(frames), "--out", "is a file; expected a folder for PNG frames, or FILE.mp4")])
    old = sorted({p for pat in ("frame_*.png", "final.png") for p in frames.glob(pat)}) if frames.is_dir() else []
    runs.check_outputs(old, {"RUN.npz": run_path, "scene": scene})
    for f in old:  # coopctl's own frames of an earlier render (checked above)
        files.remove(f)
    return False, frames


def _draw(spec: dict, frames: Path, video: bool):
    """Run the child on each headless OpenGL until one starts: (the written paths, the platform)."""
    from coopctl import render as rd

    tried = [os.environ["MUJOCO_GL"]] if os.environ.get("MUJOCO_GL") else list(rd.PLATFORMS)
    notes = []
    for gl in tried:
        p = subprocess.run([sys.executable, "-m", "coopctl.render", json.dumps(spec)],
                           env=dict(os.environ, MUJOCO_GL=gl), capture_output=True, text=True)
        if p.returncode == rd.NO_GL:
            notes.append(f"{gl}: {p.stderr.strip().splitlines()[-1] if p.stderr.strip() else 'no context'}")
            continue
        if p.returncode != 0:
            if video:
                shutil.rmtree(frames)  # the temporary folder made by `_target`
            raise ConfigError([("render", gl, f"rendering failed: {p.stderr.strip()[-500:]}")])
        return json.loads(p.stdout.strip().splitlines()[-1]), gl
    if video:
        shutil.rmtree(frames)
    raise ConfigError([("render", "OpenGL", "no headless OpenGL could be started (" + "; ".join(notes) + "): install "
                        "EGL (libegl1) or OSMesa (libosmesa6), or set MUJOCO_GL")])


def _video(req, frames: Path) -> None:
    """Encode the frames with ffmpeg into `req.out` and its still beside it; remove the frames."""
    from coopctl import files

    p = subprocess.run(["ffmpeg", "-y", "-loglevel", "error", "-framerate", str(req.fps), "-i",
                        str(frames / "frame_%05d.png"), "-pix_fmt", "yuv420p", str(frames / "video.mp4")],
                       capture_output=True, text=True)
    if p.returncode != 0:
        shutil.rmtree(frames)
        raise ConfigError([("render", "--out", f"ffmpeg failed: {p.stderr.strip()[-300:]}")])
    for src, dst in ((frames / "video.mp4", Path(req.out)), (frames / "final.png", Path(req.out).with_suffix(".png"))):
        with files.atomic(dst) as f, open(src, "rb") as g:
            shutil.copyfileobj(g, f)
    shutil.rmtree(frames)  # the temporary folder made by `_target`


def render(req: RenderRequest, *, limits: work.Limits | None = None,
           progress: runner.Progress = runner.SILENT) -> RenderResult:
    """Draw the run of `req`; the work (rows read, memory) is estimated and checked first."""
    from coopctl import render as rd, scenario as scn

    run_path = Path(req.run_file)
    rows, with_arms, size = _rows(run_path)
    every = req.every or max(1, -(-rows // MAX_FRAMES))
    n_frames = len(rd.frame_rows(rows, every))
    est = work.check(limits or work.default_limits(), "render",
                     work.Estimate(rows, RENDER_COPIES * size + work.BASE_MEMORY, 0.0))
    sc = _scenario(run_path, req.scenario)
    scene = str(Path(req.scene).resolve()) if req.scene else sc.scene
    if with_arms and Path(scene) != Path(sc.scene).resolve():
        progress.note(f"{scene} is not the run's scene; the arms are not drawn", "note")
        with_arms = False
    if with_arms and sc.plant.name != "arms":
        sc = scn.with_backend(sc, "arms")
    video, frames = _target(req, run_path, scene)
    spec = {"run": str(run_path), "scene": scene, "object": sc.body, "out": str(frames), "every": every,
            "width": req.width, "height": req.height, "surface_pos": np.asarray(sc.params.surface_pos).tolist(),
            "surface_quat": np.asarray(sc.params.surface_quat).tolist(),
            "arm_qadr": [list(r) for r in sc.plant.rig.qadr] if with_arms else None}
    progress.note(f"rendering {n_frames} frames of {run_path} ({sc.name}): {rows:,} logged rows, {est}")
    written, gl = _draw(spec, frames, video)
    if video:
        _video(req, frames)
        return RenderResult([Path(req.out), Path(req.out).with_suffix(".png")], n_frames, gl, Path(req.out), None, est)
    return RenderResult([Path(p) for p in written], n_frames, gl, None, frames, est)
