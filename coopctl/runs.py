"""The run layer: the one place where simulate, sweep, tune and Monte Carlo keep chunks and
checkpoints, resume, and lock their output.

- A run's identity is a flat dict of everything that determines its bits: the SHA-256 of every
  input file (the scenario and what it extends, the MJCF and the files it names, the study, the
  gains, the recipe), every setting, the dtype, the JAX platform and the coopctl, JAX and MuJoCo
  versions. Its fingerprint is the SHA-256 of that dict.
- The run's state lives in `.coopctl/<command>[/<file>]/` inside its output folder: `run.json`
  (the identity and the resolved input paths), `lock` (held while the run lives, so a second run
  on the same output is refused) and the chunks, each an npz carrying the fingerprint and a
  checksum of its arrays. `--resume` goes on only when the identity matches; a damaged chunk is
  recomputed.
- Work is estimated before it starts (`check_work`) and refused past `Limits`.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import math
import os
import re
import zipfile
from pathlib import Path
from typing import NamedTuple

import numpy as np

from coopctl import files
from coopctl.errors import ConfigError

GIB = 1 << 30
MAX_SAMPLES = 2**31 - 1


class Limits(NamedTuple):
    """The most work a command may start: sample-steps, resident memory (bytes), disk (bytes)."""

    sample_steps: float = 1e11
    memory: float = 8 * GIB
    disk: float = 4 * GIB


def default_limits() -> Limits:
    """`Limits` with the memory limit at half of this machine's memory (at most 64 GiB)."""
    try:
        ram = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        ram = 16 * GIB
    return Limits(memory=min(0.5 * ram, 64 * GIB))


def _size(x: float) -> str:
    return f"{x / GIB:.3g} GiB" if x >= GIB / 10 else f"{x / (1 << 20):.3g} MiB"


def check_work(limits: Limits, what: str, *, sample_steps: float, memory: float = 0.0, disk: float = 0.0) -> str:
    """Refuse work past `limits` with its estimate; else the estimate, for the terminal."""
    est = f"{sample_steps:,.0f} sample-steps, about {_size(memory)} of memory and {_size(disk)} of disk"
    over = [(n, v, lim, flag) for n, v, lim, flag in (
        ("sample-steps", sample_steps, limits.sample_steps, "--max-steps"),
        ("memory", memory, limits.memory, "--max-memory"), ("disk", disk, limits.disk, "--max-disk"))
        if v > lim]
    if over:
        n, v, lim, flag = over[0]
        shown = (lambda x: f"{x:,.0f}") if n == "sample-steps" else _size
        raise ConfigError([(what, n, f"this run needs {est}: {n} {shown(v)} is over the limit of {shown(lim)}; "
                                     f"raise it deliberately with `coopctl {flag} ...` or shorten the run")])
    return est


def versions() -> dict:
    """What the bits depend on beyond the inputs: versions, dtype and JAX platform."""
    import jax
    import jaxlib
    import mujoco

    import coopctl
    from coopctl import rollout

    return {"coopctl": coopctl.__version__, "jax": jax.__version__, "jaxlib": jaxlib.__version__,
            "mujoco": mujoco.__version__, "dtype": str(np.dtype(rollout.float_dtype())), "platform": jax.default_backend()}


_FILE_ATTR = re.compile(rb'\bfile\s*=\s*"([^"]+)"')


def mjcf_files(mjcf) -> list[Path]:
    """The MJCF and every existing file it names in a `file="..."` attribute (includes, meshes), recursively."""
    seen, todo = [], [Path(mjcf).resolve()]
    while todo:
        p = todo.pop()
        if p in seen or not p.is_file():
            continue
        seen.append(p)
        if p.suffix.lower() == ".xml":
            try:
                text = p.read_bytes()
            except OSError:
                continue
            todo += [(p.parent / m.decode(errors="replace")).resolve() for m in _FILE_ATTR.findall(text)]
    return seen


def scenario_files(sc) -> dict:
    """{role: path} of every file a loaded scenario was built from."""
    out = {f"scenario[{i}]" if i else "scenario": p for i, p in enumerate(sc.files or (sc.source,))}
    out |= {f"mjcf[{i}]" if i else "mjcf": p for i, p in enumerate(mjcf_files(sc.scene) if sc.scene else [])}
    return out


def _plain(v):
    """A JSON-stable form of a setting."""
    return json.loads(json.dumps(v, default=lambda x: np.asarray(x).tolist(), sort_keys=True))


def array_digest(*arrays) -> str:
    """SHA-256 of arrays' dtypes, shapes and bytes."""
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def identity(command: str, *, inputs: dict, settings: dict, arrays: dict | None = None) -> dict:
    """The identity of a run: {name: value or SHA-256}, flat, JSON-stable."""
    out = {"command": command} | versions()
    for role, path in inputs.items():
        if path is not None:
            try:
                out[f"file {role}"] = files.sha256(path)
            except OSError as e:
                raise ConfigError([(str(path), role, f"cannot be read: {e.strerror}")]) from None
    out |= {f"setting {k}": _plain(v) for k, v in settings.items()}
    out |= {f"array {k}": array_digest(*(v if isinstance(v, (list, tuple)) else [v])) for k, v in (arrays or {}).items()}
    return out


def fingerprint(ident: dict) -> str:
    return hashlib.sha256(json.dumps(ident, sort_keys=True).encode()).hexdigest()


def differences(old: dict, new: dict) -> list[str]:
    """What changed between two identities, for a person."""
    out = []
    for k in sorted(set(old) | set(new)):
        a, b = old.get(k), new.get(k)
        if a == b:
            continue
        if k.startswith(("file ", "array ")):
            out.append(f"{k} (contents changed)")
        else:
            out.append(f"{k} ({json.dumps(a)} -> {json.dumps(b)})")
    return out


def check_outputs(targets, inputs: dict, field: str = "--out") -> None:
    """Refuse outputs that are, or would replace, an input, or that would replace a file coopctl did not make."""
    for t in targets:
        hit = files.is_input(t, inputs.values())
        if hit:
            raise ConfigError([(str(t), field, f"would replace an input of this run ({hit}); choose another output")])
    for t in targets:
        files.check_target(t, field)


def _digest_arrays(arrays: dict) -> str:
    h = hashlib.sha256()
    for k in sorted(arrays):
        a = np.ascontiguousarray(arrays[k])
        h.update(k.encode() + f"{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


class Run:
    """One command's run on its output: its identity, a lock, and chunks that prove they belong to it.

    Use `Run.open(...)` as a context manager; the lock is released when it closes (or the process dies).
    """

    def __init__(self, state: Path, ident: dict, inputs: dict, lock, resumed: bool):
        self.state, self.identity, self.inputs, self._lock = state, ident, inputs, lock
        self.fingerprint = fingerprint(ident)
        self.resumed = resumed
        self.damaged: list[str] = []

    @classmethod
    def open(cls, out: Path, state: Path, ident: dict, inputs: dict, *, resume: bool, targets=(), field="--out"):
        """Take `state` (a folder under `out`'s `.coopctl`) for this run: refuse outputs that would replace
        an input or a file coopctl did not make, refuse an output in use, and (resume) a run of another
        identity; a fresh run clears the chunks of the last one."""
        hit = files.is_input(out, inputs.values())
        if hit:
            raise ConfigError([(str(out), field, f"is an input of this run ({hit}); choose another output")])
        check_outputs(targets, inputs, field)
        files.mkdir(state, field)
        lock = open(state / "lock", "a+")
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            lock.seek(0)
            who = lock.read().strip() or "?"
            lock.close()
            raise ConfigError([(str(out), field, f"is in use by another coopctl run (pid {who}); wait for it or "
                                                 "choose another output")]) from None
        lock.seek(0)
        lock.truncate()
        lock.write(str(os.getpid()))
        lock.flush()
        run_json = state / "run.json"
        inputs_doc = {k: str(Path(v).resolve()) for k, v in inputs.items() if v is not None}
        try:
            if resume:
                try:
                    old = json.loads(run_json.read_text())["identity"]
                    if not isinstance(old, dict):
                        raise TypeError
                except (OSError, ValueError, KeyError, TypeError):
                    raise ConfigError([(str(out), "--resume", "no interrupted run of this command to resume here")]) from None
                diff = differences(old, ident)
                if diff:
                    raise ConfigError([(str(out), "--resume", "the run saved here differs from this one in: " + "; ".join(diff)
                                        + " (run without --resume to start afresh)")])
            else:
                for t in targets:  # the last run's results: coopctl's own (checked above), so never mixed with this one's
                    files.remove(t)
                for f in state.iterdir():
                    if f.name.startswith(("chunk_", "checkpoint")) or f.name.endswith(".tmp"):
                        f.unlink()
                files.save_json(run_json, {"identity": ident, "fingerprint": fingerprint(ident), "inputs": inputs_doc})
        except BaseException:
            lock.close()
            raise
        for f in state.glob(".*.tmp"):  # temporary files of a killed run
            f.unlink(missing_ok=True)
        return cls(state, ident, inputs_doc, lock, resume)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False

    def close(self) -> None:
        if self._lock is not None:
            self._lock.close()
            self._lock = None

    def save(self, name: str, arrays: dict) -> None:
        """Save a chunk (or checkpoint) with this run's fingerprint and a checksum of its arrays."""
        arrays = {k: np.asarray(v) for k, v in arrays.items()}
        files.save_npz(self.state / f"{name}.npz",
                       arrays | {"_run": np.asarray(self.fingerprint), "_sha256": np.asarray(_digest_arrays(arrays))})

    def load(self, name: str, keys=()) -> dict | None:
        """A saved chunk's arrays, or None when there is none, or it is damaged or not this run's
        (then it is deleted and named in `damaged`)."""
        path = self.state / f"{name}.npz"
        if not path.is_file():
            return None
        try:
            with np.load(path, allow_pickle=False) as z:
                ok = str(z["_run"]) == self.fingerprint  # before any data is read
                arrays = {k: z[k] for k in z.files if k not in ("_run", "_sha256")} if ok else {}
                ok = ok and str(z["_sha256"]) == _digest_arrays(arrays) and all(k in arrays for k in keys)
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
            ok = False
        if not ok:
            self.damaged.append(path.name)
            path.unlink(missing_ok=True)
            return None
        return arrays

    def discard(self, name: str) -> None:
        (self.state / f"{name}.npz").unlink(missing_ok=True)

    def clear(self) -> None:
        """Delete this run's chunks (its result is written)."""
        for f in self.state.glob("chunk_*.npz"):
            f.unlink()


def folder_run(out, command: str, ident: dict, inputs: dict, *, resume: bool, targets=()) -> Run:
    """`Run.open` for a command whose output is a folder (sweep, tune, montecarlo)."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ConfigError([(str(out), "--out", "is a file; expected a folder")])
    return Run.open(out, out / files.MARK / command, ident, inputs, resume=resume,
                    targets=[out / t for t in targets])


def file_run(out, command: str, ident: dict, inputs: dict, *, resume: bool, targets=()) -> Run:
    """`Run.open` for a command whose output is one file (simulate's npz), with other targets beside it."""
    out = Path(out)
    return Run.open(out, out.parent / files.MARK / command / out.name[:200], ident, inputs, resume=resume,
                    targets=[out, *targets])


def bounded_count(v, field: str, where: str, hi: int) -> int:
    """A whole number read from a file, in [0, hi]."""
    if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= hi:
        raise ConfigError([(where, field, f"expected a whole number in [0, {hi:,}], got {v!r}")])
    return v


def finite_in(dtype, value: float) -> bool:
    """Whether `value` stays finite when cast to `dtype`."""
    with np.errstate(over="ignore"):
        return bool(math.isfinite(float(value)) and np.isfinite(np.asarray(value, dtype)))
