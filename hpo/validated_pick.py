"""The validated pick (``hpo.validate``): the study's best distinct trials, the rule that picks
among their runs at the horizon (:func:`choose`), and the table ``summary.md`` shows them in.
Pure functions of a study and the validation's record: no training, no files."""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from typing import Any

import optuna
from optuna.trial import TrialState

from algos.evaluate import SCORES

RULE = (
    "the highest 95% lower bound at its worst checkpoint (mean success over the validation "
    "seeds), ties broken by the study's score"
)
"""On an env other than the reach task the mean is of the evaluation's return (``score``
``return`` in the record); the rule is the same."""


def top_trials(study: optuna.Study, k: int) -> list[optuna.trial.FrozenTrial]:
    """The ``k`` best complete trials by score, one per distinct config (an enqueued config
    that equals a sampled one counts once)."""
    complete = study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
    ranked = sorted(complete, key=lambda t: (-t.value, t.number))
    chosen, seen = [], set()
    for trial in ranked:
        key = json.dumps(trial.user_attrs["config"], sort_keys=True)
        if key not in seen:
            seen.add(key)
            chosen.append(trial)
        if len(chosen) == k:
            break
    return chosen


def label(trial: optuna.trial.FrozenTrial) -> str:
    return f"trial_{trial.number}"


def lower_bound(cell: dict[str, float]) -> float:
    """A checkpoint's 95% lower bound (its mean where one seed gives no bound)."""
    low = cell.get("ci_low", math.nan)
    return cell["mean"] if cell.get("n", 0) < 2 or not math.isfinite(low) else low


def worst_lower_bound(success: dict[str, dict[str, float]]) -> float:
    """The lowest 95% lower bound over the checkpoints reached (:func:`lower_bound`)."""
    reached = [lower_bound(cell) for cell in success.values() if cell.get("n", 1) > 0]
    return min(reached, default=math.nan)


def falls(success: dict[str, dict[str, float]]) -> bool | None:
    """The seeds support a decline: a later checkpoint's 95% interval lies wholly below the
    first checkpoint's (its upper bound under the first's lower bound). None where a checkpoint
    trained has fewer than two seeds: one seed gives no interval, so no claim either way."""
    cells = [success[c] for c in sorted(success, key=int) if success[c].get("n", 1) > 0]
    if any(cell.get("n", 2) < 2 for cell in cells):
        return None
    first = cells[0]
    return any(cell["ci_high"] < first["ci_low"] for cell in cells[1:])


FALLS_TEXT = {True: "yes", False: "no", None: "needs 2 seeds"}
"""The table's "falls later" cell for :func:`falls`' answer."""


def choose(rows: Sequence[dict[str, Any]], key: str = "success") -> dict[str, Any]:
    """The validated pick among ``rows`` (each with ``score`` and its checkpoints' aggregates
    under ``key``: ``success``, or ``return`` on another env): :data:`RULE`."""
    return max(rows, key=lambda r: (worst_lower_bound(r[key]), r["score"]))


VALIDATION_HEADING = "## Validation at the horizon"


def validation_table(record: dict[str, Any]) -> str:
    """Markdown: each validated trial's study score beside its success at every checkpoint."""
    checkpoints = record["checkpoints"]
    seeds = record["seeds"]
    key = record.get("score_key", "success")
    scale = SCORES[key].scale
    head = " | ".join(f"{c // 1000}K" if c % 1000 == 0 else str(c) for c in checkpoints)
    if key == "success":
        test = (f"each checkpoint on the paper's test ({record['eval_targets']:,} targets): "
                "success (%)")  # fmt: skip
    else:
        test = (f"each checkpoint scored by the mean return of {record['eval_episodes']} "
                f"deterministic episodes of {record['env']}")  # fmt: skip
    lines = [
        VALIDATION_HEADING,
        "",
        f"The {len(record['rows'])} best trials, trained again on seeds "
        f"{', '.join(map(str, seeds))} (the study never trained on them) to "
        f"{record['timesteps']:,} env steps, {test}, mean with its 95% Student t "
        f"interval over the seeds. The study's score is at {record['study_budget']:,} steps "
        "on its own seeds and targets.",
        "",
        f"| trial | study score{SCORES[key].unit} | {head} | worst lower bound | "
        "falls later (intervals apart) |",
        "|---|---|" + "---|" * len(checkpoints) + "---|---|",
    ]
    for row in record["rows"]:
        cells = []
        for c in checkpoints:
            cell = row[key][str(c)]
            if row.get("stopped_at") is not None and c > row["stopped_at"]:
                cells.append("not trained")
                continue
            cells.append(
                f"{scale * cell['mean']:.2f}" if cell.get("n", 2) < 2 else
                f"{scale * cell['mean']:.2f} [{scale * cell['ci_low']:.2f}, "
                f"{scale * cell['ci_high']:.2f}]"
            )  # fmt: skip
        name = str(row["trial"]) + (f" ({row['known']})" if row["known"] else "")
        if row["trial"] == record["chosen"]:
            name = f"**{name}: best_config.json**"
        if row["trial"] == record["study_best"]:
            name += " (the study's best)"
        lines.append(
            f"| {name} | {scale * row['score']:.2f} | {' | '.join(cells)} | "
            f"{scale * row['worst_lower_bound']:.2f} | {FALLS_TEXT[row['falls']]} |"
        )
    lines += ["", f"best_config.json is the pick by {record['rule']}; the study's own best is "
              "study_best_config.json."]  # fmt: skip
    if len(seeds) < 2:
        lines += ["", "One seed: no interval, so the worst lower bound is the worst mean and no "
                  "decline can be told from noise; validate on two or more seeds (--seeds) for "
                  "intervals."]  # fmt: skip
    if "training_s" in record:  # older validations did not record it
        lines += ["", f"Training: {record['training_s'] / 3600:.2f} h, the runs' wall times "
                  "summed, each over all its sittings (time a run was paused or shared its core "
                  "counts; work a kill lost and redone does not)."]  # fmt: skip
    stacked = [r for r in record["rows"] if r.get("stacked_with")]
    if stacked:
        groups = "; ".join(
            f"trial {r['trial']}, " + " and ".join(
                "seeds " + ", ".join(map(str, g)) for g in r["stacked_with"])
            for r in stacked
        )  # fmt: skip
        lines += ["", f"Trained stacked (`--stack-seeds`: several seeds of a trial in one "
                  f"process, each as alone up to float rounding): {groups}."]  # fmt: skip
    stopped = [r for r in record["rows"] if r.get("stopped_at") is not None]
    if stopped:
        bar = record["stop_bar"]
        names = ", ".join(
            f"{r['trial']} ({scale * lower_bound(r[key][str(r['stopped_at'])]):.2f})"
            for r in stopped
        )
        lines += ["", f"Stopped at {stopped[0]['stopped_at']:,} steps, where their lower bound "
                  f"lies below trial {bar['trial']}'s worst ({scale * bar['worst_lower_bound']:.2f}"
                  f"): trials {names}. A trial's worst lower bound is at most that, so no later "
                  "checkpoint could make one the pick; rerunning hpo.validate keeps them "
                  "paused there."]  # fmt: skip
    return "\n".join(lines)
