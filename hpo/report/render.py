"""The report's Markdown: table 5 against the paper, SB3 beside ours, steps, convergence, the
study, hyperparameters, throughput and provenance, from the rows of :mod:`hpo.report.rows`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from algos.core.io import read_json
from algos.parsing import steps_label
from algos.peers.sb3 import sb3_available
from algos.registry import algorithm
from algos.runs.experiment import Variant, oracle_ceiling
from algos.runs.folder import CURVE_METRIC
from algos.runs.summary import plot_curves
from algos.stats import (
    DIFFERENCE_INTERVAL,
    INTERVAL,
    NONNEGATIVE,
    STEPS_BOUNDS,
    aggregate,
    mean_difference,
    relative_reduction,
)
from hpo.report.provenance import provenance
from hpo.report.rows import (
    BASELINE,
    CONFIGS,
    LIBRARY_ROWS,
    NOT_LEARNED,
    PAPER_ROW,
    TUNED_ROWS,
    Row,
    absent,
    as_aggregate,
    differs,
    duplicate,
    load_rows,
    method_changes,
    paper_value,
    reasons,
)
from hpo.report.tuned import hyperparameter_table, study_section


def success_table(rows: Sequence[Row], ceiling: float | None) -> tuple[list[str], list[str]]:
    """Table 5 with our mean [95% CI] and the paper's single run beside each cell; the notes."""
    checkpoints = sorted({c for row in rows for c in row.checkpoints})
    head = " | ".join(steps_label(c) for c in checkpoints)
    lines = [f"| config | seeds | {head} |", "|---|---|" + "---|" * len(checkpoints)]
    grouped: dict[str, list[str]] = {}
    by_config = {row.config: row for row in rows}
    peers = {}
    for library_row, config in LIBRARY_ROWS.items():
        peers[config] = by_config.get(library_row)
        peers[library_row] = by_config.get(config)
    for row in rows:
        cells = []
        for c in checkpoints:
            ours = row.success(c)
            if ours is None:
                cells.append("not run")
                continue
            cell = ours.format(100)
            paper = paper_value(row.algo, row.config, c)
            if paper is not None:
                mark = " †" if differs(ours, paper) else ""
                cell += f" (paper {paper:.2f}){mark}"
                if mark:
                    where = f"{row.config} {steps_label(c)} ({100 * ours.mean:.2f} vs {paper:.2f})"
                    for why in reasons(row, c, paper, peers.get(row.config)):
                        grouped.setdefault(why, []).append(where)
            cells.append(cell)
        lines.append(f"| {row.config} | {len(row.seeds)} | {' | '.join(cells)} |")
    if ceiling is not None:
        lines.append(
            f"| oracle ceiling | - | {' | '.join(f'{100 * ceiling:.2f}' for _ in checkpoints)} |"
        )
    notes = [f"- {', '.join(cells)}: {why}." for why, cells in grouped.items()]
    return lines, notes


def steps_table(rows: Sequence[Row]) -> list[str]:
    """Steps needed on successes at the last checkpoint: mean over seeds and the distribution."""
    lines = ["| config | at | mean steps [95% CI] | 1 | 2 | 3 | 4 | 5 |", "|---" * 8 + "|"]
    for row in rows:
        c = row.checkpoints[-1]
        evals = [e for r in row.results for e in r["evaluations"] if e["checkpoint"] == c]
        histogram = np.sum([e["steps_histogram"] for e in evals], axis=0) if evals else None
        mean = as_aggregate(row.variant["mean_steps_on_success"], STEPS_BOUNDS).format(1)
        if histogram is None or histogram.sum() == 0:
            shares = ["-"] * 5
        else:
            shares = [f"{100 * h / histogram.sum():.1f}%" for h in histogram[:5]]
        lines.append(f"| {row.config} | {steps_label(c)} | {mean} | {' | '.join(shares)} |")
    return lines


def convergence_table(algo: str, rows: Sequence[Row]) -> list[str]:
    """Steps to 95% of the maximum reward, and how much sooner than the paper's default."""
    by_config = {row.config: row for row in rows}
    base = by_config.get(BASELINE)
    base_mean = base.variant["convergence_steps"]["mean"] if base else math.nan
    lines = [
        f"| config | steps to 95% of max reward, mean [95% CI] | sooner than {BASELINE} | "
        "the paper (tuned vs default) |",
        "|---|---|---|---|",
    ]
    for row in rows:
        data = row.variant["convergence_steps"]
        sooner = relative_reduction(base_mean, data["mean"]) if row is not base else math.nan
        text = "-" if math.isnan(sooner) else f"{100 * sooner:.1f}%"
        known = algorithm(algo).paper
        tpe = PAPER_ROW[row.config] == "tpe" and known is not None
        paper = f"{100 * known.sooner:.2f}%" if tpe else "-"
        lines.append(
            f"| {row.config} | {as_aggregate(data, NONNEGATIVE).format(1, 0)} | {text} | {paper} |"
        )
    last = base.success(base.checkpoints[-1]) if base else None
    if base and last is not None and last.mean < NOT_LEARNED:
        paper = paper_value(algo, BASELINE, base.checkpoints[-1])
        at = steps_label(base.checkpoints[-1])
        learned = f" (it reached {paper:.2f}% at {at})" if paper is not None else ""
        lines += [
            "",
            f"`{BASELINE}` ends at {100 * last.mean:.2f}% success here: it has not learned the "
            f"task, so its 95% point ({base_mean:,.0f} steps) marks an early plateau of a "
            f'reward curve that stays low, and "sooner than {BASELINE}" compares against a run '
            f"that converged to no solution. The paper's default learned{learned}, so its figure "
            "and these measure different things.",
        ]
    return lines


def library_table(rows: Sequence[Row]) -> list[str]:
    """Our agent against SB3's on the same config, seeds and targets, checkpoint by checkpoint:
    one table per config both libraries ran."""
    by_config = {row.config: row for row in rows}
    lines: list[str] = []
    for library_row, config in LIBRARY_ROWS.items():
        ours, theirs = by_config.get(config), by_config.get(library_row)
        if ours is None or theirs is None:
            continue
        lines += [
            *([""] if lines else []),
            f"Ours against SB3's agent, both on `{config}` (same seeds, same targets): "
            f"success %, and ours minus SB3's with a 95% {DIFFERENCE_INTERVAL} (independent "
            "samples, unequal variances; an interval that excludes 0 is a difference the "
            "seeds support).",
            "",
            "| checkpoint | ours | SB3 | ours - SB3 [95% CI] |",
            "|---|---|---|---|",
        ]
        for c in ours.checkpoints:
            a, b = ours.success(c), theirs.success(c)
            if a is None or b is None:
                continue
            delta, low, high = mean_difference(a.values, b.values)
            interval = (
                f"[{100 * low:+.2f}, {100 * high:+.2f}]"
                if math.isfinite(low)
                else "(no interval: one seed)"
            )
            lines.append(
                f"| {steps_label(c)} | {a.format(100)} | {b.format(100)} | "
                f"{100 * delta:+.2f} {interval} |"
            )
    return lines


def speed_table(rows: Sequence[Row]) -> list[str]:
    """Wall-clock and env steps/s of every run, and ours against SB3's on the same config."""
    lines = [
        "| config | library | runs | wall-clock per run over its sittings, s (median) | "
        "env steps/s of its last sitting, mean [95% CI] |",
        "|---|---|---|---|---|",
    ]
    rates = {}
    for row in rows:
        library = row.experiment["request"].get("library", "ours")
        walls = [r["training_wall_s"] for r in row.results]
        rate = aggregate([r["env_steps_per_s"] for r in row.results], bounds=NONNEGATIVE)
        rates[row.config] = rate.mean
        lines.append(
            f"| {row.config} | {library} | {len(walls)} | {np.median(walls):,.0f} | "
            f"{rate.format(1, 0)} |"
        )
    ratios = [
        f"**{rates[config] / rates[library_row]:.2f}x** on `{config}`"
        for library_row, config in LIBRARY_ROWS.items()
        if library_row in rates and config in rates
    ]
    if ratios:
        lines += [
            "",
            f"Ours against SB3's agent on the same config, in env steps per second (means "
            f"over seeds): {', '.join(ratios)}. Rows ran at different times on a shared 2-core "
            "machine, beside other jobs, so these ratios are indicative; `python -m "
            "algos.bench` measures them with the two interleaved. A run's wall-clock includes "
            "evaluating its checkpoints.",
        ]
    return lines


def missing_rows(out: Path, algo: str, rows: Sequence[Row]) -> list[str]:
    """A line per row of :data:`CONFIGS` the report lacks: never started, or under way (how
    far each run got, from its evaluations). PPO's ``sb3`` is no gap: it is ``paper-default``."""
    present = {row.config for row in rows}
    lines = []
    for config in CONFIGS:
        if config in present or duplicate(algo, config) or absent(algo, config):
            continue
        root = out / algo / config
        if not (root / "experiment.json").is_file():
            if config in LIBRARY_ROWS and not sb3_available():
                lines.append(f"- `{config}`: needs Stable-Baselines3, which is not installed: "
                             "`pip install -e \".[bench]\"`, then rerun hpo.report")  # fmt: skip
            else:
                lines.append(f"- `{config}`: not started")
            continue
        record = read_json(root / "experiment.json", "move that row's folder away to train it anew")
        request = record["request"]
        label = request["variants"][0]["label"]
        runs = []
        for seed in request["seeds"]:
            run = root / Variant(label, label).folder_name / f"seed_{seed}"
            done = sorted(int(p.stem.removeprefix("step_")) for p in run.glob("eval/step_*.json"))
            if (run / "result.json").is_file():
                runs.append(f"seed {seed} complete")
            elif done:
                runs.append(f"seed {seed} evaluated up to {steps_label(done[-1])}")
            else:
                runs.append(f"seed {seed} {'started' if run.is_dir() else 'not started'}")
        command = record.get("command", "?")
        lines.append(f"- `{config}`: under way ({'; '.join(runs)}): `{command}`")
    return lines


def render(out: Path, algos: Sequence[str], history: list[dict]) -> str:
    """The whole report.md from the experiments under ``out``."""
    lines = [
        "# kin-panda: the paper's experiment, reproduced",
        "",
        "Success rate (%) on the paper's test: deterministic policy, 5 steps per target, "
        "targets drawn uniformly in the goal box. Each cell: our mean over seeds with a 95% "
        f"{INTERVAL} (clipped to 0-100), and the paper's single run beside it; † marks a cell "
        "where the paper's number is outside our interval (reasons under the table). `sb3`: "
        "SB3's defaults; `paper-default` / `paper-best`: the paper's tables 3-4; `tuned`: our "
        "study's best; `sb3-agent-paper-default` and `sb3-agent-sb3`: Stable-Baselines3's own "
        "agent on `paper-default` and on `sb3`, trained, checkpointed and evaluated through the "
        "same code as ours.",
        "",
    ]
    every_row: list[Row] = []
    for algo in algos:
        rows = load_rows(out, algo)
        every_row += rows
        if not rows:
            continue
        first = rows[0].experiment
        evaluation = first["request"]["evaluation"]
        lines += [
            f"## {algo.upper()}",
            "",
            f"{evaluation['n_targets']:,} targets (seed {evaluation['seed']}); "
            f"{first['request']['timesteps']:,} env steps per run. The oracle ceiling row is "
            "the best any policy can do on these targets within 5 steps of 0.05 rad.",
            "",
        ]
        ceiling = oracle_ceiling(
            out / f"ceiling-{evaluation['n_targets']}-{evaluation['seed']}.json",
            evaluation["n_targets"],
            evaluation["seed"],
        )
        table, notes = success_table(rows, ceiling)
        lines += table
        if duplicate(algo, "sb3"):
            lines += [
                "",
                f"For {algo.upper()} SB3's defaults are the paper's default column, so `sb3` is "
                "the `paper-default` row and `sb3-agent-sb3` the `sb3-agent-paper-default` row.",
            ]
        if notes:
            lines += ["", "Where we differ from the paper (†), and the likely reasons:", "", *notes]
        moved = method_changes(rows)
        if moved:
            lines += [
                "",
                f"Until 2026-12-15 this report's intervals were percentile bootstraps, which at "
                f"3-5 seeds cover the mean 76-84% of the time, not 95%; the {INTERVAL}s and "
                f"{DIFFERENCE_INTERVAL}s that replaced them moved these verdicts:",
                "",
                *[f"- {change}." for change in moved],
            ]
        absent = missing_rows(out, algo, rows)
        if absent:
            lines += ["", "Not in this report yet (rerun hpo.report to go on):", "", *absent]
        comparison = library_table(rows)
        if comparison:
            lines += ["", "### Ours and Stable-Baselines3's", "", *comparison]
        lines += ["", "### Steps needed on successes", "", *steps_table(rows)]
        lines += [
            "",
            "### Convergence",
            "",
            f"First step at which the training curve ({CURVE_METRIC}), smoothed as TensorBoard "
            "does (debiased EMA, weight 0.6), is 95% of the way from its lowest point before "
            "the maximum to the maximum; per seed from its `metrics.csv`, then aggregated.",
            "",
            *convergence_table(algo, rows),
        ]
        jobs = [job for row in rows for job in row.jobs()]
        figure = plot_curves(jobs, out / algo / "curves.png")
        if figure is not None:
            lines += ["", f"![{algo} training curves]({algo}/curves.png)"]
        if not duplicate(algo, "tuned"):  # an algorithm with the paper's space
            lines += ["", "### The study", "", *study_section(algo, out / algo)]
        extra = [r for r in TUNED_ROWS if r != "tuned" and (out / algo / f"{r}.json").is_file()]
        for row in extra:
            lines += ["", f"### The study of the {row} row", "",
                      *study_section(algo, out / algo, row)]  # fmt: skip
        tuned = {row: out / algo / f"{row}.json" for row in ["tuned", *extra]}
        lines += ["", "### Hyperparameters", "", *hyperparameter_table(algo, tuned)]
        lines += ["", "### Wall-clock and throughput", "", *speed_table(rows), ""]
    lines += provenance(history, every_row)
    return "\n".join(lines) + "\n"
