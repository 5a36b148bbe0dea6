"""Scenarios: an MJCF scene (geometry, masses, inertias, read with `mujoco`) plus a TOML file
(arms, environment, schedule, noise, gains, time step). Validated here, at the boundary.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from pathlib import Path
from typing import Any

import jax
import numpy as np

from coopctl import dynamics, environment, hic, noise, rollout, schedule
from coopctl.errors import ConfigError, Problems

HERE = Path(__file__).resolve().parent
SCENE_DIRS = (HERE / "scenes", HERE.parent / "scenes")

_REQ = object()  # marks a required field
# section -> field -> (default, kind). kinds: str, pos (> 0), nonneg, real, vec3, vec6, sel, names, arm, choice tuple
SCHEMA: dict[str, dict[str, tuple[Any, Any]]] = {
    "scene": {
        "mjcf": (_REQ, "str"),
        "object": ("object", "str"),
        "grasps": (None, "names"),
        "tool": ("tool", "str"),
        "surface": ("surface", "str"),
    },
    "sim": {
        "dt": (1e-3, "pos"),
        "duration": (200.0, "pos"),
        "feedback": ("measured", rollout.FEEDBACK),
        "backend": ("analytic", rollout.BACKENDS),
        "arm_law": ("natural", rollout.ARM_LAWS),
    },
    "arms": {name: (_REQ, "arm") for name in ("m", "J", "d", "delta", "k", "kappa")},
    "environment": {
        "model": ("cutting", environment.MODELS),
        "A_f": (1e5, "nonneg"),
        "A_tau": (1e4, "nonneg"),
        "A_n": (0.0, "nonneg"),
        "k_w": (1e5, "nonneg"),
        "c_w": (1e3, "nonneg"),
        "mu": (0.0, "nonneg"),
    },
    "schedule": {
        "kind": ("raster", schedule.KINDS),
        "force": (100.0, "nonneg"),
        "pass_length": (2.0, "pos"),
        "step": (0.2, "pos"),
        "depth": (0.01, "real"),
        "tau_h": (0.5, "pos"),
        "selection": ([0, 1, 0, 1, 1, 1], "sel"),
        "wrench": ([0.0] * 6, "vec6"),
    },
    "noise": {
        "sample_time": (0.01, "pos"),
        "sensor": (0.2, "nonneg"),
        "model": (1.0, "nonneg"),
        "arm": (0.0, "nonneg"),
    },
    "gains": {"M": (_REQ, "vec6"), "D": (_REQ, "vec6"), "K": (_REQ, "vec6")},
    "metrics": {  # present: `simulate` also reports the study metrics (`loss.Metrics`) of its run
        "settle": (0.0, "nonneg"),  # s left out of the metrics
        "w_motion": (1e3, "nonneg"),  # N/m, the objective's motion weight
    },
    "model": {  # what the controller believes, where it differs from the plant
        "mass": (None, "pos"),
        "inertia": (None, "vec3"),
        "grasp_pos": (None, "rows3"),
        "tool_pos": (None, "vec3"),
    },
}
REQUIRED_SECTIONS = ("scene", "arms", "gains")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Scenario:
    """A loaded scenario: traced `params` and default `gains`, static `config` and metadata."""

    params: rollout.Params
    gains: hic.Gains
    config: rollout.Config = dataclasses.field(metadata=dict(static=True))
    duration: float = dataclasses.field(metadata=dict(static=True))
    name: str = dataclasses.field(default="", metadata=dict(static=True))
    source: str = dataclasses.field(default="", metadata=dict(static=True))
    grasps: tuple = dataclasses.field(default=(), metadata=dict(static=True))
    scene: str = dataclasses.field(default="", metadata=dict(static=True))  # the MJCF file
    files: tuple = dataclasses.field(default=(), metadata=dict(static=True))  # the TOML files it was read from
    body: str = dataclasses.field(default="", metadata=dict(static=True))  # the object's body in it
    plant: object = dynamics.Plant()  # the physics backend (`dynamics.Plant`, `mjxplant.Plant`, `arms.Plant`)
    metrics: tuple = dataclasses.field(default=(), metadata=dict(static=True))  # ([metrics] settle s, w_motion) or ()

    @property
    def n_arms(self) -> int:
        return int(self.params.plant.grasp_pos.shape[0])


def resolve(name_or_path) -> Path:
    """A scenario file: an existing path, or the name of a bundled scene (`peel_off`)."""
    p = Path(name_or_path)
    if p.is_file():
        return p
    for d in SCENE_DIRS:
        for cand in (d / f"{name_or_path}.toml", d / str(name_or_path)):
            if cand.is_file():
                return cand
    known = sorted({f.stem for d in SCENE_DIRS if d.is_dir() for f in d.glob("*.toml")})
    raise ConfigError([(str(name_or_path), "scenario", f"no such file or bundled scenario; bundled: {known}")])


def read_toml(path: Path, what: str = "file") -> dict:
    """Parse a TOML file, turning every failure into a `ConfigError` that names the file."""
    from coopctl.files import read_bytes

    raw = read_bytes(path, what)
    try:
        return tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError as e:
        raise ConfigError([(str(path), what, f"is not UTF-8 text (byte {e.start})")]) from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError([(str(path), what, f"is not valid TOML: {e}")]) from None


def _number(pb, field, v, kind):
    """A float from a TOML value, checked against kind (pos, nonneg, real); None if bad."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        pb.add(field, f"expected a number, got {v!r}")
        return None
    v = float(v)
    if not math.isfinite(v):
        pb.add(field, f"expected a finite number, got {v}")
    elif rollout.out_of_range(v):
        pb.add(field, rollout.out_of_range(v))
    elif kind == "pos" and v <= 0:
        pb.add(field, f"expected a positive number, got {v}")
    elif kind == "nonneg" and v < 0:
        pb.add(field, f"expected a number >= 0, got {v}")
    else:
        return v
    return None


def _vector(pb, field, v, n, kind="real"):
    """A length-n float vector from a TOML list; None if bad."""
    if not isinstance(v, list) or len(v) != n:
        pb.add(field, f"expected a list of {n} numbers, got {v!r}")
        return None
    out = [_number(pb, f"{field}[{i}]", x, kind) for i, x in enumerate(v)]
    return None if any(x is None for x in out) else np.array(out)


def _check_fields(pb, doc):
    """Unknown and missing sections and fields, and value types; returns section -> field -> value."""
    out = {}
    if not isinstance(doc, dict):
        pb.add("(top)", "expected TOML tables")
        return out
    for sec in doc:
        if sec not in SCHEMA:
            pb.add(sec, f"unknown section; expected one of {sorted(SCHEMA)}")
    for sec, fields in SCHEMA.items():
        table = doc.get(sec)
        if table is None:
            if sec in REQUIRED_SECTIONS:
                pb.add(sec, "missing section")
            table = {}
        if not isinstance(table, dict):
            pb.add(sec, f"expected a table, got {table!r}")
            table = {}
        for key in table:
            if key not in fields:
                pb.add(f"{sec}.{key}", f"unknown field; expected one of {sorted(fields)}")
        vals = out.setdefault(sec, {})
        for key, (default, kind) in fields.items():
            field = f"{sec}.{key}"
            if key not in table:
                if default is _REQ:
                    pb.add(field, "missing field")
                if default is _REQ:
                    default = None
                elif isinstance(default, list):
                    default = np.array(default, float)
                vals[key] = default
                continue
            v = table[key]
            if isinstance(kind, tuple):
                if v not in kind:
                    pb.add(field, f"expected one of {list(kind)}, got {v!r}")
                    v = None
            elif kind == "str":
                if not isinstance(v, str) or not v:
                    pb.add(field, f"expected a non-empty string, got {v!r}")
                    v = None
            elif kind == "names":
                if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
                    pb.add(field, f"expected a list of site names, got {v!r}")
                    v = None
                elif len(set(v)) != len(v):
                    pb.add(field, f"expected distinct site names, got {v!r}")
                    v = None
            elif kind in ("pos", "nonneg", "real"):
                v = _number(pb, field, v, kind)
            elif kind == "vec3":
                v = _vector(pb, field, v, 3)
            elif kind == "vec6":
                v = _vector(pb, field, v, 6)
            elif kind == "sel":
                if not isinstance(v, list) or len(v) != 6 or any(
                    isinstance(x, bool) or x not in (0, 1) for x in v
                ):
                    pb.add(field, f"expected a list of six 0/1 values (1 motion, 0 force axis), got {v!r}")
                    v = None
                else:
                    v = np.array(v, float)
            elif kind == "rows3":
                if not isinstance(v, list) or not v:
                    pb.add(field, f"expected a list of [x, y, z] rows, got {v!r}")
                    v = None
                else:
                    rows = [_vector(pb, f"{field}[{i}]", r, 3) for i, r in enumerate(v)]
                    v = None if any(r is None for r in rows) else np.stack(rows)
            vals[key] = v
    return out


def _arm_values(pb, field, v, n, positive):
    """(N, 3) diagonals from a scalar, a 3-vector, or a list of N of those."""
    kind = "pos" if positive else "nonneg"
    if v is None:
        return None
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        x = _number(pb, field, v, kind)
        return None if x is None else np.full((n, 3), x)
    if isinstance(v, list) and v and all(isinstance(x, list) for x in v):
        if len(v) != n:
            pb.add(field, f"expected one entry per arm ({n}), got {len(v)}")
            return None
        rows = [_arm_values(pb, f"{field}[{i}]", x, 1, positive) for i, x in enumerate(v)]
        return None if any(r is None for r in rows) else np.concatenate(rows)
    if isinstance(v, list) and len(v) == 3:
        x = _vector(pb, field, v, 3, kind)
        return None if x is None else np.tile(x, (n, 1))
    pb.add(field, f"expected a number, a list of 3 numbers, or {n} such lists, got {v!r}")
    return None


def _scene(pb, mjcf: Path, names):
    """Read the object body, its sites and the surface site from the MJCF with mujoco."""
    import mujoco

    try:
        m = mujoco.MjModel.from_xml_path(str(mjcf))
    except Exception as e:  # mujoco raises ValueError with the compiler's message
        pb.add("scene.mjcf", f"MuJoCo cannot load {mjcf}: {str(e).strip()}")
        return None
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    obj = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, names["object"])
    if obj < 0:
        pb.add("scene.object", f"no body named {names['object']!r} in {mjcf.name}")
        return None
    sites = {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_SITE, i): i for i in range(m.nsite)}
    grasp_names = names["grasps"]
    if grasp_names is None:
        grasp_names = sorted(
            s for s, i in sites.items() if s and s.startswith("grasp") and m.site_bodyid[i] == obj
        )
    out = {"grasps": tuple(grasp_names)}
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
    if pb:
        return None
    mass = float(m.body_mass[obj])
    if not mass > 0:
        pb.add("scene.object", f"body {names['object']!r} must have a positive mass, got {mass}")
    # {O}: the body frame moved to the COM. Inertia about the COM in {O}.
    iquat = m.body_iquat[obj]
    ri = np.zeros(9)
    mujoco.mju_quat2Mat(ri, iquat)
    ri = ri.reshape(3, 3)
    inertia = ri @ np.diag(m.body_inertia[obj]) @ ri.T
    if not np.all(np.linalg.eigvalsh(inertia) > 0):
        pb.add("scene.object", f"body {names['object']!r} must have a positive definite inertia, got {m.body_inertia[obj]}")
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


def _quat_mul(a, b):
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([
        w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
        w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
    ])


def _rot(q):
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def _grasp_condition(r):
    """Condition number of G G^T for offsets r (N, 3)."""
    n = len(r)
    sk = [np.array([[0, -x[2], x[1]], [x[2], 0, -x[0]], [-x[1], x[0], 0]]) for x in r]
    s = sum(sk)
    gg = np.block([[n * np.eye(3), -s], [s, n * np.eye(3) - sum(k @ k for k in sk)]])
    return np.linalg.cond(gg)


def _merged(path: Path, seen=()) -> tuple[dict, tuple]:
    """The TOML document, with `extends = "base.toml"` (a path beside it or a bundled name) merged
    under it table by table (the base's relative `scene.mjcf` stays relative to the base), and
    the files read, resolved."""
    doc = read_toml(path, "scenario")
    base_name = doc.pop("extends", None)
    if base_name is None:
        return doc, (str(path.resolve()),)
    if not isinstance(base_name, str) or not base_name:
        raise ConfigError([(str(path), "extends", f"expected the name or path of a scenario, got {base_name!r}")])
    near = path.parent / base_name
    base_path = near if near.is_file() else resolve(base_name)
    if base_path.resolve() in seen or base_path.resolve() == path.resolve():
        raise ConfigError([(str(path), "extends", f"{base_name!r} extends itself")])
    base, read = _merged(base_path, seen + (path.resolve(),))
    if isinstance(base.get("scene"), dict) and "mjcf" in base["scene"]:
        base["scene"]["mjcf"] = str((base_path.parent / base["scene"]["mjcf"]).resolve())
    for sec, table in doc.items():
        if isinstance(table, dict) and isinstance(base.get(sec), dict):
            base[sec] = {**base[sec], **table}
        else:
            base[sec] = table
    return base, (str(path.resolve()), *read)


def load_scenario(name_or_path) -> Scenario:
    """Load and validate a scenario TOML (a path, or a bundled name such as `peel_off`).

    A scenario may start with `extends = "peel_off"` and give only the fields it changes.
    Raises `ConfigError` listing every problem, each naming the file and the field.
    """
    path = resolve(name_or_path)
    try:
        doc, read = _merged(path)
    except (RuntimeError, OSError) as e:  # a symbolic-link loop
        raise ConfigError([(str(name_or_path), "scenario", f"cannot be read: {e}")]) from None
    pb = Problems(str(path))
    perturb = doc.pop("perturb", None) if isinstance(doc, dict) else None
    v = _check_fields(pb, doc)
    if pb:
        raise pb.error()
    sc, sim = v["scene"], v["sim"]
    try:
        mjcf = (path.parent / sc["mjcf"]).resolve()
    except (RuntimeError, OSError) as e:
        pb.add("scene.mjcf", f"cannot be resolved: {e}")
        raise pb.error() from None
    if not mjcf.is_file():
        pb.add("scene.mjcf", f"no such file: {mjcf}")
        raise pb.error()
    geo = _scene(pb, mjcf, sc)
    if pb:
        raise pb.error()
    n = len(geo["grasps"])
    arm = {}
    for key in SCHEMA["arms"]:
        arm[key] = _arm_values(pb, f"arms.{key}", doc["arms"][key], n, positive=key in ("m", "J"))
    dt, nz, sch = sim["dt"], v["noise"], v["schedule"]
    hold = nz["sample_time"] / dt
    if abs(hold - round(hold)) > 1e-6 * max(1.0, hold) or round(hold) < 1:
        pb.add("noise.sample_time", f"expected a whole multiple of sim.dt ({dt}), got {nz['sample_time']}")
    if round(sim["duration"] / dt) < 1:
        pb.add("sim.duration", f"expected at least one step of sim.dt ({dt}), got {sim['duration']}")
    elif round(sim["duration"] / dt) > rollout.INT32_MAX:
        pb.add("sim.duration", f"{sim['duration']:g} s is {round(sim['duration'] / dt):,} steps of sim.dt ({dt}); "
                               f"expected at most {rollout.INT32_MAX:,}")
    gains = hic.Gains(*(v["gains"][k] for k in ("M", "D", "K")))
    hic.check_gains(pb, gains)
    mdl = v["model"]
    if mdl["grasp_pos"] is not None and mdl["grasp_pos"].shape != (n, 3):
        pb.add("model.grasp_pos", f"expected {n} rows of [x, y, z], got {mdl['grasp_pos'].shape[0]}")
    if mdl["inertia"] is not None and not np.all(mdl["inertia"] > 0):
        pb.add("model.inertia", f"expected 3 positive principal moments, got {mdl['inertia'].tolist()}")
    r0 = _rot(geo["quat0"]) @ geo["grasp_pos"].T
    if n >= 2:
        gaps = [np.linalg.norm(r0[:, i] - r0[:, j]) for i in range(n) for j in range(i)]
        if min(gaps) < 1e-6:
            pb.add("scene.grasps", "two grasp sites coincide: no two arms can hold the same point")
        elif _grasp_condition(r0.T) > 1e10:
            pb.add("scene.grasps", "the grasp matrix G G^T is numerically singular (condition > 1e10)")
    if pb:
        raise pb.error()

    plant = dynamics.Body(
        np.float64(geo["mass"]), geo["inertia"], geo["grasp_pos"], geo["grasp_quat"],
        geo["tool_pos"], geo["tool_quat"],
    )
    model = plant._replace(
        **{k: (np.diag(x) if k == "inertia" else np.float64(x) if k == "mass" else x)
           for k, x in mdl.items() if x is not None}
    )
    diag6 = lambda a, b: np.stack([np.diag(np.concatenate([x, y])) for x, y in zip(a, b)])
    arms = dynamics.Arms(
        diag6(arm["m"], arm["J"]), diag6(arm["d"], arm["delta"]), diag6(arm["k"], arm["kappa"])
    )
    env = v["environment"]
    material = environment.Material(*(np.float64(env[k]) for k in environment.Material._fields))
    power = noise.Power(np.float64(nz["sensor"]), np.float64(nz["model"]), np.float64(nz["arm"]))
    # Desired tool pose in {C}: the initial one, at the desired depth.
    init = dynamics.ObjectState(geo["pos0"], geo["quat0"], np.zeros(6))
    rc = _rot(geo["surface_quat"])
    tool0 = geo["pos0"] + _rot(geo["quat0"]) @ model.tool_pos
    pos_c = rc.T @ (tool0 - geo["surface_pos"])
    conj_c = geo["surface_quat"] * np.array([1, -1, -1, -1])
    quat_c = _quat_mul(conj_c, _quat_mul(geo["quat0"], model.tool_quat))
    plan = schedule.Plan(
        pos=np.array([pos_c[0], sch["depth"], pos_c[2]]), quat=quat_c, selection=sch["selection"],
        force=np.float64(sch["force"]), pass_length=np.float64(sch["pass_length"]),
        step=np.float64(sch["step"]), x_start=np.float64(pos_c[0]), wrench=sch["wrench"],
        tau_h=np.float64(sch["tau_h"]),
    )
    params = rollout.Params(
        plant, model, arms, geo["gravity"], geo["surface_pos"], geo["surface_quat"],
        material, power, plan, init, np.zeros(6), np.zeros(3),
    )
    if perturb is not None:
        params = _perturbed(pb, params, perturb, n, sim["backend"])
    cfg = rollout.Config(
        dt=dt, noise_sample_time=nz["sample_time"], environment=env["model"],
        schedule=sch["kind"], feedback=sim["feedback"], arm_law=sim["arm_law"],
    )
    to_np = lambda x: np.asarray(x, np.float64)
    sc = Scenario(
        jax.tree.map(to_np, params), hic.Gains(*map(to_np, gains)), cfg, float(sim["duration"]),
        name=path.stem, source=str(path), grasps=geo["grasps"], scene=str(mjcf), body=sc["object"], files=read,
        metrics=(float(v["metrics"]["settle"]), float(v["metrics"]["w_motion"])) if "metrics" in doc else (),
    )
    return with_backend(sc, sim["backend"]) if sim["backend"] != "analytic" else sc


BODY_DRAWS = ("mass_scale", "inertia_scale", "com_offset", "grasp_pos_error", "grasp_rot_error", "arm_M_scale")


def _perturbed(pb, params, table, n_arms: int, backend: str):
    """Params with a `[perturb]` table applied: `name = value` (a number, a list along the last
    axis, or the whole array of `study.PARAMS`' shape) or `name = {value = ..., apply = "plant" |
    "model" | "both"}`, as one study sample (`montecarlo.perturb`); what `coopctl falsify` writes."""
    from coopctl import montecarlo, study

    if not isinstance(table, dict):
        pb.add("perturb", "expected a table of name = value")
        raise pb.error()
    draws, values = [], {}
    for name, v in table.items():
        field = f"perturb.{name}"
        spec = v if isinstance(v, dict) else {"value": v}
        if name not in study.PARAMS:
            pb.add(field, f"unknown parameter; expected one of {sorted(study.PARAMS)}")
            continue
        if set(spec) - {"value", "apply"} or "value" not in spec:
            pb.add(field, "expected a value or {value = ..., apply = ...} (a scenario's perturbation is one sample)")
            continue
        p, shape, apply = study.PARAMS[name], study.shape_of(name, n_arms), spec.get("apply", "plant")
        if apply not in study.APPLY or (apply != "plant" and not p.model_too):
            pb.add(f"{field}.apply", f"expected {list(study.APPLY) if p.model_too else ['plant']}, got {apply!r}")
            continue
        try:
            x = np.asarray(spec["value"], np.float64)
            x = np.broadcast_to(x, shape) if x.shape in ((), shape[-1:], shape) else None
        except (ValueError, TypeError):
            x = None
        if x is None or not np.all(np.isfinite(x)):
            pb.add(f"{field}", f"expected finite numbers of shape {shape} (or one number, or a list along the last axis), "
                               f"got {spec['value']!r}")
            continue
        if (p.support == "pos" and not np.all(x > 0)) or (p.support == "nonneg" and not np.all(x >= 0)):
            pb.add(field, f"expected values {'> 0' if p.support == 'pos' else '>= 0'}, got {x.tolist()}")
            continue
        if backend != "analytic" and name in BODY_DRAWS:
            pb.add(field, f"the {backend} backend builds its bodies from the scene; use sim.backend = \"analytic\"")
            continue
        draws.append(study.Draw(name, "constant", ((0.0,),), apply))
        values[name] = x
    if pb:
        raise pb.error()
    with jax.enable_x64(True):  # applied in float64, like the rest of a scenario's parameters
        out = montecarlo.perturb(jax.tree.map(jax.numpy.asarray, params), values, tuple(draws))
    return jax.tree.map(lambda x: np.asarray(x, np.float64), out)


def with_backend(sc: Scenario, backend: str) -> Scenario:
    """The scenario stepped by another physics backend ("analytic", "mjx" or "arms")."""
    if backend not in rollout.BACKENDS:
        raise ConfigError([(sc.source, "backend", f"expected one of {list(rollout.BACKENDS)}, got {backend!r}")])
    plant = dynamics.Plant()
    if backend == "arms":
        from coopctl import arms

        p = sc.params
        rig = arms.build(sc.scene, sc.grasps, sc.body, jax.tree.map(np.asarray, p.init), float(p.plant.mass),
                         np.asarray(p.gravity), sc.config.dt)
        plant = arms.Plant(rig, sc.config.arm_law)
    elif backend == "mjx":
        from coopctl import mjxplant

        p = sc.params
        plant = mjxplant.Plant(mjxplant.build(p.plant, p.arms, p.gravity, sc.config.dt))
    return dataclasses.replace(sc, plant=plant, config=dataclasses.replace(sc.config, backend=backend))


def default_gains(scenario: Scenario) -> hic.Gains:
    """The scenario's target impedance gains: diagonals (6,) of M_t, D_t, K_t in {C}."""
    return scenario.gains
