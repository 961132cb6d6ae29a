"""The report's rows read back from their experiments, and what they show against the paper.

The reading and deciding half of ``hpo.report``: which rows exist (:data:`CONFIGS`), the
paper's table 5, each row's aggregates (:class:`Row`, :func:`load_rows`), and the verdicts a
cell draws from them (:func:`differs`, :func:`reasons`). :mod:`hpo.report.render` writes them
out as Markdown.
"""

from __future__ import annotations

import json
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from algos.core.config import config_to_dict
from algos.core.io import read_json
from algos.parsing import steps_label
from algos.registry import ALGOS, algorithm, resolve_config
from algos.runs.experiment import Variant
from algos.runs.folder import training_wall_s
from algos.runs.job import RunJob
from algos.stats import (
    SUCCESS_BOUNDS,
    Aggregate,
    aggregate,
    mean_difference,
    percentile_bootstrap,
)

CONFIGS = (
    "sb3",
    "paper-default",
    "paper-best",
    "tuned",
    "tuned-batched",
    "sb3-agent-paper-default",
    "sb3-agent-sb3",
)
"""The report's rows, in order: two defaults, the paper's pick, ours (a study's pick in the
paper's space, and SAC's in the batched space), SB3's agent on each of the two defaults
(``sb3-agent-<config>``: Stable-Baselines3's agent on ``<config>``)."""
TUNED_ROWS = {"tuned": "paper", "tuned-batched": "batched"}
"""The rows of a study's pick -> the search space such a study searched: ``--tuned ALGO=PATH``
gives ``tuned``, ``--tuned ALGO.batched=PATH`` gives ``tuned-batched``."""
RENAMED = {"sb3-library": "sb3-agent-paper-default", "sb3-library-sb3": "sb3-agent-sb3"}
"""Old row names -> today's: still accepted by ``--configs``, and a report
folder that holds a row under its old name has it renamed (:func:`migrate_row_folders`)."""
BASELINE = "paper-default"
"""The default the paper tuned against: convergence is measured against it."""
LIBRARY_ROWS = {"sb3-agent-paper-default": "paper-default", "sb3-agent-sb3": "sb3"}
"""Rows of Stable-Baselines3's own agent -> the config it runs, which is also the row of ours it
stands beside: the paper's default (which the paper ran through SB3) and SB3's own defaults
(for SAC they differ: the paper's table 4 fixes the temperature at 0.2, SB3 learns it)."""
PAPER_TABLE5 = {
    (algo, column): getattr(entry.paper, column)
    for algo, entry in ALGOS.items()
    if entry.paper is not None
    for column in ("default", "tpe")
}
"""The paper's table 5 (success %, 5-step test, 100,000 targets) at 20K, 50K, 100K steps: one
run each, on PyBullet (PROTOCOL.md), for the algorithms the paper ran (``algos.registry``)."""
PAPER_CHECKPOINTS = (20_000, 50_000, 100_000)
PAPER_ROW = {
    "sb3": "default",
    "paper-default": "default",
    "paper-best": "tpe",
    "tuned": "tpe",
    "tuned-batched": "tpe",
    "sb3-agent-paper-default": "default",
    "sb3-agent-sb3": "default",
}
STUDY_PLOTS = ("parallel_coordinate.png", "param_importances.png", "optimization_history.png")


def row_name(name: str) -> str:
    """A row's name as ``--configs`` takes it: today's names, and the old ones of
    :data:`RENAMED` (said once on stderr)."""
    if name in RENAMED:
        print(f"row {name!r} is now called {RENAMED[name]!r}", file=sys.stderr)
        return RENAMED[name]
    return name


def migrate_row_folders(out: Path, algo: str) -> list[str]:
    """Rename the rows under ``out/algo`` stored under an old name (:data:`RENAMED`), unless
    the new name is taken; the lines saying what was renamed. The runs' own files name no row,
    so a renamed row resumes and renders as it was."""
    moved = []
    for old, new in RENAMED.items():
        before, after = out / algo / old, out / algo / new
        if before.is_dir() and not after.exists():
            before.rename(after)
            moved.append(f"{algo}: row folder {before} renamed to {after.name}")
    return moved


def duplicate(algo: str, config: str) -> bool:
    """Rows that would repeat another where ``sb3`` and ``paper-default`` are one config (PPO):
    ``sb3`` repeats ``paper-default`` and ``sb3-agent-sb3`` repeats ``sb3-agent-paper-default``;
    and rows an algorithm has none of (a ``tuned-batched`` row where there is no batched space)."""
    if config in TUNED_ROWS:
        return TUNED_ROWS[config] not in algorithm(algo).spaces
    if absent(algo, "sb3") or absent(algo, BASELINE):
        return False
    return config in ("sb3", "sb3-agent-sb3") and same_config(algo, "sb3", BASELINE)


def absent(algo: str, config: str) -> bool:
    """Rows an algorithm has no config for: a preset row, or SB3's agent on a preset, where the
    algorithm has no such preset (the paper's presets, for an algorithm the paper did not run)."""
    if config in TUNED_ROWS:
        return False
    return LIBRARY_ROWS.get(config, config) not in algorithm(algo).presets


def study_folder(config: str) -> str:
    """The folder beside a tuned row that holds its study's summary and plots."""
    return "study" if config == "tuned" else f"study-{TUNED_ROWS[config]}"


def same_config(algo: str, first: str, second: str) -> bool:
    """Whether two presets resolve to the same config (PPO's sb3 and paper-default do)."""
    return config_to_dict(resolve_config(algo, first)) == config_to_dict(
        resolve_config(algo, second)
    )


@dataclass
class Row:
    """One config of one algorithm as the report shows it."""

    algo: str
    config: str
    root: Path
    experiment: dict[str, Any]
    summary: dict[str, Any]
    results: list[dict[str, Any]]

    @property
    def variant(self) -> dict[str, Any]:
        return next(iter(self.summary["variants"].values()))

    @property
    def checkpoints(self) -> list[int]:
        return [int(c) for c in self.summary["checkpoints"]]

    @property
    def seeds(self) -> list[int]:
        return list(self.variant["seeds"])

    def success(self, c: int) -> Aggregate | None:
        data = self.variant["success"].get(str(c))
        return None if data is None else as_aggregate(data, SUCCESS_BOUNDS)

    def jobs(self) -> list[RunJob]:
        """Enough of each run to draw its curve (:func:`algos.runs.summary.plot_curves`)."""
        request = self.experiment["request"]
        label = request["variants"][0]["label"]
        name = "SB3 " + label if self.config in LIBRARY_ROWS else self.config
        return [
            RunJob(
                algo=self.algo,
                label=name,
                seed=seed,
                config={},
                timesteps=request["timesteps"],
                checkpoints=tuple(request["checkpoints"]),
                n_targets=request["evaluation"]["n_targets"],
                eval_seed=request["evaluation"]["seed"],
                folder=str(self.root / Variant(label, label).folder_name / f"seed_{seed}"),
                tensorboard=False,
                progress_bar=False,
                torch_threads=1,
                library=request.get("library", "ours"),
            )
            for seed in self.seeds
        ]


def as_aggregate(data: dict[str, Any], bounds: tuple[float, float] | None = None) -> Aggregate:
    """An aggregate recomputed from a stored one's values, so every interval in the report is
    made by today's :func:`algos.stats.aggregate`, whatever method the experiment stored."""
    return aggregate(data["values"], bounds=bounds)


def run_result(folder: Path) -> dict[str, Any]:
    """A run's ``result.json``, with its ``training_wall_s`` (all its sittings) worked out from
    its folder when a run older than that field lacks it
    (:func:`algos.runs.folder.training_wall_s`)."""
    result = read_json(
        folder / "result.json", "rerun hpo.report (without --render-only) to finish the run again"
    )
    if result.get("training_wall_s") is None:
        result["training_wall_s"] = training_wall_s(folder, result["wall_s"])
    return result


def load_rows(out: Path, algo: str) -> list[Row]:
    """The report's rows of ``algo`` found under ``out/algo``, in :data:`CONFIGS` order."""
    rows = []
    for config in CONFIGS:
        root = out / algo / config
        if not (root / "summary.json").is_file():
            continue
        then = "rerun hpo.report (without --render-only) to write it again"
        experiment = read_json(root / "experiment.json", then)
        summary = read_json(root / "summary.json", then)
        results = [run_result(p.parent) for p in sorted(root.glob("*/seed_*/result.json"))]
        rows.append(Row(algo, config, root, experiment, summary, results))
    return rows


def paper_value(algo: str, config: str, checkpoint: int) -> float | None:
    if checkpoint not in PAPER_CHECKPOINTS or (algo, PAPER_ROW[config]) not in PAPER_TABLE5:
        return None
    return PAPER_TABLE5[(algo, PAPER_ROW[config])][PAPER_CHECKPOINTS.index(checkpoint)]


def paper_note(algo: str) -> str:
    """Why the paper's default column falls short on this env, where the algorithm says."""
    paper = algorithm(algo).paper
    return "" if paper is None else paper.default_note


def differs(ours: Aggregate, paper: float) -> bool:
    """The paper's single run falls outside our 95% interval over seeds."""
    if ours.n < 2:  # one seed: no interval; a point of success either way is the same
        return abs(100 * ours.mean - paper) > 1.0
    return not 100 * ours.ci_low <= paper <= 100 * ours.ci_high


def study_horizon(row: Row) -> int | None:
    """The env steps after which the study that chose the ``tuned`` config scored its trials."""
    path = row.root.parent / f"{row.config}.json"
    if not path.is_file():
        return None
    timesteps = json.loads(path.read_text()).get("settings", {}).get("timesteps")
    return int(timesteps) if timesteps is not None else None


def fall_past_study_horizon(row: Row, checkpoint: int) -> str | None:
    """Why a tuned row falls after its study's horizon, when it does: the study scored each
    trial after ``timesteps`` steps, and this checkpoint, past them, is below an earlier one
    by more than the seeds' spread (the earlier interval's low end above this one's high)."""
    horizon, now = study_horizon(row), row.success(checkpoint)
    if horizon is None or horizon >= checkpoint or now is None:
        return None
    earlier = [(c, row.success(c)) for c in row.checkpoints if c < checkpoint]
    earlier = [(c, a) for c, a in earlier if a is not None and a.ci_low > now.ci_high]
    if not earlier:
        return None
    c, peak = max(earlier, key=lambda item: item[1].mean)
    return (
        f"the study scored each trial after {horizon:,} env steps, so it never saw this "
        f"config past them, and the config learns early and then falls ({100 * peak.mean:.2f} "
        f"at {steps_label(c)}, {100 * now.mean:.2f} at {steps_label(checkpoint)})"
    )


def reasons(row: Row, checkpoint: int, paper: float, peer: Row | None = None) -> list[str]:
    """Why a cell differs from the paper, from what the runs show (the likely causes).

    ``peer`` is the same config run by the other library (ours for ``sb3-agent-paper-default``
    and back).
    """
    ours = row.success(checkpoint)
    assert ours is not None
    values = [100 * v for v in ours.values]
    config = LIBRARY_ROWS.get(row.config, row.config)  # the config SB3's rows ran
    found = []
    other = peer.success(checkpoint) if peer is not None else None
    if other is not None and max(100 * ours.mean, 100 * other.mean) < paper - 10:
        found.append(
            "both libraries' agents fall short alike on this config, so the cause is the "
            "config on this env, not our implementation"
            + (paper_note(row.algo) if config == "paper-default" else "")
        )
    if values and min(values) <= paper <= max(values):
        found.append(
            "the paper's value lies within the range of our seeds: one run, as the paper's "
            "is, can land there"
        )
    elif row.config in TUNED_ROWS:
        found.append(
            "our tuned config comes from our own study on the kinematic env (its budget and "
            "trials are below), not from the paper's"
        )
        fall = fall_past_study_horizon(row, checkpoint)
        if fall:
            found.append(fall)
    if 100 * ours.mean > paper:
        found.append(
            "above the paper: the kinematic env moves the joints exactly by each action (no "
            "dynamics, controller lag or contacts as in PyBullet), an easier problem per step"
        )
    else:
        found.append(
            "below the paper: the learning problem differs from the paper's PyBullet one "
            "(kinematic steps, our start state and goal sampling), and the paper's number is "
            "one run with no spread"
        )
    return found


NOT_LEARNED = 0.10
"""Success at the last checkpoint below which a row has not learned the task."""


def method_changes(rows: Sequence[Row]) -> list[str]:
    """The verdicts the change from percentile bootstrap to t intervals moved: a
    cell whose † (the paper outside our interval) and a comparison with SB3's agent whose
    "the seeds support a difference" (an interval excluding 0) would read otherwise under the
    old method, each with both intervals."""
    changes = []
    by_config = {row.config: row for row in rows}
    for row in rows:
        for c in row.checkpoints:
            ours, paper = row.success(c), paper_value(row.algo, row.config, c)
            if ours is None or paper is None or ours.n < 2:
                continue
            low, high = percentile_bootstrap(ours.values)
            if (not 100 * low <= paper <= 100 * high) != differs(ours, paper):
                now = "outside" if differs(ours, paper) else "inside"
                changes.append(
                    f"{row.algo.upper()} {row.config} {steps_label(c)}: the paper's {paper:.2f} "
                    f"is {now} the t interval [{100 * ours.ci_low:.2f}, {100 * ours.ci_high:.2f}]"
                    f", not the bootstrap's [{100 * low:.2f}, {100 * high:.2f}] "
                    f"({'now †' if now == 'outside' else 'no longer †'})"
                )
    for library_row, config in LIBRARY_ROWS.items():
        mine, theirs = by_config.get(config), by_config.get(library_row)
        if mine is None or theirs is None:
            continue
        for c in mine.checkpoints:
            a, b = mine.success(c), theirs.success(c)
            if a is None or b is None:
                continue
            _, low, high = mean_difference(a.values, b.values)
            old_low, old_high = percentile_bootstrap(a.values, b.values)
            if math.isnan(low) or math.isnan(old_low):
                continue
            if (old_low > 0 or old_high < 0) != (low > 0 or high < 0):
                supported = low > 0 or high < 0
                changes.append(
                    f"{mine.algo.upper()} ours - SB3's on `{config}` at {steps_label(c)}: Welch "
                    f"[{100 * low:+.2f}, {100 * high:+.2f}], bootstrap [{100 * old_low:+.2f}, "
                    f"{100 * old_high:+.2f}]: the seeds "
                    f"{'now support' if supported else 'no longer support'} a difference"
                )
    return changes
