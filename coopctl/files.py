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
