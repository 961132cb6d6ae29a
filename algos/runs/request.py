"""What an experiment is, as ``experiment.json`` records it: the request a rerun must match to
resume (:func:`request_record`), and the file itself, made or checked (:func:`open_experiment`).
"""

from __future__ import annotations

import json
import shlex
import sys
from collections.abc import Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from algos.core.config import without_seed
from algos.core.io import read_json, write_json
from algos.core.provenance import cpu_model, machine, versions
from algos.core.threads import DEFAULT_THREADS, thread_settings
from algos.evaluate import N_EPISODES
from algos.runs.job import RunJob
from kin_panda import ENV_ID

EXPERIMENT_FORMAT = "kin-panda-experiment"


def request_record(
    algo: str,
    variants: Sequence[Any],
    jobs: Sequence[RunJob],
    seeds: Sequence[int],
    timesteps: int,
    checkpoints: Sequence[int],
    n_targets: int,
    eval_seed: int,
    library: str = "ours",
    env: str = ENV_ID,
    eval_episodes: int = N_EPISODES,
) -> dict[str, Any]:
    """What an experiment is: the part of experiment.json a rerun must match to resume.

    ``library`` is recorded only when it is not "ours", and ``env`` only when it is not the
    reach task (with the evaluation's episodes in place of its targets), so experiments written
    before the options existed still resume.
    """
    if env == ENV_ID:
        evaluation: dict[str, Any] = {"n_targets": n_targets, "seed": eval_seed, "max_steps": 5}
    else:
        evaluation = {"episodes": eval_episodes, "seed": eval_seed}
    configs = {}
    for job in jobs:
        configs.setdefault(job.label, without_seed(job.config))
    return json.loads(
        json.dumps(
            {
                "algo": algo,
                **({"library": library} if library != "ours" else {}),
                **({"env": env} if env != ENV_ID else {}),
                "variants": [
                    {"label": v.label, "source": v.source, "overrides": dict(v.overrides)}
                    for v in variants
                ],
                "configs": configs,
                "seeds": list(seeds),
                "timesteps": timesteps,
                "checkpoints": sorted(set(checkpoints)),
                "evaluation": evaluation,
            }
        )
    )


def _comparable(request: dict[str, Any]) -> dict[str, Any]:
    """What a rerun must match: the request without where each variant's config was read from
    (its full config is in ``configs``), so a study folder moved, or named by another path,
    resumes its validation (``hpo.validate``)."""
    variants = [{k: v for k, v in variant.items() if k != "source"}
                for variant in request.get("variants", [])]  # fmt: skip
    return {**request, "variants": variants}


class ExperimentClash(ValueError):
    """The folder holds another experiment's request: nothing was written."""


def open_experiment(
    root: Path, request: dict[str, Any], argv: Sequence[str], threads: int = DEFAULT_THREADS
) -> bool:
    """Create ``root/experiment.json``, or check that it holds the same request.

    Returns True when resuming. A different request raises ``ValueError`` naming what differs.
    """
    path = root / "experiment.json"
    if path.is_file():
        try:
            existing = read_json(
                path,
                "the experiment's request is unknown: move the folder "
                "away, or remove that file to make it anew (its runs are kept)",
            )
        except OSError as error:
            raise ValueError(f"{path} cannot be read ({error}); move the folder away") from None
        if existing.get("format") != EXPERIMENT_FORMAT:
            raise ValueError(f"{path} is not a kin-panda experiment; choose another --name")
        old = existing.get("request", {})
        before, now = _comparable(old), _comparable(request)
        if before != now:
            differ = sorted(k for k in set(before) | set(now) if before.get(k) != now.get(k))
            raise ExperimentClash(
                f"{root} holds a different experiment ({', '.join(differ)} differ): refusing to "
                "mix runs. Rerun its own command to resume it, or pick another --name/--out."
            )
        return True
    # (a dot file is another copy of this command writing experiment.json at this moment)
    if root.exists() and any(not p.name.startswith(".") for p in root.iterdir()):
        raise ValueError(f"{root} exists and is not an experiment folder; choose another --name")
    write_json(
        path,
        {
            "format": EXPERIMENT_FORMAT,
            "request": request,
            "command": shlex.join([sys.executable, "-m", "algos.train", *argv]),
            "versions": versions(),
            "machine": machine(),
            "cpu": cpu_model(),
            "threads": thread_settings(threads),
            "created": datetime.now(UTC).isoformat(timespec="seconds"),
        },
    )
    return False
