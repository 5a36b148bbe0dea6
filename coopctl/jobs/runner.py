"""The runner of coopctl's commands: progress, the multi-process lead, and the chunk loop with
its resume, recompute of damaged chunks and stopping-rule replay.

A job opens its `runs.Run` (identity, lock, chunk store), asks `work.check` for its estimate, and
runs its chunks through `chunks`, which owns:
- resume: the chunks of an interrupted run that prove they belong to it are reused, the others
  (damaged, foreign, missing) recomputed;
- the stopping rule, checked where an unbroken run checks it (after every `group` chunks), so a
  resumed run stops at the same prefix;
- in a distributed run, the lead's view of what is saved (`share`), so every process runs the
  same blocks;
- progress.
"""

from __future__ import annotations

import itertools
from typing import Callable, NamedTuple, Protocol, Sequence

import numpy as np


class Task(Protocol):
    """One progress bar."""

    def update(self, completed: int | None = None, advance: int | None = None, info: str = "",
               total: int | None = None) -> None: ...


class Progress(Protocol):
    """Where a job reports: bars (`task`) and lines for a person (`note`: "note", "warning", "info")."""

    def task(self, description: str, total: int, completed: int = 0, info: str = "") -> Task: ...

    def note(self, text: str, kind: str = "info") -> None: ...


class _NoTask:
    def update(self, completed=None, advance=None, info="", total=None) -> None:
        pass


class Silent:
    """Progress that shows nothing (the library's default, and the other processes of a distributed run)."""

    def task(self, description, total, completed=0, info="") -> Task:
        return _NoTask()

    def note(self, text, kind="info") -> None:
        pass


SILENT = Silent()


def chunk_name(k: int) -> str:
    """The file name (without .npz) of chunk `k` in a run's state folder."""
    return f"chunk_{k:05d}"


def note_damaged(run, progress: Progress) -> None:
    """Say which saved chunks were damaged or not this run's (and so are recomputed)."""
    for name in (run.damaged if run is not None else ()):
        progress.note(f"{run.state / name} was damaged or not this run's; recomputed", "note")


class Chunks(NamedTuple):
    """What `chunks` ran: every chunk's arrays (None where not run), the prefix kept, the stop."""

    parts: list
    kept: int
    stop: object


def chunks(run, n: int, compute: Callable[[list[int]], Sequence[dict]], *, keys: Sequence[str] = (),
           resume: bool = False, valid: Callable[[int, dict], bool] | None = None, group: int = 1,
           stop: Callable[[list, np.ndarray], object] | None = None, share=None, task: Task | None = None,
           info: Callable[[list[int], bool], str] | None = None, size: Callable[[int], int] = lambda k: 1) -> Chunks:
    """Run chunks 0..n-1 in order, `group` at a time (`compute(ks) -> [arrays]`), saving each in
    `run` (None: a process that does not write). With `resume`, saved chunks that have `keys` and
    pass `valid(k, arrays)` are reused; `share(mask)` gives every process the lead's view of which
    chunks are saved (a distributed run: each runs the same blocks). After every `group` chunks of the prefix, `stop(parts, mask)`
    may end the run (its value is returned); the chunks after the kept prefix are not used."""
    parts = [None] * n
    if resume and run is not None:
        for k in range(n):
            z = run.load(chunk_name(k), keys)
            if z is not None and (valid is None or valid(k, z)):
                parts[k] = z
                if task is not None:
                    task.update(advance=size(k), info=info([k], True) if info else "resumed")
    saved = np.array([p is not None for p in parts], bool)
    saved = saved if share is None else share(saved)
    pos, halt = 0, None
    while True:
        while pos < n and saved[pos] and halt is None:
            pos += 1
            if stop is not None and (pos % group == 0 or pos == n):
                halt = stop(parts, np.arange(n) < pos)
        if halt is not None or pos == n:
            break
        todo = list(itertools.islice((k for k in range(pos, n) if not saved[k]), group))
        for k, arrays in zip(todo, compute(todo)):
            if run is not None:
                run.save(chunk_name(k), arrays)
            parts[k], saved[k] = arrays, True
        if task is not None:
            task.update(advance=sum(size(k) for k in todo), info=info(todo, False) if info else "")
    return Chunks(parts, pos, halt)


def lead() -> bool:
    """Whether this process writes the results (process 0 of a `jax.distributed` run, or the only one)."""
    import jax

    return jax.process_index() == 0


def agree(ok: bool) -> bool:
    """The lead's `ok`, on every process (a refusal stops them all instead of a hang in a collective)."""
    import jax

    if jax.process_count() == 1:
        return ok
    from jax.experimental import multihost_utils

    return bool(int(multihost_utils.broadcast_one_to_all(np.int32(ok))))


def share(mask: np.ndarray) -> np.ndarray:
    """The lead's boolean mask, on every process (a writable copy)."""
    import jax

    if jax.process_count() == 1:
        return mask
    from jax.experimental import multihost_utils

    return np.array(multihost_utils.broadcast_one_to_all(mask))


def distributed(coordinator: str | None, num_processes: int | None, process_id: int | None) -> None:
    """Join a `jax.distributed` run (before any JAX computation); on CPU, collectives go through gloo."""
    from coopctl.errors import ConfigError

    given = [x is not None for x in (coordinator, num_processes, process_id)]
    if not any(given):
        return
    if not all(given):
        raise ConfigError([("montecarlo", "--coordinator/--num-processes/--process-id", "give all three or none")])
    if not 0 <= process_id < num_processes:
        raise ConfigError([("montecarlo", "--process-id", f"expected 0 <= id < {num_processes}, got {process_id}")])
    import jax

    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator, num_processes=num_processes, process_id=process_id)
