"""The end of a tuning job: the report (training, fresh seeds, dt/2, robustness, the articulated
arms), its warnings, and the files of a tune folder."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def _dt_half(rep, opts, progress) -> None:
    """Warn where the tuned gains change by more than 5 % at dt/2, or diverge there."""
    h = rep["dt_half"]
    if not h["flagged"]:
        return
    if h["diverged_after"] or not np.isfinite(h["change"]):
        progress.note(f"at dt/2 the tuned gains diverge on {h['diverged_after']} of {opts['eval_seeds']} fresh seeds "
                      f"(the start on {h['diverged_before']}); their J there, {h['fresh_after']:.4g}, leaves those out",
                      "warning")
    else:
        why = ("they lean on the step's error" if h["change"] > 0 else
               "they do better at the finer step, so the step holds them back; they do not lean on its error")
        progress.note(f"at dt/2 (plant and controller both) the tuned gains' fresh-seed J changes by "
                      f"{100 * h['change']:+.1f}% (> 5%; the start's by {100 * h['change_before']:+.1f}%): {why}", "warning")


def _told(r, name) -> str:
    """One gain set's peak joint torque on the arms, for a person."""
    if r["peak_at"] is None:
        return f"{name} diverged at {r['diverged_at']:g} s"
    return (f"{r['peak_over_limit']:.3g} at t = {r['peak_at']:g} s, past the limit on {100 * r['clipped_fraction']:.3g}% "
            f"of the steps ({name}" + (f", diverged at {r['diverged_at']:g} s; the steps before" if r["diverged"] else "")
            + ")")


def _arms(s, rep, start_g, tuned, progress) -> None:
    """The start's and tuned gains' joint torques on the articulated arms, where the scene has them."""
    from coopctl import tune as tn

    torques = rep["arm_torques"] = tn.arm_torques(s.sc, start_g, tuned, s.fresh[0], s.opts["duration"])
    if torques is None:
        progress.note("no articulated arms in this scene: joint torques not checked")
        return
    progress.note(f"articulated arms, peak joint torque / limit: {_told(torques['start'], 'start')}; "
                  f"{_told(torques['tuned'], 'tuned')}")
    tq = torques["tuned"]
    if tq["diverged"] or not tq["peak_over_limit"] <= 1:
        progress.note("on the articulated arms the tuned gains " + ("diverge" if tq["diverged"] else
                      "ask for more joint torque than the motors give (clipped)"), "warning")


def _evaluate(s, res, i, j_held, robust, progress):
    """(report, start gains, tuned gains): `tune.report` with the search's choice and robust objective."""
    from coopctl import tune as tn

    opts = s.opts
    progress.note("evaluating on the training seeds and on fresh ones, and at dt/2")
    rep, start_g, tuned = tn.report(s.sc, opts, s.x0, res.x[i], s.keys, s.fresh, s.weights, res)
    if robust is not None:
        rep["robust_objective"] = robust | {"objective": opts["objective"], "study": opts["study"]}
        progress.note(f"{opts['objective']} objective on the study's plants: training {robust['train']['start']:.4g} -> "
                      f"{robust['train']['tuned']:.4g}, fresh plants {robust['fresh']['start']:.4g} -> "
                      f"{robust['fresh']['tuned']:.4g}")
    rep["search"] |= {"method": opts["method"], "chosen": i, "train_j": res.j.tolist(),
                      "held_out_j": None if j_held is None else np.asarray(j_held).tolist()}
    if not all(rep["stability_after"].values()):
        progress.note(f"the tuned gains are outside the stable region: {rep['stability_after']}", "warning")
    _dt_half(rep, opts, progress)
    return rep, start_g, tuned


def finish(s, out: Path, res, i: int, j_held, run, robust, before, progress):
    """Write gains.toml, history.csv, the figures and report.json; (report, tuned gains)."""
    from coopctl import files, gainfile, gainsched, plots as figs, rollout, tune as tn

    opts = s.opts
    rep, start_g, tuned = _evaluate(s, res, i, j_held, robust, progress)
    gainfile.save_gains(tuned, out / "gains.toml", meta={"source": "coopctl tune", "scenario": s.sc.name,
                                                         "objective_train": rep["train_after"],
                                                         "objective_fresh": rep["fresh_after"]})
    files.save_csv(out / "history.csv", *tn.history_table(res.history))
    if before is None:  # the compile-ahead thread failed
        before = rollout.simulate(s.sc, start_g, s.fresh[0], duration=opts["duration"])
    after = rollout.simulate(s.sc, tuned, s.fresh[0], duration=opts["duration"])
    figs.tuning_figures(res.history, before, after, out, float(res.j[i]) if opts["draws"] == "fresh" else None)
    if gainsched.is_schedule(tuned):  # the schedule's gains and margin against time, on the fresh seed's run
        sel = s.sc.params.plan.selection
        applied = gainsched.series(tuned, after.phase, s.sc.config.dt)
        figs.schedule_figure(after, applied, gainsched.kb_series(tuned, applied, sel, s.sc.config.dt), sel,
                             out / figs.SCHEDULE_FIGURE)
    if opts["robustness"] != "none":
        progress.note(f"Monte Carlo of both gain sets under {opts['robustness']} ({opts['robust_samples']:,} samples)")
        rep["robustness"] = tn.robustness(opts["robustness"], start_g, tuned, opts["robust_samples"])
    rep["robustness"] = rep.get("robustness")
    _arms(s, rep, start_g, tuned, progress)
    files.save_json(out / "report.json", rep | {"provenance": files.provenance(s.sc),
                                                "run": {"identity": run.identity, "inputs": run.inputs}})
    mg = rep["margins_after"]
    progress.note(f"margins: dt D/M {mg['dt_D_over_M']:.3g}, dt^2 K/M {mg['dt2_K_over_M']:.3g} (limit {opts['margin']:g}); "
                  f"{res.rejected} step(s) rejected and retried smaller")
    return rep, tuned
