"""MJCF scenes: the held object, its grasp and tool sites and the surface site, read with mujoco.

Every mass lies in (0, `MAX_MASS`] kg and every principal moment of inertia in (0, `MAX_INERTIA`]
kg m^2, inside the range of the dtype the run computes in (`physical`): far above any load that
arms hold, far below what overflows the model's products (m g, J w w at the 100 rad/s bound).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from coopctl import rollout

MAX_MASS = 1e6  # kg: the heaviest body (object or arm) a scenario may hold, a thousand tonnes
MAX_INERTIA = 1e6  # kg m^2: the largest principal moment of inertia


def physical(x, inertia: bool = False) -> str | None:
    """Why masses (kg) or principal moments of inertia (kg m^2) `x` are not a body's: not finite,
    not positive, above `MAX_MASS` / `MAX_INERTIA`, or outside the run's dtype; None if they are."""
    x = np.asarray(x, np.float64).ravel()
    top, unit = (MAX_INERTIA, "kg m^2") if inertia else (MAX_MASS, "kg")
    if not (np.all(np.isfinite(x)) and np.all(x > 0) and np.all(x <= top)):
        return f"expected values in (0, {top:g}] {unit}, got {x.tolist()}"
    why = [rollout.out_of_range(float(v)) for v in x]
    return next((w for w in why if w), None)


def _open(pb, mjcf: Path):
    """The compiled MjModel and its MjData after `mj_forward`; None if MuJoCo refuses the file."""
    import mujoco

    try:
        m = mujoco.MjModel.from_xml_path(str(mjcf))
    except Exception as e:  # mujoco raises ValueError with the compiler's message
        pb.add("scene.mjcf", f"MuJoCo cannot load {mjcf}: {str(e).strip()}")
        return None
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    return m, d


def _sites(pb, m, mjcf: Path, names, obj: int, sites: dict) -> tuple:
    """The grasp site names (given, or the body's `grasp*` sites), every named site checked."""
    grasp_names = names["grasps"]
    if grasp_names is None:
        grasp_names = sorted(
            s for s, i in sites.items() if s and s.startswith("grasp") and m.site_bodyid[i] == obj
        )
    for key, want_body in (("tool", obj), ("surface", 0)):
        s = names[key]
        if s not in sites:
            pb.add(f"scene.{key}", f"no site named {s!r} in {mjcf.name}")
        elif m.site_bodyid[sites[s]] != want_body:
            where = "the world body" if want_body == 0 else f"body {names['object']!r}"
            pb.add(f"scene.{key}", f"site {s!r} must be on {where}")
    for s in grasp_names:
        if s not in sites:
            pb.add("scene.grasps", f"no site named {s!r} in {mjcf.name}")
        elif m.site_bodyid[sites[s]] != obj:
            pb.add("scene.grasps", f"site {s!r} is not on body {names['object']!r}")
    if len(grasp_names) < 2:
        pb.add("scene.grasps", f"expected at least 2 grasp sites, got {len(grasp_names)}")
    return tuple(grasp_names)


def _inertial(pb, m, mjcf: Path, name: str, obj: int):
    """The body's mass (kg) and inertia (3, 3) about the COM in {O}, each checked (`physical`)."""
    import mujoco

    mass = float(m.body_mass[obj])
    if not mass > 0:
        pb.add("scene.object", f"body {name!r} must have a positive mass, got {mass}")
    elif physical(mass):
        pb.add("scene.object", f"the mass of body {name!r} in {mjcf.name}: {physical(mass)}")
    iquat = m.body_iquat[obj]
    ri = np.zeros(9)
    mujoco.mju_quat2Mat(ri, iquat)
    ri = ri.reshape(3, 3)
    inertia = ri @ np.diag(m.body_inertia[obj]) @ ri.T
    if not np.all(np.linalg.eigvalsh(inertia) > 0):
        pb.add("scene.object", f"body {name!r} must have a positive definite inertia, got {m.body_inertia[obj]}")
    elif physical(m.body_inertia[obj], inertia=True):
        pb.add("scene.object", f"the principal inertia of body {name!r} in {mjcf.name}: "
                               f"{physical(m.body_inertia[obj], inertia=True)}")
    return mass, inertia


def read(pb, mjcf: Path, names) -> dict | None:
    """The object body, its sites and the surface site of an MJCF file (read with mujoco), for
    the `[scene]` names {object, grasps, tool, surface}: masses in kg, inertia (3, 3) about the COM
    in {O}, site poses in {O} (the body frame moved to the COM), the initial poses in the world;
    None, with the problems in `pb`, if it has none of them."""
    import mujoco

    opened = _open(pb, mjcf)
    if opened is None:
        return None
    m, d = opened
    obj = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, names["object"])
    if obj < 0:
        pb.add("scene.object", f"no body named {names['object']!r} in {mjcf.name}")
        return None
    sites = {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_SITE, i): i for i in range(m.nsite)}
    grasp_names = _sites(pb, m, mjcf, names, obj, sites)
    out = {"grasps": grasp_names}
    if pb:
        return None
    mass, inertia = _inertial(pb, m, mjcf, names["object"], obj)
    ipos = m.body_ipos[obj]
    site_pose = lambda s: (m.site_pos[sites[s]] - ipos, m.site_quat[sites[s]])
    gp, gq = zip(*(site_pose(s) for s in grasp_names))
    tp, tq = site_pose(names["tool"])
    # Initial object pose at the COM, world frame, from the compiled model.
    com0 = d.xipos[obj].copy()
    quat0 = d.xquat[obj].copy()
    surf = sites[names["surface"]]
    sq = np.zeros(4)
    mujoco.mju_mat2Quat(sq, d.site_xmat[surf])
    out.update(
        mass=mass, inertia=inertia, grasp_pos=np.stack(gp), grasp_quat=np.stack(gq),
        tool_pos=np.array(tp), tool_quat=np.array(tq), pos0=com0, quat0=quat0,
        surface_pos=d.site_xpos[surf].copy(), surface_quat=sq, gravity=m.opt.gravity.copy(),
    )
    return out
