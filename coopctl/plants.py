"""The plant backend protocol: what `rollout.step` asks of the physics that moves the object.

A plant is chosen once, when a scenario is loaded (`scenario.with_backend`), and passed to the
jitted entry points as a pytree argument (its static fields and class fix the program); it is
never chosen inside the traced step. Three implement it: `dynamics.Plant` (the
analytic solve), `mjxplant.Plant` (MuJoCo MJX steps the object and the arm inertias) and
`arms.Plant` (MJX steps the scene's articulated arms). A MuJoCo plant is built from the
scenario's `sim.dt` and gravity (`Params.gravity`) and keeps the step it was built for
(`same_step` refuses another).
"""

from __future__ import annotations

import math
from typing import Protocol, runtime_checkable

from coopctl import dynamics


@runtime_checkable
class Plant(Protocol):
    """A physics backend. Tuple form throughout (`coopctl.linalg`).

    - `name`: "analytic", "mjx" or "arms" (the scenario's `sim.backend`).
    - `init(params, obj, dtype)`: the backend's own state at object state `obj` (arrays):
      `()`, an `mjx.Data`, or the arms' (qpos, qvel, h_meas).
    - `step(params, state, obj, targets, h_env, h_obj, h_arm, dt)`: one step of `dt` seconds
      from the object state `obj` under the arm references `targets` (`dynamics.ArmTargets`),
      the environment wrench `h_env` (6, world, at the tool point), the object disturbance
      `h_obj` (6) and the arm disturbances `h_arm` (N x 6) (None with noise off). Returns
      `dynamics.Step`.
    """

    name: str

    def init(self, params, obj, dtype): ...

    def step(self, params, state, obj, targets, h_env, h_obj, h_arm, dt) -> dynamics.Step: ...


def same_step(built: float, dt: float) -> None:
    """Raise ValueError unless a MuJoCo plant built for a step of `built` s is stepped by `dt`
    (static), up to the float32 rounding of an MJX model's timestep."""
    if not math.isclose(float(built), float(dt), rel_tol=2.0 ** -23):
        raise ValueError(f"the plant's MuJoCo model steps {built!r} s, the scenario's sim.dt is {dt!r} s: "
                         "build the backend from the scenario (scenario.with_backend)")
