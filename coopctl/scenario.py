"""Scenarios: an MJCF scene (geometry, masses, inertias, read with `mujoco`) plus a TOML file
(arms, environment, schedule, noise, gains, time step). Validated here, at the boundary.

Every mass (the object's in the MJCF, `[model] mass`, `[arms] m`, and after a `[perturb]` table)
lies in (0, `mjcf.MAX_MASS`] kg and every principal moment of inertia in (0, `mjcf.MAX_INERTIA`]
kg m^2, each also inside the range of the dtype the run computes in (`mjcf.physical`); other
values are refused by name.
"""

from __future__ import annotations

import dataclasses
import types
from pathlib import Path
from typing import Any

import jax
import numpy as np

from coopctl import dynamics, environment, files, grasp, hic, mjcf, noise, plants, quat, requirements, rollout, schedule, task, uncertainty
from coopctl.errors import ConfigError, Problems
from coopctl.tomlfile import REQUIRED, check_fields, number, read_toml, vector  # noqa: F401  (read_toml: callers)

HERE = Path(__file__).resolve().parent
SCENE_DIRS = (HERE / "scenes", HERE.parent / "scenes")

# section -> field -> (default, kind); the kinds are `tomlfile`'s (str, pos, nonneg, real, vec3, vec6, sel, names, arm, a tuple)
SCHEMA: dict[str, dict[str, tuple[Any, Any]]] = {
    "scene": {
        "mjcf": (REQUIRED, "str"),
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
    "arms": {name: (REQUIRED, "arm") for name in ("m", "J", "d", "delta", "k", "kappa")},
    "environment": {
        "model": ("cutting", environment.MODELS),
        "A_f": (1e5, "nonneg"),
        "A_tau": (1e4, "nonneg"),
        "A_n": (0.0, "nonneg"),
        "k_w": (1e5, "nonneg"),
        "c_w": (1e3, "nonneg"),
        "mu": (0.0, "nonneg"),
        "v_s": (0.01, "pos"),  # m/s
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
        "segments": (None, "arm"),  # kind "waypoints": a CSV file or [[schedule.segments]] tables (`coopctl.task`)
    },
    "noise": {
        "sample_time": (0.01, "pos"),
        "sensor": (0.2, "nonneg"),
        "model": (1.0, "nonneg"),
        "arm": (0.0, "nonneg"),
    },
    "gains": {"M": (REQUIRED, "vec6"), "D": (REQUIRED, "vec6"), "K": (REQUIRED, "vec6")},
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
    plant: plants.Plant = dynamics.Plant()  # the physics backend (`coopctl.plants`)
    metrics: tuple = dataclasses.field(default=(), metadata=dict(static=True))  # ([metrics] settle s, w_motion) or ()
    task: str = dataclasses.field(default="", metadata=dict(static=True))  # a waypoints task's CSV file, or ""

    @property
    def n_arms(self) -> int:
        """The number of arms (grasp sites)."""
        return int(self.params.plant.grasp_pos.shape[0])


def resolve(name_or_path) -> Path:
    """A scenario file: an existing path, or the name of a bundled scene (`peel_off`)."""
    return files.find(name_or_path, SCENE_DIRS, "scenario", "scenario")


def _arm_values(pb, field, v, n, positive):
    """(N, 3) diagonals from a scalar, a 3-vector, or a list of N of those."""
    kind = "pos" if positive else "nonneg"
    if v is None:
        return None
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        x = number(pb, field, v, kind)
        return None if x is None else np.full((n, 3), x)
    if isinstance(v, list) and v and all(isinstance(x, list) for x in v):
        if len(v) != n:
            pb.add(field, f"expected one entry per arm ({n}), got {len(v)}")
            return None
        rows = [_arm_values(pb, f"{field}[{i}]", x, 1, positive) for i, x in enumerate(v)]
        return None if any(r is None for r in rows) else np.concatenate(rows)
    if isinstance(v, list) and len(v) == 3:
        x = vector(pb, field, v, 3, kind)
        return None if x is None else np.tile(x, (n, 1))
    pb.add(field, f"expected a number, a list of 3 numbers, or {n} such lists, got {v!r}")
    return None


def _f64(x, k: int = 1) -> tuple:
    """`x` (k,) or (N, k) in the model's tuple form of float64 arrays ((1,) or (N,)): NumPy, no folding."""
    x = np.asarray(x, np.float64)
    return tuple(x.reshape(-1, 1)) if x.ndim == 1 else tuple(x.T)


def _grasps(pb, geo, n: int) -> None:
    """Refuse coincident grasp sites and a numerically singular G G^T (`grasp.gram`)."""
    r0 = np.stack(quat.rotate(_f64(geo["quat0"]), _f64(geo["grasp_pos"])))  # (3, N), world
    if n >= 2:
        gaps = [np.linalg.norm(r0[:, i] - r0[:, j]) for i in range(n) for j in range(i)]
        gram = grasp.gram([tuple(r) for r in r0.T])
        if min(gaps) < 1e-6:
            pb.add("scene.grasps", "two grasp sites coincide: no two arms can hold the same point")
        elif np.linalg.cond(np.array([[np.asarray(x, np.float64) for x in row] for row in gram])) > 1e10:
            pb.add("scene.grasps", "the grasp matrix G G^T is numerically singular (condition > 1e10)")


def _tool_pose(geo, model: dynamics.Body):
    """The initial tool pose in {C} of body `model`, (pos (3,), quat (4,)): `rollout.tool_in_surface` in float64 NumPy."""
    surface = types.SimpleNamespace(surface_pos=_f64(geo["surface_pos"]), surface_quat=_f64(geo["surface_quat"]))
    body = model._replace(tool_pos=_f64(model.tool_pos), tool_quat=_f64(model.tool_quat))
    init = dynamics.ObjectState(_f64(geo["pos0"]), _f64(geo["quat0"]), _f64(np.zeros(6)))
    pos_c, quat_c, _, _ = rollout.tool_in_surface(surface, body, init)
    return np.concatenate(pos_c), np.concatenate(quat_c)


def _merged(path: Path, seen=()) -> tuple[dict, tuple]:
    """(The TOML document with its `extends` bases merged under it table by table, the files read)."""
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
    for sec, key in (("scene", "mjcf"), ("schedule", "segments")):  # files named relative to the base
        if isinstance(base.get(sec), dict) and isinstance(base[sec].get(key), str):
            base[sec][key] = str((base_path.parent / base[sec][key]).resolve())
    for sec, table in doc.items():
        if isinstance(table, dict) and isinstance(base.get(sec), dict):
            base[sec] = {**base[sec], **table}
        else:
            base[sec] = table
    return base, (str(path.resolve()), *read)


def _xml(pb, path: Path, name: str) -> Path:
    """The scene's MJCF file, resolved beside the scenario; raises if there is none."""
    try:
        xml = (path.parent / name).resolve()
    except (RuntimeError, OSError) as e:
        pb.add("scene.mjcf", f"cannot be resolved: {e}")
        raise pb.error() from None
    reason = files.unreadable(xml)
    if reason is not None:
        pb.add("scene.mjcf", f"{reason}: {xml}")
        raise pb.error()
    return xml


def _timing(pb, sim, nz, settle) -> None:
    """The noise sample time, the duration and the metrics' settle against sim.dt."""
    dt = sim["dt"]
    hold = nz["sample_time"] / dt
    if abs(hold - round(hold)) > 1e-6 * max(1.0, hold) or round(hold) < 1:
        pb.add("noise.sample_time", f"expected a whole multiple of sim.dt ({dt}), got {nz['sample_time']}")
    n = round(sim["duration"] / dt)
    if n < 1:
        pb.add("sim.duration", f"expected at least one step of sim.dt ({dt}), got {sim['duration']}")
    elif n > rollout.INT32_MAX:
        pb.add("sim.duration", f"{sim['duration']:g} s is {n:,} steps of sim.dt ({dt}); "
                               f"expected at most {rollout.INT32_MAX:,}")
    elif settle is not None and round(settle / dt) >= n:
        pb.add("metrics.settle", f"{settle:g} s rounds to {round(settle / dt):,} steps of sim.dt ({dt:g} s), and "
                                 f"sim.duration to {n:,}: expected a settle in [0, {sim['duration']:g}) s that leaves "
                                 "at least one step")


def _values(pb, doc, v, geo) -> dict:
    """The arms' (N, 3) diagonals {m, J, d, delta, k, kappa}, with every cross-field check."""
    n = len(geo["grasps"])
    arm = {}
    for key in SCHEMA["arms"]:
        arm[key] = _arm_values(pb, f"arms.{key}", doc["arms"][key], n, positive=key in ("m", "J"))
        if key in ("m", "J") and arm[key] is not None and mjcf.physical(arm[key], key == "J"):
            pb.add(f"arms.{key}", mjcf.physical(arm[key], key == "J"))
    _timing(pb, v["sim"], v["noise"], v["metrics"]["settle"] if "metrics" in doc else None)
    if v["environment"]["v_s"] < environment.MIN_SLIP:
        pb.add("environment.v_s", f"expected a friction smoothing speed >= {environment.MIN_SLIP:g} m/s, got "
                                  f"{v['environment']['v_s']:g}")
    hic.check_gains(pb, hic.Gains(*(v["gains"][k] for k in ("M", "D", "K"))))
    mdl = v["model"]
    if mdl["grasp_pos"] is not None and mdl["grasp_pos"].shape != (n, 3):
        pb.add("model.grasp_pos", f"expected {n} rows of [x, y, z], got {mdl['grasp_pos'].shape[0]}")
    if mdl["inertia"] is not None and not np.all(mdl["inertia"] > 0):
        pb.add("model.inertia", f"expected 3 positive principal moments, got {mdl['inertia'].tolist()}")
    elif mdl["inertia"] is not None and mjcf.physical(mdl["inertia"], inertia=True):
        pb.add("model.inertia", mjcf.physical(mdl["inertia"], inertia=True))
    if mdl["mass"] is not None and mjcf.physical(mdl["mass"]):
        pb.add("model.mass", mjcf.physical(mdl["mass"]))
    _grasps(pb, geo, n)
    return arm


def _segments(pb, sch, base: Path, quat_c, dt: float):
    """A waypoints task's `schedule.Segments` from the initial tool pose in {C}; none for the other kinds."""
    if sch["kind"] != "waypoints":
        if sch["segments"] is not None:
            pb.add("schedule.segments", f"segments are read for kind = \"waypoints\" only, got kind = {sch['kind']!r}")
        return task.empty()
    if sch["segments"] is None:
        pb.add("schedule.segments", "missing: kind \"waypoints\" needs a CSV file name or [[schedule.segments]] tables")
        return None
    return task.load(pb, sch["segments"], base, quat_c, dt)


def _params(pb, v, geo, arm, base: Path) -> rollout.Params | None:
    """The scenario's `rollout.Params` (float64 NumPy) from checked values (None where its task is bad)."""
    mdl, nz, sch = v["model"], v["noise"], v["schedule"]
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
    pos_c, quat_c = _tool_pose(geo, model)
    segments = _segments(pb, sch, base, quat_c, v["sim"]["dt"])
    if segments is None:
        return None
    waypoints = sch["kind"] == "waypoints"
    plan = schedule.Plan(
        pos=pos_c if waypoints else np.array([pos_c[0], sch["depth"], pos_c[2]]), quat=quat_c,
        selection=np.any(segments.selection > 0.5, 0).astype(float) if waypoints else sch["selection"],
        force=np.float64(sch["force"]), pass_length=np.float64(sch["pass_length"]),
        step=np.float64(sch["step"]), x_start=np.float64(pos_c[0]), wrench=sch["wrench"],
        tau_h=np.float64(sch["tau_h"]), segments=segments,
    )
    return rollout.Params(
        plant, model, arms, geo["gravity"], geo["surface_pos"], geo["surface_quat"],
        material, power, plan, init, np.zeros(6), np.zeros(3),
    )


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
    reqs = requirements.parse(doc.pop("requirements"), str(path)) if isinstance(doc, dict) and "requirements" in doc else ()
    v = check_fields(pb, doc, SCHEMA, REQUIRED_SECTIONS)
    if pb:
        raise pb.error()
    sc, sim = v["scene"], v["sim"]
    xml = _xml(pb, path, sc["mjcf"])
    geo = mjcf.read(pb, xml, sc)
    if pb:
        raise pb.error()
    arm = _values(pb, doc, v, geo)
    if pb:
        raise pb.error()
    params = _params(pb, v, geo, arm, path.parent)
    if pb:
        raise pb.error()
    if perturb is not None:
        params = _perturbed(pb, params, perturb, len(geo["grasps"]), sim["backend"])
    nz, env, sch = v["noise"], v["environment"], v["schedule"]
    cfg = rollout.Config(
        dt=sim["dt"], noise_sample_time=nz["sample_time"], environment=env["model"],
        schedule=sch["kind"], feedback=sim["feedback"], arm_law=sim["arm_law"], requirements=reqs,
    )
    to_np = lambda x: np.asarray(x, np.float64)
    gains = hic.Gains(*(v["gains"][k] for k in ("M", "D", "K")))
    sc = Scenario(
        jax.tree.map(to_np, params), hic.Gains(*map(to_np, gains)), cfg, float(sim["duration"]),
        name=path.stem, source=str(path), grasps=geo["grasps"], scene=str(xml), body=sc["object"], files=read,
        metrics=(float(v["metrics"]["settle"]), float(v["metrics"]["w_motion"])) if "metrics" in doc else (),
        task=task.csv_path(sch["segments"], path.parent) if sch["kind"] == "waypoints" else "",
    )
    return with_backend(sc, sim["backend"]) if sim["backend"] != "analytic" else sc


def _perturb_value(pb, name, v, n_arms: int, backend: str):
    """One `[perturb]` entry: (`uncertainty.Draw` of a constant, value of its shape), or None."""
    field = f"perturb.{name}"
    spec = v if isinstance(v, dict) else {"value": v}
    if name not in uncertainty.PARAMS:
        pb.add(field, f"unknown parameter; expected one of {sorted(uncertainty.PARAMS)}")
        return None
    if set(spec) - {"value", "apply"} or "value" not in spec:
        pb.add(field, "expected a value or {value = ..., apply = ...} (a scenario's perturbation is one sample)")
        return None
    p, shape, apply = uncertainty.PARAMS[name], uncertainty.shape_of(name, n_arms), spec.get("apply", "plant")
    if apply not in uncertainty.APPLY or (apply != "plant" and not p.model_too):
        pb.add(f"{field}.apply", f"expected {list(uncertainty.APPLY) if p.model_too else ['plant']}, got {apply!r}")
        return None
    try:
        x = np.asarray(spec["value"], np.float64)
        x = np.broadcast_to(x, shape) if x.shape in ((), shape[-1:], shape) else None
    except (ValueError, TypeError):
        x = None
    if x is None or not np.all(np.isfinite(x)):
        pb.add(f"{field}", f"expected finite numbers of shape {shape} (or one number, or a list along the last axis), "
                           f"got {spec['value']!r}")
        return None
    if (p.support == "pos" and not np.all(x > 0)) or (p.support == "nonneg" and not np.all(x >= 0)):
        pb.add(field, f"expected values {'> 0' if p.support == 'pos' else '>= 0'}, got {x.tolist()}")
        return None
    why = next((w for w in map(rollout.out_of_range, x.ravel().tolist()) if w), None)
    if why:
        pb.add(field, why)
        return None
    if backend != "analytic" and name in uncertainty.BODY_DRAWS:
        pb.add(field, f"the {backend} backend builds its bodies from the scene; use sim.backend = \"analytic\"")
        return None
    return uncertainty.Draw(name, "constant", ((0.0,),), apply), x


def _unphysical(params: rollout.Params) -> str | None:
    """Why perturbed params are no plant (a value beyond the dtype, a mass or inertia not `mjcf.physical`), or None."""
    big = float(np.finfo(rollout.float_dtype()).max)
    for where, x in jax.tree_util.tree_leaves_with_path(params):
        if not np.all(np.isfinite(x) & (np.abs(x) <= big)):
            return f"makes {jax.tree_util.keystr(where)} not finite in {np.dtype(rollout.float_dtype())}"
    for side in ("plant", "model"):
        b = getattr(params, side)
        why = mjcf.physical(b.mass) or mjcf.physical(np.linalg.eigvalsh(b.inertia), inertia=True)
        if why:
            return f"gives the {side}'s object {why}"
    m = np.diagonal(params.arms.M, axis1=-2, axis2=-1)
    why = mjcf.physical(m[:, :3]) or mjcf.physical(m[:, 3:], inertia=True)
    return f"gives an arm's M_i {why}" if why else None


def _perturbed(pb, params, table, n_arms: int, backend: str):
    """Params with a `[perturb]` table (one study sample, what `coopctl falsify` writes) applied."""
    if not isinstance(table, dict):
        pb.add("perturb", "expected a table of name = value")
        raise pb.error()
    entries = {name: _perturb_value(pb, name, v, n_arms, backend) for name, v in table.items()}
    if pb:
        raise pb.error()
    draws, values = tuple(d for d, _ in entries.values()), {name: x for name, (_, x) in entries.items()}
    out = _apply(params, values, draws)
    why = _unphysical(out)  # in the run's dtype
    if why:  # name the values that do it alone, else all of them
        for name, (d, x) in entries.items():
            alone = _unphysical(_apply(params, {name: x}, (d,)))
            if alone:
                pb.add(f"perturb.{name}", alone)
        if not pb:
            pb.add("perturb", f"these values together {why}")
        raise pb.error()
    return out


def _apply(params, values: dict, draws: tuple):
    """`uncertainty.perturb` in float64, like the rest of a scenario's parameters."""
    with jax.enable_x64(True):
        out = uncertainty.perturb(jax.tree.map(jax.numpy.asarray, params), values, draws)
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
        model = mjxplant.build(p.plant, p.arms, p.gravity, sc.config.dt)
        plant = mjxplant.Plant(model, float(model.opt.timestep))
    return dataclasses.replace(sc, plant=plant)


def default_gains(scenario: Scenario) -> hic.Gains:
    """The scenario's target impedance gains: diagonals (6,) of M_t, D_t, K_t in {C}."""
    return scenario.gains
