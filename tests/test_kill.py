"""Long commands killed with SIGKILL mid-run leave only whole files, and `--resume` finishes
them with the bits of an uninterrupted run."""

import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from click.testing import CliRunner

from coopctl.cli import main


# `python -m coopctl ARGS` with Python's Ctrl-C handler installed: a child inherits an ignored
# SIGINT (tests run as a background job of a shell), and Python then installs none of its own
_CHILD = ("import runpy, signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
          "sys.argv[0] = 'coopctl'; runpy.run_module('coopctl', run_name='__main__', alter_sys=True)")


def _kill_when(args, ready, timeout=300, sig=signal.SIGKILL):
    """Start `coopctl ARGS` in a fresh interpreter and send it `sig` as soon as `ready()` holds:
    whether it had finished first (and, for SIGINT, its exit status and stderr)."""
    p = subprocess.Popen([sys.executable, "-c", _CHILD, *args], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    t0 = time.time()
    while not ready() and p.poll() is None and time.time() - t0 < timeout:
        time.sleep(0.02)
    finished = p.poll() is not None
    p.send_signal(sig)
    _, stderr = p.communicate()
    return finished if sig == signal.SIGKILL else (finished, p.returncode, stderr)


@pytest.mark.slow
def test_sweep_killed_then_resumed_equals_uninterrupted(tmp_path):
    common = ["sweep", "peel_off", "--random", "8", "--seeds", "1", "--duration", "20", "--chunk", "2"]
    whole, cut = tmp_path / "whole", tmp_path / "cut"
    r = CliRunner().invoke(main, common + ["--out", str(whole)])
    assert r.exit_code == 0, r.output
    chunks = cut / ".coopctl" / "sweep"
    finished = _kill_when(common + ["--out", str(cut)], lambda: (chunks / "chunk_00000.npz").exists())
    assert not finished, "the sweep ended before it could be killed"
    done = sorted(chunks.glob("chunk_*.npz"))
    assert done and len(done) < 4 and not (cut / "results.csv").exists()
    for f in done:  # whatever carries a final name is whole
        with np.load(f) as z:
            assert z["objective"].shape == (2, 1) and len(str(z["_run"])) == 64  # the run's fingerprint
    r = CliRunner().invoke(main, common + ["--out", str(cut), "--resume"])
    assert r.exit_code == 0, r.output
    assert (cut / "results.csv").read_bytes() == (whole / "results.csv").read_bytes()


def test_simulate_killed_then_resumed_equals_uninterrupted(tmp_path):
    common = ["simulate", "peel_off", "--duration", "5", "--chunk-steps", "100", "--no-plots", "--log-every", "10"]
    whole, cut = tmp_path / "whole.npz", tmp_path / "cut.npz"
    r = CliRunner().invoke(main, common + ["--out", str(whole)])
    assert r.exit_code == 0, r.output
    chunks = tmp_path / ".coopctl" / "simulate" / "cut.npz"
    finished, rc, stderr = _kill_when(common + ["--out", str(cut)], lambda: (chunks / "chunk_00001.npz").exists(),
                                      sig=signal.SIGINT)  # Ctrl-C: a clean stop that says how to resume
    assert not finished and rc == 130 and "--resume" in stderr and "Traceback" not in stderr
    assert not cut.exists() and 2 <= len(list(chunks.glob("chunk_*.npz"))) < 50  # of 50 chunks: room for a slow poll
    r = CliRunner().invoke(main, common[:-2] + ["--log-every", "5", "--out", str(cut), "--resume"])
    assert r.exit_code == 2 and "setting log_every (10 -> 5)" in r.output  # a different run is refused
    r = CliRunner().invoke(main, common + ["--out", str(cut), "--resume"])
    assert r.exit_code == 0, r.output
    assert cut.read_bytes() == whole.read_bytes()
    assert not list(chunks.glob("chunk_*"))


def test_simulate_sigkilled_then_resumed_is_byte_identical(tmp_path):
    common = ["simulate", "peel_off", "--duration", "5", "--chunk-steps", "100", "--no-plots", "--log-every", "10"]
    whole, cut = tmp_path / "whole.npz", tmp_path / "cut.npz"
    assert CliRunner().invoke(main, common + ["--out", str(whole)]).exit_code == 0
    chunks = tmp_path / ".coopctl" / "simulate" / "cut.npz"
    assert not _kill_when(common + ["--out", str(cut)], lambda: (chunks / "chunk_00001.npz").exists())
    assert not cut.exists()
    r = CliRunner().invoke(main, common + ["--out", str(cut), "--resume"])
    assert r.exit_code == 0, r.output
    assert cut.read_bytes() == whole.read_bytes()


@pytest.mark.slow
def test_tune_killed_then_resumed_equals_uninterrupted(tmp_path):
    # the tune settings of test_runs', test_sweep's and test_tune's CLI runs: their programs compile once
    common = ["tune", "peel_off", "--robustness", "none", "--seeds", "2", "--eval-seeds", "2", "--duration", "0.2", "--starts", "2",
              "--steps", "6", "--checkpoint-every", "1"]
    whole, cut = tmp_path / "whole", tmp_path / "cut"
    r = CliRunner().invoke(main, common + ["--out", str(whole)])
    assert r.exit_code == 0, r.output

    def two_steps():
        ck = cut / ".coopctl" / "tune" / "checkpoint.npz"
        try:
            with np.load(ck) as z:
                return int(z["step"]) >= 2
        except (OSError, KeyError, ValueError):
            return False

    assert not _kill_when(common + ["--out", str(cut)], two_steps, timeout=600)
    assert not (cut / "gains.toml").exists()
    r = CliRunner().invoke(main, common + ["--out", str(cut), "--resume"])
    assert r.exit_code == 0, r.output
    rows = lambda f: [[c for c, h in zip(r.split(","), head.split(",")) if h != "seconds"]  # wall time differs
                      for head in [f.read_text().splitlines()[0]] for r in f.read_text().splitlines()]
    assert rows(cut / "history.csv") == rows(whole / "history.csv")
    assert (cut / "gains.toml").read_text() == (whole / "gains.toml").read_text()
