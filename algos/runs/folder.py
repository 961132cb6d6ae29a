"""What a run's folder holds, read back: the metrics log, the checkpoint, evaluation and resume
point paths, ``result.json`` and the record it holds, the training curve and wall time.

:mod:`algos.runs.trainer` trains into the folder (``algos.train``'s docstring draws its layout);
what reports on runs (``algos.runs.summary``, ``hpo.validate``, ``hpo.report``) reads it through
here.
"""

from __future__ import annotations

import bisect
import csv
import json
import math
import sys
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from algos.core.io import CorruptFile, loads, read_json, write_json
from algos.runs.job import RunJob
from algos.stats import steps_to_converge

CURVE_METRIC = "ep_rew_mean"
"""The training curve: SB3's rollout/ep_rew_mean (mean return of the last 100 episodes)."""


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


def evaluation_path(folder: Path, checkpoint: int) -> Path:
    """The paper's test of checkpoint ``checkpoint``, as :func:`evaluate_checkpoint` writes it."""
    return folder / "eval" / f"step_{checkpoint}.json"


def resume_path(folder: Path) -> Path:
    """The run's latest resume point between checkpoints (overwritten; removed when done)."""
    return folder / "checkpoints" / "resume.pt"


def sb3_checkpoint_path(folder: Path, checkpoint: int) -> Path:
    return folder / "checkpoints" / f"step_{checkpoint}.zip"


def sb3_resume_path(folder: Path) -> Path:
    """An SB3 run's latest resume point (with its buffer beside it, off-policy)."""
    return folder / "checkpoints" / "resume.zip"


def read_result(folder: Path) -> dict[str, Any] | None:
    """The run's ``result.json``, or None for a run not finished. One that cannot be read is
    set aside as ``result.json.damaged``, said in one line, and the run is finished again from
    its checkpoints and evaluations (nothing is lost: they are its record)."""
    path = folder / "result.json"
    if not path.is_file():
        return None
    try:
        return read_json(path, "set aside as result.json.damaged; the run is finished again")
    except CorruptFile as error:
        path.replace(path.with_name("result.json.damaged"))
        print(f"{error} from its checkpoints", file=sys.stderr, flush=True)
        return None


def read_evaluation(folder: Path, c: int, field: str = "success_rate") -> dict[str, Any] | None:
    """Checkpoint ``c``'s evaluation on record in ``eval/`` (with its score ``field``: the
    reach task's ``success_rate``, another env's ``mean_return``), or None: none, or one that
    cannot be read (said in one line naming the file: the run makes it again from its
    checkpoint, or trains to it again)."""
    path = evaluation_path(folder, c)
    if not path.is_file():
        return None
    try:
        record = loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        record, reason = None, f"not readable JSON ({error})"
    else:
        reason = "not an evaluation of this checkpoint"
        fits = isinstance(record, dict) and record.get("checkpoint") == c
        if not fits or not isinstance(record.get(field), int | float):
            record = None
    if record is None:
        print(f"{path}: {reason}; ignored, the run evaluates checkpoint {c:,} again",
              file=sys.stderr, flush=True)  # fmt: skip
    return record


def write_result(job: RunJob, result: dict[str, Any]) -> dict[str, Any]:
    """Write ``result.json`` (a :func:`run_record`) and return it."""
    write_json(Path(job.folder) / "result.json", result)
    return result


def run_record(
    job: RunJob,
    status: str,
    error: str | None,
    timesteps: int,
    evals: dict[int, dict[str, Any]],
    elapsed: float,
    start_steps: int,
    resumed_from: int | None,
    extra: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The run's evaluations, convergence and speed (and ``extra``, such as the seeds a stacked
    run trained with): what ``result.json`` holds."""
    folder = Path(job.folder)
    resumes = folder / "resumes.json"
    convergence = curve_convergence(read_curve(folder))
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
        "wall_s": elapsed,  # this sitting's, as the rate below
        "env_steps_per_s": (timesteps - start_steps) / max(elapsed, 1e-9),
        "training_wall_s": training_wall_s(folder, elapsed),
        "resumed_from": resumed_from,
        "resumes": json.loads(resumes.read_text()) if resumes.is_file() else [],
        **(extra or {}),
    }
    return result


def training_wall_s(folder: Path, this_sitting: float | None = None) -> float | None:
    """The run's training wall time over all its sittings, in seconds.

    ``metrics.csv``'s ``wall_s`` restarts at each resume (``resumes.json`` gives the step each
    sitting went on from, and the rows past it were dropped), so this is the last value of each
    sitting's rows, summed; ``this_sitting``, when given, stands for the last sitting's. Work a
    kill lost past the point the next sitting resumed from is not counted. ``None`` when the log
    has no ``wall_s`` (Stable-Baselines3's runs)."""
    rows = [r for r in read_metrics(folder / "metrics.csv") if "wall_s" in r]
    if not rows:
        return this_sitting
    resumes = folder / "resumes.json"
    starts = [int(e["from"]) for e in json.loads(resumes.read_text())] if resumes.is_file() else []
    steps = [r["timesteps"] for r in rows]
    ends = {bisect.bisect_right(steps, start) - 1 for start in starts}  # steps only grow
    earlier = sum(rows[i]["wall_s"] for i in ends if 0 <= i < len(rows) - 1)
    if len(rows) - 1 in ends:  # the last sitting went on past every row and wrote none
        return float(earlier + rows[-1]["wall_s"] + (this_sitting or 0.0))
    return float(earlier + (rows[-1]["wall_s"] if this_sitting is None else this_sitting))


def read_curve(folder: Path) -> tuple[np.ndarray, np.ndarray]:
    """The run's training curve from ``metrics.csv``: (steps, values) where the value stands."""
    rows = [r for r in read_metrics(folder / "metrics.csv") if CURVE_METRIC in r]
    steps = np.array([r["timesteps"] for r in rows])
    values = np.array([r[CURVE_METRIC] for r in rows])
    keep = np.isfinite(values)
    return steps[keep], values[keep]


def curve_convergence(curve: tuple[np.ndarray, np.ndarray]) -> float:
    """Steps until a :func:`read_curve` curve converges (:func:`algos.stats.steps_to_converge`);
    nan for an empty one."""
    steps, values = curve
    return steps_to_converge(steps, values) if steps.size else math.nan


def stacked_groups(results: Iterable[dict[str, Any]]) -> list[tuple[int, ...]]:
    """The seed groups that trained together in one process (``stacked_with`` in each run's
    ``result.json``), in seed order; none for runs that trained alone."""
    groups = {tuple(r["stacked_with"]) for r in results if len(r.get("stacked_with") or []) > 1}
    return sorted(groups)


def process_wall_s(results: Iterable[dict[str, Any]]) -> float:
    """The training wall time of the processes behind ``results`` (each run's
    ``training_wall_s``, over all its sittings), summed: seeds stacked in one process
    (``stacked_with``) share its time, which counts once."""
    groups: dict[tuple[Any, ...], float] = {}
    for r in results:
        key = (r.get("label"), *(r.get("stacked_with") or [r["seed"]]))
        groups[key] = max(groups.get(key, 0.0), r.get("training_wall_s") or 0.0)
    return sum(groups.values())
