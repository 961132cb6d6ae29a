"""Check a study's best trials at the horizon: ``python -m hpo.validate``.

    python -m hpo.validate runs/hpo/kin-panda-sac       # its 3 best trials, seeds 100-102, 100K
    python -m hpo.run --algo ppo --validate             # the same, right after the study

A study scores each trial at its budget (20,000 env steps by default) on its training seeds.
Neither the paper nor rl-zoo3 looks past that, and a pick can fall later: the old 10K-step SAC
study's best scored 21% and fell to 4% by 100K. So the ``--top-k`` best complete trials
(distinct configs) are trained again from scratch on seeds no study trains on (``--seeds``,
100-102), to ``--timesteps`` with checkpoints at 20K / 50K / 100K, each evaluated on the paper's
test (100,000 targets). Their configs go to ``<study>/validation_configs/``, and the runs are an
``algos.train`` experiment in ``<study>/validation/``, with its layout, its resume (rerun the
same command) and its report.

The pick (:func:`hpo.validated_pick.choose`): the config whose worst checkpoint has the highest 95%
lower bound on its mean success, ties broken by the study's score. A config that is good at the
budget and falls later has a low worst checkpoint, and one that is good on average but unsteady over
seeds has a low bound. ``best_config.json`` becomes that config; the study's own best stays in
``study_best_config.json``, and ``summary.md`` shows the study's scores beside the validated ones
(``validation.json`` holds the same as data). A trial that can no longer be the pick once the
study's best is validated stops at the first checkpoint (:func:`validate`'s two stages).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import optuna
import torch

from algos.core.config import config_from_dict, save_config
from algos.core.io import atomic_write_bytes, read_json, write_json
from algos.evaluate import N_EPISODES, N_TARGETS, SUCCESS
from algos.parsing import command_parser, parse_int_list, parse_overrides
from algos.registry import ALGOS, algorithm, stacking_algos
from algos.runs.experiment import Experiment, build
from algos.runs.folder import process_wall_s, stacked_groups, training_wall_s
from algos.runs.job import DEFAULT_SAVE_EVERY
from algos.runs.processes import stop_on_sigterm
from algos.runs.spec import ExperimentSpec
from algos.runs.summary import summary_score
from hpo.errors import StudyError
from hpo.storage import STORAGE_ENV, load_study_folder
from hpo.validated_pick import (
    RULE,
    VALIDATION_HEADING,
    choose,
    falls,
    label,
    lower_bound,
    top_trials,
    validation_table,
    worst_lower_bound,
)
from kin_panda import ENV_ID

DEFAULT_SEEDS = (100, 101, 102)
"""Validation seeds: no study's default seeds (0, 1) and no report row's (0-4)."""
DEFAULT_CHECKPOINTS = (20_000, 50_000, 100_000)


def trial_config(
    trial: optuna.trial.FrozenTrial, algo: str, overrides: Mapping[str, Any] | None = None
) -> Any:
    """A trial's config, with field ``overrides`` on top (``--set engine=numpy``: SAC's same
    update to float tolerance, faster); ``ValueError`` names a field or value at fault."""
    cls = algorithm(algo).agent_class.config_class
    config = config_from_dict(cls, trial.user_attrs["config"])
    if not overrides:
        return config
    try:
        return config_from_dict(cls, overrides, config)
    except ValueError as error:
        raise ValueError(f"--set: {error}") from None


def save_trial_config(
    study: optuna.Study,
    trial: optuna.trial.FrozenTrial,
    path: Path,
    overrides: Mapping[str, Any] | None = None,
    **metadata: Any,
) -> None:
    """A trial's full config as the JSON ``algos.train --config`` loads, with its provenance."""
    algo = study.user_attrs["settings"]["algo"]
    save_config(trial_config(trial, algo, overrides), path, algo=algo, study=study.study_name,
                trial=trial.number, score=trial.value, **metadata)  # fmt: skip


def validation_spec(
    algo: str,
    configs: Sequence[Path],
    seeds: Sequence[int],
    timesteps: int,
    checkpoints: Sequence[int],
    eval_targets: int,
    folder: Path,
    jobs: int,
    save_every: int = DEFAULT_SAVE_EVERY,
    stack_seeds: int = 1,
    settings: Mapping[str, Any] | None = None,
) -> ExperimentSpec:
    """The validation runs' experiment, ``folder/validation``, on the study's env (its
    ``settings``: ``env``, ``env_packages`` and ``eval_episodes``, where it has them)."""
    settings = settings or {}
    return ExperimentSpec(
        algo=algo, configs=tuple(map(str, configs)), seeds=tuple(sorted(set(seeds))),
        timesteps=timesteps, checkpoints=tuple(sorted(set(checkpoints))),
        eval_targets=eval_targets, out=folder, name="validation", jobs=jobs, tensorboard=False,
        save_every=save_every, stack_seeds=stack_seeds,
        env=settings.get("env", ENV_ID), env_packages=tuple(settings.get("env_packages", ())),
        eval_episodes=settings.get("eval_episodes", N_EPISODES),
    )  # fmt: skip


def plan(
    study: optuna.Study,
    folder: Path,
    top_k: int = 3,
    seeds: Sequence[int] = DEFAULT_SEEDS,
    timesteps: int = 100_000,
    checkpoints: Sequence[int] = DEFAULT_CHECKPOINTS,
    eval_targets: int = N_TARGETS,
    jobs: int = 2,
    save_every: int | None = None,
    stack_seeds: int = 1,
    overrides: Mapping[str, Any] | None = None,
) -> tuple[Experiment, list[optuna.trial.FrozenTrial]]:
    """The validation experiment of ``study`` (in ``folder/validation``), its config files
    written; ``ValueError`` names what is wrong before anything is written. ``save_every``:
    env steps between resume points (default: the algorithm's ``save_every`` in
    ``algos.registry``); ``stack_seeds``: seeds of a trial trained together, for an algorithm
    that stacks them (``algos.train --stack-seeds``); ``overrides``: fields set on every
    trial's config for the runs (:func:`trial_config`; ``best_config.json`` stays the trial's
    own config)."""
    settings = study.user_attrs.get("settings")
    if settings is None:
        raise ValueError(f"study {study.study_name!r} was not made by hpo.run")
    algo = settings["algo"]
    save_every = algorithm(algo).save_every if save_every is None else save_every
    if top_k < 1:
        raise ValueError(f"--top-k={top_k}: must be >= 1")
    if stack_seeds > 1 and algorithm(algo).stack is None:
        raise ValueError(f"--stack-seeds={stack_seeds}: {algo} does not train stacked")
    used = set(settings["seeds"]) & set(seeds)
    if used:
        raise ValueError(f"--seeds {sorted(used)}: the study trains on them; validate on others")
    trials = top_trials(study, top_k)
    if not trials:
        raise ValueError(f"study {study.study_name!r} has no complete trial to validate")
    root = folder / "validation"
    wanted = [label(t) for t in trials]
    existing = root / "experiment.json"
    if existing.is_file():
        then = f"move {root} away to validate again"
        held = [v["label"] for v in read_json(existing, then)["request"]["variants"]]
        if held != wanted:
            raise ValueError(
                f"{root} validated {', '.join(held)}; the study's top {top_k} is now "
                f"{', '.join(wanted)}: move {root} away to validate again"
            )
    configs = [trial_config(t, algo, overrides) for t in trials]  # all checked before any write
    paths = [folder / "validation_configs" / f"{label(t)}.json" for t in trials]
    cls = algorithm(algo).agent_class.config_class
    again = f"move {folder / 'validation_configs'} and {root} away to validate again"
    for config, path in zip(configs, paths, strict=True):
        if path.is_file() and config_from_dict(cls, read_json(path, again)["config"]) != config:
            raise ValueError(f"{path} holds another config (another --set?): {again}")
    with tempfile.TemporaryDirectory() as scratch:  # the whole command checked, nothing kept
        drafts = [Path(scratch) / f"{label(t)}.json" for t in trials]
        for trial, path in zip(trials, drafts, strict=True):
            save_trial_config(study, trial, path, overrides)
        build(validation_spec(algo, drafts, seeds, timesteps, checkpoints, eval_targets, folder,
                              jobs, save_every, stack_seeds, settings))  # fmt: skip
    for trial, path in zip(trials, paths, strict=True):
        if not path.is_file():
            save_trial_config(study, trial, path, overrides)
    spec = validation_spec(algo, paths, seeds, timesteps, checkpoints, eval_targets, folder, jobs,
                           save_every, stack_seeds, settings)  # fmt: skip
    return build(spec), trials


def validate(
    study: optuna.Study, folder: Path, experiment: Experiment, trials: Sequence[Any]
) -> dict[str, Any]:
    """Train what is not complete, choose, and write best_config.json, validation.json and the
    validation section of summary.md; returns validation.json's content.

    In two stages, so no run trains where it cannot change the pick: first the study's best
    to the horizon and the others to the first checkpoint only; then, to the horizon, only
    those whose lower bound at the first checkpoint is not below the best's worst lower
    bound. A trial's worst lower bound is at most its first checkpoint's, so one below can
    never be the pick (:func:`choose`): it stays paused there, resumable, and its row says so."""
    experiment.open()
    first = min(experiment.request["checkpoints"])
    lead, others = label(trials[0]), [label(t) for t in trials[1:]]
    results, summary = experiment.run(stop_at=dict.fromkeys(others, first))
    variants, key = summary["variants"], summary_score(summary)
    bar = worst_lower_bound(variants[lead][key])
    stopped = [n for n in others if lower_bound(variants[n][key][str(first)]) < bar]
    if len(stopped) < len(others):
        later, summary = experiment.run(stop_at=dict.fromkeys(stopped, first))
        results = [*results, *later]  # a run paused in stage 1 is not trained in stage 2
    settings = study.user_attrs["settings"]
    rows = []
    for trial in trials:
        variant = summary["variants"][label(trial)]
        rows.append(
            {
                "trial": trial.number,
                "label": label(trial),
                "score": trial.value,
                "known": trial.user_attrs.get("known")
                or ("baseline" if trial.user_attrs.get("baseline") else None),
                key: variant[key],
                "diverged": variant["diverged"],
                # paused there: a run an earlier validation trained to the end stays whole
                "stopped_at": first if variant.get("paused") else None,
                "stacked_with": stacked_groups(r for r in results if r["label"] == label(trial)),
            }
        )
    pick = choose(rows, key)
    request = experiment.request
    evaluation = request["evaluation"]
    on_env = {"env": request.get("env"), "score_key": key,
              "eval_episodes": evaluation.get("episodes")}  # fmt: skip
    record = {
        "study": study.study_name,
        "rule": RULE if key == SUCCESS.key else RULE.replace("mean success", "mean return"),
        **({} if key == SUCCESS.key else on_env),
        "seeds": request["seeds"],
        "timesteps": request["timesteps"],
        "checkpoints": request["checkpoints"],
        "eval_targets": evaluation.get("n_targets"),
        "study_budget": settings["timesteps"],
        "chosen": pick["trial"],
        "study_best": rows[0]["trial"],
        "stop_bar": {"trial": trials[0].number, "worst_lower_bound": bar},
        "training_s": training_s(experiment, results),
        "rows": [
            {
                **r,
                "worst_lower_bound": worst_lower_bound(r[key]),
                "falls": falls(r[key]),
            }
            for r in rows
        ],
    }
    write_json(folder / "validation.json", record)
    # trials[0] is the study's best (top_trials ranks by score)
    save_trial_config(study, trials[0], folder / "study_best_config.json", settings=settings)
    chosen = next(t for t in trials if t.number == pick["trial"])
    validation = {"rule": record["rule"], "seeds": request["seeds"], key: pick[key]}
    save_trial_config(study, chosen, folder / "best_config.json", settings=settings,
                      validation=validation)  # fmt: skip
    summary_path = folder / "summary.md"
    text = summary_path.read_text() if summary_path.is_file() else ""
    text = text.split(VALIDATION_HEADING)[0].rstrip("\n")
    atomic_write_bytes(summary_path, (text + "\n\n" + validation_table(record) + "\n").encode())
    return record


def training_s(experiment: Experiment, results: Sequence[dict[str, Any]]) -> float:
    """The validation's training time: every run over all its sittings, read from its folder
    (:func:`algos.runs.trainer.training_wall_s`), a stacked process's seeds counting it once."""
    stacked = {(r["label"], r["seed"]): r.get("stacked_with") for r in results}
    return process_wall_s(
        {
            "label": job.label,
            "seed": job.seed,
            "stacked_with": stacked.get((job.label, job.seed)),
            "training_wall_s": training_wall_s(Path(job.folder)),
        }
        for job in experiment.jobs
    )


def build_parser():
    p = command_parser("python -m hpo.validate", __doc__)
    p.add_argument("folder", type=Path, help="the study's folder (hpo.run's --out/--study-name)")
    p.add_argument("--top-k", type=int, default=3, help="best trials to train again")
    p.add_argument("--seeds", default=",".join(map(str, DEFAULT_SEEDS)),
                   help="validation seeds, none of the study's")  # fmt: skip
    p.add_argument("--timesteps", default="100000", help="env steps of each run")
    p.add_argument("--checkpoints", default=",".join(map(str, DEFAULT_CHECKPOINTS)),
                   help="steps evaluated on the paper's test")  # fmt: skip
    p.add_argument("--eval-targets", type=int, default=N_TARGETS, help="targets of each test")
    p.add_argument("--jobs", type=int, default=2, help="runs trained in parallel processes")
    p.add_argument("--stack-seeds", type=int, default=1, metavar="N",
                   help=f"up to N seeds of a trial trained together in one process, for "
                        f"{' and '.join(stacking_algos()).upper()} (each as alone up to float "
                        "rounding; summary.md names them)")  # fmt: skip
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="a field set on every trial's config for the runs, repeatable (SAC's "
                        "engine=numpy: the same update to float tolerance, faster on CPU); "
                        "best_config.json stays the trial's own")  # fmt: skip
    per_algo = ", ".join(f"{a.upper()} {entry.save_every}" for a, entry in ALGOS.items())
    p.add_argument("--save-every", type=int, default=argparse.SUPPRESS,
                   help=f"env steps between resume points; a rerun may change it (default: "
                   f"{per_algo})")  # fmt: skip
    p.add_argument(
        "--storage",
        default=None,
        help=f"the study's storage if not the folder's journal (or ${STORAGE_ENV})",
    )
    p.add_argument("--study-name", default=None,
                   help="default: the journal's only study, else the folder's name")  # fmt: skip
    p.add_argument("--env", default=None, metavar="ID",
                   help="the env the study tuned on, checked (the runs train on the study's "
                        "own env, which it records: hpo.run --env)")  # fmt: skip
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(None if argv is None else list(argv))
    torch.set_num_threads(1)
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    storage = args.storage or os.environ.get(STORAGE_ENV) or None
    try:
        timesteps = parse_int_list(args.timesteps, "--timesteps")
        if len(timesteps) != 1:
            raise ValueError(f"--timesteps {args.timesteps!r}: one number")
        study = load_study_folder(args.folder, storage, args.study_name)
        tuned_on = study.user_attrs.get("settings", {}).get("env", ENV_ID)
        if args.env is not None and args.env != tuned_on:
            raise ValueError(f"--env {args.env}: study {study.study_name!r} tuned on {tuned_on}")
        experiment, trials = plan(
            study,
            args.folder,
            top_k=args.top_k,
            seeds=parse_int_list(args.seeds, "seed"),
            timesteps=timesteps[0],
            checkpoints=parse_int_list(args.checkpoints, "checkpoint"),
            eval_targets=args.eval_targets,
            jobs=args.jobs,
            save_every=getattr(args, "save_every", None),
            stack_seeds=args.stack_seeds,
            overrides=parse_overrides(args.set),
        )
    except (ValueError, StudyError) as error:
        parser.error(str(error))
    return run_validation(study, args.folder, experiment, trials)


def run_validation(
    study: optuna.Study, folder: Path, experiment: Experiment, trials: Sequence[Any]
) -> int:
    """Validate with progress lines; the exit status (130 when interrupted: rerun resumes)."""
    stop_on_sigterm()
    print(
        f"validating trials {', '.join(str(t.number) for t in trials)} of {study.study_name!r}: "
        f"{experiment.complete_runs()} of {len(experiment.jobs)} runs complete, in "
        f"{experiment.root}",
        flush=True,
    )
    try:
        record = validate(study, folder, experiment, trials)
    except ValueError as error:  # another experiment in validation/: nothing was trained
        print(f"hpo.validate: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(
            f"\ninterrupted: {experiment.complete_runs()} of {len(experiment.jobs)} runs "
            "complete; rerun the same command to resume",
            file=sys.stderr,
        )
        return 130
    print(validation_table(record))
    print(f"\nbest_config.json: trial {record['chosen']} (validated); "
          f"study_best_config.json: trial {record['study_best']}")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
