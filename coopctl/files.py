"""Result files: written atomically (a temporary name in the target folder, then a rename), each
one recorded with its SHA-256 in its folder's manifest (`.coopctl/files.json`), and never put
over a file that the manifest does not show coopctl wrote, unchanged since.

Reads are bounded too: `read_bytes` refuses a file larger than it may be, `npz_shapes` reads an
npz's array headers without its data.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import hashlib
import json
import math
import os
import stat
import tempfile
import zipfile
from pathlib import Path

import numpy as np

from coopctl.errors import ConfigError

MARK = ".coopctl"  # the folder of coopctl's own bookkeeping inside any folder it writes to
NAME_MAX = 255  # bytes in a file name (temporary names keep at most 200 bytes of it)
TEXT_LIMIT = 1 << 20  # the most bytes a TOML, JSON or CSV input may have


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def sha256(path) -> str:
    """Hex SHA-256 of a file's bytes (read in blocks)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def in_mark(path: Path) -> bool:
    """Whether `path` lies inside a `.coopctl` bookkeeping folder (coopctl's by construction)."""
    return MARK in Path(path).parts


def _manifest(folder: Path) -> dict:
    try:
        doc = json.loads((folder / MARK / "files.json").read_text())
        return doc["files"] if isinstance(doc.get("files"), dict) else {}
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return {}


@contextlib.contextmanager
def _folder_lock(folder: Path):
    """An exclusive lock on a folder's manifest while it is read and rewritten."""
    (folder / MARK).mkdir(exist_ok=True)
    with open(folder / MARK / "files.lock", "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def _record(folder: Path, name: str, digest: str | None) -> None:
    files = _manifest(folder)
    if digest is None:
        files.pop(name, None)
    else:
        files[name] = digest
    fd, tmp = tempfile.mkstemp(prefix=".files.", suffix=".tmp", dir=folder / MARK)
    with os.fdopen(fd, "w") as f:
        json.dump({"written_by": "coopctl", "files": files}, f, indent=1, sort_keys=True)
    os.replace(tmp, folder / MARK / "files.json")


def owned(path) -> bool:
    """Whether coopctl wrote `path` (its folder's manifest lists it) and it is unchanged since."""
    path = Path(path)
    if in_mark(path):
        return path.is_file()
    want = _manifest(path.parent).get(path.name)
    try:
        return want is not None and path.is_file() and not path.is_symlink() and sha256(path) == want
    except OSError:
        return False


def check_target(path, field: str = "--out") -> None:
    """Refuse, before any work, a path that coopctl could not write or must not replace."""
    path = Path(path)
    try:
        str(path).encode("utf-8")
    except UnicodeEncodeError:
        raise ConfigError([(ascii(str(path)), field, "is not valid UTF-8: coopctl writes only names it can print and record")]) from None
    if len(path.name.encode()) > NAME_MAX:
        raise ConfigError([(str(path)[:80] + "...", field, f"the file name is too long ({len(path.name.encode())} bytes; "
                                                           f"at most {NAME_MAX})")])
    for parent in path.parents:
        if parent.exists() or parent.is_symlink():
            if not parent.is_dir():
                raise ConfigError([(str(path), field, f"{parent} is not a folder")])
            if not os.access(parent, os.W_OK | os.X_OK) and parent == path.parent:
                raise ConfigError([(str(path), field, f"{parent} is not writable")])
            break
    if path.is_symlink() or path.exists():
        if path.is_dir():
            raise ConfigError([(str(path), field, "is a folder; expected a file name")])
        if not owned(path):
            raise ConfigError([(str(path), field, "exists and was not written by coopctl (or was changed since): "
                                                  "move it away or choose another name")])


def mkdir(folder, field: str = "--out") -> Path:
    """Create a folder (and its parents) or refuse with the reason."""
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ConfigError([(str(folder), field, f"cannot be created as a folder: {e.strerror}")]) from None
    return folder


@contextlib.contextmanager
def atomic(path, mode="wb"):
    """Open a temporary file beside `path`; on success rename it to `path` and record it in the
    folder's manifest, else remove it. Refuses to replace a file coopctl did not write."""
    path = Path(path)
    check_target(path, "output")
    mkdir(path.parent, "output")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name.encode()[:200].decode(errors='ignore')}.", suffix=".tmp",
                               dir=path.parent)
    try:
        with os.fdopen(fd, mode) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_umask())
        if in_mark(path):
            os.replace(tmp, path)
        else:
            digest = sha256(tmp)
            with _folder_lock(path.parent):
                check_target(path, "output")  # another process may have put something there meanwhile
                os.replace(tmp, path)
                _record(path.parent, path.name, digest)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def remove(path) -> bool:
    """Delete `path` if coopctl wrote it and it is unchanged (and drop it from the manifest)."""
    path = Path(path)
    if not owned(path):
        return False
    path.unlink()
    if not in_mark(path):
        with _folder_lock(path.parent):
            _record(path.parent, path.name, None)
    return True


def prune(folder) -> bool:
    """Delete `folder` if all it holds is coopctl's bookkeeping of no file (every result in it removed)."""
    folder = Path(folder)
    mark = folder / MARK
    try:
        if folder.is_symlink() or {p.name for p in folder.iterdir()} != {MARK} or _manifest(folder):
            return False
        if not {p.name for p in mark.iterdir()} <= {"files.json", "files.lock"}:
            return False
        for p in mark.iterdir():
            p.unlink()
        mark.rmdir()
        folder.rmdir()
    except OSError:
        return False
    return True


def save_npz(path, arrays: dict) -> None:
    """An npz (what np.savez writes, readable by np.load) at `path`, atomically; the same arrays give
    the same bytes (no time stamps)."""
    with atomic(path) as f, zipfile.ZipFile(f, "w", zipfile.ZIP_STORED, allowZip64=True) as z:
        for k, v in arrays.items():
            with z.open(zipfile.ZipInfo(f"{k}.npy", date_time=(1980, 1, 1, 0, 0, 0)), "w", force_zip64=True) as m:
                np.lib.format.write_array(m, np.asanyarray(v), allow_pickle=False)


def save_json(path, obj) -> None:
    """Strict JSON to `path` atomically: a non-finite float (a diverged sample's metric, the best
    of no candidates) is written as null, which every JSON reader takes (NaN and Infinity are
    Python's extension, refused by strict parsers)."""
    with atomic(path, "w") as f:
        json.dump(_finite(obj), f, indent=2, sort_keys=True, allow_nan=False)
        f.write("\n")


def _finite(obj):
    """`obj` with non-finite floats in its dicts, lists and tuples replaced by None."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    return obj


def save_csv(path, header, table, ints=()) -> None:
    """A CSV table to `path` atomically: `header`, then the rows of `table` (2-D numbers; the
    columns in `ints` as whole numbers, the rest with 17 significant digits, so float64 round-trips)."""
    import csv
    import io

    table = np.asarray(table, np.float64).reshape(-1, len(header))
    fmt = ["%d" if i in set(ints) else "%.17g" for i in range(len(header))]
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerow(header)  # quoted where a name holds a comma (a gains file's name)
    np.savetxt(buf, table, fmt=fmt, delimiter=",")
    with atomic(path, "w") as f:
        f.write(buf.getvalue())


_KINDS = ((stat.S_ISFIFO, "a FIFO"), (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
          (stat.S_ISSOCK, "a socket"))


def unreadable(path) -> str | None:
    """Why `path` cannot be read as a file ("no such file", "is a folder", "is not a regular file
    (a FIFO)", "is a symbolic link loop", ...), or None for a regular file (through its links)."""
    try:
        mode = os.stat(path).st_mode
    except OSError as e:
        if e.errno == errno.ELOOP:
            return "is a symbolic link loop"
        if e.errno == errno.ENOENT and os.path.islink(path):
            return "is a symbolic link to a missing file"
        if e.errno in (errno.ENOENT, errno.ENOTDIR):
            return "no such file"
        return f"cannot be read: {e.strerror or e}"
    except ValueError as e:  # a NUL byte in the name
        return f"is not a usable path: {e}"
    if stat.S_ISDIR(mode):
        return "is a folder; expected a file"
    if not stat.S_ISREG(mode):
        kind = next((name for test, name in _KINDS if test(mode)), "a special file")
        return f"is not a regular file ({kind})"
    return None


def find(name_or_path, dirs, what: str, field: str) -> Path:
    """An existing file, or the name of a bundled `what` (NAME.toml or NAME in one of `dirs`);
    else a `ConfigError` naming `field` that says why not and lists the bundled ones."""
    p = Path(name_or_path)
    if p.is_file():
        return p
    for d in dirs:
        for cand in (d / f"{name_or_path}.toml", d / str(name_or_path)):
            if cand.is_file():
                return cand
    reason = unreadable(p)
    if reason not in (None, "no such file"):
        raise ConfigError([(str(p), field, reason)])
    known = sorted({f.stem for d in dirs if d.is_dir() for f in d.glob("*.toml")})
    raise ConfigError([(str(name_or_path), field, f"no such file or bundled {what}; bundled: {known}")])


def check_readable(path, what: str) -> Path:
    """`path` as a Path if it is a regular file (through its links), else a `ConfigError` naming
    `what` and saying what it is instead (`unreadable`). Nothing is opened: a FIFO never blocks."""
    reason = unreadable(path)
    if reason is not None:
        raise ConfigError([(str(path), what, reason)])
    return Path(path)


def read_bytes(path, what: str, limit: int = TEXT_LIMIT) -> bytes:
    """A file's bytes, refusing one that cannot be read (saying what it is: `unreadable`) or holds
    more than `limit` bytes."""
    path = Path(path)
    if os.path.lexists(path):  # a FIFO or device would block or never end (a missing file: open's words)
        check_readable(path, what)
    try:
        with open(path, "rb") as f:
            raw = f.read(limit + 1)
    except RuntimeError:  # a symbolic-link loop, on some Pythons
        raise ConfigError([(str(path), what, "is a symbolic link loop")]) from None
    except OSError as e:
        raise ConfigError([(str(path), what, f"cannot be read: {e.strerror or e}")]) from None
    if len(raw) > limit:
        raise ConfigError([(str(path), what, f"is larger than {limit:,} bytes: not a file coopctl reads")])
    return raw


def read_json(path, what: str) -> dict:
    """A JSON object from a file, or a `ConfigError` naming the file."""
    raw = read_bytes(path, what)  # its own error for a file that cannot be read
    try:
        doc = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as e:
        raise ConfigError([(str(path), what, f"is not valid JSON: {e}")]) from None
    if not isinstance(doc, dict):
        raise ConfigError([(str(path), what, "expected a JSON object")])
    return doc


def npz_shapes(path, what: str) -> dict:
    """{name: (shape, dtype)} of an npz's arrays, from their headers alone (no data is read)."""
    path = check_readable(path, what)  # a FIFO would block
    out = {}
    try:
        with zipfile.ZipFile(path) as z:
            for info in z.infolist():
                if not info.filename.endswith(".npy"):
                    continue
                with z.open(info) as f:
                    version = np.lib.format.read_magic(f)
                    read = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
                    shape, _, dtype = read(f)
                out[info.filename[:-4]] = (tuple(shape), np.dtype(dtype))
    except (OSError, ValueError, zipfile.BadZipFile, EOFError, KeyError) as e:
        raise ConfigError([(str(path), what, f"cannot be read as an npz: {e}")]) from None
    return out


def is_input(target, inputs) -> str | None:
    """The input that `target` is (the same path, or the same file through a link); else None."""
    try:
        t = Path(target).resolve()
    except (OSError, RuntimeError) as e:  # a symbolic-link loop
        raise ConfigError([(str(target), "--out", f"cannot be resolved: {e}")]) from None
    for p in inputs:
        if p is None:
            continue
        try:
            q = Path(p).resolve()
            if t == q or (t.exists() and q.exists() and os.path.samefile(t, q)):
                return str(p)
        except (OSError, RuntimeError):
            continue
    return None


def provenance(scenario=None) -> dict:
    """Where a result came from: versions, device, command line, the scenario and scene (MJCF) files and their SHA-256."""
    import platform
    import sys
    import time

    import jax
    import mujoco

    from coopctl.version import __version__

    dev = jax.devices()[0]
    out = {"coopctl": __version__, "jax": jax.__version__, "mujoco": mujoco.__version__,
           "python": platform.python_version(), "device": f"{dev.platform}: {getattr(dev, 'device_kind', '')}",
           "devices": jax.device_count(), "processes": jax.process_count(), "command": sys.argv, "cwd": os.getcwd(),
           "x64": bool(jax.config.jax_enable_x64), "written": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
    if scenario is not None:
        out["scenario"] = str(Path(scenario.source).resolve())
        out["backend"] = scenario.plant.name
        out["scene"] = str(Path(scenario.scene).resolve()) if scenario.scene else ""
        out["task"] = scenario.task  # a waypoints task's CSV file, or ""
        for key, path in (("scenario_sha256", out["scenario"]), ("scene_sha256", out["scene"]), ("task_sha256", out["task"])):
            try:
                out[key] = sha256(path) if path else None
            except OSError:
                out[key] = None
    return out


__all__ = ["MARK", "atomic", "check_readable", "check_target", "in_mark", "is_input", "mkdir", "npz_shapes", "owned",
           "provenance", "read_bytes", "read_json", "remove", "save_csv", "save_json", "save_npz", "sha256", "unreadable"]
