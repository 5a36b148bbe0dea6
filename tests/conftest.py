"""Shared fixtures: the paper's scenario, and scenario files with edits for bad-input tests."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest

import coopctl

ROOT = Path(__file__).resolve().parents[1]
SCENE = ROOT / "scenes" / "peel_off.toml"
DELETE = object()


def _value(v):
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    return repr(v)


def dump_toml(doc: dict) -> str:
    """A minimal TOML writer for tables of scalars and lists."""
    lines = []
    for sec, table in doc.items():
        lines.append(f"[{sec}]")
        lines += [f"{k} = {_value(v)}" for k, v in table.items()]
        lines.append("")
    return "\n".join(lines)


def scenario_file(tmp_path: Path, edits=None, mjcf: str | None = None, name="scenario.toml") -> Path:
    """Write peel_off.toml with `edits` ({section: {key: value or DELETE}} or {section: DELETE})."""
    doc = tomllib.loads(SCENE.read_text())
    doc["scene"]["mjcf"] = str(ROOT / "scenes" / "peel_off.xml")
    if mjcf is not None:
        (tmp_path / "scene.xml").write_text(mjcf)
        doc["scene"]["mjcf"] = str(tmp_path / "scene.xml")
    for sec, table in (edits or {}).items():
        if table is DELETE:
            doc.pop(sec, None)
            continue
        doc.setdefault(sec, {})
        for k, v in table.items():
            if v is DELETE:
                doc[sec].pop(k, None)
            else:
                doc[sec][k] = v
    path = tmp_path / name
    path.write_text(dump_toml(doc))
    return path


@pytest.fixture(scope="session")
def scenario():
    return coopctl.load_scenario("peel_off")


@pytest.fixture(autouse=True, scope="module")
def _free_compiled_code():
    """Drop each module's compiled programs when it ends: every XLA executable maps code pages,
    and a whole suite in one process would otherwise pass the kernel's map limit (vm.max_map_count)
    and crash in the compiler."""
    yield
    import gc

    import jax

    jax.clear_caches()
    gc.collect()


@pytest.fixture(autouse=True, scope="session")
def _compile_cache(tmp_path_factory):
    """One persistent compilation cache for the session, in a temporary folder: the same program
    compiled again after `jax.clear_caches` (each module) or by a CLI subprocess loads from it.
    The user's own cache folder is never touched."""
    import os

    import jax

    cache = tmp_path_factory.mktemp("xdg-cache")
    old = os.environ.get("XDG_CACHE_HOME")
    os.environ["XDG_CACHE_HOME"] = str(cache)  # the CLI (in-process and subprocesses) puts its cache here
    jax.config.update("jax_compilation_cache_dir", str(cache / "coopctl" / "jax"))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    yield
    if old is None:
        os.environ.pop("XDG_CACHE_HOME", None)
    else:
        os.environ["XDG_CACHE_HOME"] = old
