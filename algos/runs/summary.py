"""An experiment's outputs: aggregates over seeds, table.csv, report.md and the curves.

Drawn from the runs' ``result.json`` and ``metrics.csv`` (:mod:`algos.runs.trainer`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from algos.core.io import atomic_write_bytes, atomic_write_png, write_json
from algos.evaluate import SUCCESS, score_for
from algos.parsing import steps_label
from algos.runs.folder import CURVE_METRIC, curve_convergence, read_curve
from algos.runs.job import PAUSED, RunJob
from algos.stats import (
    CONVERGENCE_FRACTION,
    INTERVAL,
    NONNEGATIVE,
    SMOOTHING,
    STEPS_BOUNDS,
    aggregate,
    mean_band,
    relative_reduction,
)


def summarise(
    jobs: Sequence[RunJob], results: Sequence[dict[str, Any]], root: Path
) -> dict[str, Any]:
    """Aggregate over seeds per variant; write summary.json, table.csv, report.md, curves.png."""
    labels = list(dict.fromkeys(job.label for job in jobs))
    by_label = {label: [r for r in results if r["label"] == label] for label in labels}
    curves = {job.folder: read_curve(Path(job.folder)) for job in jobs}  # read once, used twice
    folders = {(job.label, job.seed): job.folder for job in jobs}
    checkpoints = jobs[0].checkpoints
    score = score_for(jobs[0].env)
    summary: dict[str, Any] = {"checkpoints": list(checkpoints), "variants": {}}
    if score is not SUCCESS:  # a reach experiment's summary keeps the form it always had
        summary = {"env": jobs[0].env, "score": score.key, **summary}
    for label in labels:
        runs = sorted(by_label[label], key=lambda r: r["seed"])
        evals = [e for r in runs for e in r["evaluations"]]
        scores = {
            c: aggregate([e[score.field] for e in evals if e["checkpoint"] == c],
                         bounds=score.bounds)
            for c in checkpoints
        }  # fmt: skip
        summary["variants"][label] = {
            "seeds": [r["seed"] for r in runs],
            "diverged": [r["seed"] for r in runs if r["status"] == "diverged"],
            "paused": [r["seed"] for r in runs if r["status"] == PAUSED],
            score.key: {str(c): a.to_dict() for c, a in scores.items()},
        }
        if score is SUCCESS:
            steps_needed = [
                e["mean_steps_on_success"] for e in evals if e["checkpoint"] == checkpoints[-1]
            ]
            summary["variants"][label]["mean_steps_on_success"] = aggregate(
                steps_needed, bounds=STEPS_BOUNDS
            ).to_dict()
        summary["variants"][label] |= {
            # From each run's curve with today's measure, not result.json's value at its end.
            "convergence_steps": aggregate(
                [curve_convergence(curves[folders[label, r["seed"]]]) for r in runs],
                bounds=NONNEGATIVE,
            ).to_dict(),
            "env_steps_per_s": aggregate(
                [r["env_steps_per_s"] for r in runs], bounds=NONNEGATIVE
            ).to_dict(),
        }
    baseline = summary["variants"][labels[0]]["convergence_steps"]["mean"]
    for label in labels[1:]:
        other = summary["variants"][label]["convergence_steps"]["mean"]
        summary["variants"][label]["convergence_sooner_than_first"] = relative_reduction(
            baseline, other
        )
    write_json(root / "summary.json", summary)
    _write_table(summary, root / "table.csv", score.key)
    figure = plot_curves(jobs, root / "curves.png", curves)
    atomic_write_bytes(root / "report.md", report_markdown(summary, jobs, figure).encode())
    return summary


def summary_score(summary: dict[str, Any]) -> str:
    """The key a summary's variants hold their scores under (:class:`algos.evaluate.Score`)."""
    return summary.get("score", SUCCESS.key)


def _write_table(summary: dict[str, Any], path: Path, key: str) -> None:
    lines = ["variant,checkpoint,n,mean,ci_low,ci_high,iqm,values"]
    for label, data in summary["variants"].items():
        for c, a in data[key].items():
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
    score = score_for(job.env)
    success = score is SUCCESS
    head = " | ".join(steps_label(c) for c in checkpoints)
    if success:
        title = f"# {agent_name(job)}: success on the 5-step test"
        test = f"{job.n_targets:,} targets (seed {job.eval_seed}), deterministic policy"
    else:
        title = f"# {agent_name(job)} on {job.env}: mean return"
        test = (f"{job.eval_episodes} deterministic episodes (reset with seeds {job.eval_seed}-"
                f"{job.eval_seed + job.eval_episodes - 1})")  # fmt: skip
    on_success = " steps on success |" if success else ""
    lines = [
        title,
        "",
        f"{test}; seeds {seeds}; each cell the mean over seeds with a 95% {INTERVAL}"
        f"{', in %' if success else ''}.",
        "",
        f"| variant | {head} |{on_success} steps to 95% of max reward | IQM at "
        f"{steps_label(checkpoints[-1])} |",
        "|---" * (len(checkpoints) + 3 + success) + "|",
    ]
    for label, data in summary["variants"].items():
        cells = [_fmt(data[score.key][str(c)], score.scale) for c in checkpoints]
        sooner = data.get("convergence_sooner_than_first")
        convergence = _fmt(data["convergence_steps"], 1, 0)
        if sooner is not None and math.isfinite(sooner):
            word = "sooner" if sooner >= 0 else "later"
            convergence += f" ({100 * abs(sooner):.1f}% {word})"
        iqm = data[score.key][str(checkpoints[-1])]["iqm"]
        steps = f" {_fmt(data['mean_steps_on_success'], 1)} |" if success else ""
        lines.append(
            f"| {label} | {' | '.join(cells)} |{steps} "
            f"{convergence} | {'-' if math.isnan(iqm) else score.text(iqm)} |"
        )
        if data["diverged"]:
            lines.append(f"|  | diverged on seeds {data['diverged']} | | | |")
        if data.get("paused"):
            lines.append(f"|  | paused short of the budget on seeds {data['paused']} | | | |")
    lines += [
        "",
        f"Convergence: the first step at which the training curve ({CURVE_METRIC}), smoothed as "
        f"TensorBoard does (debiased EMA, weight {SMOOTHING}), is {CONVERGENCE_FRACTION:.0%} of "
        "the way from its lowest point before the maximum to the maximum; '% sooner' is against "
        "the first variant.",
    ]
    if figure is not None:
        lines += ["", f"![training curves]({figure.name})"]
    return "\n".join(lines) + "\n"


def agent_name(job: RunJob) -> str:
    """``PPO``, or ``PPO (Stable-Baselines3)`` for an SB3 run."""
    return job.algo.upper() + (" (Stable-Baselines3)" if job.library == "sb3" else "")


def _fmt(data: dict[str, Any], scale: float, digits: int = 2) -> str:
    from algos.stats import Aggregate

    return Aggregate(**{**data, "values": tuple(data["values"])}).format(scale, digits)


def plot_curves(
    jobs: Sequence[RunJob],
    path: Path,
    curves: dict[str, tuple[np.ndarray, np.ndarray]] | None = None,
) -> Path | None:
    """Mean training curve over seeds with its pointwise 95% t band, one line per variant;
    ``curves`` (by run folder) are the runs' curves already read, else each is read here."""
    import matplotlib.style
    from matplotlib.figure import Figure

    # The object API, not pyplot: no backend is chosen or switched (a notebook keeps its inline
    # figures) and no figure is left open. optuna's plots switch the global style to ggplot.
    with matplotlib.style.context("default"):
        fig = Figure(figsize=(7, 4.2), dpi=120)
        ax = fig.subplots()
    drawn, read = False, curves or {}
    for label in dict.fromkeys(job.label for job in jobs):
        runs = [read[j.folder] if j.folder in read else read_curve(Path(j.folder))
                for j in jobs if j.label == label]  # fmt: skip
        runs = [c for c in runs if c[0].size > 0]
        if not runs:
            continue
        grid = min((c[0] for c in runs), key=lambda s: s[-1])  # the shortest run's steps
        ys = np.stack([np.interp(grid, s, v) for s, v in runs])
        mean, low, high = mean_band(ys)
        (line,) = ax.plot(grid, mean, label=f"{label} ({len(runs)} seeds)")
        ax.fill_between(grid, low, high, color=line.get_color(), alpha=0.25, linewidth=0)
        drawn = True
    if not drawn:
        return None
    ax.set_xlabel("env steps")
    ax.set_ylabel(f"mean episode reward ({CURVE_METRIC})")
    ax.set_title(f"{agent_name(jobs[0])} on {jobs[0].env}: mean and 95% t band")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    atomic_write_png(fig, path)
    return path
