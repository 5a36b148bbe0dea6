"""The run layer: the one place where simulate, sweep, tune and Monte Carlo keep chunks and
checkpoints, resume, and lock their output.

- A run's identity is a flat dict of everything that determines its bits: the SHA-256 of every
  input file (the scenario and what it extends, the MJCF and the files it names, the study, the
  gains, the recipe), every setting, the dtype, the JAX platform, the coopctl, JAX and MuJoCo
  versions and the SHA-256 of coopctl's own source. Its fingerprint is the SHA-256 of that dict.
- The run's state lives in `.coopctl/<command>[/<file>]/` inside its output folder: `run.json`
  (the identity and the resolved input paths), `lock` (held while the run lives, so a second run
  on the same output is refused) and the chunks, each an npz carrying the fingerprint and a
  checksum of its arrays. `--resume` goes on only when the identity matches; a damaged chunk is
  recomputed.
- Work is estimated before it starts and refused past the limits (`work.check`).
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import re
import zipfile
from pathlib import Path

import numpy as np

from coopctl import files
from coopctl.errors import ConfigError

def source() -> str:
    """SHA-256 of coopctl's own modules (their names and bytes): the version number alone does
    not change when the code does, and a resumed run must go on with the code that began it."""
    root = Path(__file__).parent
    digests = {f.relative_to(root).as_posix(): files.sha256(f) for f in root.rglob("*.py")}
    return hashlib.sha256(json.dumps(digests, sort_keys=True).encode()).hexdigest()


def versions() -> dict:
    """What the bits depend on beyond the inputs: versions (and the source), dtype and JAX platform."""
    import jax
    import jaxlib
    import mujoco

    from coopctl.version import __version__
    from coopctl import rollout

    return {"coopctl": __version__, "source": source(), "jax": jax.__version__, "jaxlib": jaxlib.__version__,
            "mujoco": mujoco.__version__, "dtype": str(np.dtype(rollout.float_dtype())), "platform": jax.default_backend(),
            "device_kind": jax.devices()[0].device_kind,
            "threefry_partitionable": bool(jax.config.jax_threefry_partitionable),
            "matmul_precision": str(jax.config.jax_default_matmul_precision)}


_FILE_ATTR = re.compile(rb'\bfile\s*=\s*["\']([^"\']+)["\']')
_DIR_ATTR = re.compile(rb'\b(meshdir|texturedir|assetdir)\s*=\s*["\']([^"\']+)["\']')


def mjcf_files(mjcf) -> list[Path]:
    """The MJCF and every existing file it names in a `file="..."` attribute (includes, meshes,
    textures: beside the including file, or under the main file's compiler meshdir, texturedir or
    assetdir), recursively."""
    main = Path(mjcf).resolve()
    try:
        dirs = {main.parent / d.decode(errors="replace") for _, d in _DIR_ATTR.findall(main.read_bytes())}
    except OSError:
        dirs = set()
    seen, todo = [], [main]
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
            for m in _FILE_ATTR.findall(text):
                name = m.decode(errors="replace")
                todo += [(base / name).resolve() for base in (p.parent, main.parent, *dirs)]
    return seen


def scenario_files(sc) -> dict:
    """{role: path} of every file a loaded scenario was built from."""
    out = {f"scenario[{i}]" if i else "scenario": p for i, p in enumerate(sc.files or (sc.source,))}
    out |= {f"mjcf[{i}]" if i else "mjcf": p for i, p in enumerate(mjcf_files(sc.scene) if sc.scene else [])}
    return out | ({"task": sc.task} if sc.task else {})


def _plain(v):
    """A JSON-stable form of a setting."""
    return json.loads(json.dumps(v, default=lambda x: np.asarray(x).tolist(), sort_keys=True))


def array_digest(*arrays) -> str:
    """SHA-256 of arrays' dtypes, shapes and bytes, in order."""
    return _digest({f"{i:06d}": a for i, a in enumerate(arrays)})


def identity(command: str, *, inputs: dict, settings: dict, arrays: dict | None = None) -> dict:
    """The identity of a run: {name: value or SHA-256}, flat, JSON-stable."""
    out = {"command": command} | versions()
    for role, path in inputs.items():
        if path is not None:
            files.check_readable(path, role)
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
    """Refuse outputs that are, or would replace, an input, that lie in coopctl's bookkeeping, or
    that would replace a file coopctl did not make."""
    for t in targets:
        hit = files.is_input(t, inputs.values())
        if hit:
            raise ConfigError([(str(t), field, f"would replace an input of this run ({hit}); choose another output")])
        if files.in_mark(t):
            raise ConfigError([(str(t), field, f"lies inside a {files.MARK} folder, coopctl's own bookkeeping")])
    for t in targets:
        files.check_target(t, field)


def _digest(arrays: dict, name: str = "") -> str:
    """SHA-256 of `name` and named arrays (names, dtypes, shapes, bytes)."""
    h = hashlib.sha256(name.encode())
    for k in sorted(arrays):
        a = np.ascontiguousarray(arrays[k])
        h.update(k.encode() + f"{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _lock(folder: Path, out: Path, field: str):
    """An exclusive lock on an output folder (its `.coopctl/lock`), held until the file closes."""
    files.mkdir(folder / files.MARK, field)
    f = open(folder / files.MARK / "lock", "a+")
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        f.seek(0)
        who = f.read().strip() or "?"
        f.close()
        raise ConfigError([(str(out), field, f"{folder} is in use by another coopctl run (pid {who}); wait for it or "
                                             "choose another output")]) from None
    f.seek(0)
    f.truncate()
    f.write(str(os.getpid()))
    f.flush()
    return f


class Run:
    """One command's run on its output: its identity, locks on the folders it writes, and chunks
    that prove they belong to it. Use `Run.open(...)` as a context manager; the locks are released
    when it closes (or the process dies)."""

    def __init__(self, state: Path, ident: dict, inputs: dict, locks=()):
        self.state, self.identity, self.inputs, self._locks = state, ident, inputs, list(locks)
        self.fingerprint = fingerprint(ident)
        self.damaged: list[str] = []

    @classmethod
    def open(cls, out: Path, command: str, state: Path, ident: dict, inputs: dict, *, resume: bool, targets=(),
             folders=(), field="--out"):
        """Take `state` (a folder under a `.coopctl`) for this run: refuse outputs that would replace an
        input or a file coopctl did not make, refuse output `folders` in use by another run or holding another
        command's results, and (resume) a run of another identity; a fresh run removes all the last
        run saved (chunks, checkpoints), and its `targets` once it ends whole (`finish`)."""
        hit = files.is_input(out, inputs.values())
        if hit:
            raise ConfigError([(str(out), field, f"is an input of this run ({hit}); choose another output")])
        check_outputs(targets, inputs, field)
        locks = []
        try:
            for folder in dict.fromkeys(Path(f).resolve() for f in folders):
                locks.append(_lock(folder, out, field))
                other = {p.relative_to(folder / files.MARK).parts[0] for p in (folder / files.MARK).rglob("run.json")}
                other.discard(command)
                if other:
                    raise ConfigError([(str(out), field, f"{folder} holds the results of a coopctl {min(other)} run; "
                                                         "choose another folder")])
            files.mkdir(state, field)
            run_json = state / "run.json"
            inputs_doc = {k: str(Path(v).resolve()) for k, v in inputs.items() if v is not None}
            if resume:
                try:
                    doc = json.loads(run_json.read_text())
                    old = doc["identity"]
                    if not isinstance(old, dict):
                        raise TypeError
                    stale = {Path(t): tuple(v) for t, v in doc.get("stale", {}).items()
                             if isinstance(v, list) and len(v) == 3 and Path(t) in map(Path, targets)}
                except (OSError, ValueError, KeyError, TypeError):
                    raise ConfigError([(str(out), "--resume", "no interrupted run of this command to resume here")]) from None
                diff = differences(old, ident)
                if diff:
                    raise ConfigError([(str(out), "--resume", "the run saved here differs from this one in: " + "; ".join(diff)
                                        + " (run without --resume to start afresh)")])
            else:  # the last run's results (coopctl's own, checked above) stay until this run has replaced them
                stale = {Path(t): _inode(t) for t in targets if files.owned(t)}
                for f in state.glob("*.npz"):  # all the last run saved: chunks, checkpoints, a stage's state
                    f.unlink()
                files.save_json(run_json, {"identity": ident, "fingerprint": fingerprint(ident), "inputs": inputs_doc,
                                           "stale": {str(t): list(v) for t, v in stale.items()}})
            for f in state.glob(".*.tmp"):  # temporary files of a killed run
                f.unlink(missing_ok=True)
        except BaseException:
            for f in locks:
                f.close()
            raise
        run = cls(state, ident, inputs_doc, locks)
        run._stale = stale  # the last fresh run's predecessor's results, kept across its resumes in run.json
        return run

    def __enter__(self):
        return self

    def __exit__(self, kind, *exc):
        if kind is None:
            self.finish()
        self.close()
        return False

    def finish(self) -> None:
        """The run ended whole: remove the last run's results that this one did not write anew (a
        result is never mixed with an older run's, nor lost to an interrupted one)."""
        for t, ino in getattr(self, "_stale", {}).items():
            if _inode(t) == ino:
                files.remove(t)
        self._stale = {}

    def close(self) -> None:
        for f in self._locks:
            f.close()
        self._locks = []

    def save(self, name: str, arrays: dict) -> None:
        """Save a chunk (or checkpoint) with this run's fingerprint and a checksum of its arrays."""
        arrays = {k: np.asarray(v) for k, v in arrays.items()}
        files.save_npz(self.state / f"{name}.npz",  # the checksum covers the name: a chunk moved to another place is foreign
                       arrays | {"_run": np.asarray(self.fingerprint), "_sha256": np.asarray(_digest(arrays, name))})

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
                ok = ok and str(z["_sha256"]) == _digest(arrays, name) and all(k in arrays for k in keys)
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
            ok = False
        if not ok:
            self.damaged.append(path.name)
            path.unlink(missing_ok=True)
            return None
        return arrays

    def load_prefix(self, keys=()) -> list[dict]:
        """The chunks `chunk_00000`, `chunk_00001`, ... up to the first missing or damaged one; the
        chunks after it are deleted (a run that goes on in order recomputes them)."""
        out = []
        while (z := self.load(f"chunk_{len(out):05d}", keys)) is not None:
            out.append(z)
        _clear(self.state, keep=len(out))
        return out

    def clear(self) -> None:
        """Delete this run's chunks (its result is written)."""
        _clear(self.state)


def _inode(path) -> tuple | None:
    """(device, inode, mtime) of `path`, None where there is none: a file written anew has another."""
    try:
        st = os.stat(path)
    except OSError:
        return None
    return st.st_dev, st.st_ino, st.st_mtime_ns


def _clear(state: Path, keep: int = 0) -> None:
    """Delete the chunks in `state` from `chunk_{keep:05d}` on."""
    for f in state.glob("chunk_*.npz"):
        if not f.stem[6:].isdigit() or int(f.stem[6:]) >= keep:
            f.unlink()


def folder_run(out, command: str, ident: dict, inputs: dict, *, resume: bool, targets=(), folders=()) -> Run:
    """`Run.open` for a command whose output is a folder (sweep, tune, montecarlo): it locks the
    folder and its subfolders `folders` (relative names) that the run writes into."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ConfigError([(str(out), "--out", "is a file; expected a folder")])
    if files.in_mark(out):
        raise ConfigError([(str(out), "--out", f"lies inside a {files.MARK} folder, coopctl's own bookkeeping")])
    return Run.open(out, command, out / files.MARK / command, ident, inputs, resume=resume,
                    targets=[out / t for t in targets], folders=[files.mkdir(out), *(files.mkdir(out / f) for f in folders)])


def file_run(out, command: str, ident: dict, inputs: dict, *, resume: bool, targets=(), folders=()) -> Run:
    """`Run.open` for a command whose output is one file (simulate's npz), with other targets beside it
    or in `folders`: it locks the npz's folder and those."""
    out = Path(out)
    check_outputs([out], inputs)
    name = out.name if len(os.fsencode(out.name)) <= 200 else f"{out.name[:120]}-{hashlib.sha256(os.fsencode(out.name)).hexdigest()[:16]}"
    return Run.open(out, command, out.parent / files.MARK / command / name, ident, inputs, resume=resume,
                    targets=[out, *targets], folders=[files.mkdir(out.parent), *map(files.mkdir, folders)])
