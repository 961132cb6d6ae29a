"""Which score window ranks a study's trials as the horizon does: ``python -m hpo.score_window``.

    python -m hpo.score_window results/hpo-default-ppo
    python -m hpo.score_window results/hpo-default-ppo --validated runs/window/ppo-window

A study scores a trial by the mean of its last ``--score-last`` evaluations (``hpo.run``). A
config that learns early and falls, or that touches a high score once at the end, is ranked
differently by different windows. This command rescores a finished study's complete trials
with every window the study's stored evaluations allow (the last 1, 2, ... evaluations) and
shows, for each:

- its ``--top`` trials, and for each one validated at the horizon (``hpo.validate``'s
  ``validation/`` in the study folder, and any ``--validated`` ``algos.train`` experiment whose
  configs are labelled ``trial_N``, each checked to be that trial's config) the lowest 95% lower
  bound over its checkpoints, the number ``hpo.validate`` picks by;
- how many of those top trials the last evaluation alone also puts on top.

It also counts the trials whose score moved by more than the test's noise within the budget:
those that ended below their best evaluation (fell) and those whose last step rose past the
evaluation before it. Nothing is trained: the figures come from the study's journal and the
experiments' ``summary.json``.
"""

from __future__ import annotations

import dataclasses
import math
import re
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import optuna
from optuna.trial import FrozenTrial, TrialState

from algos.compare import evaluation_key
from algos.core.config import without_seed
from algos.core.io import read_json
from algos.parsing import command_parser, steps_label
from hpo.errors import StudyError
from hpo.storage import load_study_folder
from hpo.study import StudySettings
from hpo.validated_pick import worst_lower_bound

LABEL = re.compile(r"trial_(\d+)$")


def window_scores(trial: FrozenTrial, steps: Sequence[int]) -> dict[int, float]:
    """Window length -> the mean of the trial's last that many evaluations, for every length
    whose evaluations the trial holds (a SAC trial skips those before ``learning_starts``)."""
    scores = {}
    for k in range(1, len(steps) + 1):
        window = steps[-k:]
        if not all(s in trial.intermediate_values for s in window):
            break
        scores[k] = sum(trial.intermediate_values[s] for s in window) / k
    return scores


def validated_trials(roots: Sequence[Path]) -> dict[int, dict[str, Any]]:
    """Trial number -> its validated success cells, from each experiment's ``summary.json``;
    the experiments must share one test (targets, seed, steps)."""
    found: dict[int, dict[str, Any]] = {}
    tests = {}
    for root in roots:
        summary = root / "summary.json"
        if not summary.is_file() or not (root / "experiment.json").is_file():
            raise ValueError(f"{root}: no finished algos.train experiment (summary.json)")
        tests[root] = evaluation_key(root)
        then = "rerun hpo.validate to write it again"
        for name, variant in read_json(summary, then)["variants"].items():
            match = LABEL.match(name)
            if match and variant["success"]:
                found[int(match.group(1))] = variant["success"]
    if len(set(tests.values())) > 1:
        raise ValueError(
            "the validated experiments used different tests: "
            + "; ".join(f"{r}: {t[0]:,} targets, seed {t[1]}" for r, t in tests.items())
        )
    return found


def check_validated(study: optuna.Study, roots: Sequence[Path]) -> None:
    """``ValueError`` unless every ``trial_N`` an experiment validated trained study trial N's
    own config (another study's experiment shares the labels, not the configs)."""
    trials = {t.number: t for t in study.get_trials(deepcopy=False)}
    for root in roots:
        record = read_json(root / "experiment.json", "rerun hpo.validate to write it again")
        configs = record["request"]["configs"]
        for name, config in configs.items():
            match = LABEL.match(name)
            if not match:
                continue
            trial = trials.get(int(match.group(1)))
            own = without_seed(trial.user_attrs.get("config", {})) if trial else None
            if own != without_seed(config):  # both plain JSON data
                raise ValueError(
                    f"{root}: {name} is not the config of trial {match.group(1)} of study "
                    f"{study.study_name!r}"
                )


def noise(value: float, n_targets: int) -> float:
    """Two binomial standard errors of a success rate measured on ``n_targets`` targets."""
    return 2 * math.sqrt(max(value * (1 - value), 1e-12) / n_targets)


def analyse(
    study: optuna.Study, validated: dict[int, dict[str, Any]], top: int = 3
) -> dict[str, Any]:
    """Every window's ranking, the validated worst lower bounds of its top trials, and the
    in-budget moves; see the module's text."""
    settings = study.user_attrs.get("settings")
    if settings is None:
        raise ValueError(f"study {study.study_name!r} was not made by hpo.run")
    fields = {f.name for f in dataclasses.fields(StudySettings)}
    study_settings = StudySettings(**{k: v for k, v in settings.items() if k in fields})
    steps, n = study_settings.evaluation_steps, study_settings.n_evaluations
    n_targets = study_settings.eval_targets * len(study_settings.seeds)
    trials = [
        t
        for t in study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
        if steps[-1] in t.intermediate_values
    ]
    scored = {t.number: window_scores(t, steps) for t in trials}
    lengths = [k for k in range(1, n + 1) if all(k in s for s in scored.values())]
    first = sorted(scored, key=lambda t: (-scored[t][1], t))
    windows = []
    for k in lengths:
        order = sorted(scored, key=lambda t: (-scored[t][k], t))
        picks = [
            {
                "trial": t,
                "score": scored[t][k],
                "worst_lower_bound": worst_lower_bound(validated[t]) if t in validated else None,
            }
            for t in order[:top]
        ]
        windows.append(
            {
                "last": k,
                "steps": steps[-k:],
                "top": picks,
                "shared": len(set(order[:top]) & set(first[:top])),
            }
        )
    fell, rose = [], []
    for t in trials:
        values = [t.intermediate_values[s] for s in steps if s in t.intermediate_values]
        last = values[-1]
        if max(values) - last > noise(max(values), n_targets):
            fell.append({"trial": t.number, "best": max(values), "last": last})
        if len(values) > 1 and last - values[-2] > noise(last, n_targets):
            rose.append({"trial": t.number, "before": values[-2], "last": last})
    return {
        "study": study.study_name,
        "steps": steps,
        "score_last": study_settings.score_last,
        "n_targets": n_targets,
        "complete": len(trials),
        "windows": windows,
        "fell": sorted(fell, key=lambda r: r["last"] - r["best"]),
        "rose": sorted(rose, key=lambda r: r["before"] - r["last"]),
    }


def markdown(result: dict[str, Any]) -> str:
    """The analysis as the tables ``python -m hpo.score_window`` prints."""

    def pct(value: float) -> str:
        return f"{100 * value:.2f}"

    lines = [
        f"study {result['study']!r}: {result['complete']} complete trials, evaluated at "
        f"{', '.join(f'{s:,}' for s in result['steps'])} steps on {result['n_targets']:,} "
        f"targets (all seeds); the study scored the last {result['score_last']}.",
        "",
        "| score: mean of the last | top trials: score (%), validated worst lower bound (%) "
        f"| of the top {len(result['windows'][0]['top']) if result['windows'] else 0}, also on "
        "top by the last alone |",
        "|---|---|---|",
    ]
    for w in result["windows"]:
        picks = ", ".join(
            f"{p['trial']}: {pct(p['score'])}"
            + (f" ({pct(p['worst_lower_bound'])})" if p["worst_lower_bound"] is not None else "")
            for p in w["top"]
        )
        steps = ", ".join(steps_label(s) for s in w["steps"])
        lines.append(f"| {w['last']} ({steps}) | {picks} | {w['shared']} |")

    def largest(rows: list[dict[str, Any]], before: str) -> str:
        shown = ", ".join(
            f"trial {r['trial']} {pct(r[before])} -> {pct(r['last'])}" for r in rows[:3]
        )
        return f" (largest: {shown})" if rows else ""

    lines += [
        "",
        f"Within the budget, {len(result['fell'])} of {result['complete']} complete trials ended "
        "below their best evaluation by more than two standard errors of the test"
        f"{largest(result['fell'], 'best')}; {len(result['rose'])} rose that much at their last "
        f"evaluation{largest(result['rose'], 'before')}.",
    ]
    return "\n".join(lines)


def build_parser():
    p = command_parser("python -m hpo.score_window", __doc__)
    p.add_argument("folder", type=Path, help="the study's folder (hpo.run's --out/--study-name)")
    p.add_argument("--validated", type=Path, nargs="*", default=[],
                   help="more algos.train experiments of the study's trials (labels trial_N), "
                   "on the validation's test")  # fmt: skip
    p.add_argument("--top", type=int, default=3, help="trials shown per window")
    p.add_argument("--storage", default=None, help="the study's storage if not the folder's")
    p.add_argument("--study-name", default=None, help="default: the journal's only study")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(None if argv is None else list(argv))
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    try:
        if args.top < 1:
            raise ValueError(f"--top={args.top}: must be >= 1")
        study = load_study_folder(args.folder, args.storage, args.study_name)
        roots = [r for r in [args.folder / "validation"] if (r / "summary.json").is_file()]
        roots += args.validated
        check_validated(study, roots)
        validated = validated_trials(roots)
        result = analyse(study, validated, top=args.top)
    except (ValueError, StudyError) as error:
        parser.error(str(error))
    print(markdown(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
