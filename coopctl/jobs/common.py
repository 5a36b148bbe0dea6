"""What every job shares: loading a scenario on a backend, choosing and naming the driver, renaming
a field in a refusal, the output folder's default."""

from __future__ import annotations

from pathlib import Path

from coopctl.errors import ConfigError


def load(name, backend: str | None = None):
    """A scenario (a TOML path or a bundled name) on `backend` (None: the scenario's)."""
    from coopctl import scenario as scn

    sc = scn.load_scenario(name)
    return scn.with_backend(sc, backend) if backend and backend != sc.config.backend else sc


def driver(sc, impl: str, progress, needs: str = "", grad: str = "reverse") -> str:
    """The driver a job runs (`kernel.driver` of `impl`), said on `progress`."""
    import jax

    from coopctl import kernel, policy

    chosen, why = kernel.driver(impl, sc.config.backend, grad, needs)
    dev = jax.devices()[0]
    progress.note(f"driver: {chosen} on {dev.platform} ({getattr(dev, 'device_kind', dev.platform)})"
                  + (f"; Pallas cannot run {why}" if why and policy.gpu() else ""))
    return chosen


def renamed(e: ConfigError, old: str, new: str) -> ConfigError:
    """`e` with the field `old` named `new` (a loader's default flag, where another option gave the file)."""
    return ConfigError([(f, new if k == old else k, m) for f, k, m in e.problems])


def out_folder(out, sc, command: str) -> Path:
    """`out`, or runs/SCENARIO/COMMAND."""
    return Path(out or Path("runs") / sc.name / command)


def bounds_text() -> str:
    """The divergence bounds, for a person."""
    from coopctl import loss

    return f"the documented bounds ({loss.BOUND_POS:g} m from its start, or {loss.BOUND_SPEED:g} m/s or rad/s)"
