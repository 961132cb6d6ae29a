"""Trials per hour of ``hpo.run`` on this machine, with one worker and with several.

    python -m hpo.bench --algo ppo --timesteps 100000 --trials 6 --workers 1 2
    python -m hpo.bench --load --workers 2 4 8     # short trials on the journal and PostgreSQL

Each row is a fresh study in a temporary folder (journal storage, no pruner, one training seed
per trial) whose trials are all the base config (``paper-default``), enqueued before the run: so
every row does identical work, whatever the number of workers, and the ratio against the
one-worker row of the same run is the parallel speed-up of ``hpo.run`` itself. (A real study's
trials cost more or less than the base config: a PPO minibatch of 16 makes four times the
updates of one of 64.)
"""

from __future__ import annotations

import contextlib
import io
import itertools
import json
import os
import platform
import tempfile
import time
import uuid
from pathlib import Path
from typing import Any

import optuna
import torch
from optuna.trial import TrialState

from algos.parsing import command_parser
from hpo.run import main as hpo_main
from hpo.storage import open_storage
from hpo.study import StudySettings, baseline_params, open_study


def run_study(
    algo: str,
    timesteps: int,
    trials: int,
    workers: int,
    eval_targets: int,
    storage_url: str | None = None,
    base: dict[str, Any] | None = None,
) -> tuple[float, list[optuna.trial.FrozenTrial]]:
    """Wall time of ``hpo.run`` on a fresh study of ``trials`` identical trials, and its trials.

    ``base``: field overrides of the base config (written to a file that ``--base`` reads).
    """
    with tempfile.TemporaryDirectory() as folder:
        name = f"bench-{uuid.uuid4().hex[:8]}"
        base_source = "paper-default"
        if base:
            base_source = str(Path(folder) / "base.json")
            Path(base_source).write_text(json.dumps({"preset": "paper-default", **base}))
        args = ["--algo", algo, "--timesteps", str(timesteps), "--n-trials", str(trials),
                "--workers", str(workers), "--pruner", "none", "--eval-targets",
                str(eval_targets), "--n-evaluations", "1", "--seeds", "0", "--base", base_source,
                "--study-name", name, "--out", folder]  # fmt: skip
        if storage_url is not None:
            args += ["--storage", storage_url]
        settings = StudySettings(algo=algo, base=base_source, timesteps=timesteps,
                                 n_evaluations=1, eval_targets=eval_targets, seeds=(0,),
                                 pruner="none")  # fmt: skip
        storage, _ = open_storage(storage_url, Path(folder) / name)
        study = open_study(storage, name, settings, {"command": "hpo.bench"})
        for _ in range(trials):  # identical work in every row
            study.enqueue_trial(baseline_params(settings), user_attrs={"baseline": True})
        start = time.perf_counter()
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
            code = hpo_main(args)
        elapsed = time.perf_counter() - start
        if code != 0:
            raise RuntimeError(f"hpo.run {' '.join(args)} exited with {code}")
        return elapsed, optuna.load_study(study_name=name, storage=storage).get_trials()


def trials_per_hour(algo: str, timesteps: int, trials: int, workers: int, eval_targets: int):
    """(trials per hour, mean trial wall time in s) of one fresh study."""
    elapsed, done = run_study(algo, timesteps, trials, workers, eval_targets)
    walls = [t.user_attrs.get("wall_s", float("nan")) for t in done]
    return 3600 * trials / elapsed, sum(walls) / len(walls)


SHORT_TRIAL = {"n_steps": 64, "batch_size": 64, "n_epochs": 1}
"""The load test's trial: one 64-step PPO rollout, one epoch, a 10-target evaluation."""


def storage_overhead(trials: list[optuna.trial.FrozenTrial]) -> float:
    """Seconds per trial a worker spends on the study rather than the objective: from a trial's
    start to its end outside the objective, plus the gap before its worker's next trial (count,
    lock, reap, ask, tell)."""
    costs = []
    by_worker: dict[str, list[optuna.trial.FrozenTrial]] = {}
    for t in trials:
        by_worker.setdefault(t.user_attrs["worker"], []).append(t)
        costs.append(
            (t.datetime_complete - t.datetime_start).total_seconds() - t.user_attrs["wall_s"]
        )
    for runs in by_worker.values():
        runs.sort(key=lambda t: t.datetime_start)
        for previous, following in itertools.pairwise(runs):
            costs.append((following.datetime_start - previous.datetime_complete).total_seconds())
    return sum(costs) / max(len(trials), 1)


def load_table(storages: dict[str, str | None], workers: list[int], trials: int) -> None:
    """Many short trials on each storage: throughput, time per trial outside the objective,
    and trials lost or run twice."""
    print(f"\n# Load: {trials} short trials per study (one 64-step PPO rollout each)")
    print("| storage | workers | trials/s (whole command) | storage overhead per trial, ms | "
          "finished | lost | extra |")  # fmt: skip
    print("|---|---|---|---|---|---|---|")
    for label, url in storages.items():
        for n in workers:
            elapsed, done = run_study("ppo", 64, trials, n, 10, url, SHORT_TRIAL)
            finished = [t for t in done if t.state == TrialState.COMPLETE]
            overhead = storage_overhead(finished)
            lost, extra = max(trials - len(finished), 0), max(len(finished) - trials, 0)
            print(f"| {label} | {n} | {len(finished) / elapsed:,.1f} | {1000 * overhead:,.0f} | "
                  f"{len(finished)} | {lost} | {extra} |", flush=True)  # fmt: skip


def main(argv: list[str] | None = None) -> None:
    parser = command_parser("python -m hpo.bench", __doc__)
    parser.add_argument("--algo", choices=["ppo", "sac"], default="ppo", help="whose trials")
    parser.add_argument("--timesteps", type=int, default=100_000, help="env steps per trial")
    parser.add_argument("--trials", type=int, default=6, help="trials per study")
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2],
                        help="worker counts, one row each")  # fmt: skip
    parser.add_argument("--eval-targets", type=int, default=10_000,
                        help="targets of each trial's evaluation")  # fmt: skip
    parser.add_argument("--load", action="store_true",
                        help="instead: short trials on the journal and PostgreSQL")  # fmt: skip
    parser.add_argument("--postgres", default=os.environ.get("KIN_PANDA_POSTGRES_URL"),
                        help="for --load (default: $KIN_PANDA_POSTGRES_URL)")  # fmt: skip
    parser.add_argument("--load-trials", type=int, default=40, help="--load: trials per study")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    if args.load:
        storages: dict[str, str | None] = {"journal file": None}
        if args.postgres:
            storages["PostgreSQL"] = args.postgres
        else:
            print("no PostgreSQL URL (--postgres or $KIN_PANDA_POSTGRES_URL): journal only")
        load_table(storages, args.workers, args.load_trials)
        return
    print(f"# hpo.run trials per hour, {args.algo}, {args.timesteps:,} env steps per trial")
    print(f"{platform.node()}: {platform.machine()}, torch {torch.__version__}, 1 thread/worker;")
    print(f"{args.trials} trials per study, all the base config (paper-default), no pruner")
    print("| workers | trials/hour | mean trial wall s | vs 1 worker |\n|---|---|---|---|")
    first = None
    for workers in args.workers:
        rate, wall = trials_per_hour(
            args.algo, args.timesteps, args.trials, workers, args.eval_targets
        )
        first = first or rate
        print(f"| {workers} | {rate:,.1f} | {wall:,.1f} | {rate / first:.2f}x |", flush=True)


if __name__ == "__main__":
    main()
