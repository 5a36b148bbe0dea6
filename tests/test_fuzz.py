"""Property-based fuzzing of every input file: a hostile file gives a `ConfigError` naming the
file and a field (exit status 2 from the CLI), or loads; never another exception, never a hang."""

import math
import tomllib

import pytest
from click.testing import CliRunner
from hypothesis import HealthCheck, given, settings, strategies as st

from coopctl import gainfile, scenario as scn, study
from coopctl.cli import main
from coopctl.errors import ConfigError

from conftest import ROOT, SCENE

HOSTILE = st.one_of(
    st.sampled_from([math.nan, math.inf, -math.inf, 0, -1, 0.0, -0.0, 1e308, -1e308, 5e-324, 2**63 - 1, -(2**63),
                     True, False, "", "peel_off", "nan", "\x00", [], [[]], [1.0], [math.nan] * 6, [0.0] * 6]),
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(min_value=-(2**63), max_value=2**63 - 1),
    st.text(max_size=8),
    st.lists(st.floats(allow_nan=True, allow_infinity=True), max_size=8),
    st.dictionaries(st.sampled_from(["dist", "low", "high", "mean", "std", "median", "sigma", "value", "x"]),
                    st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=6)), max_size=4),
)


def _toml_value(v):
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    if isinstance(v, int):
        return str(v)
    if isinstance(v, str):
        return '"' + "".join(c if c.isprintable() and c not in '"\\' else f"\\u{ord(c):04x}" for c in v) + '"'
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return "{" + ", ".join(f'"{k}" = {_toml_value(x)}' for k, x in v.items()) + "}"


def _dump(doc):
    out = []
    for sec, table in doc.items():
        if not isinstance(table, dict):
            out.insert(0, f'"{sec}" = {_toml_value(table)}')
            continue
        out.append(f'["{sec}"]')
        out += [f'"{k}" = {_toml_value(v)}' for k, v in table.items()]
    return "\n".join(out) + "\n"


@st.composite
def mutated(draw, doc):
    """A valid document with a few hostile edits: values replaced, keys or sections removed or added."""
    doc = {s: dict(t) if isinstance(t, dict) else t for s, t in doc.items()}
    for _ in range(draw(st.integers(1, 3))):
        secs = [s for s in doc if isinstance(doc[s], dict)]
        op = draw(st.sampled_from(["value", "value", "drop_key", "drop_section", "unknown_key", "unknown_section"]))
        if not secs:
            break
        sec = draw(st.sampled_from(secs))
        keys = list(doc[sec])
        if op == "value" and keys:
            doc[sec][draw(st.sampled_from(keys))] = draw(HOSTILE)
        elif op == "drop_key" and keys:
            doc[sec].pop(draw(st.sampled_from(keys)))
        elif op == "drop_section":
            doc.pop(sec)
        elif op == "unknown_key":
            doc[sec][draw(st.text("abcxyz_", min_size=1, max_size=6))] = draw(HOSTILE)
        else:
            doc[draw(st.text("abcxyz_", min_size=1, max_size=6))] = {"k": draw(HOSTILE)}
    return doc


RAW = st.one_of(st.just(b""), st.binary(max_size=64), st.just(b"\xff\xfe[sim]\n"), st.just(b"[sim\n"),
                st.just(b"\x00" * 16), st.text(max_size=64).map(lambda s: s.encode("utf-8")))

FUZZ = settings(max_examples=40, deadline=10_000, suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                                         HealthCheck.too_slow])


def _base_scenario():
    doc = tomllib.loads(SCENE.read_text())
    doc["scene"]["mjcf"] = str(ROOT / "scenes" / "peel_off.xml")
    return doc


def _check(load, path):
    try:
        load(path)
    except ConfigError as e:
        assert e.problems, "a ConfigError without problems"
        for file, field, msg in e.problems:
            assert file and field and msg


@FUZZ
@given(doc=mutated(_base_scenario()))
def test_scenario_files(tmp_path, doc):
    p = tmp_path / "s.toml"
    p.write_text(_dump(doc))
    _check(scn.load_scenario, p)


@FUZZ
@given(doc=mutated({"gains": {"M": [20.0] * 6, "D": [100.0] * 6, "K": [0.0] * 6}, "meta": {"source": "x"}}))
def test_gains_files(tmp_path, doc):
    p = tmp_path / "g.toml"
    p.write_text(_dump(doc))
    _check(gainfile.load_gains, p)


@FUZZ
@given(doc=mutated(tomllib.loads((ROOT / "tuning" / "peel_off_robustness.toml").read_text())))
def test_study_files(tmp_path, doc):
    p = tmp_path / "st.toml"
    p.write_text(_dump(doc))
    _check(lambda x: study.load(x, 3), p)


@FUZZ
@given(raw=RAW, kind=st.sampled_from(["scenario", "gains", "study"]))
def test_raw_bytes(tmp_path, raw, kind):
    p = tmp_path / "raw.toml"
    p.write_bytes(raw)
    load = {"scenario": scn.load_scenario, "gains": gainfile.load_gains, "study": lambda x: study.load(x, 3)}[kind]
    _check(load, p)


@pytest.mark.parametrize("raw", [b"", b"\xff\xfe\x00", b"[sim]\ndt = nan\n", b"[gains]\nM = 1\n"])
def test_cli_exits_2_without_traceback(tmp_path, raw):
    p = tmp_path / "bad.toml"
    p.write_bytes(raw)
    for args in (["simulate", str(p)], ["sweep", "--random", "2", "--init", str(p)],
                 ["montecarlo", "--study", str(p)]):
        r = CliRunner().invoke(main, args)
        assert r.exit_code == 2, (args, r.output)
        assert "Traceback" not in r.output and "error:" in r.output
