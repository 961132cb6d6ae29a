"""Two experiments' runs side by side: ``python -m algos.compare A B``.

    python -m algos.compare runs/parity/sac-sb3-stacked results/report/sac/sb3

For each config both ``algos.train`` experiments hold (by label) and each checkpoint both
evaluated: the mean success over seeds of A and of B, A minus B with a 95% Welch t interval
(:func:`algos.stats.mean_difference`: an interval that excludes 0 is a difference the seeds
support), and each seed's pair. This is how a training mode is checked against the default
(``--stack-seeds`` against runs trained alone: issue 18's learning parity); whether both used
the same targets is checked, not assumed. Experiments on another env (``algos.train --env``) are
compared by their mean return, on the same episodes: each experiment's env is read from its
``experiment.json``, and two on different envs are refused.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from algos.core.io import read_json
from algos.evaluate import score_for, score_of
from algos.parsing import command_parser, steps_label
from algos.stats import mean_difference
from kin_panda import ENV_ID


def read_runs(root: Path) -> dict[str, dict[int, dict[str, Any]]]:
    """label -> seed -> result.json of every complete run under an experiment folder."""
    if not root.is_dir():
        raise ValueError(f"{root}: no such folder")
    if not (root / "experiment.json").is_file():
        raise ValueError(f"{root}: not an algos.train experiment (no experiment.json)")
    runs: dict[str, dict[int, dict[str, Any]]] = {}
    for path in sorted(root.glob("*/seed_*/result.json")):
        result = read_json(path, "rerun the command that trained it to finish it again")
        runs.setdefault(result["label"], {})[int(result["seed"])] = result
    return runs


def _request(root: Path) -> dict[str, Any]:
    return read_json(root / "experiment.json", "the experiment cannot be compared")["request"]


def evaluation_key(root: Path) -> tuple[Any, ...]:
    """What the experiment was evaluated on: the reach task's targets, or another env's
    episodes (``env``, their number, their first seed)."""
    request = _request(root)
    evaluation = request["evaluation"]
    if "env" in request:
        return request["env"], evaluation["episodes"], evaluation["seed"]
    return evaluation["n_targets"], evaluation["seed"], evaluation["max_steps"]


def compare(first: Path, second: Path) -> list[dict[str, Any]]:
    """One row per (label, checkpoint) both experiments hold; ``ValueError`` if they share
    none, or tested on different targets."""
    a_runs, b_runs = read_runs(first), read_runs(second)
    if evaluation_key(first) != evaluation_key(second):
        raise ValueError(f"{first} and {second} were evaluated on different targets: "
                         f"{evaluation_key(first)} and {evaluation_key(second)}")  # fmt: skip
    scale = score_for(_request(first).get("env", ENV_ID)).scale  # success in %, returns as are
    rows = []
    for label in sorted(set(a_runs) & set(b_runs)):
        a, b = a_runs[label], b_runs[label]
        checkpoints = sorted(
            {e["checkpoint"] for r in a.values() for e in r["evaluations"]}
            & {e["checkpoint"] for r in b.values() for e in r["evaluations"]}
        )
        for c in checkpoints:
            a_values = {s: _success(r, c) for s, r in a.items()}
            b_values = {s: _success(r, c) for s, r in b.items()}
            a_list = [v for v in a_values.values() if v is not None]
            b_list = [v for v in b_values.values() if v is not None]
            delta, low, high = mean_difference(a_list, b_list)
            rows.append({
                "label": label, "checkpoint": c, "a": a_list, "b": b_list,
                "a_mean": sum(a_list) / len(a_list), "b_mean": sum(b_list) / len(b_list),
                "delta": delta, "ci_low": low, "ci_high": high,
                "scale": scale,
                "pairs": {s: (a_values.get(s), b_values.get(s)) for s in sorted(set(a) | set(b))},
            })  # fmt: skip
    if not rows:
        raise ValueError(f"{first} and {second} share no config label with evaluations")
    return rows


def left_out(first: Path, second: Path) -> str | None:
    """The line that names the configs only one experiment holds (so no row compares them), or
    None where both hold the same."""
    a, b = set(read_runs(first)), set(read_runs(second))
    only = [f"{', '.join(sorted(x - y))} (only in {name})" for x, y, name in
            ((a, b, "A"), (b, a, "B")) if x - y]  # fmt: skip
    return None if not only else f"left out: {'; '.join(only)}: a config is compared only "
    "where both experiments trained it"


def _success(result: dict[str, Any], checkpoint: int) -> float | None:
    for evaluation in result["evaluations"]:
        if evaluation["checkpoint"] == checkpoint:
            return score_of(evaluation)
    return None


def table(rows: Sequence[dict[str, Any]]) -> str:
    """Markdown: success in % (or mean return), A - B with its interval, and whether the
    interval holds 0."""

    def pct(value: float | None) -> str:
        return "-" if value is None else f"{scale * value:.2f}"

    lines = [
        "| config | checkpoint | A | B | A - B [95% CI] | holds 0 | per seed (A / B) |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        scale = r.get("scale", 100.0)
        holds = r["ci_low"] <= 0 <= r["ci_high"] if r["ci_low"] == r["ci_low"] else None
        seeds = ", ".join(f"{s}: {pct(x)} / {pct(y)}" for s, (x, y) in r["pairs"].items())
        lines.append(
            f"| {r['label']} | {steps_label(r['checkpoint'])} | {pct(r['a_mean'])} | "
            f"{pct(r['b_mean'])} | {scale * r['delta']:+.2f} [{scale * r['ci_low']:+.2f}, "
            f"{scale * r['ci_high']:+.2f}] | {'-' if holds is None else 'yes' if holds else 'no'} "
            f"| {seeds} |"
        )
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    parser = command_parser("python -m algos.compare", __doc__)
    parser.add_argument("first", type=Path, help="experiment A (an algos.train folder)")
    parser.add_argument("second", type=Path, help="experiment B")
    parser.add_argument("--env", default=None, metavar="ID",
                        help="the env both experiments trained on, checked (each records its "
                        "own: algos.train --env)")  # fmt: skip
    args = parser.parse_args(argv)
    try:
        for root in (args.first, args.second):
            trained_on = _request(root).get("env", ENV_ID) if root.is_dir() else args.env
            if args.env is not None and trained_on != args.env:
                raise ValueError(f"--env {args.env}: {root} trained on {trained_on}")
        rows = compare(args.first, args.second)
    except ValueError as error:
        parser.error(str(error))
    print(f"A: {args.first}\nB: {args.second}\n")
    print(table(rows))
    unshared = left_out(args.first, args.second)
    if unshared is not None:
        print(unshared, file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
