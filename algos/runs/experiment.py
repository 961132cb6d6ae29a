"""An experiment: configs crossed with ``--set`` overrides, trained on seeds, and its request.

:func:`build` turns a request (:class:`algos.runs.spec.ExperimentSpec`, which :func:`prepare`
parses an ``algos.train`` command line into) into a validated :class:`Experiment` (nothing
written); :meth:`Experiment.open` creates or checks ``experiment.json`` (a rerun must
ask for the same thing); :meth:`Experiment.run` trains what is not complete and summarises.
``hpo.validate`` and ``hpo.report`` build theirs from specs.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import re
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from algos.core.config import config_from_dict, config_to_dict, ours_only_set
from algos.core.envs import check_env
from algos.core.io import CorruptFile, read_json, write_json
from algos.core.machine import check_machine
from algos.core.zoo import zoo_label
from algos.evaluate import N_EPISODES, evaluation_targets
from algos.parsing import at_least, folder_name
from algos.registry import agent_class, algorithm, resolve_config, stacking_algos
from algos.runs.job import DEFAULT_SAVE_EVERY, LIBRARIES, RunJob
from algos.runs.pool import run_jobs
from algos.runs.request import open_experiment, request_record
from algos.runs.spec import ExperimentSpec, parse_spec
from algos.runs.summary import summarise
from kin_panda import ENV_ID


@dataclasses.dataclass(frozen=True)
class Variant:
    """One config of an experiment: a source (preset or file) with field overrides."""

    label: str
    source: str
    overrides: tuple[tuple[str, Any], ...] = ()

    @property
    def folder_name(self) -> str:
        return re.sub(r"[^A-Za-z0-9._=,+-]+", "_", self.label)


def config_label(source: str) -> str:
    """A preset's name, a file's stem (``runs/x/best_config.json`` -> ``best_config``), or an
    rl-zoo3 entry's file and entry (``hyperparams/sac.yml:Pendulum-v1`` -> ``sac-Pendulum-v1``)."""
    zoo = zoo_label(source)
    if zoo is not None:
        return zoo
    return Path(source).stem if Path(source).suffix else source


def make_variants(sources: Sequence[str], sets: Sequence[tuple[str, list[Any]]]) -> list[Variant]:
    """Every source crossed with every combination of the ``--set`` values."""
    labels = [config_label(s) for s in sources]
    if len(set(labels)) != len(labels):
        raise ValueError(f"two configs share a name: {labels}; give the files distinct names")
    fields = [field for field, _ in sets]
    if len(set(fields)) != len(fields):
        raise ValueError(f"--set names a field twice: {fields}")
    variants = []
    for source, label in zip(sources, labels, strict=True):
        for values in itertools.product(*(v for _, v in sets)):
            overrides = tuple(zip(fields, values, strict=True))
            parts = [f"{f}={json.dumps(v) if not isinstance(v, str) else v}" for f, v in overrides]
            name = ",".join(([label] if len(sources) > 1 or not parts else []) + parts)
            variants.append(Variant(name.replace(" ", ""), source, overrides))
    return variants


def build_jobs(
    algo: str,
    variants: Sequence[Variant],
    seeds: Sequence[int],
    timesteps: int,
    checkpoints: Sequence[int],
    n_targets: int,
    eval_seed: int,
    root: Path,
    tensorboard: bool = True,
    progress_bar: bool = False,
    torch_threads: int = 1,
    library: str = "ours",
    save_every: int = DEFAULT_SAVE_EVERY,
    quiet: bool = False,
    video: int = 0,
    env: str = ENV_ID,
    env_packages: Sequence[str] = (),
    eval_episodes: int = N_EPISODES,
) -> list[RunJob]:
    """Resolve and validate every run's config; raises ``ValueError`` before anything trains.
    ``quiet``: no progress bar or lines (``progress_bar`` is then ignored). ``video``: targets
    in the clip recorded at each checkpoint's evaluation (0: none). ``env``: the env id trained
    on (:func:`algos.core.envs.check_env`), after importing ``env_packages``; on any env but
    the reach task each evaluation is ``eval_episodes`` episodes."""
    agent_class(algo)
    check_env(env, env_packages)
    at_least("--eval-episodes", eval_episodes)
    if video and env != ENV_ID:
        raise ValueError(f"--video draws the arm reaching its targets: {ENV_ID} only, not {env}")
    if library not in LIBRARIES:
        raise ValueError(f"--library={library!r}: choose from {list(LIBRARIES)}")
    if library == "sb3":
        from algos.peers.sb3 import require_sb3

        require_sb3()
    at_least("--timesteps", timesteps)
    if not checkpoints or min(checkpoints) < 1 or max(checkpoints) > timesteps:
        raise ValueError(f"--checkpoints {list(checkpoints)}: each must be in 1..{timesteps}")
    if not seeds or min(seeds) < 0:
        raise ValueError(f"--seeds {list(seeds)}: need one or more seeds >= 0")
    at_least("--eval-targets", n_targets)
    at_least("--save-every", save_every, 0, "0: checkpoints only")
    at_least("--video", video, 0, "0: no clips")
    jobs = []
    for variant in variants:
        overrides = dict(variant.overrides)
        if "seed" in overrides:
            raise ValueError("--set seed=...: give seeds with --seeds")
        for seed in seeds:
            try:
                config = resolve_config(algo, variant.source, {**overrides, "seed": seed})
            except ValueError as error:
                raise ValueError(f"config {variant.label!r}: {error}") from None
            try:
                check_machine(config)
            except ValueError as error:
                raise ValueError(f"config {variant.label!r}: {error}") from None
            ignored = ours_only_set(config) if library != "ours" else []
            if ignored:
                raise ValueError(
                    f"config {variant.label!r}: {', '.join(ignored)} is a field of our agent only, "
                    f"which --library {library} would ignore: drop it, or train --library ours"
                )
            horizon = config.schedule_timesteps
            if library == "sb3" and horizon is not None and horizon != timesteps:
                raise ValueError(
                    f"config {variant.label!r}: schedule_timesteps={horizon:,}, but SB3's "
                    f"schedules run over its learn call, --timesteps {timesteps:,}: set one to "
                    "the other"
                )
            jobs.append(
                RunJob(
                    algo=algo,
                    label=variant.label,
                    seed=seed,
                    config=config_to_dict(config),
                    timesteps=timesteps,
                    checkpoints=tuple(sorted(set(checkpoints))),
                    n_targets=n_targets,
                    eval_seed=eval_seed,
                    folder=str(root / variant.folder_name / f"seed_{seed}"),
                    tensorboard=tensorboard,
                    progress_bar=progress_bar and not quiet,
                    torch_threads=torch_threads,
                    library=library,
                    save_every=save_every,
                    quiet=quiet,
                    video=video,
                    env=env,
                    env_packages=tuple(env_packages),
                    eval_episodes=eval_episodes,
                )
            )
    return jobs


def default_name(
    algo: str, variants: Sequence[Variant], sets: Sequence[tuple[str, Any]], env: str = ENV_ID
) -> str:
    """``ALGO-CONFIGS[-set-FIELDS]``, with the env's id after the algorithm on any env but the
    reach task (``sac-Pendulum-v1-sb3``)."""
    sources = list(dict.fromkeys(config_label(v.source) for v in variants))
    name = f"{algo}-{'' if env == ENV_ID else env + '-'}{'+'.join(sources)}"
    if sets:
        name += "-set-" + "+".join(field for field, _ in sets)
    return re.sub(r"[^A-Za-z0-9._=+-]+", "_", name)


@dataclasses.dataclass(frozen=True)
class Experiment:
    """A parsed and validated ``algos.train`` request: nothing is written until :meth:`open`."""

    argv: tuple[str, ...]
    root: Path
    jobs: tuple[RunJob, ...]
    request: dict[str, Any]
    workers: int
    ceiling: bool
    stack: int = 1
    """Seeds of one SAC config trained together per process (``--stack-seeds``)."""

    def open(self) -> bool:
        """Create or check experiment.json (``ValueError`` on another request); True: resuming."""
        return open_experiment(self.root, self.request, self.argv, self.jobs[0].torch_threads)

    def run(
        self, stop_at: dict[str, int] | None = None
    ) -> tuple[list[dict[str, Any]], dict[str, Any]]:
        """Train what is not complete, then summarise: (results, summary). Ctrl-C propagates.

        ``stop_at`` (variant label -> env step): those variants' runs train no further than
        that step this time, and are paused there (``RunJob.stop_at``), not finished; they run
        first, the short runs whose numbers a caller is waiting for."""
        stop_at = stop_at or {}
        jobs = [
            dataclasses.replace(job, stop_at=stop_at[job.label]) if job.label in stop_at else job
            for job in self.jobs
        ]
        jobs.sort(key=lambda job: job.stop_at is None)  # stable: the order within each kept
        done = dict(zip((j.folder for j in jobs), run_jobs(jobs, self.workers, stack=self.stack),
                        strict=True))  # fmt: skip
        results = [done[job.folder] for job in self.jobs]  # in the request's order
        summary = summarise(self.jobs, results, self.root)
        if self.ceiling:
            job = self.jobs[0]
            summary["ceiling"] = oracle_ceiling(self.root / "ceiling.json", job.n_targets,
                                                job.eval_seed)  # fmt: skip
            write_json(self.root / "summary.json", summary)
            with (self.root / "report.md").open("a") as handle:
                handle.write(
                    f"\nOracle ceiling for these targets: {100 * summary['ceiling']:.2f}% "
                    "(no policy can do better in 5 steps).\n"
                )
        return results, summary

    def complete_runs(self) -> int:
        return sum((Path(j.folder) / "result.json").is_file() for j in self.jobs)


def oracle_ceiling(path: Path, n_targets: int, eval_seed: int) -> float:
    """The oracle's 5-step ceiling on the test's targets, cached in ``path`` (slow to compute)."""
    key = {"n_targets": n_targets, "eval_seed": eval_seed, "max_steps": 5}
    if path.is_file():
        try:
            cached = read_json(path, "computed again")
        except CorruptFile as error:
            print(error, file=sys.stderr)
            cached = {}
        if all(cached.get(k) == v for k, v in key.items()):
            return float(cached["ceiling"])
    from kin_panda.oracle import success_ceiling

    goals = evaluation_targets(n_targets, eval_seed)
    ceiling = success_ceiling(goals=goals, max_steps=5)
    write_json(path, {**key, "ceiling": ceiling})
    return ceiling


def prepare(argv: Sequence[str]) -> Experiment:
    """Parse and validate an ``algos.train`` command line (:func:`algos.runs.spec.parse_spec`, then
    :func:`build`); ``ValueError`` names what is wrong (argparse's own errors exit with status
    2, as on the command line)."""
    return build(parse_spec(argv), argv)


def build(spec: ExperimentSpec, argv: Sequence[str] | None = None) -> Experiment:
    """Validate ``spec`` into an :class:`Experiment` (nothing written); ``ValueError`` names
    what is wrong by its ``algos.train`` option. ``argv``: the command line it was parsed from,
    which ``experiment.json`` records (default: :meth:`ExperimentSpec.command`)."""
    checkpoints = list(spec.checkpoints or (spec.timesteps,))
    at_least("--jobs", spec.jobs)
    at_least("--torch-threads", spec.torch_threads)
    at_least("--eval-seed", spec.eval_seed, 0, "a NumPy seed")
    at_least("--stack-seeds", spec.stack_seeds)
    if spec.stack_seeds > 1 and (algorithm(spec.algo).stack is None or spec.library != "ours"):
        stacking = [a.upper() for a in stacking_algos()]
        raise ValueError(f"--stack-seeds: only our {', '.join(stacking)} trains stacked "
                         f"(--algo {' or '.join(stacking).lower()} --library ours)")  # fmt: skip
    sets = [(field, list(values)) for field, values in spec.sets]
    configs = spec.configs or (algorithm(spec.algo).recommended,)
    if not spec.configs:  # recorded by name, so the command keeps its meaning if that changes
        spec = dataclasses.replace(spec, configs=configs)
        argv = None if argv is None else [*argv, "--config", *configs]
    variants = make_variants(configs, sets)
    name = default_name(spec.algo, variants, sets, spec.env) if spec.name is None else spec.name
    folder_name(name, "--name")
    if spec.library != "ours" and not spec.name:
        name += f"-{spec.library}-library"
    root = spec.out / name
    jobs = build_jobs(
        spec.algo,
        variants,
        spec.seeds,
        spec.timesteps,
        checkpoints,
        spec.eval_targets,
        spec.eval_seed,
        root,
        tensorboard=spec.tensorboard,
        progress_bar=spec.jobs == 1,
        torch_threads=spec.torch_threads,
        library=spec.library,
        save_every=spec.save_every,
        quiet=spec.quiet,
        video=spec.video,
        env=spec.env,
        env_packages=spec.env_packages,
        eval_episodes=spec.eval_episodes,
    )
    if spec.ceiling and spec.env != ENV_ID:
        raise ValueError(f"--ceiling is the oracle's on the reach task's targets: {ENV_ID} only")
    refusal = algorithm(spec.algo).stack_refusal if spec.stack_seeds > 1 else None
    for job in jobs if refusal is not None else ():
        config = config_from_dict(agent_class(spec.algo).config_class, job.config)
        if (why := refusal(config)) is not None:
            raise ValueError(f"--stack-seeds {spec.stack_seeds}, config {job.label!r}: {why}")
    request = request_record(
        spec.algo, variants, jobs, spec.seeds, spec.timesteps, checkpoints, spec.eval_targets,
        spec.eval_seed, spec.library, spec.env, spec.eval_episodes,
    )  # fmt: skip
    argv = spec.command() if argv is None else argv
    return Experiment(tuple(argv), root, tuple(jobs), request, spec.jobs, spec.ceiling,
                      spec.stack_seeds)  # fmt: skip
