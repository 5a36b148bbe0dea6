"""Result files written atomically: a temporary name in the target folder, then a rename."""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from pathlib import Path

import numpy as np


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic(path, mode="wb"):
    """Open a temporary file beside `path`; on success rename it to `path`, else remove it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, mode) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def save_npz(path, arrays: dict) -> None:
    """np.savez to `path` atomically (the name is kept as given)."""
    with atomic(path) as f:
        np.savez(f, **{k: np.asarray(v) for k, v in arrays.items()})


def save_json(path, obj) -> None:
    """JSON to `path` atomically."""
    with atomic(path, "w") as f:
        json.dump(obj, f, indent=2, sort_keys=True)
        f.write("\n")


def sha256(path) -> str:
    """Hex SHA-256 of a file's bytes."""
    import hashlib

    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def provenance(scenario=None) -> dict:
    """Where a result came from: versions, device, command line, the scenario and scene (MJCF) files and their SHA-256."""
    import platform
    import sys
    import time

    import jax
    import mujoco

    import coopctl

    dev = jax.devices()[0]
    out = {"coopctl": coopctl.__version__, "jax": jax.__version__, "mujoco": mujoco.__version__,
           "python": platform.python_version(), "device": f"{dev.platform}: {getattr(dev, 'device_kind', '')}",
           "devices": jax.device_count(), "processes": jax.process_count(), "command": sys.argv,
           "x64": bool(jax.config.jax_enable_x64), "written": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
    if scenario is not None:
        out["scenario"] = scenario.source
        out["backend"] = scenario.config.backend
        out["scene"] = getattr(scenario, "scene", "")
        for key, path in (("scenario_sha256", scenario.source), ("scene_sha256", out["scene"])):
            try:
                out[key] = sha256(path) if path else None
            except OSError:
                out[key] = None
    return out
