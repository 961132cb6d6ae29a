"""The report's tuned rows: a study's pick adopted into the report's folder (its config, plots
and summary), a row of an earlier pick retired whole, and a validated pick's runs taken as the
row's, so they are not trained again; and the report's sections of a tuned row: its
hyperparameters beside the defaults, and its study."""

from __future__ import annotations

import argparse
import json
import math
import shutil
from collections.abc import Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from algos.core.io import atomic_write_bytes, read_json, write_json
from algos.parsing import parse_int_list
from algos.registry import algorithm, resolve_config
from algos.runs.experiment import Experiment
from hpo.report.rows import (
    STUDY_PLOTS,
    TUNED_ROWS,
    absent,
    study_folder,
)
from hpo.sitting import StudyRequest
from hpo.study import StudySettings
from hpo.study_files import IMPORTANCE


# --- what to run ------------------------------------------------------------------------------
def parse_tuned(items: Sequence[str]) -> dict[tuple[str, str], Path]:
    """``["ppo=results/hpo-default-ppo", "sac.batched=results/hpo-batched-sac"]`` ->
    ``{("ppo", "tuned"): Path(...), ("sac", "tuned-batched"): Path(...)}``: each a study folder
    or a config file, keyed by algorithm and the tuned row it makes (:data:`TUNED_ROWS`)."""
    rows = {space: row for row, space in TUNED_ROWS.items()}
    tuned = {}
    for item in items:
        key, equals, path = item.partition("=")
        if not equals or not path:
            raise ValueError(f"--tuned {item!r}: expected ALGO=PATH or ALGO.SPACE=PATH")
        algo, _, space = key.partition(".")
        space = space or "paper"
        algorithm(algo).space(space)  # an unknown algorithm or space: named
        if find_best_config(Path(path)) is None:
            raise ValueError(f"--tuned {item!r}: no best_config.json there (hpo.run writes one)")
        tuned[algo, rows[space]] = Path(path)
    return tuned


def find_best_config(path: Path) -> Path | None:
    """A study folder's ``best_config.json``, or the file itself; None if there is none."""
    candidate = path / "best_config.json" if path.is_dir() else path
    return candidate if candidate.is_file() else None


def describe_study(folder: Path) -> str:
    """`` (runs/hpo/x holds a study: 150 trials of 20,000 steps)``, or "" where none is."""
    best = find_best_config(folder)
    if best is None:
        return ""
    settings = json.loads(best.read_text()).get("settings", {})
    trials = folder / "trials.csv"
    count = len(trials.read_text().splitlines()) - 1 if trials.is_file() else "?"
    return f" ({folder} holds a study: {count} trials of {settings.get('timesteps', 0):,} steps)"


QUICK_TRIALS = 3
QUICK_SETTINGS = {"timesteps": 500, "n_startup_trials": QUICK_TRIALS - 1, "seeds": (0,)}
"""``hpo.report --quick``'s study: 3 trials of 500 env steps on seed 0, 2 of them random."""


def study_request(algo: str, args: argparse.Namespace) -> StudyRequest:
    """The study ``--run-study`` runs for ``algo``'s tuned row, into ``OUT/ALGO/study``: the
    algorithm's default study (``python -m hpo.run --algo ALGO``) on ``--jobs`` workers and
    ``--eval-targets`` (at most 10,000) targets; with ``--quick``, :data:`QUICK_SETTINGS`."""
    quick = QUICK_SETTINGS if args.quick else {}
    settings = StudySettings.for_algo(algo, eval_targets=min(args.eval_targets, 10_000), **quick)
    trials = {"n_trials": QUICK_TRIALS} if args.quick else {}
    return StudyRequest.for_algo(
        settings, workers=args.jobs, out=args.out / algo, study_name="study", **trials
    )


def run_study(request: StudyRequest) -> Path | None:
    """A sitting of ``request``'s study (:func:`hpo.run.run_study`); returns its best config
    file."""
    from hpo.run import run_study as sit

    code = sit(request)
    if code != 0:
        raise KeyboardInterrupt if code == 130 else RuntimeError(f"hpo.run exited with {code}")
    return find_best_config(request.folder)


def retire_tuned_row(best: Path, folder: Path, row: str = "tuned") -> Path | None:
    """Move ``folder``'s tuned row ``row`` aside when it is another pick than ``best``; returns
    where.

    The row (``tuned/``, ``tuned.json`` and the ``study/`` it was drawn from; for
    ``tuned-batched``, ``tuned-batched/``, ``tuned-batched.json`` and ``study-batched/``) is
    another study's pick, or another validation's, when its JSON is not ``best``'s bytes: the
    report is to show ``best`` now, and the old row's runs are kept, whole, under
    ``folder/retired/<row>-<UTC time>/`` rather than mixed with the new ones or refused."""
    tuned = folder / f"{row}.json"
    if not tuned.is_file() or tuned.read_bytes() == best.read_bytes():
        return None
    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
    place = folder / "retired" / f"{row}-{stamp}"
    place.mkdir(parents=True)
    for name in (row, study_folder(row), f"{row}.json"):  # the JSON last: it marks the row
        if (folder / name).exists():
            (folder / name).rename(place / name)
    return place


def adopt_study(best: Path, folder: Path, row: str = "tuned") -> Path:
    """Copy the study's best config to ``folder/<row>.json`` (the experiment's source) and its
    plots and summary to ``folder/study/`` (``study-batched/``), so the report's folder holds
    all it shows."""
    folder.mkdir(parents=True, exist_ok=True)
    tuned = folder / f"{row}.json"
    data = best.read_bytes()
    if not tuned.is_file() or tuned.read_bytes() != data:
        atomic_write_bytes(tuned, data)
    study = folder / study_folder(row)
    if best.parent.resolve() != study.resolve():
        study.mkdir(exist_ok=True)
        for name in (*STUDY_PLOTS, "summary.md", "trials.csv", "best_config.json"):
            if (best.parent / name).is_file():
                shutil.copyfile(best.parent / name, study / name)
    return tuned


def validated_runs(given: Path | None, args: argparse.Namespace) -> list[Path] | None:
    """The validated pick's run folders, when ``given`` is a study folder whose ``hpo.validate``
    trained them, every one to its end, on the report's budget, checkpoints and test.

    Those runs are the tuned row (:func:`adopt_runs` copies them where the row's experiment
    finds them complete): the pick trained on seeds the study never used, which is what the row
    should show, and a SAC config's three 100K runs are hours on 2 cores."""
    if given is None or not (given / "validation.json").is_file():
        return None
    then = f"rerun python -m hpo.validate {given} to write it again"
    record = read_json(given / "validation.json", then)
    request = read_json(given / "validation" / "experiment.json", then)["request"]
    same = (
        request["timesteps"] == parse_int_list(args.timesteps, "--timesteps")[0]
        and request["checkpoints"] == sorted(parse_int_list(args.checkpoints, "checkpoint"))
        and request["evaluation"]["n_targets"] == args.eval_targets
        and request["evaluation"]["seed"] == args.eval_seed
    )
    runs = [given / "validation" / f"trial_{record['chosen']}" / f"seed_{s}" for s in
            record["seeds"]]  # fmt: skip
    if not same or not all((run / "result.json").is_file() for run in runs):
        return None
    return runs


def adopt_runs(runs: Sequence[Path], experiment: Experiment) -> None:
    """Copy finished runs (without their checkpoints' weights) into ``experiment``'s folders of
    the same seeds, once its experiment.json is written."""
    jobs = {Path(job.folder).name: job for job in experiment.jobs}
    for run in runs:
        job = jobs[run.name]
        target = Path(job.folder)
        if (target / "result.json").is_file():
            continue
        if target.exists():
            shutil.rmtree(target)
        skip = shutil.ignore_patterns("*.pt", "owner.lock", "result.json")  # result.json: last
        shutil.copytree(run, target, ignore=skip)
        result = read_json(run / "result.json", f"rerun python -m hpo.validate {run.parents[2]}")
        write_json(target / "result.json", {**result, "label": job.label, "adopted_from": str(run)})


def hyperparameter_table(algo: str, tuned: Path | dict[str, Path] | None) -> list[str]:
    """Each field a search space holds: the paper's default, the paper's best and our tuned
    value (the paper's fields first; SAC's batched space adds n_envs); a column per tuned row
    (``{"tuned": path, "tuned-batched": path}``) whose file is there."""
    fixed = {"paper default": "paper-default", "paper best": "paper-best"}
    if any(absent(algo, preset) for preset in fixed.values()):  # not an algorithm of the paper
        fixed = {"sb3 defaults": "sb3"}
    presets = {name: resolve_config(algo, preset) for name, preset in fixed.items()}
    given = {"tuned": tuned} if not isinstance(tuned, dict) else tuned
    ours = {row: resolve_config(algo, str(path)) for row, path in given.items()
            if path is not None and path.is_file()}  # fmt: skip
    columns = ours or {"tuned": None}
    lines = [
        "| field | " + " | ".join([*presets, *(f"ours ({row})" for row in columns)]) + " |",
        "|---|" + "---|" * (len(presets) + len(columns)),
    ]

    def show(config: Any, name: str) -> str:
        if config is None:
            return "-"
        value = getattr(config, name)
        return f"{value:.4g}" if isinstance(value, float) else str(value)

    for name in algorithm(algo).searched_fields():
        cells = " | ".join(show(config, name) for config in columns.values())
        known = " | ".join(show(config, name) for config in presets.values())
        lines.append(f"| {name} | {known} | {cells} |")
    return lines


def study_section(algo: str, folder: Path, row: str = "tuned") -> list[str]:
    """The study the tuned row's config came from: its settings and its plots."""
    tuned = folder / f"{row}.json"
    if not tuned.is_file():
        return ["No study was given for this algorithm (`--tuned`, or `--run-study`)."]
    record = read_json(tuned, "rerun hpo.report with --tuned to copy it again")
    settings = record.get("settings")
    if not settings:  # a config file written by hand, not by hpo.run: no study to describe
        return [f"The {row} config (`{algo}/{row}.json`) was given as a file that names no study."]

    def count(key: str) -> str:
        value = settings.get(key)
        return f"{value:,}" if isinstance(value, int) else "?"

    lines = [
        f"The tuned config is trial {record.get('trial')} of study `{record.get('study')}` "
        f"(score {record.get('score', math.nan):.4f}: {settings.get('metric', 'success')} on "
        f"{count('eval_targets')} targets after {count('timesteps')} "
        f"steps, seeds {settings.get('seeds')}; TPE after {settings.get('n_startup_trials')} "
        f"random trials, {settings.get('pruner')} pruner). Importance: "
        f"{IMPORTANCE.__name__}.",
    ]
    validation = record.get("validation")
    if validation:
        seeds = ", ".join(map(str, validation["seeds"]))
        lines[0] += (
            f" It was picked by `hpo.validate` from the study's best trials, trained again to "
            f"the horizon on seeds {seeds}, which the study never trained on, by "
            f"{validation['rule']}; the tuned row is those runs."
        )
    study = study_folder(row)
    summary = folder / study / "summary.md"
    if summary.is_file():  # its headings below this section's
        text = summary.read_text().strip().replace("\n## ", "\n#### ")
        lines += ["", text]
    for name in STUDY_PLOTS[:2]:
        if (folder / study / name).is_file():
            lines += ["", f"![{name[:-4]}]({algo}/{study}/{name})"]
    return lines
