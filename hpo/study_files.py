"""What a study leaves in its folder: the best config, the trials as CSV, the study's plots and
the summary of best against default."""

from __future__ import annotations

import csv
import io
import math
import sys
import warnings
from pathlib import Path
from typing import Any

import optuna
from optuna.trial import TrialState

from algos.core.config import config_from_dict, save_config
from algos.core.io import CorruptFile, atomic_write_bytes, atomic_write_png, read_json
from algos.registry import algorithm
from hpo.study import search_space
from hpo.validated_pick import validation_table
from hpo.workers import sittings, spent_wall_s, stopped

IMPORTANCE = optuna.importance.PedAnovaImportanceEvaluator
"""PED-ANOVA, Optuna 5's default importance evaluator (the paper's Optuna used fANOVA, which
needs scikit-learn); its arguments are given explicitly in :func:`write_plots`."""


def best_trial(study: optuna.Study) -> optuna.trial.FrozenTrial | None:
    complete = study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
    return max(complete, key=lambda t: t.value) if complete else None


def baseline_trial(study: optuna.Study) -> optuna.trial.FrozenTrial | None:
    done = (TrialState.COMPLETE, TrialState.PRUNED, TrialState.FAIL)
    baselines = [
        t for t in study.get_trials(deepcopy=False, states=done) if t.user_attrs.get("baseline")
    ]
    finished = [t for t in baselines if t.state != TrialState.FAIL]  # not one interrupted
    return (finished or baselines or [None])[0]


def write_best_config(study: optuna.Study, algo: str, path: Path) -> Path | None:
    """The best trial's full config as the JSON that ``algos.train --config`` loads unchanged."""
    best = best_trial(study)
    if best is None:
        return None
    cls = algorithm(algo).agent_class.config_class
    config = config_from_dict(cls, best.user_attrs["config"])
    save_config(
        config,
        path,
        algo=algo,
        study=study.study_name,
        trial=best.number,
        score=best.value,
        settings=study.user_attrs.get("settings"),
    )
    return path


def study_space(study: optuna.Study, algo: str) -> tuple[Any, ...]:
    """The fields ``study`` searched (its recorded settings' space; the paper's before)."""
    return search_space({"algo": algo, **(study.user_attrs.get("settings") or {})})


def trained_value(trial: optuna.trial.FrozenTrial, name: str) -> Any:
    """The value of field ``name`` the trial trained with: its recorded config's, which the
    algorithm's ``fit_sampled`` may have lowered from the sampled ``trial.params`` (SAC's
    replay cap, PPO's minibatch cut to the rollout); the sampled value for a trial with no
    recorded config; "" where the trial has neither."""
    config = trial.user_attrs.get("config")
    if config is not None and name in config:
        return config[name]
    return trial.params.get(name, "")


def write_trials_csv(study: optuna.Study, algo: str, path: Path) -> Path:
    """One row per trial: number, state, score, wall time, every searched field as trained
    (:func:`trained_value`), the reason a trial failed or was pruned, and whether it is the
    baseline."""
    names = [p.name for p in study_space(study, algo)]
    out = io.StringIO()
    writer = csv.writer(out)
    writer.writerow(["number", "state", "score", "wall_s", *names, "baseline", "known",
                     "resumed_at", "reason"])  # fmt: skip
    for t in study.get_trials(deepcopy=False):
        reason = t.user_attrs.get("fail_reason") or t.user_attrs.get("pruned_reason") or ""
        writer.writerow(
            [
                t.number,
                t.state.name,
                "" if t.value is None else f"{t.value:.6f}",
                f"{t.user_attrs.get('wall_s', math.nan):.1f}",
                *(trained_value(t, n) for n in names),
                bool(t.user_attrs.get("baseline")),
                t.user_attrs.get("known", ""),
                min(t.user_attrs["resumed"].values()) if t.user_attrs.get("resumed") else "",
                reason,
            ]
        )
    atomic_write_bytes(path, out.getvalue().encode())
    return path


def score_name(settings: dict[str, Any]) -> str:
    """What a trial's value is, as the study plots' axes name it (Optuna's "Objective Value")."""
    if settings.get("metric", "success") == "reward":
        return "training reward (ep_rew_mean, last evaluation)"
    if settings.get("metric") == "return":
        return f"mean return ({settings['eval_episodes']} episodes of {settings['env']})"
    targets = settings.get("eval_targets")
    return f"success (5-step, {targets:,} targets)" if targets else "success (5-step)"


def write_plots(study: optuna.Study, folder: Path) -> dict[str, Path | str]:
    """optimization_history.png, parallel_coordinate.png and param_importances.png (matplotlib
    back end of ``optuna.visualization``); a plot that cannot be drawn yet (too few complete
    trials) is named with the reason instead."""
    import matplotlib.pyplot as plt  # optuna draws with pyplot; headless, it picks Agg itself
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter
    from optuna.visualization import matplotlib as ovm

    evaluator = IMPORTANCE(target_quantile=0.1, region_quantile=1.0, evaluate_on_local=True)
    score = score_name(study.user_attrs.get("settings", {}))
    plots = {
        "optimization_history": lambda: _history(ovm, study, score),
        "parallel_coordinate": lambda: ovm.plot_parallel_coordinate(study, target_name=score),
        "param_importances": lambda: ovm.plot_param_importances(
            study, evaluator=evaluator, target_name=score
        ),
    }
    written: dict[str, Path | str] = {}
    complete = len(study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,)))
    for name, draw in plots.items():
        if complete < 2:
            written[name] = f"not drawn: {complete} complete trial(s), need 2"
            continue
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # optuna's ExperimentalWarning for matplotlib
                axes = draw()
            figure = axes.flatten()[0].figure if hasattr(axes, "flatten") else axes.figure
            figure.set_size_inches(10, 5.5)
            if name == "parallel_coordinate":  # an axis a parameter: room for each one's ticks
                width = 1.6 * len(study.best_trial.params) + 3
                figure.set_size_inches(max(10.0, width), 6.0)
                main = axes.flatten()[0] if hasattr(axes, "flatten") else axes
                for label in main.get_xticklabels():
                    label.set_rotation(25)
                    label.set_horizontalalignment("right")
                for ax in figure.axes:  # log axes label their minor ticks too: not here
                    ax.tick_params(which="both", labelsize=7)
                    ax.yaxis.set_minor_formatter(NullFormatter())
                    if ax.get_yscale() == "log":  # n_steps, batch_size: 1-2-5 ticks, as numbers
                        ax.yaxis.set_major_locator(LogLocator(base=10, subs=(1, 2, 5)))
                        ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
                    if ax is not main:  # each parameter's own axis: its grid would cross all
                        ax.grid(False)
                for lines in main.collections:  # Blues ends in white: lost on the grey ground
                    lines.set_cmap("viridis")
                    if lines.colorbar is not None:
                        lines.colorbar.update_normal(lines)
            figure.tight_layout()
            written[name] = atomic_write_png(figure, folder / f"{name}.png", dpi=110)
        except (ValueError, RuntimeError) as error:
            written[name] = f"not drawn: {error}"
        finally:
            plt.close("all")
    return written


def _history(ovm: Any, study: optuna.Study, score: str) -> Any:
    """Optuna's optimisation history (complete trials only), titled with how many pruned trials
    it leaves out: a pruned trial has no score."""
    axes = ovm.plot_optimization_history(study, target_name=score)
    pruned = len(study.get_trials(deepcopy=False, states=(TrialState.PRUNED,)))
    if pruned:
        axes.set_title(f"Optimization history: complete trials ({pruned} pruned ones, with no "
                       "score, left out)", fontsize=10)  # fmt: skip
    return axes


def trained_steps(study: optuna.Study) -> dict[str, Any]:
    """What the pruner saved: env steps the complete and pruned trials trained over all their
    seeds, the same trials' steps had none been stopped early, and how many pruned trials
    stopped at each evaluation step (0: before their first, a SAC trial that diverged). A trial
    pruned between evaluations (diverged) counts up to its last one: a lower bound."""
    settings = study.user_attrs.get("settings", {})
    budget, seeds = settings.get("timesteps"), len(settings.get("seeds", [0]))
    trained = unpruned = 0
    stops: dict[int, int] = {}
    finished = (TrialState.COMPLETE, TrialState.PRUNED)
    for t in study.get_trials(deepcopy=False, states=finished) if budget else []:
        last = max(t.intermediate_values, default=0)
        trained += seeds * (budget if t.state == TrialState.COMPLETE else last)
        unpruned += seeds * budget
        if t.state == TrialState.PRUNED:
            stops[last] = stops.get(last, 0) + 1
    return {"trained": trained, "unpruned": unpruned, "pruned_at": dict(sorted(stops.items()))}


def budget_text(hours: float) -> str:
    """A time budget as a person reads it: ``4 h``, ``1.5 h``, ``4 min``, ``3.6 s``."""
    if hours >= 1:
        return f"{hours:g} h"
    if hours * 60 >= 1:
        return f"{round(hours * 60, 2):g} min"
    return f"{round(hours * 3600, 2):g} s"


def summary_table(study: optuna.Study, algo: str) -> str:
    """Markdown: each searched field's default (the baseline trial) and best value, the scores."""
    best, base = best_trial(study), baseline_trial(study)
    states = {s.name: 0 for s in (TrialState.COMPLETE, TrialState.PRUNED, TrialState.FAIL)}
    outside = 0  # failed trials stopped by Ctrl-C or the time budget
    for t in study.get_trials(deepcopy=False):
        if t.state.name in states:
            states[t.state.name] += 1
        outside += t.state == TrialState.FAIL and stopped(t)
    # "done" as the progress bar counts: complete and pruned (the failed hold no slot)
    done = states["COMPLETE"] + states["PRUNED"]
    lines = [
        f"study {study.study_name!r}: {done} trials done (complete {states['COMPLETE']}, "
        f"pruned {states['PRUNED']}), {states['FAIL']} failed"
        + (
            f" ({outside} of the failed were stopped by Ctrl-C, the time budget or a full disk, "
            "their slots run again)"
            if outside
            else ""
        ),
        "",
        "| field | default (baseline trial) | best |",
        "|---|---|---|",
    ]

    def show(trial: optuna.trial.FrozenTrial | None, name: str) -> str:
        value = "" if trial is None else trained_value(trial, name)
        if value == "":
            return "-"
        return f"{value:.4g}" if isinstance(value, float) else str(value)

    for param in study_space(study, algo):
        lines.append(f"| {param.name} | {show(base, param.name)} | {show(best, param.name)} |")

    def score(trial: optuna.trial.FrozenTrial | None) -> str:
        if trial is None:
            return "-"
        if trial.state != TrialState.COMPLETE:
            return f"{trial.state.name.lower()}"
        return f"{trial.value:.4f} (trial {trial.number})"

    metric = study.user_attrs.get("settings", {}).get("metric", "success")
    lines.append(f"| **score ({metric})** | {score(base)} | {score(best)} |")
    steps = trained_steps(study)
    if steps["unpruned"]:  # 0 without trials or a budget to count against
        stops = ", ".join(
            f"{n} at {s:,}" if s else f"{n} before their first evaluation"
            for s, n in steps["pruned_at"].items()
        )
        share = steps["trained"] / steps["unpruned"]
        text = (f"The complete and pruned trials trained {steps['trained']:,} env steps over "
                f"their seeds, {share:.0%} of what they would have unpruned")  # fmt: skip
        lines += ["", text + (f" (pruned: {stops})." if stops else ".")]
    resumed = [t.number for t in study.get_trials(deepcopy=False) if t.user_attrs.get("resumed")]
    if resumed:
        lines += ["", f"Trials {', '.join(map(str, resumed))} went on from the resume points of "
                  "a trial stopped from outside (`resumed_at` in trials.csv)."]  # fmt: skip
    stacked = [t for t in study.get_trials(deepcopy=False) if t.user_attrs.get("stacked")]
    if stacked:
        lines += ["", f"{len(stacked)} trial(s) trained their seeds stacked (`--stack-seeds`: "
                  "together in one process, each as alone up to float rounding; the groups are "
                  "each trial's `stacked` attribute)."]  # fmt: skip
    held = sittings(study)
    if held:
        total = spent_wall_s(study)
        text = (f"Wall time: {total:,.0f} s ({total / 3600:.2f} h) over {len(held)} "
                "sitting(s) of `hpo.run` (each rerun resumes the study; sittings at the same "
                "time count their overlap once).")  # fmt: skip
        budget = held[-1].get("time_budget_h")
        if budget is not None:
            spent = held[-1].get("out_of_time")
            text += f" Time budget {budget_text(budget)}" + (
                ": spent, the study stopped there." if spent else "."
            )
        lines += ["", text]
    return "\n".join(lines)


def dashboard_hint(storage_url: str) -> str:
    return f"optuna-dashboard {storage_url}"


def write_outputs(study: optuna.Study, algo: str, folder: Path) -> dict[str, Any]:
    """Every output file; returns what was written (paths, or why a plot was not drawn).

    ``study_best_config.json`` is the study's best trial. ``best_config.json`` is the same until
    ``hpo.validate`` has checked the best trials at the horizon; from then on it is the
    validated pick, and summary.md keeps the validation's table (``validation.json``).
    """
    folder.mkdir(parents=True, exist_ok=True)
    validation = folder / "validation.json"
    study_best = write_best_config(study, algo, folder / "study_best_config.json")
    best = folder / "best_config.json"
    if not validation.is_file() and study_best is not None:
        atomic_write_bytes(best, study_best.read_bytes())
    written: dict[str, Any] = {
        "best_config": best if best.is_file() else None,
        "study_best_config": study_best,
        "trials": write_trials_csv(study, algo, folder / "trials.csv"),
    }
    written.update(write_plots(study, folder))
    table = summary_table(study, algo)
    record = None
    if validation.is_file():
        try:
            record = read_json(validation, "summary.md is written without its validation; "
                               "rerun hpo.validate on the study to write it again")  # fmt: skip
        except CorruptFile as error:
            print(error, file=sys.stderr)
    if record is not None:
        table += "\n\n" + validation_table(record)
        current = best_trial(study)
        if current is not None and record["study_best"] != current.number:
            table += (
                "\n\nThe study has a new best trial since this validation: move validation/ "
                "away and run hpo.validate again."
            )
        written["validation"] = validation
    atomic_write_bytes(folder / "summary.md", (table + "\n").encode())
    written["summary"] = folder / "summary.md"
    return written
