"""Trials per hour of ``hpo.run`` on this machine, with one worker and with several.

    python -m hpo.bench --algo ppo --timesteps 100000 --trials 6 --workers 1 2

Each row is a fresh study in a temporary folder (journal storage, no pruner, so every trial
runs its whole budget; the sampled configs follow the sampler seed, so rows with the same number
of workers train the same configs). The ratio compares each row with the one-worker row of the
same run. Trial cost depends on the sampled configs (a PPO minibatch of 16 costs four times the
updates of one of 64), so figures are for the stated seed and trial count.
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
from hpo.study import open_storage


def trials_per_hour(algo: str, timesteps: int, trials: int, workers: int, eval_targets: int):
    """(trials per hour, mean trial wall time in s) of one fresh study."""
    with tempfile.TemporaryDirectory() as folder:
        args = ["--algo", algo, "--timesteps", str(timesteps), "--n-trials", str(trials),
                "--workers", str(workers), "--pruner", "none", "--eval-targets",
                str(eval_targets), "--n-evaluations", "1", "--out", folder]  # fmt: skip
        start = time.perf_counter()
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
            code = hpo_main(args)
        elapsed = time.perf_counter() - start
        if code != 0:
            raise RuntimeError(f"hpo.run {' '.join(args)} exited with {code}")
        storage, _ = open_storage(None, Path(folder) / f"kin-panda-{algo}")
        study = optuna.load_study(study_name=f"kin-panda-{algo}", storage=storage)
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
    print(f"# hpo.run trials per hour, {args.algo}, {args.timesteps:,} env steps per trial")
    print(f"{platform.node()}: {platform.machine()}, torch {torch.__version__}, 1 thread/worker;")
    print(f"{args.trials} trials per study (the baseline and random warm-up), no pruner")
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
