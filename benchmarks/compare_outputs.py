"""Behaviour-unchanged check (issue 36): run a fixed set of small coopctl commands with the package
of one source tree, then compare two such output folders file by file.

    python benchmarks/compare_outputs.py run TREE OUTDIR [NAME ...] [--cache DIR]
    python benchmarks/compare_outputs.py compare A B [--strict]    # exit 1 on an unexpected difference

`run` uses the current interpreter with PYTHONPATH=TREE (`python -m coopctl ...`), the working
folder OUTDIR, and XDG_CACHE_HOME=OUTDIR/cache (JAX's compile cache; the user's stays untouched;
`--cache DIR` shares one between runs, which saves the compiles and changes no bits). Every
command writes into OUTDIR/<name>/; its inputs (a cut-down copy of TREE's
tuning/peel_off_robustness.toml, the scenario's gains, a hybrid recipe) into OUTDIR/inputs/; each
command's argv, exit code, wall and CPU seconds into OUTDIR/log/commands.json, its stdout and
stderr into OUTDIR/log/<name>.stdout|.stderr. NAMEs re-run only those commands into an existing
OUTDIR. Default dtype (float32), fixed seeds; about 9 min of CPU in all (most of it XLA compiles:
falsify's gradient step, tune's reverse-mode gradient).

`compare` prints one line per file: `same`, `same after paths` (absolute paths of the tree, of
OUTDIR and of the interpreter rewritten to <TREE>, <OUT>, <PYBIN>) with what it dropped from the
tables below, `differs (...)`, `only in A|B`, or `skipped (reason)`; then a count. How:

- CSV: cell by cell as text, after paths, without the columns in CSV_IGNORED.
- TOML and other text: byte for byte, after paths (worst.toml names its scenario by path).
- NPZ: each array's dtype, shape and bytes (not the zip container, which holds write times),
  without the arrays in NPZ_IGNORED.
- JSON: the parsed document after paths, without the fields in JSON_IGNORED.
- PNG: pixels (RGBA; the PNG's text chunks are ignored). A pixel difference fails, except in
  PNG_TIMED (figures that plot wall-clock time): the same data drawn by the same matplotlib is
  the same picture.
- INTERNAL (the runner's state under .coopctl/): compared and reported; a difference fails only
  with --strict, since the redesign may change that layout.
- SKIPPED (the compile cache, stdout/stderr with their progress and timings): not compared.
  Exit codes and argv are compared through log/commands.json.
"""

from __future__ import annotations

import csv
import fnmatch
import io
import json
import os
import re
import resource
import subprocess
import sys
import time
import tomllib
import zipfile
from pathlib import Path

import numpy as np

# The commands, in order: (name, argv after `python -m coopctl`). {out} is OUTDIR/<name>,
# {study}, {gains} and {recipe} the inputs written into OUTDIR/inputs/ (the recipe only sets the
# hybrid's cma_steps = 1, which has no option). All paths are relative to OUTDIR.
COMMANDS = [
    ("simulate", ["simulate", "peel_off", "--duration", "0.5", "--seed", "3", "--out", "{out}/run.npz"]),
    ("sweep", ["sweep", "peel_off", "--random", "8", "--seeds", "2", "--duration", "0.3", "--seed", "1",
               "--out", "{out}"]),
    ("montecarlo_plain", ["montecarlo", "peel_off", "--study", "{study}", "--chunk", "16", "--out", "{out}"]),
    ("montecarlo_importance", ["montecarlo", "peel_off", "--study", "{study}", "--estimator", "importance",
                               "--ce-samples", "20", "--samples", "32", "--chunk", "16", "--out", "{out}"]),
    ("montecarlo_until_ci", ["montecarlo", "peel_off", "--study", "{study}", "--until-ci", "0.5", "--chunk", "16",
                             "--out", "{out}"]),
    *[(f"tune_{m}", ["tune", "peel_off", "--method", m, "--duration", "0.3", "--seeds", "2", "--eval-seeds", "2",
                     "--steps", "2", "--robustness", "none", *(["--popsize", "4"] if m != "adam" else []),
                     *(["--recipe", "{recipe}"] if m == "hybrid" else []), "--out", "{out}"])
      for m in ("adam", "cma", "hybrid")],
    ("falsify", ["falsify", "peel_off", "--study", "{study}", "--gains", "{gains}", "--budget", "16",
                 "--restarts", "2", "--seed", "2", "--out", "{out}"]),
]

# The study copy: TREE/tuning/peel_off_robustness.toml with these [study] fields replaced.
STUDY_SOURCE = "tuning/peel_off_robustness.toml"
STUDY_FIELDS = {"duration": "0.3", "settle": "0.1", "samples": "64"}

# JSON fields that may differ between two trees or two runs: (file glob, dotted key glob, reason).
# Keys are dotted paths into the document (list items by index); a glob that matches a key or one
# of its prefixes drops it. Paths of the tree and of OUTDIR are rewritten before this (<TREE>, <OUT>).
JSON_IGNORED = [
    ("*.json", "provenance.written", "wall-clock time the file was written"),
    ("*.json", "provenance.coopctl", "package version string (the redesign may bump it)"),
    ("*.json", "run.identity.coopctl", "package version string"),
    ("*.json", "run.identity.source", "SHA-256 of coopctl's own source: changes with every edit"),
    ("*/.coopctl/*run.json", "identity.coopctl", "package version string"),
    ("*/.coopctl/*run.json", "identity.source", "SHA-256 of coopctl's own source: changes with every edit"),
    ("*/.coopctl/*run.json", "fingerprint", "SHA-256 of the identity, which holds the source hash"),
    ("*/.coopctl/files.json", "files.*.json", "SHA-256 of a JSON file, which holds times and the source hash"),
    ("*/.coopctl/files.json", "files.*.png", "SHA-256 of a figure (PNG metadata; loss.png plots wall seconds)"),
    ("*/.coopctl/files.json", "files.*.npz", "SHA-256 of an npz (the zip container holds write times)"),
    ("*/.coopctl/files.json", "files.history.csv", "SHA-256 of history.csv, which holds wall seconds"),
    ("*/.coopctl/files.json", "files.worst.toml", "SHA-256 of worst.toml, which names its scenario by absolute path"),
    ("*/report.json", "search.seconds", "wall-clock seconds of the search (tune)"),
    ("*/summary.json", "methods.*.seconds", "wall-clock seconds of each search (falsify)"),
    ("montecarlo_importance/summary.json", "failures.*.ci95", "issue 36, defect 1: the importance-weighted "
     "interval is none ([0, 1]) below stats.MIN_SAMPLES or MIN_ESS, else the hull of normal and Wilson (was normal)"),
    ("montecarlo_importance/summary.json", "failures.*.reliable", "issue 36, defect 1: new, whether an interval is given"),
    ("montecarlo_importance/summary.json", "stopping.interval", "issue 36, defect 1: the interval's name"),
    ("simulate/summary.json", "metrics.result", "issue 36, step 2: new, the run's result code (the first fault's: "
     "ok, nonfinite or out_of_bounds)"),
    ("log/commands.json", "cache", "where the compile cache was: it changes no bits"),
    ("log/commands.json", "seconds", "wall-clock seconds of the set"),
    ("log/commands.json", "cpu_seconds", "CPU seconds of the set"),
    ("log/commands.json", "commands.*.seconds", "wall-clock seconds of each command"),
    ("log/commands.json", "commands.*.cpu_seconds", "CPU seconds of each command"),
]

# CSV columns that may differ: (file glob, column name, reason).
CSV_IGNORED = [
    ("*/history.csv", "seconds", "wall-clock seconds since the search began (tune)"),
]

# NPZ arrays that may differ: (file glob, array name glob, reason).
NPZ_IGNORED = [
    ("*/.coopctl/*.npz", "_run", "the run's fingerprint, which holds the source hash"),
    ("*/.coopctl/tune/checkpoint.npz", "_sha256", "digest of the checkpoint's arrays, seconds included"),
    ("*/.coopctl/tune/checkpoint.npz", "seconds", "wall-clock seconds of the search"),
    ("*/.coopctl/tune/checkpoint.npz", "hist_seconds", "wall-clock seconds of each step"),
]

# Figures whose pixels may differ: (glob, reason). Other figures must match pixel for pixel.
PNG_TIMED = [
    ("*/loss.png", "its right panel plots J against wall-clock seconds (tune)"),
]

# The runner's private state: compared and reported, but a difference fails only with --strict,
# since the redesign (one runner; a checkpoint is the state pytree) may change its layout.
INTERNAL = [("*/.coopctl/*", "the runner's private state (identity, chunks, checkpoints, manifest)")]

# Files listed but not compared: (glob, reason).
SKIPPED = [
    ("cache/*", "JAX's persistent compile cache"),
    ("log/*.stderr", "progress, timings and estimates for a person"),
    ("log/*.stdout", "printed for a person; the files carry the results"),
    ("*/.coopctl/*lock", "lock files"),
]

TEXT_SUFFIXES = {".csv", ".toml", ".txt", ".md", ".tsv", ".xml", ".jsonl"}


def _fill(argv: list[str], name: str) -> list[str]:
    """The argv with {out}, {study} and {gains} filled in (relative to OUTDIR)."""
    return [a.format(out=name, study="inputs/study.toml", gains="inputs/gains.toml", recipe="inputs/hybrid.toml")
            for a in argv]


def _write_inputs(tree: Path, outdir: Path) -> None:
    """The study copy (STUDY_FIELDS replaced), the scenario's gains and the hybrid's recipe, into
    OUTDIR/inputs/ (those not there yet)."""
    inputs = outdir / "inputs"
    inputs.mkdir(exist_ok=True)
    text = (tree / STUDY_SOURCE).read_text()
    for key, value in STUDY_FIELDS.items():
        text, n = re.subn(rf"(?m)^{key}\s*=\s*[^#\n]*?(\s*(#.*)?)$", rf"{key} = {value}\1", text, count=1)
        if n != 1:
            sys.exit(f"{tree / STUDY_SOURCE}: no [study] field {key!r} to replace")
    with open(tree / "scenes" / "peel_off.toml", "rb") as f:
        gains = tomllib.load(f)["gains"]
    lines = ["# the gains of scenes/peel_off.toml, for falsify", "[gains]"]
    lines += [f"{k} = [{', '.join(repr(float(v)) for v in gains[k])}]" for k in ("M", "D", "K")]
    docs = {"study.toml": text, "gains.toml": "\n".join(lines) + "\n",
            "hybrid.toml": "# the hybrid: one CMA-ES generation, then Adam\n[tune]\ncma_steps = 1\n"}
    for name, doc in docs.items():
        if not (inputs / name).exists():
            (inputs / name).write_text(doc)


def _cpu() -> float:
    """CPU seconds (user + system) of the finished child processes so far."""
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def run(tree: Path, outdir: Path, only: list[str], cache: Path | None = None) -> int:
    """Run COMMANDS (or those named in `only`, into an existing OUTDIR) with coopctl from `tree`."""
    tree, outdir = tree.resolve(), outdir.resolve()
    names = [n for n, _ in COMMANDS]
    if set(only) - set(names):
        sys.exit(f"unknown command name(s) {sorted(set(only) - set(names))}; known: {names}")
    logfile = outdir / "log" / "commands.json"
    if only:
        if not logfile.is_file():
            sys.exit(f"{outdir}: no log/commands.json; run the whole set first")
        log = json.loads(logfile.read_text())
        if log["tree"] != str(tree):
            sys.exit(f"{outdir} was run with {log['tree']}, not {tree}")
        for n in only:
            if (outdir / n).exists():
                sys.exit(f"{outdir / n}: exists; remove it to run {n} again")
    else:
        if outdir.exists() and any(outdir.iterdir()):
            sys.exit(f"{outdir}: exists and is not empty; give a new folder")
        outdir.mkdir(parents=True, exist_ok=True)
        log = {"tree": str(tree), "out": str(outdir), "python": sys.executable, "commands": {}}
    log["cache"] = str((cache or outdir / "cache").resolve())
    env = dict(os.environ, PYTHONPATH=str(tree), XDG_CACHE_HOME=str((cache or outdir / "cache").resolve()), PYTHONHASHSEED="0")
    where = subprocess.run([sys.executable, "-c", "import coopctl; print(coopctl.__file__)"], env=env, cwd=outdir,
                           capture_output=True, text=True, check=True).stdout.strip()
    if not Path(where).resolve().is_relative_to(tree):
        sys.exit(f"coopctl imports from {where}, not from {tree}")
    _write_inputs(tree, outdir)
    (outdir / "log").mkdir(exist_ok=True)
    for name, argv in COMMANDS:
        if only and name not in only:
            continue
        argv = _fill(argv, name)
        t0, c0 = time.time(), _cpu()
        p = subprocess.run([sys.executable, "-m", "coopctl", *argv], env=env, cwd=outdir, capture_output=True)
        seconds, cpu = time.time() - t0, _cpu() - c0
        (outdir / "log" / f"{name}.stdout").write_bytes(p.stdout)
        (outdir / "log" / f"{name}.stderr").write_bytes(p.stderr)
        log["commands"][name] = {"argv": argv, "returncode": p.returncode, "seconds": round(seconds, 1),
                                 "cpu_seconds": round(cpu, 1)}
        print(f"{name:24s} rc={p.returncode}  {seconds:6.1f} s wall  {cpu:6.1f} s CPU", flush=True)
        logfile.write_text(json.dumps(log, indent=1) + "\n")
    log["commands"] = {n: log["commands"][n] for n in names if n in log["commands"]}
    log["seconds"] = round(sum(c["seconds"] for c in log["commands"].values()), 1)
    log["cpu_seconds"] = round(sum(c.get("cpu_seconds", 0.0) for c in log["commands"].values()), 1)
    logfile.write_text(json.dumps(log, indent=1) + "\n")
    print(f"all: {log['seconds']:.1f} s wall, {log['cpu_seconds']:.1f} s CPU; logs in {outdir / 'log'}")
    return 0


def _roots(folder: Path) -> list[tuple[str, str]]:
    """(absolute path, placeholder) pairs to rewrite in a folder's files, longest first."""
    try:
        log = json.loads((folder / "log" / "commands.json").read_text())
        pairs = [(log["out"], "<OUT>"), (log["tree"], "<TREE>"), (str(Path(log["python"]).parent), "<PYBIN>")]
    except (OSError, ValueError, KeyError):
        pairs = [(str(folder.resolve()), "<OUT>")]
    return sorted(pairs, key=lambda p: -len(p[0]))


def _normalise(text: str, roots) -> str:
    for path, mark in roots:
        text = text.replace(path, mark)
    return text


def _match(rel: str, table) -> list:
    return [row for row in table if fnmatch.fnmatch(rel, row[0])]


def _flatten(obj, prefix=""):
    """{dotted key: leaf} of a JSON document (list items keyed by index)."""
    if isinstance(obj, dict) and obj:
        out = {}
        for k, v in obj.items():
            out |= _flatten(v, f"{prefix}{k}.")
        return out
    if isinstance(obj, list) and obj:
        out = {}
        for i, v in enumerate(obj):
            out |= _flatten(v, f"{prefix}{i}.")
        return out
    return {prefix[:-1]: obj}


def _dropped(key: str, globs) -> bool:
    """Whether a dotted key, or one of its prefixes, matches a key glob."""
    parts = key.split(".")
    return any(fnmatch.fnmatchcase(".".join(parts[:i]), g) for g in globs for i in range(1, len(parts) + 1))


def _compare_json(rel, a: bytes, b: bytes, roots_a, roots_b):
    """(differing keys, dropped key globs that matched) of two JSON documents."""
    globs = [row[1] for row in _match(rel, JSON_IGNORED)]
    fa = _flatten(json.loads(_normalise(a.decode(), roots_a)))
    fb = _flatten(json.loads(_normalise(b.decode(), roots_b)))
    keys = fa.keys() | fb.keys()
    diff = sorted(k for k in keys if fa.get(k, KeyError) != fb.get(k, KeyError) and not _dropped(k, globs))
    dropped = sorted({g for g in globs for k in keys if _dropped(k, [g])})
    return diff, dropped


def _compare_csv(rel, a: bytes, b: bytes, roots_a, roots_b):
    """(differing columns or 'rows'/'header', dropped columns) of two CSV files, cells as text."""
    drop = {row[1] for row in _match(rel, CSV_IGNORED)}
    ra = list(csv.reader(io.StringIO(_normalise(a.decode(), roots_a))))
    rb = list(csv.reader(io.StringIO(_normalise(b.decode(), roots_b))))
    if not ra or not rb or ra[0] != rb[0]:
        return ["header"], []
    if len(ra) != len(rb) or any(len(x) != len(ra[0]) for x in ra + rb):
        return ["rows"], []
    cols = [i for i, c in enumerate(ra[0]) if c not in drop]
    diff = [ra[0][i] for i in cols if any(x[i] != y[i] for x, y in zip(ra[1:], rb[1:]))]
    return diff, sorted(drop & set(ra[0]))


def _npz_arrays(data: bytes) -> dict:
    with np.load(io.BytesIO(data), allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def _compare_npz(rel, a: bytes, b: bytes):
    """(differing arrays, dropped arrays): dtype, shape and bytes of each array."""
    globs = [row[1] for row in _match(rel, NPZ_IGNORED)]
    za, zb = _npz_arrays(a), _npz_arrays(b)
    diff, dropped = [], []
    for k in sorted(za.keys() | zb.keys()):
        if any(fnmatch.fnmatchcase(k, g) for g in globs):
            dropped.append(k)
        elif k not in za or k not in zb:
            diff.append(f"{k} (only in {'B' if k not in za else 'A'})")
        elif (za[k].dtype, za[k].shape) != (zb[k].dtype, zb[k].shape) or za[k].tobytes() != zb[k].tobytes():
            diff.append(k)
    return diff, dropped


def _compare_png(a: bytes, b: bytes) -> str:
    """'' when two PNGs have the same pixels (RGBA), else what differs."""
    from PIL import Image

    pa, pb = (np.asarray(Image.open(io.BytesIO(x)).convert("RGBA")) for x in (a, b))
    if pa.shape != pb.shape:
        return f"size {pa.shape[1]}x{pa.shape[0]} vs {pb.shape[1]}x{pb.shape[0]}"
    n = int(np.any(pa != pb, axis=-1).sum())
    return f"{n} of {pa.shape[0] * pa.shape[1]} pixels" if n else ""


def _files(folder: Path) -> set[str]:
    return {p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file()}


def _listing(diff, limit=12) -> str:
    return ", ".join(diff[:limit]) + (f", ... ({len(diff)} in all)" if len(diff) > limit else "")


def compare_one(rel: str, da: bytes, db: bytes, roots_a, roots_b) -> tuple[str, bool]:
    """(line, same) for one file present in both folders."""
    if da == db:
        return "same", True
    suffix = Path(rel).suffix.lower()
    if suffix == ".json":
        diff, dropped = _compare_json(rel, da, db, roots_a, roots_b)
        if diff:
            return f"differs (keys {_listing(diff)})", False
        return f"same after paths{', dropping ' + ', '.join(dropped) if dropped else ''}", True
    if suffix == ".npz":
        try:
            diff, dropped = _compare_npz(rel, da, db)
        except (ValueError, OSError, zipfile.BadZipFile) as e:
            return f"differs (unreadable npz: {e})", False
        if diff:
            return f"differs (arrays {_listing(diff)})", False
        return "same arrays" + (f", dropping {', '.join(dropped)}" if dropped else ""), True
    if suffix == ".png":
        diff = _compare_png(da, db)
        return (f"differs ({diff})", False) if diff else ("same pixels (PNG bytes differ)", True)
    try:
        if suffix == ".csv":
            diff, dropped = _compare_csv(rel, da, db, roots_a, roots_b)
            if diff:
                return f"differs (columns {_listing(diff)})", False
            return "same after paths" + (f", dropping columns {', '.join(dropped)}" if dropped else ""), True
        if suffix in TEXT_SUFFIXES and _normalise(da.decode(), roots_a) == _normalise(db.decode(), roots_b):
            return "same after paths", True
    except UnicodeDecodeError:
        pass
    return "differs (bytes)", False


def _verdict(rel: str, same: bool, line: str, strict: bool) -> tuple[str, bool]:
    """(line, ok): a difference is allowed in a timed figure, and in the run state unless strict."""
    if same:
        return line, True
    for table, what in ((PNG_TIMED, "allowed"), ([] if strict else INTERNAL, "allowed")):
        row = _match(rel, table)
        if row:
            return f"{line}; {what}: {row[0][1]}", True
    return line, False


def compare(a: Path, b: Path, strict: bool = False) -> int:
    """Print one line per file of `a` and `b`; 1 on any unexpected difference."""
    roots_a, roots_b = _roots(a), _roots(b)
    fa, fb = _files(a), _files(b)
    bad = n_cache = 0
    for rel in sorted(fa | fb):
        skip = _match(rel, SKIPPED)
        if rel.startswith("cache/"):
            n_cache += 1
            continue
        if rel not in fa or rel not in fb:
            line = f"only in {'A' if rel in fa else 'B'}" + (f" (skipped: {skip[0][1]})" if skip else "")
            line, ok = _verdict(rel, bool(skip), line, strict)
        elif skip:
            line, ok = f"skipped ({skip[0][1]})", True
        else:
            same_line = compare_one(rel, (a / rel).read_bytes(), (b / rel).read_bytes(), roots_a, roots_b)
            line, ok = _verdict(rel, same_line[1], same_line[0], strict)
        print(f"{rel}: {line}")
        bad += not ok
    if n_cache:
        print(f"cache/: {n_cache} files skipped (JAX's persistent compile cache)")
    print(f"{len(fa | fb)} files, {bad} unexpected difference{'s' * (bad != 1)}")
    return 1 if bad else 0


def main(argv: list[str]) -> int:
    cache = None
    if "--cache" in argv:
        i = argv.index("--cache")
        cache, argv = Path(argv[i + 1]), argv[:i] + argv[i + 2:]
    strict = "--strict" in argv
    argv = [x for x in argv if x != "--strict"]
    if len(argv) >= 3 and argv[0] == "run":
        return run(Path(argv[1]), Path(argv[2]), argv[3:], cache)
    if len(argv) == 3 and argv[0] == "compare":
        return compare(Path(argv[1]), Path(argv[2]), strict)
    print(__doc__.split("\n\n")[1], file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
