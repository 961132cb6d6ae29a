"""Trials per hour of ``hpo.run`` on this machine, with one worker and with several.

    python -m hpo.bench --algo ppo --timesteps 100000 --trials 6 --workers 1 2

Each row is a fresh study in a temporary folder (journal storage, no pruner, one training seed
per trial) whose trials are all the base config (``paper-default``), enqueued before the run: so
every row does identical work, whatever the number of workers, and the ratio against the
one-worker row of the same run is the parallel speed-up of ``hpo.run`` itself. (A real study's
trials cost more or less than the base config: a PPO minibatch of 16 makes four times the
updates of one of 64.)
"""

from __future__ import annotations

import argparse
import contextlib
import io
import platform
import tempfile
import time
from pathlib import Path

import optuna
import torch

from hpo.run import main as hpo_main
from hpo.study import StudySettings, baseline_params, open_storage, open_study


def trials_per_hour(algo: str, timesteps: int, trials: int, workers: int, eval_targets: int):
    """(trials per hour, mean trial wall time in s) of one fresh study."""
    with tempfile.TemporaryDirectory() as folder:
        args = ["--algo", algo, "--timesteps", str(timesteps), "--n-trials", str(trials),
                "--workers", str(workers), "--pruner", "none", "--eval-targets",
                str(eval_targets), "--n-evaluations", "1", "--seeds", "0",
                "--out", folder]  # fmt: skip
        settings = StudySettings(algo=algo, timesteps=timesteps, n_evaluations=1,
                                 eval_targets=eval_targets, seeds=(0,), pruner="none")  # fmt: skip
        name = f"kin-panda-{algo}"
        storage, _ = open_storage(None, Path(folder) / name)
        study = open_study(storage, name, settings, {"command": "hpo.bench"})
        for _ in range(trials):  # identical work in every row
            study.enqueue_trial(baseline_params(settings), user_attrs={"baseline": True})
        start = time.perf_counter()
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
            code = hpo_main(args)
        elapsed = time.perf_counter() - start
        if code != 0:
            raise RuntimeError(f"hpo.run {' '.join(args)} exited with {code}")
        study = optuna.load_study(study_name=name, storage=storage)
        walls = [t.user_attrs.get("wall_s", float("nan")) for t in study.get_trials()]
    return 3600 * trials / elapsed, sum(walls) / len(walls)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--algo", choices=["ppo", "sac"], default="ppo")
    parser.add_argument("--timesteps", type=int, default=100_000, help="env steps per trial")
    parser.add_argument("--trials", type=int, default=6, help="trials per study")
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--eval-targets", type=int, default=10_000)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    optuna.logging.set_verbosity(optuna.logging.WARNING)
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
