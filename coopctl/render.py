"""Offscreen pictures of a logged run with MuJoCo's renderer: the scene's MJCF with the object
at its logged poses, and the tool's path so far as a trail of dots.

Rendering needs a headless OpenGL (EGL or OSMesa). MuJoCo picks it from `MUJOCO_GL` when it is
imported, so `coopctl render` draws in a child process (`python -m coopctl.render`), trying
EGL, then OSMesa; the child exits with `NO_GL` when the platform cannot make a context.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from coopctl.files import atomic

NO_GL = 3
PLATFORMS = ("egl", "osmesa")


def _rotate(q, v):
    """R(q) v for a (w, x, y, z) quaternion and v (3,) or (N, 3), NumPy (the child imports no JAX)."""
    u, w = q[1:], q[0]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def frame_rows(n: int, every: int) -> list[int]:
    """Logged rows drawn: every `every`-th, and the last."""
    rows = list(range(0, n, every))
    return rows if rows[-1] == n - 1 else rows + [n - 1]


def draw(scene_file: str, object_name: str, surface_pos, surface_quat, run: dict, out_dir: Path,
         every: int = 1, width: int = 640, height: int = 360, arm_qadr=None) -> list[Path]:
    """PNG frames (every `every`-th logged row) and `final.png` of a run in `out_dir`.

    run: arrays of a `Trajectory` (obj_pos (T, 3) COM, obj_quat (T, 4), tool_pos_c (T, 3) in {C},
    and with `arm_qadr` (N, 6) qpos addresses, joint_pos (T, N, 6) rad of the arms backend).
    """
    import mujoco
    from PIL import Image

    m = mujoco.MjModel.from_xml_path(scene_file)
    d = mujoco.MjData(m)
    body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, object_name)
    jnt = m.body_jntadr[body]
    if body < 0 or jnt < 0 or m.jnt_type[jnt] != mujoco.mjtJoint.mjJNT_FREE:
        raise SystemExit(f"body {object_name!r} of {scene_file} has no free joint to pose it by")
    adr = m.jnt_qposadr[jnt]
    ipos = m.body_ipos[body]
    n = len(run["obj_pos"])
    rows = frame_rows(n, every)
    trail = np.linspace(0, n - 1, min(n, 400)).astype(int)  # only the rows drawn are converted and rotated
    com, quat = np.asarray(run["obj_pos"][rows], float), np.asarray(run["obj_quat"][rows], float)
    tool_w = np.asarray(surface_pos, float) + _rotate(np.asarray(surface_quat, float),
                                                      np.asarray(run["tool_pos_c"][trail], float))
    m.vis.global_.offwidth = max(m.vis.global_.offwidth, width)
    m.vis.global_.offheight = max(m.vis.global_.offheight, height)
    renderer = mujoco.Renderer(m, height, width, max_geom=2000)
    cam = mujoco.MjvCamera()
    cam.lookat[:] = 0.5 * (com[0] + np.asarray(surface_pos, float))  # between the object and {C}
    cam.distance, cam.azimuth, cam.elevation = 11.0, 55.0, -20.0
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for k, i in enumerate(rows):
        d.qpos[adr:adr + 3] = com[k] - _rotate(quat[k], ipos)
        d.qpos[adr + 3:adr + 7] = quat[k]
        if arm_qadr is not None:
            d.qpos[np.asarray(arm_qadr).ravel()] = np.asarray(run["joint_pos"][i], float).ravel()
        mujoco.mj_forward(m, d)
        renderer.update_scene(d, camera=cam)
        scn = renderer.scene
        for j in np.flatnonzero(trail <= i):
            if scn.ngeom >= scn.maxgeom:
                break
            mujoco.mjv_initGeom(scn.geoms[scn.ngeom], mujoco.mjtGeom.mjGEOM_SPHERE, np.array([0.05, 0, 0]),
                                tool_w[j], np.eye(3).reshape(-1), np.array([0.9, 0.1, 0.1, 1.0], np.float32))
            scn.ngeom += 1
        img = renderer.render()
        path = out_dir / f"frame_{k:05d}.png"
        with atomic(path) as f:
            Image.fromarray(img).save(f, format="PNG")
        written.append(path)
    final = out_dir / "final.png"
    with atomic(final) as f:
        f.write(written[-1].read_bytes())
    return written + [final]


def main(argv=None) -> int:
    """The child process: arguments as JSON on argv[1]; prints the written paths as JSON."""
    ap = argparse.ArgumentParser()
    ap.add_argument("spec")
    a = ap.parse_args(argv)
    spec = json.loads(a.spec)
    try:
        import mujoco

        mujoco.Renderer(mujoco.MjModel.from_xml_string("<mujoco/>"), 8, 8)
    except Exception as e:  # noqa: BLE001 - any failure to make a context means this platform is out
        print(f"{type(e).__name__}: {e}", file=sys.stderr)
        return NO_GL
    with np.load(spec["run"]) as z:
        run = {k: z[k] for k in ("obj_pos", "obj_quat", "tool_pos_c", "joint_pos") if k in z.files}
    paths = draw(spec["scene"], spec["object"], spec["surface_pos"], spec["surface_quat"], run, Path(spec["out"]),
                 spec["every"], spec["width"], spec["height"], spec.get("arm_qadr"))
    print(json.dumps([str(p) for p in paths]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
