"""What a tuning run reports on its result: the objective of the start and tuned gains on the
training and fresh seeds and at dt/2 (`report`, `finer`), Monte Carlo failure rates on a study
(`robustness`), joint torques on the articulated arms (`arm_torques`), and the history's CSV."""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from coopctl import engine, gainsched, hic, loss, rollout
from coopctl.errors import ConfigError
from coopctl.feasible import margins
from coopctl.problem import decode, unflat


def report(scenario, settings: dict, x0, x, keys, fresh, weights, res=None) -> tuple[dict, hic.Gains, hic.Gains]:
    """The tuning report: the objective of the start and tuned gains (log-gains x0, x (18,)) on
    the training `keys` and on `fresh` seeds, and at dt/2 on the fresh seeds (`dt_half`: both J,
    their relative changes and diverged seeds; flagged where the tuned gains' J changes past 5 %
    or is not finite, or a seed diverges), both gain sets, their stability margins, and what the
    search spent; and (start, tuned) `Gains`."""
    sel = scenario.params.plan.selection
    start, tuned = (jax.tree.map(np.asarray, decode(unflat(v), sel, rollout.cast(scenario.gains))) for v in (x0, x))
    alpha = settings["alpha"] or None
    def ev(sc, *sets):  # for each seed set: (J of start and tuned, their diverged seeds), every set in one batch
        m = engine.metrics(sc, both, jnp.concatenate(sets), duration=settings["duration"], weights=weights,
                           impl=settings.get("impl"))
        cut = tuple(int(c) for c in np.cumsum([0] + [len(k) for k in sets]))
        out = _per_set(m, cut, alpha)
        met.append([np.asarray(p).tolist() for *_, p in out])
        return [(np.asarray(j, np.float64).tolist(), np.asarray(n).tolist()) for j, n, _ in out]

    both = jax.tree.map(lambda a, b: np.stack([a, b]), start, tuned)
    met = []  # per evaluation, per seed set: seeds meeting each requirement (2, R)
    half = finer(scenario)
    ((train_before, train_after), _), ((fresh_before, fresh_after), _) = ev(scenario, keys, fresh)
    rep = {"train_before": train_before, "train_after": train_after,
           "fresh_before": fresh_before, "fresh_after": fresh_after,
           "steps": settings["steps"], "settings": dict(settings),
           "gains_before": gainsched.record(start), "gains_after": gainsched.record(tuned),
           "stability_after": gainsched.stable(tuned, sel, scenario.config.dt),
           **({"kb_margin_before": gainsched.stability(start, sel, scenario.config.dt)["kb_margin"],
               "kb_margin_after": gainsched.stability(tuned, sel, scenario.config.dt)["kb_margin"]}
              if gainsched.is_schedule(tuned) else {}),
           "margins_before": margins(x0, scenario.config.dt), "margins_after": margins(x, scenario.config.dt)}
    reqs = scenario.config.requirements
    if reqs:  # the share of the seeds meeting each requirement, and all of them ("all")
        rep["requirements"] = {name: {f"{where}_{when}": counts[i][k] / len(seeds)
                                      for where, counts, seeds in (("train", met[0][0], keys), ("fresh", met[0][1], fresh))
                                      for i, when in enumerate(("before", "after"))}
                               for k, name in enumerate([r.name for r in reqs] + ["all"])}
    [((half_before, half_after), div)] = ev(half, fresh)
    h = rep["dt_half"] = {"dt": half.config.dt, "fresh_before": half_before, "fresh_after": half_after,
                          "change_before": half_before / fresh_before - 1, "change": half_after / fresh_after - 1,
                          "diverged_before": int(div[0]), "diverged_after": int(div[1])}
    h["flagged"] = not abs(h["change"]) <= 0.05 or h["diverged_after"] > 0
    if res is not None:
        rep["search"] = {"rollouts": res.rollouts, "seconds": res.seconds, "accepted_steps": res.accepted,
                         "rejected_steps": res.rejected, "candidates": len(res.x),
                         "steps_taken": len(res.history), "stopped": res.stopped}
    return rep, start, tuned


@functools.partial(jax.jit, static_argnames=("cut", "alpha"))
def _per_set(m: loss.Metrics, cut: tuple, alpha):
    """(J (B,), diverged seeds (B,), `_meeting` (B, R + 1)) of each seed set, columns cut[i]:cut[i + 1] of per-sample
    metrics (B, S), as `loss.reduce`: one small program (eagerly, each op would compile)."""
    parts = [loss.Metrics(*(x[:, a:b] for x in m)) for a, b in zip(cut, cut[1:])]
    return [(loss.reduce(p, alpha), jnp.sum(p.diverged, -1), _meeting(p)) for p in parts]


def _meeting(m: loss.Metrics):
    """Seeds (B,) meeting each requirement, and all of them, (B, R + 1), of metrics (B, S)."""
    ok = (m.margins >= 0) & ~m.diverged[..., None]
    return jnp.concatenate([jnp.sum(ok, -2), jnp.sum(jnp.all(ok, -1), -1)[..., None]], -1)


def robustness(study_path, start: hic.Gains, tuned: hic.Gains, samples: int) -> dict:
    """Monte Carlo failure rates of the start and the tuned gains on the same `samples` draws of
    a study (its own scenario, duration and limits), with Wilson 95 % intervals, and the paired
    counts (failures only one of them has)."""
    from coopctl import montecarlo as mc, requirements, scenario as scn, stats, study

    study_path = study.resolve(study_path)
    sc = scn.load_scenario(study.scenario_of(study_path))
    sc, st = requirements.in_study(sc, study.load(study_path, sc.n_arms)._replace(samples=samples, chunk=0))
    study.steps(st, sc)
    for g in (start, tuned):  # a schedule must fit the study's own scenario (phases, horizon)
        gainsched.check_set(sc, g, str(study_path), st.duration)
    g = gainsched.stack([start, tuned])
    _, m = mc.run_chunk(sc, st, g, np.arange(samples))
    a, b = (loss.Metrics(*(np.asarray(x)[:, i] for x in m)) for i in (0, 1))
    ra, rb = stats.failures(a, st.limits), stats.failures(b, st.limits)
    return {"study": str(study_path), "samples": samples, "limits": dict(st.limits),
            "start": ra, "tuned": rb, "paired": stats.paired(a, b, st.limits)["failures"]}


def arm_torques(scenario, start: hic.Gains, tuned: hic.Gains, key, duration) -> dict | None:
    """Peak joint torque (N m) of each joint, arms x joints flattened, on the articulated-arms
    backend (one rollout each of the start and tuned gains) against the actuators' limits, over
    the steps before the run diverged (`metrics.divergence`, also recorded), with the time of the
    largest peak / limit and the fraction of those steps where a joint asks past its limit (the
    motors clip it); None where the scene has no arms."""
    from coopctl import logsummary
    from coopctl import scenario as scn

    try:
        sa = scn.with_backend(scenario, "arms")
    except ConfigError:
        return None
    lim = np.abs(np.asarray(sa.plant.rig.model.actuator_ctrlrange)[np.asarray(sa.plant.rig.act)]).max(-1).reshape(-1)
    out = {"limit": lim.tolist()}
    for name, g in (("start", start), ("tuned", tuned)):
        traj = rollout.simulate(sa, g, key, duration=duration)
        div = logsummary.divergence(traj, sa.params.init.pos)
        t = np.asarray(traj.t, np.float64)
        r = np.abs(np.asarray(traj.joint_torque, np.float64).reshape(len(t), -1)) / lim
        if div["diverged"]:
            r = r[:int(np.argmax(t >= div["diverged_at"]))]
        out[name] = {"peak": None, "peak_over_limit": None, "peak_at": None, "clipped_fraction": None,
                     "diverged": div["diverged"], "diverged_at": div["diverged_at"]}  # None: diverged at the first step
        if len(r):
            worst = r.max(1)
            out[name] |= {"peak": (r.max(0) * lim).tolist(), "peak_over_limit": float(worst.max()),
                          "peak_at": float(t[np.argmax(worst)]), "clipped_fraction": float(np.mean(worst > 1))}
    return out


def finer(scenario, n: int = 2):
    """The scenario stepped at dt/n, plant and controller alike (the noise held for the same time;
    a MuJoCo plant rebuilt with the smaller timestep)."""
    from coopctl import scenario as scn

    sc = dataclasses.replace(scenario, config=dataclasses.replace(scenario.config, dt=scenario.config.dt / n))
    return sc if scenario.plant.name == "analytic" else scn.with_backend(sc, scenario.plant.name)


def history_table(history) -> tuple[list, np.ndarray, list[int]]:
    """CSV header, table and whole-number columns (`files.save_csv`) of a tuning history: step,
    best training J, gradient norm, rollouts, seconds, rejected steps, the 18 gains."""
    m = len(history[0].gains[0]) // 6 if history else 1  # knots (a schedule's P K, in order)
    header = ["step", "loss", "grad_norm", "rollouts", "seconds", "rejected",
              *[f"{g}{i if m > 1 else ''}_{a}" for g in "MDK" for i in range(m) for a in ("x", "y", "z", "rx", "ry", "rz")]]
    body = np.asarray([[r.step, r.loss, r.grad_norm, r.rollouts, r.seconds, r.rejected,
                        *np.stack(r.gains).reshape(-1).tolist()] for r in history], np.float64)
    return header, body.reshape(len(history), len(header)), [0, 3, 5]
