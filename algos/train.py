"""Train configs on several seeds, checkpoint, evaluate with the paper's test, compare.

    python -m algos.train --algo ppo --config sb3 --timesteps 100000 \\
        --checkpoints 20000,50000,100000 --seeds 0-4 --jobs 2

One experiment is one or more configs (``--config``: preset names or files, such as the tuner's
``best_config.json``), optionally crossed with field overrides (``--set clip_range=0.1,0.2``:
an ablation), each trained on the same seeds and evaluated on the same targets. It writes::

    runs/<name>/experiment.json          what was asked (configs, seeds, budget), command, versions
    runs/<name>/<variant>/seed_<s>/
        config.json                      the full resolved config of this run
        metrics.csv                      training metrics, one row per rollout (SAC: 1,000 steps)
        tensorboard/                     the same, for TensorBoard (when it is installed)
        checkpoints/step_<c>.pt          the agent at each checkpoint (SAC's with its replay buffer)
        checkpoints/resume.pt            the latest resume point (every --save-every steps)
        eval/step_<c>.json               the paper's test of that checkpoint
        resumes.json                     each resume of the run: from which step, when, git commit
        result.json                      written last: the run is complete
    runs/<name>/summary.json, table.csv, report.md, curves.png

``--library sb3`` trains Stable-Baselines3's PPO or SAC with the same configs instead (the
fields both libraries have, ``algos/sb3.py``), logged, checkpointed (``step_<c>.zip``) and
evaluated through the same code, so ours and SB3's stand side by side on identical work. An
interrupted SB3 run resumes as ours do, from ``resume.zip`` or its last checkpoint (SAC with its
replay buffer, ``step_<c>.buffer.npz`` beside each file).

``--env ID`` trains on any registered Gymnasium env with Box spaces instead (``--env-package``
imports the module that registers it), each checkpoint scored by the mean return of
``--eval-episodes`` deterministic episodes on fixed seeds (docs: the runner).

Every config is resolved and validated before anything trains. Rerunning the same command
resumes: complete runs are kept, an interrupted run continues from its last checkpoint or resume
point (``--save-every``), whichever is later. Both hold everything the run's future depends on:
weights, optimisers, SAC's replay buffer, counters, every generator, the env's state mid-episode
and the episode statistics, so a resumed run is bit-identical to an uninterrupted one on the same
machine (``resumes.json`` marks such a resume ``exact``; SB3 runs restart their episodes, as SB3
does not save its env). Two copies of one command share the runs: a run folder is owned by one
process at a time (``owner.lock``). A different request under the same name is refused.

This module is the command only; the runner is in parts, each readable top to bottom:
:mod:`algos.runs.experiment` (the request, its validation and ``experiment.json``),
:mod:`algos.runs.trainer` (one run: metrics log, checkpoints, evaluations, resume, SB3's agent),
:mod:`algos.runs.summary` (aggregates, table.csv, report.md, curves.png),
:mod:`algos.core.provenance` (versions, commit, machine, resumes), :mod:`algos.runs.processes`
(signals, the worker pool) and :mod:`algos.parsing` (command-line values).
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

from algos.core.envs import EnvOutputError
from algos.core.io import disk_full, disk_full_text
from algos.runs.experiment import prepare
from algos.runs.processes import stop_on_sigterm
from algos.runs.request import ExperimentClash
from algos.runs.spec import build_parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    try:
        experiment = prepare(argv)
        try:
            resuming = experiment.open()
        except ExperimentClash as clash:
            # A name made from the configs alone: the same recipe at another budget or on other
            # seeds (a small first try, then the real one) goes to a folder of its own.
            if any(a == "--name" or a.startswith("--name=") for a in argv):
                raise
            request = experiment.request
            seeds = request["seeds"]
            span = (f"{seeds[0]}-{seeds[-1]}" if seeds == list(range(seeds[0], seeds[-1] + 1))
                    else "+".join(map(str, seeds)))  # fmt: skip
            steps = request["timesteps"]
            budget = f"{steps // 1000}k" if steps % 1000 == 0 else str(steps)
            name = f"{experiment.root.name}-{budget}-seeds{span}"
            experiment = prepare([*argv, "--name", name])
            print(f"{str(clash).split(':')[0]}; this one goes to {experiment.root} (--name "
                  "picks the folder)", file=sys.stderr)  # fmt: skip
            resuming = experiment.open()
    except ValueError as error:
        parser.error(str(error))
    stop_on_sigterm()
    request = experiment.request
    verb = "resuming" if resuming else "starting"
    print(
        f"{verb} {experiment.root}: {len(request['variants'])} variant(s) x "
        f"{len(request['seeds'])} seed(s), {experiment.complete_runs()} of "
        f"{len(experiment.jobs)} runs complete; {request['timesteps']:,} steps, checkpoints "
        f"{request['checkpoints']}",
        flush=True,
    )
    try:
        results, _ = experiment.run()
    except EnvOutputError as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    except OSError as error:
        if not disk_full(error):
            raise
        done = f"{experiment.complete_runs()} of {len(experiment.jobs)} runs complete"
        print(f"stopped: {disk_full_text(error)}; {done}, nothing written is lost; free some "
              "space and rerun the same command to resume", file=sys.stderr)  # fmt: skip
        return 1
    except KeyboardInterrupt:
        print(
            f"\ninterrupted: {experiment.complete_runs()} of {len(experiment.jobs)} runs "
            f"complete, checkpoints and metrics kept in {experiment.root}; rerun the same "
            "command to resume",
            file=sys.stderr,
        )
        return 130
    root = experiment.root
    print((root / "report.md").read_text())
    print(f"written: {root}/ (report.md, table.csv, summary.json, curves.png, one folder per run)")
    if any(r["status"] != "complete" for r in results):
        print("some runs diverged: see result.json in their folders", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
