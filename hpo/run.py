"""Tune PPO or SAC with Optuna's TPE sampler: ``python -m hpo.run``.

    python -m hpo.run                                # the default study: PPO, ~10 min, 2 workers
    python -m hpo.run --algo sac                     # SAC's: 100 trials or 1 h, whichever first
    python -m hpo.run --algo sac --n-trials 50 --timesteps 20000 --time-budget none
    python -m hpo.run --storage sqlite:///runs/hpo/studies.db --study-name mine

A warm-up of random trials (``--n-startup-trials``), then TPE, over the paper's search space on
top of a base config; the base config itself runs first, as a known baseline trial. Each trial
trains for ``--timesteps`` env steps and is scored by the 5-step success rate on a fixed set of
``--eval-targets`` targets, with ``--n-evaluations`` evaluations reported for pruning (on
another ``--env``, by the mean return of ``--eval-episodes`` episodes on fixed seeds).

The study lives in its storage (by default Optuna's journal file under ``runs/hpo/<study>/``);
rerunning the same command resumes it until ``--n-trials`` trials exist, counted over all
workers, or until ``--time-budget`` hours of wall time are spent over all its sittings (a
trial running at the budget stops and is run again by a rerun with a larger one). Ctrl-C stops
cleanly: finished trials are kept, the interrupted ones run again on the rerun. The folder
receives best_config.json (``python -m algos.train --config`` loads it), trials.csv, summary.md
and the plots.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import platform
import shlex
import sys
import time
from collections.abc import Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import optuna
import torch

from algos.core.io import disk_full, disk_full_text
from algos.core.provenance import cpu_model, machine, versions
from algos.core.threads import DEFAULT_THREADS, thread_settings
from algos.parsing import command_parser, parse_int_list
from algos.registry import ALGOS, algorithm, stacking_algos
from algos.runs.processes import stop_on_sigterm
from hpo.errors import StudyError
from hpo.sitting import (
    SittingRecord,
    StudyRequest,
    finished_trials,
    hours_text,
    parse_hours,
    run_workers,
)
from hpo.storage import STORAGE_ENV, HeartbeatOptions, open_storage, redact_argv
from hpo.study import (
    METRICS,
    PRUNERS,
    StudySettings,
    check_settings,
    ensure_baseline,
    make_sampler,
    open_study,
)
from hpo.study_files import budget_text, dashboard_hint, write_outputs
from hpo.validate import plan as validate_plan
from hpo.validate import run_validation
from hpo.workers import spent_wall_s


def by_algo(field: str, show=str) -> str:
    """``(default: PPO x, SAC y, SAC --space paper z)`` for a setting whose default depends on
    ``--algo`` (and ``--space``): each algorithm's default study, then each other space's where
    it differs."""
    studies = {"n_trials": "n_trials", "time_budget": "time_budget_h",
               "resume_every": "resume_every"}  # fmt: skip

    def value(algo: str, space: str) -> Any:
        if field in studies:
            return getattr(algorithm(algo).study(space), studies[field])
        return getattr(StudySettings.for_algo(algo, space=space), field)

    values = {}
    for algo, entry in ALGOS.items():
        first = value(algo, entry.default_space)
        values[algo.upper()] = first
        for space in entry.spaces:
            if field != "space" and space != entry.default_space and value(algo, space) != first:
                values[f"{algo.upper()} --space {space}"] = value(algo, space)
    return "(default: " + ", ".join(f"{a} {show(v)}" for a, v in values.items()) + ")"


def _progress(done: int, asked: int) -> str:
    """``3 of 6 trials done``; a study already past ``--n-trials`` says so, not ``150 of 6``."""
    if done >= asked:
        return f"{done} trials done, {asked} asked for: nothing to run (raise --n-trials for more)"
    return f"{done} of {asked} trials done"


def _steps(text: str, flag: str) -> int:
    """One number of env steps >= 0 (``2k``, ``2e3`` and ``2000`` are the same)."""
    values = parse_int_list(text, flag)
    if len(values) != 1 or values[0] < 0:
        raise ValueError(f"{flag} {text!r}: one number of env steps, >= 0")
    return values[0]


def _seeds(seeds: tuple[int, ...]) -> str:
    return ",".join(map(str, seeds))


def _sources(sources: tuple[str, ...]) -> str:
    return " ".join(sources) or "none"


def build_parser() -> argparse.ArgumentParser:
    d = StudySettings()
    p = command_parser("python -m hpo.run", __doc__)
    per_algo = argparse.SUPPRESS  # resolved after parsing, from --algo (StudySettings.for_algo)
    p.add_argument("--algo", choices=sorted(ALGOS), default=d.algo, help="what to tune")
    p.add_argument("--n-trials", type=int, default=per_algo,
                   help="total trials of the study, over all workers and reruns "
                        + by_algo("n_trials"))  # fmt: skip
    p.add_argument("--time-budget", default=per_algo, metavar="HOURS",
                   help="wall time of the whole study, over every sitting (4, 4h, 90m; none or "
                        "0: no budget; at most 10,000 h): no trial starts past it and a running "
                        "one stops, failed 'out of time' (a rerun with a larger budget runs its "
                        "slot again) " + by_algo("time_budget", hours_text))  # fmt: skip
    p.add_argument("--timesteps", type=str, default=str(d.timesteps),
                   help="env steps per trial (20k, 2e4 and 20000 are the same)")  # fmt: skip
    p.add_argument("--space", default=per_algo, metavar="NAME",
                   help="the search space: paper (the paper's tables 3 and 4) or, for SAC, "
                        "batched (n_envs, batches up to 4,096, gradient steps per vector step, "
                        "and the paper's fields) " + by_algo("space"))  # fmt: skip
    p.add_argument("--base", default=per_algo,
                   help="preset or config file the sampled fields go on top of "
                        + by_algo("base"))  # fmt: skip
    p.add_argument("--enqueue", nargs="*", default=per_algo, metavar="CONFIG",
                   help="presets or config files run as known trials after the baseline "
                        + by_algo("enqueue", _sources))  # fmt: skip
    p.add_argument(
        "--n-startup-trials",
        type=int,
        default=per_algo,
        help="random warm-up trials before TPE " + by_algo("n_startup_trials"),
    )
    p.add_argument("--pruner", choices=PRUNERS, default=per_algo,
                   help="stops a trial early on its intermediate evaluations "
                        + by_algo("pruner"))  # fmt: skip
    p.add_argument("--n-evaluations", type=int, default=d.n_evaluations,
                   help="evaluations per trial, evenly spaced")  # fmt: skip
    p.add_argument("--score-last", type=int, default=per_algo,
                   help="the score is the mean of the last N evaluations "
                        + by_algo("score_last"))  # fmt: skip
    p.add_argument("--metric", choices=METRICS, default=None,
                   help="the score: the 5-step success rate (the reach task's default), the mean "
                        "return of the evaluation's episodes (any other --env's default), or the "
                        "training episodes' mean reward")  # fmt: skip
    p.add_argument("--eval-targets", type=int, default=d.eval_targets,
                   help="targets of each evaluation (one fixed set for every trial)")  # fmt: skip
    p.add_argument("--env", default=d.env, metavar="ID",
                   help=f"the Gymnasium env trials train on (default {d.env}); any registered "
                        "env with Box spaces, scored by its mean return over --eval-episodes "
                        "deterministic episodes")  # fmt: skip
    p.add_argument("--env-package", action="append", default=[], metavar="MODULE",
                   help="import MODULE first, to register --env (repeatable)")  # fmt: skip
    p.add_argument(
        "--eval-episodes",
        type=int,
        default=d.eval_episodes,
        help=f"episodes of each evaluation on an --env other than {d.env}",
    )
    p.add_argument("--seeds", type=str, default=per_algo,
                   help="training seeds of every trial; the score is their mean "
                        + by_algo("seeds", _seeds))  # fmt: skip
    p.add_argument("--sampler-seed", type=int, default=d.sampler_seed,
                   help="seed of TPE (worker k uses seed + k)")  # fmt: skip
    p.add_argument("--multivariate", action="store_true", help="TPE's multivariate mode")
    p.add_argument("--constant-liar", action="store_true", help="TPE's constant liar")
    p.add_argument("--workers", type=int, default=2, help="processes on this machine")
    p.add_argument("--storage", default=None,  # not the variable's value: --help would show it
                   help=f"RDB URL or journal .log path (default: ${STORAGE_ENV} if set, else the "
                        "study folder's journal); put a URL with a password in "
                        f"${STORAGE_ENV}, not here: arguments are visible in ps")  # fmt: skip
    p.add_argument("--study-name", default=argparse.SUPPRESS,
                   help="the study, its folder under --out; default kin-panda-ALGO, as "
                        "kin-panda-ppo")  # fmt: skip
    beat = HeartbeatOptions()
    p.add_argument("--heartbeat-interval", type=int, default=beat.interval,
                   help="database storages: seconds between a worker's heartbeats")  # fmt: skip
    p.add_argument("--grace-period", type=int, default=beat.grace,
                   help="database storages: silence after which a trial is failed")  # fmt: skip
    p.add_argument("--retry-stale", type=int, default=beat.retry,
                   help="database storages: re-run a stale trial's parameters N times")  # fmt: skip
    p.add_argument("--resume-every", type=str, default=per_algo, metavar="STEPS",
                   help="env steps between a trial's resume points, so a trial stopped from "
                        "outside goes on where it stopped when its config runs again; 0: none "
                        + by_algo("resume_every"))  # fmt: skip
    p.add_argument("--stack-seeds", type=int, default=1, metavar="N",
                   help=f"up to N seeds of a trial (--seeds) trained together in one process, "
                        f"and of a validated one (--validate), for "
                        f"{' and '.join(stacking_algos()).upper()} (each as alone up to float "
                        "rounding; the trial's 'stacked' attribute names them)")  # fmt: skip
    p.add_argument("--out", type=Path, default=Path("runs/hpo"), help="parent of study folders")
    p.add_argument("--validate", type=int, nargs="?", const=3, default=0, metavar="K",
                   help="then train the K (3) best trials again to 100K steps on unseen seeds "
                        "(python -m hpo.validate); 0: no validation")  # fmt: skip
    p.add_argument("--quiet", action="store_true",
                   help="no progress bar, as in a notebook: the summary and any warning or "
                        "error still print")  # fmt: skip
    return p


def request_from(args: argparse.Namespace) -> StudyRequest:
    """The sitting ``hpo.run``'s parsed command line asks for; ``ValueError`` names a bad
    option."""
    timesteps = parse_int_list(args.timesteps, "--timesteps")
    if len(timesteps) != 1:
        raise ValueError(f"--timesteps {args.timesteps!r}: one number")
    given = {
        "seeds": tuple(parse_int_list(args.seeds, "seed")) if "seeds" in args else None,
        "pruner": getattr(args, "pruner", None),
        "n_startup_trials": getattr(args, "n_startup_trials", None),
        "score_last": getattr(args, "score_last", None),
        "enqueue": tuple(args.enqueue) if "enqueue" in args else None,
        "space": getattr(args, "space", None),
        "base": getattr(args, "base", None),
    }
    settings = StudySettings.for_algo(
        args.algo,
        timesteps=timesteps[0],
        n_evaluations=args.n_evaluations,
        eval_targets=args.eval_targets,
        metric=args.metric or ("success" if args.env == StudySettings.env else "return"),
        env=args.env,
        env_packages=tuple(args.env_package),
        eval_episodes=args.eval_episodes,
        sampler_seed=args.sampler_seed,
        multivariate=args.multivariate,
        constant_liar=args.constant_liar,
        **{k: v for k, v in given.items() if v is not None},
    )
    fields: dict[str, Any] = {}
    if "n_trials" in args:
        fields["n_trials"] = args.n_trials
    if "time_budget" in args:
        fields["time_budget_h"] = parse_hours(args.time_budget)
    if "resume_every" in args:
        fields["resume_every"] = _steps(args.resume_every, "--resume-every")
    return StudyRequest.for_algo(
        settings,
        workers=args.workers,
        storage=args.storage,
        study_name=getattr(args, "study_name", None),
        heartbeat=HeartbeatOptions(args.heartbeat_interval, args.grace_period, args.retry_stale),
        stack_seeds=args.stack_seeds,
        out=args.out,
        validate=args.validate,
        quiet=args.quiet,
        **fields,
    )


def open_sitting(request: StudyRequest, command: Sequence[str]) -> tuple[optuna.Study, str]:
    """The request's study, opened (made, or checked against its record) in its storage, the
    base config and every known config checked first; and where it lives, as it is shown.
    ``command``: the ``hpo.run`` arguments, as the study records how it was made.
    ``ValueError`` or ``StudyError`` names what is wrong before anything is written."""
    torch.set_num_threads(1)
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    check_settings(request.settings)  # a bad --base or --enqueue is refused before any file
    opened, storage_url = open_storage(request.storage_used, request.folder, request.heartbeat)
    record = {
        "command": shlex.join([sys.executable, "-m", "hpo.run", *redact_argv(command)]),
        "versions": versions(),
        "machine": machine(),
        "cpu": cpu_model(),  # where the study was created; each sitting records its own
        "threads": thread_settings(DEFAULT_THREADS),  # each trial's runs hold this count
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
    }
    return open_study(opened, request.name, request.settings, record), storage_url


def run_study(request: StudyRequest) -> int:
    """One sitting of ``request``, as ``python -m hpo.run`` with :meth:`StudyRequest.command`'s
    arguments runs it; returns its exit code. A bad request raises what names its fault."""
    study, storage_url = open_sitting(request, request.command())
    return sit(request, study, storage_url)


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        request = request_from(args)
        study, storage_url = open_sitting(request, argv)
    except (ValueError, StudyError) as error:
        parser.error(str(error))
    return sit(request, study, storage_url)


def sit(request: StudyRequest, study: optuna.Study, storage_url: str) -> int:
    """The sitting: trials until the study has ``n_trials`` or its budget is spent, its outputs
    written, then the validation asked for; returns the exit code (130: interrupted)."""
    settings, folder, name = request.settings, request.folder, request.name
    storage = request.storage_used
    folder.mkdir(parents=True, exist_ok=True)
    stop_on_sigterm()
    stored = len(study.get_trials(deepcopy=False))  # 0 for a new study: see sampler_seed
    study.sampler = make_sampler(settings, worker=0, stored=stored)
    ensure_baseline(study, settings)
    already = finished_trials(study)
    spent = spent_wall_s(study)
    hours = request.time_budget_h
    budget = "" if hours is None else (
        f"; {budget_text(spent / 3600)} of its {budget_text(hours)} budget spent"
    )  # fmt: skip
    print(
        f"study {name!r} ({settings.algo}, {settings.timesteps:,} env steps per trial) in "
        f"{storage_url}: {_progress(already, request.n_trials)}{budget}; "
        f"{request.workers} worker(s)",
        flush=True,
    )
    start = time.perf_counter()
    deadline = None if hours is None else time.time() + hours * 3600 - spent
    interrupted, out_of_time = False, True  # a spent budget: no sitting
    if already >= request.n_trials:  # nothing to run: no workers to start (5 s of a bar)
        out_of_time = False
    elif deadline is None or time.time() < deadline:
        record = SittingRecord(study, request.workers, hours)
        try:
            interrupted = run_workers(study, request, stored, deadline)
        except (StudyError, OSError) as error:  # a full disk, a damaged journal line, failures
            if isinstance(error, OSError) and not disk_full(error):
                raise
            with contextlib.suppress(OSError):  # what can be written is (trials.csv among it)
                record.close(interrupted=True, out_of_time=False)
                write_outputs(study, settings.algo, folder)
            if isinstance(error, OSError):
                error = f"{disk_full_text(error)}; free some space and rerun the same command: "
                "the stopped trials run again first"
            print(f"error: {error}", file=sys.stderr)
            return 1
        out_of_time = deadline is not None and time.time() >= deadline
        record.close(interrupted, out_of_time)
    try:
        written = write_outputs(study, settings.algo, folder)
    except OSError as error:
        if not disk_full(error):
            raise
        print(f"error: {disk_full_text(error)}: the study is kept, its outputs are not all "
              "written; free some space and rerun the same command", file=sys.stderr)  # fmt: skip
        return 1
    print()
    print((folder / "summary.md").read_text())
    print(f"\nwall time {time.perf_counter() - start:,.0f} s on {platform.node()}")
    print(f"written to {folder}/:")
    for what, where in written.items():
        print(f"  {what}: {where}")
    hint = dashboard_hint(storage_url)
    if storage is not None and storage_url != storage:  # a password was masked
        from_env = request.storage is None or os.environ.get(STORAGE_ENV) == storage
        hint = dashboard_hint(f'"${STORAGE_ENV}"') if from_env else f"{hint} (with your password)"
    print(f"open the study: {hint}")
    if written["best_config"] is not None:
        print(
            f"train the best config: python -m algos.train --algo {settings.algo} --config "
            f"{written['best_config']} --seeds 0-4 --checkpoints 20000,50000,100000"
            + ("" if settings.env == StudySettings.env else f" --env {settings.env}")
            + "".join(f" --env-package {p}" for p in settings.env_packages)
        )
    if interrupted:
        print("interrupted: finished trials are kept; rerun the same command to resume",
              file=sys.stderr)  # fmt: skip
        return 130
    if out_of_time and finished_trials(study) < request.n_trials:
        print(
            f"the study's time budget ({budget_text(hours)} over every sitting) is spent: "
            f"{finished_trials(study)} of {request.n_trials} trials finished; rerun with a "
            "larger --time-budget to go on",
            file=sys.stderr,
        )
    if request.validate:
        try:
            experiment, trials = validate_plan(study, folder, top_k=request.validate,
                                               stack_seeds=request.stack_seeds)  # fmt: skip
        except ValueError as error:
            print(f"no validation: {error}", file=sys.stderr)
            return 1
        return run_validation(study, folder, experiment, trials)
    return 0


if __name__ == "__main__":
    sys.exit(main())
