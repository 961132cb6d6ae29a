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

Every config is resolved and validated before anything trains. Rerunning the same command
resumes: complete runs are kept, an interrupted run continues from its last checkpoint or resume
point (``--save-every``), whichever is later: weights, optimiser, SAC's replay buffer, counters
and random generator; its episodes restart, so a resumed run is not bit-identical to an
uninterrupted one. A different request under the same name is refused.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import itertools
import json
import math
import multiprocessing
import os
import platform
import re
import shlex
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from datetime import UTC, datetime
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml
from tqdm import tqdm

import kin_panda
from algos.agent import Agent, NonFiniteError
from algos.config import (
    atomic_write_bytes,
    atomic_write_png,
    config_from_dict,
    config_to_dict,
    save_config,
)
from algos.evaluate import EVAL_SEED, N_TARGETS, evaluate, evaluation_targets
from algos.registry import ALGOS, agent_class, resolve_config
from algos.stats import (
    CONVERGENCE_FRACTION,
    SMOOTHING,
    aggregate,
    mean_band,
    relative_reduction,
    steps_to_converge,
)

EXPERIMENT_FORMAT = "kin-panda-experiment"
LIBRARIES = ("ours", "sb3")
"""Whose agent trains: ours (algos/) or Stable-Baselines3's with the same config."""
CURVE_METRIC = "ep_rew_mean"
"""The training curve: SB3's rollout/ep_rew_mean (mean return of the last 100 episodes)."""


# --- parsing ----------------------------------------------------------------------------------
def parse_int_list(text: str, what: str = "value") -> list[int]:
    """``"0-4"``, ``"0,2,5"``, ``"0-2,7"`` -> sorted unique ints; ``K`` means thousand."""

    def number(part: str) -> int:
        part = part.strip()
        scale = 1000 if part[-1:] in ("k", "K") else 1
        try:
            value = float(part[:-1] if scale > 1 else part) * scale
        except ValueError:
            raise ValueError(f"{what} {part!r} is not an integer") from None
        if value != int(value):
            raise ValueError(f"{what} {part!r} is not an integer")
        return int(value)

    values: set[int] = set()
    for part in text.split(","):
        if not part.strip():
            raise ValueError(f"empty {what} in {text!r}")
        low, dash, high = part.strip().partition("-")
        if dash and low:
            a, b = number(low), number(high)
            if b < a:
                raise ValueError(f"{what} range {part!r} runs backwards")
            values.update(range(a, b + 1))
        else:
            values.add(number(part))
    return sorted(values)


def parse_value(text: str) -> Any:
    """One override value from the command line: bool, None, int, float, a list, or a string."""
    text = text.strip()
    lowered = text.lower()
    if lowered in ("true", "false"):
        return lowered == "true"
    if lowered in ("none", "null"):
        return None
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    if text[:1] in "[(":
        try:
            return yaml.safe_load("[" + text[1:-1] + "]")
        except yaml.YAMLError:
            raise ValueError(f"cannot read {text!r} as a list") from None
    return text


def split_top_level(text: str) -> list[str]:
    """Split on commas outside brackets: ``"[64,64],[256,256]"`` -> two items."""
    parts, depth, current = [], 0, []
    for char in text:
        depth += char in "[("
        depth -= char in "])"
        if char == "," and depth == 0:
            parts.append("".join(current))
            current = []
        else:
            current.append(char)
    parts.append("".join(current))
    return parts


def parse_set(text: str) -> tuple[str, list[Any]]:
    """``"clip_range=0.1,0.2"`` -> ``("clip_range", [0.1, 0.2])``."""
    field, equals, values = text.partition("=")
    field = field.strip()
    if not equals or not field or not values.strip():
        raise ValueError(f"--set {text!r}: expected field=value[,value...]")
    return field, [parse_value(v) for v in split_top_level(values)]


# --- the request ------------------------------------------------------------------------------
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
    """A preset's name, or a file's stem (``runs/x/best_config.json`` -> ``best_config``)."""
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


DEFAULT_SAVE_EVERY = 10_000
"""Env steps between a run's resume points: a kill loses at most this much training (a SAC
run of the paper's best config trains about 20 env steps/s here, so 10,000 steps is ~8 min)."""


@dataclasses.dataclass(frozen=True)
class RunJob:
    """One (variant, seed) training run: everything a worker process needs."""

    algo: str
    label: str
    seed: int
    config: dict[str, Any]
    timesteps: int
    checkpoints: tuple[int, ...]
    n_targets: int
    eval_seed: int
    folder: str
    tensorboard: bool
    progress_bar: bool
    torch_threads: int
    library: str = "ours"
    """"ours" (algos/) or "sb3" (Stable-Baselines3's agent with the same config)."""
    save_every: int = DEFAULT_SAVE_EVERY
    """Env steps between resume points (``checkpoints/resume.pt``); 0: checkpoints only."""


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
) -> list[RunJob]:
    """Resolve and validate every run's config; raises ``ValueError`` before anything trains."""
    agent_class(algo)
    if library not in LIBRARIES:
        raise ValueError(f"--library={library!r}: choose from {list(LIBRARIES)}")
    if library == "sb3":
        from algos.sb3 import require_sb3

        require_sb3()
    if timesteps < 1:
        raise ValueError(f"--timesteps={timesteps}: must be >= 1")
    if not checkpoints or min(checkpoints) < 1 or max(checkpoints) > timesteps:
        raise ValueError(f"--checkpoints {list(checkpoints)}: each must be in 1..{timesteps}")
    if not seeds or min(seeds) < 0:
        raise ValueError(f"--seeds {list(seeds)}: need one or more seeds >= 0")
    if n_targets < 1:
        raise ValueError(f"--eval-targets={n_targets}: must be >= 1")
    if save_every < 0:
        raise ValueError(f"--save-every={save_every}: must be >= 0 (0: checkpoints only)")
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
                    progress_bar=progress_bar,
                    torch_threads=torch_threads,
                    library=library,
                    save_every=save_every,
                )
            )
    return jobs


# --- one run ----------------------------------------------------------------------------------
class MetricsLog:
    """metrics.csv, one row per callback, flushed as written; TensorBoard beside it if asked."""

    def __init__(self, folder: Path, keep_until: int | None, tensorboard: bool) -> None:
        self.path = folder / "metrics.csv"
        rows = read_metrics(self.path) if keep_until is not None else []
        rows = [r for r in rows if r["timesteps"] <= (keep_until or 0)]
        self.fields: list[str] | None = list(rows[0]) if rows else None
        self.handle = self.path.open("w", newline="")
        self.writer: csv.DictWriter | None = None
        for row in rows:  # rows past the checkpoint resumed from are dropped
            self.write(row, to_tensorboard=False)
        self.tb = None
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:  # tensorboard is optional
                pass
            else:
                self.tb = SummaryWriter(str(folder / "tensorboard"), purge_step=keep_until)

    def write(self, row: dict[str, float], to_tensorboard: bool = True) -> None:
        if self.writer is None:
            self.fields = self.fields or list(row)
            self.writer = csv.DictWriter(self.handle, self.fields, extrasaction="ignore")
            self.writer.writeheader()
        self.writer.writerow(row)
        self.handle.flush()
        if to_tensorboard and self.tb is not None:
            step = int(row["timesteps"])
            for key, value in row.items():
                if key != "timesteps":
                    self.tb.add_scalar(f"train/{key}", value, step)

    def scalar(self, tag: str, value: float, step: int) -> None:
        if self.tb is not None:
            self.tb.add_scalar(tag, value, step)

    def close(self) -> None:
        self.handle.close()
        if self.tb is not None:
            self.tb.close()


def read_metrics(path: Path) -> list[dict[str, float]]:
    """The rows of a metrics.csv as floats; a row cut short by a kill is dropped."""
    if not path.is_file():
        return []
    rows = []
    with path.open(newline="") as handle:
        for raw in csv.DictReader(handle):
            if None in raw or None in raw.values():  # too many or too few fields
                continue
            try:
                rows.append({k: float(v) for k, v in raw.items()})
            except ValueError:
                continue
    return rows


def checkpoint_path(folder: Path, checkpoint: int) -> Path:
    return folder / "checkpoints" / f"step_{checkpoint}.pt"


def resume_path(folder: Path) -> Path:
    """The run's latest resume point between checkpoints (overwritten; removed when done)."""
    return folder / "checkpoints" / "resume.pt"


def write_json(path: Path, data: Any) -> None:
    atomic_write_bytes(path, (json.dumps(data, indent=2, allow_nan=True) + "\n").encode())


def train_run(job: RunJob) -> dict[str, Any]:
    """Train, checkpoint and evaluate one run (resuming it if it was interrupted).

    Returns the run's result (what ``result.json`` holds). A diverging run (NaN) ends with
    ``status="diverged"`` and the checkpoints it reached; the experiment carries on.
    """
    torch.set_num_threads(job.torch_threads)
    folder = Path(job.folder)
    result_path = folder / "result.json"
    if result_path.is_file():
        return json.loads(result_path.read_text())
    cls = agent_class(job.algo)
    config = config_from_dict(cls.config_class, job.config)
    folder.mkdir(parents=True, exist_ok=True)
    save_config(config, folder / "config.json", algo=job.algo, label=job.label, seed=job.seed)
    if job.library == "sb3":
        return _train_sb3_run(job, config)

    done = [c for c in job.checkpoints if checkpoint_path(folder, c).is_file()]
    agent, resumed_from = _resume(
        lambda path: cls.load(path, env=kin_panda.ENV_ID),
        done,
        lambda c: checkpoint_path(folder, c),
        resume_path(folder),
    )
    if agent is None:
        agent = cls(config, env=kin_panda.ENV_ID)
    else:
        record_resume(folder, int(resumed_from))
    evals = {c: _evaluation(folder, c, job) for c in done}
    pending = [c for c in job.checkpoints if c not in done]
    log = MetricsLog(folder, agent.num_timesteps if resumed_from else None, job.tensorboard)
    start, start_steps = time.perf_counter(), agent.num_timesteps
    status, error = "complete", None

    next_save = agent.num_timesteps + job.save_every

    def checkpoint(agent: Agent, c: int) -> None:
        nonlocal next_save
        agent.save(checkpoint_path(folder, c), **agent.resume_options)
        next_save = agent.num_timesteps + job.save_every  # a checkpoint is a resume point too
        evals[c] = _evaluation(folder, c, job, agent)
        log.scalar("eval/success_rate", evals[c]["success_rate"], agent.num_timesteps)

    def callback(agent: Agent, metrics: dict[str, float]) -> bool:
        nonlocal next_save
        log.write({"timesteps": float(agent.num_timesteps), **metrics})
        while pending and agent.num_timesteps >= pending[0]:
            checkpoint(agent, pending.pop(0))
        if job.save_every and agent.num_timesteps >= next_save and pending:
            agent.save(resume_path(folder), **agent.resume_options)
            next_save = agent.num_timesteps + job.save_every
        return True

    try:
        if job.timesteps > agent.num_timesteps:
            agent.learn(
                job.timesteps - agent.num_timesteps,
                callback=callback,
                progress_bar=job.progress_bar,
            )
        while pending:  # a budget reached without a callback at or past the checkpoint
            checkpoint(agent, pending.pop(0))
    except NonFiniteError as diverged:
        status, error = "diverged", str(diverged)
    finally:
        log.close()
    if not pending:  # every checkpoint written: the resume point has served
        resume_path(folder).unlink(missing_ok=True)
    elapsed = time.perf_counter() - start
    return _finish_run(job, status, error, agent.num_timesteps, evals, elapsed, start_steps,
                       resumed_from)  # fmt: skip


def _resume(
    load: Callable[[Path], Any],
    done: Sequence[int],
    checkpoint: Callable[[int], Path],
    resume: Path,
) -> tuple[Any, int | None]:
    """The agent (ours or SB3's model) to continue from, and its step: the later of the last
    checkpoint saved (``done``, each step's file given by ``checkpoint``) and the resume point
    ``resume``, read with ``load``. A resume point that cannot be read is ignored with a message:
    checkpoints are kept apart, so the run goes on from the last of them."""
    agent, step = None, None
    if done:
        step = max(done)
        agent = load(checkpoint(step))
    if resume.is_file():
        try:
            latest = load(resume)
        except ValueError as error:  # AgentFileError, or SB3's unreadable model or buffer
            print(f"ignored: {error}", file=sys.stderr)
        else:
            if agent is None or latest.num_timesteps > agent.num_timesteps:
                agent, step = latest, latest.num_timesteps
    return agent, step


def record_resume(folder: Path, step: int) -> None:
    """Append this resume (from which step, when, with which code) to the run's
    ``resumes.json``: a run resumed twice, perhaps across a change of code, keeps both."""
    path = folder / "resumes.json"
    resumes = json.loads(path.read_text()) if path.is_file() else []
    commit = versions().get("git")
    resumes.append({"from": step, "at": datetime.now(UTC).isoformat(timespec="seconds"),
                    "git": commit})  # fmt: skip
    write_json(path, resumes)


def _finish_run(
    job: RunJob,
    status: str,
    error: str | None,
    timesteps: int,
    evals: dict[int, dict[str, Any]],
    elapsed: float,
    start_steps: int,
    resumed_from: int | None,
) -> dict[str, Any]:
    """Write and return ``result.json``: the run's evaluations, convergence and speed."""
    folder = Path(job.folder)
    resumes = folder / "resumes.json"
    rows = read_metrics(folder / "metrics.csv")
    curve = [(r["timesteps"], r[CURVE_METRIC]) for r in rows if CURVE_METRIC in r]
    convergence = (
        steps_to_converge([t for t, _ in curve], [v for _, v in curve]) if curve else math.nan
    )
    result = {
        "algo": job.algo,
        "library": job.library,
        "label": job.label,
        "seed": job.seed,
        "status": status,
        "error": error,
        "timesteps": timesteps,
        "evaluations": [evals[c] for c in sorted(evals)],
        "convergence_steps": convergence,
        "wall_s": elapsed,
        "env_steps_per_s": (timesteps - start_steps) / max(elapsed, 1e-9),
        "resumed_from": resumed_from,
        "resumes": json.loads(resumes.read_text()) if resumes.is_file() else [],
    }
    write_json(folder / "result.json", result)
    return result


def sb3_checkpoint_path(folder: Path, checkpoint: int) -> Path:
    return folder / "checkpoints" / f"step_{checkpoint}.zip"


def sb3_resume_path(folder: Path) -> Path:
    """An SB3 run's latest resume point (with its buffer beside it, for SAC)."""
    return folder / "checkpoints" / "resume.zip"


def _train_sb3_run(job: RunJob, config: Any) -> dict[str, Any]:
    """:func:`train_run` for Stable-Baselines3's agent: same folder, metrics, evaluations,
    checkpoints and resume points (SAC's with its replay buffer, ``algos.sb3.save_sb3``)."""
    from algos import sb3

    folder = Path(job.folder)
    include_buffer = job.algo == "sac"
    done = [c for c in job.checkpoints if sb3_checkpoint_path(folder, c).is_file()]
    for stale in (folder / "eval").glob("step_*.json"):  # evaluated, then its model lost
        if int(stale.stem.removeprefix("step_")) not in done:
            stale.unlink()
    model, resumed_from = _resume(
        lambda path: sb3.load_sb3(job.algo, config, path, include_buffer),
        done,
        lambda c: sb3_checkpoint_path(folder, c),
        sb3_resume_path(folder),
    )
    if model is None:
        model = sb3.make_sb3(job.algo, config)
    else:
        record_resume(folder, int(resumed_from))
    evals = {c: _evaluation(folder, c, job) for c in done}
    log = MetricsLog(folder, model.num_timesteps if resumed_from else None, job.tensorboard)
    start_steps = model.num_timesteps
    next_save = model.num_timesteps + job.save_every

    def on_checkpoint(model: Any, c: int) -> None:
        nonlocal next_save
        sb3.save_sb3(model, sb3_checkpoint_path(folder, c), include_buffer)
        next_save = model.num_timesteps + job.save_every  # a checkpoint is a resume point too
        evals[c] = _evaluation(folder, c, job, model)
        log.scalar("eval/success_rate", evals[c]["success_rate"], model.num_timesteps)

    def on_point(model: Any) -> None:
        nonlocal next_save
        pending = any(c not in evals for c in job.checkpoints)
        if job.save_every and model.num_timesteps >= next_save and pending:
            sb3.save_sb3(model, sb3_resume_path(folder), include_buffer)
            next_save = model.num_timesteps + job.save_every

    def on_metrics(model: Any, row: dict[str, float]) -> None:
        log.write({"timesteps": float(model.num_timesteps), **row})

    pending = [c for c in job.checkpoints if c not in done]
    start = time.perf_counter()
    status, error = "complete", None
    try:
        if pending:
            sb3.learn_sb3(model, job.timesteps - model.num_timesteps, pending, on_checkpoint,
                          on_metrics, on_point)  # fmt: skip
    except ValueError as diverged:  # torch.distributions rejects NaN parameters
        if "invalid values" not in str(diverged):
            raise
        status, error = "diverged", str(diverged).splitlines()[0]
    finally:
        log.close()
    if all(c in evals for c in job.checkpoints):  # the resume point has served
        for path in (sb3_resume_path(folder), sb3.buffer_path(sb3_resume_path(folder))):
            path.unlink(missing_ok=True)
    elapsed = time.perf_counter() - start
    return _finish_run(job, status, error, model.num_timesteps, evals, elapsed, start_steps,
                       resumed_from)  # fmt: skip


def _evaluation(folder: Path, c: int, job: RunJob, agent: Agent | None = None) -> dict[str, Any]:
    """The paper's test of checkpoint ``c``: read from eval/, or run and written there."""
    path = folder / "eval" / f"step_{c}.json"
    if agent is None and path.is_file():
        return json.loads(path.read_text())
    if agent is None and job.library == "sb3":  # a checkpoint saved just before a kill
        from algos import sb3

        config = config_from_dict(agent_class(job.algo).config_class, job.config)
        agent = sb3.load_sb3(job.algo, config, sb3_checkpoint_path(folder, c))
    elif agent is None:
        agent = agent_class(job.algo).load(checkpoint_path(folder, c))
    result = evaluate(agent, n_targets=job.n_targets, seed=job.eval_seed)
    record = {"checkpoint": c, "timesteps": agent.num_timesteps, **result.to_dict()}
    write_json(path, record)
    return record


# --- the experiment ---------------------------------------------------------------------------
def versions() -> dict[str, str]:
    """Versions of Python and of the packages a result depends on, and the git commit."""
    found = {"python": platform.python_version()}
    packages = ("kin-panda", "torch", "numpy", "gymnasium", "pin", "scipy", "optuna",
                "stable-baselines3")  # fmt: skip
    for package in packages:
        try:
            found[package] = metadata.version(package)
        except metadata.PackageNotFoundError:
            continue
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            check=True,
            cwd=Path(__file__).parent,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            check=True,
            cwd=Path(__file__).parent,
        ).stdout.strip()
        found["git"] = commit + ("+dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        pass
    return found


def machine() -> str:
    return f"{platform.node()}: {platform.machine()}, {os.cpu_count()} cores, {platform.system()}"


def request_record(
    algo: str,
    variants: Sequence[Variant],
    jobs: Sequence[RunJob],
    seeds: Sequence[int],
    timesteps: int,
    checkpoints: Sequence[int],
    n_targets: int,
    eval_seed: int,
    library: str = "ours",
) -> dict[str, Any]:
    """What an experiment is: the part of experiment.json a rerun must match to resume.

    ``library`` is recorded only when it is not "ours", so experiments of our agents written
    before the option existed still resume.
    """
    configs = {}
    for job in jobs:
        configs.setdefault(job.label, {k: v for k, v in job.config.items() if k != "seed"})
    return json.loads(
        json.dumps(
            {
                "algo": algo,
                **({"library": library} if library != "ours" else {}),
                "variants": [
                    {"label": v.label, "source": v.source, "overrides": dict(v.overrides)}
                    for v in variants
                ],
                "configs": configs,
                "seeds": list(seeds),
                "timesteps": timesteps,
                "checkpoints": sorted(set(checkpoints)),
                "evaluation": {"n_targets": n_targets, "seed": eval_seed, "max_steps": 5},
            }
        )
    )


def open_experiment(root: Path, request: dict[str, Any], argv: Sequence[str]) -> bool:
    """Create ``root/experiment.json``, or check that it holds the same request.

    Returns True when resuming. A different request raises ``ValueError`` naming what differs.
    """
    path = root / "experiment.json"
    if path.is_file():
        try:
            existing = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as error:
            raise ValueError(f"{path} cannot be read ({error}); move the folder away") from None
        if existing.get("format") != EXPERIMENT_FORMAT:
            raise ValueError(f"{path} is not a kin-panda experiment; choose another --name")
        old = existing.get("request", {})
        if old != request:
            differ = sorted(k for k in set(old) | set(request) if old.get(k) != request.get(k))
            raise ValueError(
                f"{root} holds a different experiment ({', '.join(differ)} differ): refusing to "
                "mix runs. Rerun its own command to resume it, or pick another --name/--out."
            )
        return True
    if root.exists() and any(root.iterdir()):
        raise ValueError(f"{root} exists and is not an experiment folder; choose another --name")
    write_json(
        path,
        {
            "format": EXPERIMENT_FORMAT,
            "request": request,
            "command": shlex.join([sys.executable, "-m", "algos.train", *argv]),
            "versions": versions(),
            "machine": machine(),
            "created": datetime.now(UTC).isoformat(timespec="seconds"),
        },
    )
    return False


def stop_on_sigterm() -> None:
    """SIGTERM raises KeyboardInterrupt, so ``kill`` stops as cleanly as Ctrl-C (a job started
    in the background by a shell ignores SIGINT). Only from the main thread."""
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _raise_interrupt)


def _raise_interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def _ignore_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides; workers die with it


def run_jobs(jobs: Sequence[RunJob], workers: int) -> list[dict[str, Any]]:
    """Run every job, ``workers`` processes at a time, with a progress bar over runs."""
    results = []
    with tqdm(total=len(jobs), unit="run", desc="runs", disable=len(jobs) < 2) as bar:
        if workers <= 1:
            for job in jobs:
                results.append(train_run(job))
                bar.update()
            return results
        context = multiprocessing.get_context("spawn")
        with context.Pool(min(workers, len(jobs)), initializer=_ignore_sigint) as pool:
            try:
                for result in pool.imap_unordered(train_run, jobs, chunksize=1):
                    results.append(result)
                    bar.update()
                pool.close()  # let the workers exit on their own: terminating them leaks
                pool.join()  # their semaphores (the resource tracker warns at exit)
            except KeyboardInterrupt:
                pool.terminate()
                raise
    return results


# --- the summary ------------------------------------------------------------------------------
def load_curves(job: RunJob) -> tuple[np.ndarray, np.ndarray]:
    rows = [r for r in read_metrics(Path(job.folder) / "metrics.csv") if CURVE_METRIC in r]
    steps = np.array([r["timesteps"] for r in rows])
    values = np.array([r[CURVE_METRIC] for r in rows])
    keep = np.isfinite(values)
    return steps[keep], values[keep]


def summarise(
    jobs: Sequence[RunJob], results: Sequence[dict[str, Any]], root: Path
) -> dict[str, Any]:
    """Aggregate over seeds per variant; write summary.json, table.csv, report.md, curves.png."""
    labels = list(dict.fromkeys(job.label for job in jobs))
    by_label = {label: [r for r in results if r["label"] == label] for label in labels}
    checkpoints = jobs[0].checkpoints
    summary: dict[str, Any] = {"checkpoints": list(checkpoints), "variants": {}}
    for label in labels:
        runs = sorted(by_label[label], key=lambda r: r["seed"])
        evals = [e for r in runs for e in r["evaluations"]]
        success = {
            c: aggregate([e["success_rate"] for e in evals if e["checkpoint"] == c])
            for c in checkpoints
        }
        steps_needed = [
            e["mean_steps_on_success"] for e in evals if e["checkpoint"] == checkpoints[-1]
        ]
        summary["variants"][label] = {
            "seeds": [r["seed"] for r in runs],
            "diverged": [r["seed"] for r in runs if r["status"] != "complete"],
            "success": {str(c): a.to_dict() for c, a in success.items()},
            "mean_steps_on_success": aggregate(steps_needed).to_dict(),
            "convergence_steps": aggregate([r["convergence_steps"] for r in runs]).to_dict(),
            "env_steps_per_s": aggregate([r["env_steps_per_s"] for r in runs]).to_dict(),
        }
    baseline = summary["variants"][labels[0]]["convergence_steps"]["mean"]
    for label in labels[1:]:
        other = summary["variants"][label]["convergence_steps"]["mean"]
        summary["variants"][label]["convergence_sooner_than_first"] = relative_reduction(
            baseline, other
        )
    write_json(root / "summary.json", summary)
    _write_table(summary, root / "table.csv")
    figure = plot_curves(jobs, root / "curves.png")
    (root / "report.md").write_text(report_markdown(summary, jobs, figure))
    return summary


def _write_table(summary: dict[str, Any], path: Path) -> None:
    lines = ["variant,checkpoint,n,mean,ci_low,ci_high,iqm,values"]
    for label, data in summary["variants"].items():
        for c, a in data["success"].items():
            values = " ".join(f"{v:.6f}" for v in a["values"])
            lines.append(
                f'"{label}",{c},{a["n"]},{a["mean"]:.6f},{a["ci_low"]:.6f},'
                f"{a['ci_high']:.6f},{a['iqm']:.6f},{values}"
            )
    atomic_write_bytes(path, ("\n".join(lines) + "\n").encode())


def report_markdown(summary: dict[str, Any], jobs: Sequence[RunJob], figure: Path | None) -> str:
    job = jobs[0]
    seeds = sorted({j.seed for j in jobs})
    checkpoints = summary["checkpoints"]
    head = " | ".join(steps_label(c) for c in checkpoints)
    lines = [
        f"# {agent_name(job)}: success on the 5-step test",
        "",
        f"{job.n_targets:,} targets (seed {job.eval_seed}), deterministic policy; seeds {seeds}; "
        "each cell the mean over seeds with a 95% percentile bootstrap interval, in %.",
        "",
        f"| variant | {head} | steps on success | steps to 95% of max reward | IQM at "
        f"{steps_label(checkpoints[-1])} |",
        "|---" * (len(checkpoints) + 4) + "|",
    ]
    for label, data in summary["variants"].items():
        cells = [_fmt(data["success"][str(c)], 100) for c in checkpoints]
        sooner = data.get("convergence_sooner_than_first")
        convergence = _fmt(data["convergence_steps"], 1, 0)
        if sooner is not None and math.isfinite(sooner):
            word = "sooner" if sooner >= 0 else "later"
            convergence += f" ({100 * abs(sooner):.1f}% {word})"
        iqm = data["success"][str(checkpoints[-1])]["iqm"]
        lines.append(
            f"| {label} | {' | '.join(cells)} | {_fmt(data['mean_steps_on_success'], 1)} | "
            f"{convergence} | {'-' if math.isnan(iqm) else f'{100 * iqm:.2f}'} |"
        )
        if data["diverged"]:
            lines.append(f"|  | diverged on seeds {data['diverged']} | | | |")
    lines += [
        "",
        f"Convergence: the first step at which the training curve ({CURVE_METRIC}), smoothed as "
        f"TensorBoard does (debiased EMA, weight {SMOOTHING}), is {CONVERGENCE_FRACTION:.0%} of "
        "the way from its first value to its maximum; '% sooner' is against the first variant.",
    ]
    if figure is not None:
        lines += ["", f"![training curves]({figure.name})"]
    return "\n".join(lines) + "\n"


def agent_name(job: RunJob) -> str:
    """``PPO``, or ``PPO (Stable-Baselines3)`` for an SB3 run."""
    return job.algo.upper() + (" (Stable-Baselines3)" if job.library == "sb3" else "")


def steps_label(steps: int) -> str:
    """``20000`` -> ``20K``; other counts written out (``2,048``)."""
    return f"{steps // 1000}K" if steps % 1000 == 0 else f"{steps:,}"


def _fmt(data: dict[str, Any], scale: float, digits: int = 2) -> str:
    from algos.stats import Aggregate

    return Aggregate(**{**data, "values": tuple(data["values"])}).format(scale, digits)


def plot_curves(jobs: Sequence[RunJob], path: Path) -> Path | None:
    """Mean training curve over seeds with its 95% bootstrap band, one line per variant."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with plt.style.context("default"):  # optuna's plots switch the global style to ggplot
        fig, ax = plt.subplots(figsize=(7, 4.2), dpi=120)
    drawn = False
    for label in dict.fromkeys(job.label for job in jobs):
        curves = [load_curves(j) for j in jobs if j.label == label]
        curves = [c for c in curves if c[0].size > 0]
        if not curves:
            continue
        grid = min((c[0] for c in curves), key=lambda s: s[-1])  # the shortest run's steps
        ys = np.stack([np.interp(grid, s, v) for s, v in curves])
        mean, low, high = mean_band(ys)
        (line,) = ax.plot(grid, mean, label=f"{label} ({len(curves)} seeds)")
        ax.fill_between(grid, low, high, color=line.get_color(), alpha=0.25, linewidth=0)
        drawn = True
    if not drawn:
        plt.close(fig)
        return None
    ax.set_xlabel("env steps")
    ax.set_ylabel(f"mean episode reward ({CURVE_METRIC})")
    ax.set_title(f"{agent_name(jobs[0])} on {kin_panda.ENV_ID}: mean and 95% bootstrap band")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    atomic_write_png(fig, path)
    plt.close(fig)
    return path


# --- the command ------------------------------------------------------------------------------
def default_name(algo: str, variants: Sequence[Variant], sets: Sequence[tuple[str, Any]]) -> str:
    sources = list(dict.fromkeys(config_label(v.source) for v in variants))
    name = f"{algo}-{'+'.join(sources)}"
    if sets:
        name += "-set-" + "+".join(field for field, _ in sets)
    return re.sub(r"[^A-Za-z0-9._=+-]+", "_", name)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m algos.train",
        description="Train configs on seeds, checkpoint, evaluate on the paper's test, compare.",
    )
    parser.add_argument("--algo", required=True, choices=sorted(ALGOS))
    parser.add_argument("--config", nargs="+", default=["sb3"],
                        help="presets or config files (JSON/YAML), one variant each")  # fmt: skip
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=V1[,V2...]",
                        help="override a field; several values make an ablation")  # fmt: skip
    parser.add_argument("--timesteps", type=str, default="100000", help="env steps per run")
    parser.add_argument("--checkpoints", type=str, default=None,
                        help="steps to checkpoint and evaluate (default: --timesteps)")  # fmt: skip
    parser.add_argument("--seeds", type=str, default="0", help="for example 0-4 or 0,3,7")
    parser.add_argument("--jobs", type=int, default=1, help="runs trained in parallel processes")
    parser.add_argument("--eval-targets", type=int, default=N_TARGETS)
    parser.add_argument("--eval-seed", type=int, default=EVAL_SEED)
    parser.add_argument("--ceiling", action="store_true",
                        help="also the oracle's ceiling for the test's targets (slow)")  # fmt: skip
    parser.add_argument("--out", type=Path, default=Path("runs"), help="parent folder")
    parser.add_argument("--name", type=str, default=None, help="experiment folder name")
    parser.add_argument("--no-tensorboard", action="store_true")
    parser.add_argument("--torch-threads", type=int, default=1, help="torch threads per run")
    parser.add_argument("--save-every", type=int, default=DEFAULT_SAVE_EVERY,
                        help="env steps between resume points, 0 for none (default: "
                             f"{DEFAULT_SAVE_EVERY:,})")  # fmt: skip
    parser.add_argument("--library", choices=LIBRARIES, default="ours",
                        help="whose agent trains: ours, or SB3's with the same config")  # fmt: skip
    return parser


@dataclasses.dataclass(frozen=True)
class Experiment:
    """A parsed and validated ``algos.train`` request: nothing is written until :meth:`open`."""

    argv: tuple[str, ...]
    root: Path
    jobs: tuple[RunJob, ...]
    request: dict[str, Any]
    workers: int
    ceiling: bool

    def open(self) -> bool:
        """Create or check experiment.json (``ValueError`` on another request); True: resuming."""
        return open_experiment(self.root, self.request, self.argv)

    def run(self) -> tuple[list[dict[str, Any]], dict[str, Any]]:
        """Train what is not complete, then summarise: (results, summary). Ctrl-C propagates."""
        results = run_jobs(self.jobs, self.workers)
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
        cached = json.loads(path.read_text())
        if all(cached.get(k) == v for k, v in key.items()):
            return float(cached["ceiling"])
    from kin_panda.oracle import success_ceiling

    goals = evaluation_targets(n_targets, eval_seed)
    ceiling = success_ceiling(goals=goals, max_steps=5)
    write_json(path, {**key, "ceiling": ceiling})
    return ceiling


def prepare(argv: Sequence[str]) -> Experiment:
    """Parse and validate an ``algos.train`` command line; ``ValueError`` names what is wrong
    (argparse's own errors exit with status 2, as on the command line)."""
    args = build_parser().parse_args(list(argv))
    timesteps = parse_int_list(args.timesteps, "--timesteps")
    if len(timesteps) != 1:
        raise ValueError(f"--timesteps {args.timesteps!r}: one number")
    checkpoints = parse_int_list(args.checkpoints or args.timesteps, "checkpoint")
    seeds = parse_int_list(args.seeds, "seed")
    sets = [parse_set(text) for text in args.set]
    if args.jobs < 1:
        raise ValueError(f"--jobs={args.jobs}: must be >= 1")
    variants = make_variants(args.config, sets)
    name = args.name or default_name(args.algo, variants, sets)
    if args.library != "ours" and not args.name:
        name += f"-{args.library}-library"
    root = args.out / name
    jobs = build_jobs(
        args.algo,
        variants,
        seeds,
        timesteps[0],
        checkpoints,
        args.eval_targets,
        args.eval_seed,
        root,
        tensorboard=not args.no_tensorboard,
        progress_bar=args.jobs == 1,
        torch_threads=args.torch_threads,
        library=args.library,
        save_every=args.save_every,
    )
    request = request_record(
        args.algo, variants, jobs, seeds, timesteps[0], checkpoints, args.eval_targets,
        args.eval_seed, args.library,
    )  # fmt: skip
    return Experiment(tuple(argv), root, tuple(jobs), request, args.jobs, args.ceiling)


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    try:
        experiment = prepare(argv)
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
