"""The report's last section, "How this report was made": each report command with its time,
the training time of every run, and each row's experiment with the command that created it and
how its runs were resumed or stacked."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from algos.runs.folder import process_wall_s, stacked_groups
from hpo.report.rows import Row


def resumed_steps(result: dict[str, Any], experiment: dict[str, Any]) -> str:
    """ "20,000 steps and 30,000 steps (git abc123)": where a run was resumed, each time, with the
    commit that went on when it was not the one that created the experiment. Runs finished
    before ``resumes.json`` existed record only their last resume."""
    created = (experiment.get("versions", {}).get("git") or "")[:12]
    resumes = result.get("resumes") or [{"from": result["resumed_from"], "git": None}]
    parts = []
    for resume in resumes:
        commit = (resume.get("git") or "")[:12]
        changed = f" (git {commit})" if commit and commit != created else ""
        parts.append(f"{resume['from']:,} steps{changed}")
    return " and ".join(parts) if len(parts) < 3 else ", ".join(parts)


def provenance(history: list[dict], rows: Sequence[Row]) -> list[str]:
    """Commands, seeds, versions, machine, date and time taken."""
    lines = ["## How this report was made", ""]
    for entry in history:
        lines.append(f"- {entry['date']}: `{entry['command']}` ({entry['wall_s'] / 60:.1f} min)")
    total = sum(entry["wall_s"] for entry in history)
    runs = [result for row in rows for result in row.results]
    cpu = sum(process_wall_s(row.results) for row in rows)
    lines += [
        "",
        f"Time: {total / 60:.1f} min of report commands here; the {len(runs)} training runs "
        f"took {cpu / 3600:.2f} h in all, their wall times summed over all their sittings "
        "(a resumed SB3 run counts its last sitting only; some ran before, as `algos.train` "
        "commands whose experiments the report resumed: each experiment's command is in its "
        "`experiment.json`).",
    ]
    lines += ["", "Each row's experiment, and the command that created it:", ""]
    for row in sorted(rows, key=lambda r: (r.algo, r.config)):
        record = row.experiment
        resumed = [r for r in sorted(row.results, key=lambda r: r["seed"]) if r.get("resumed_from")]
        inexact = [r for r in resumed if not all(x.get("exact") for x in r.get("resumes") or [{}])]
        exact = [r for r in resumed if r not in inexact]
        note = ""
        if inexact:
            note += (
                "; interrupted and resumed, so not bit-identical to an uninterrupted run: "
                + ", ".join(f"seed {r['seed']} from {resumed_steps(r, record)}" for r in inexact)
            )
        if exact:
            note += (
                "; interrupted and resumed exactly (env state and generators restored: "
                "bit-identical to an uninterrupted run on this machine): "
                + ", ".join(f"seed {r['seed']} from {resumed_steps(r, record)}" for r in exact)
            )
        stacked = stacked_groups(row.results)
        if stacked:
            note += (
                "; trained stacked (`--stack-seeds`, `algos.sac.stacked`: each seed as alone up to "
                "float rounding, learning parity in BENCHMARKS.md): "
                + ", ".join("seeds " + ", ".join(map(str, group)) for group in stacked)
            )
        lines.append(
            f"- `{row.algo}/{row.config}` ({record.get('created', '?')}, git "
            f"{record.get('versions', {}).get('git', '?')[:12]}): `{record.get('command', '?')}`"
            + note
        )
    if history:
        last = history[-1]
        lines += [
            "",
            f"Versions: {', '.join(f'{k} {v}' for k, v in last['versions'].items())}.",
            f"Machine: {last['machine']}.",
        ]
    return lines
