"""Where a result comes from: package versions, the git commit, the machine, each resume.

Recorded in every experiment (``experiment.json``), run (``resumes.json``, ``result.json``),
study and report, so a figure can be traced to the code and machine that made it.
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
from datetime import UTC, datetime
from importlib import metadata
from pathlib import Path

from algos.config import write_json


def versions() -> dict[str, str]:
    """Versions of Python and of the packages a result depends on, and the git commit."""
    found = {"python": platform.python_version()}
    packages = ("kin-panda", "torch", "numpy", "gymnasium", "pin", "scipy", "optuna",
                "stable-baselines3")  # fmt: skip
    for package in packages:
        try:
            found[package] = metadata.version(package)
        except metadata.PackageNotFoundError:
            continue
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            check=True,
            cwd=Path(__file__).parent,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            check=True,
            cwd=Path(__file__).parent,
        ).stdout.strip()
        found["git"] = commit + ("+dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        pass
    return found


def machine() -> str:
    return f"{platform.node()}: {platform.machine()}, {os.cpu_count()} cores, {platform.system()}"


def record_resume(folder: Path, step: int, exact: bool) -> None:
    """Append this resume (from which step, when, with which code, and whether it continues
    the run exactly: from a checkpoint that holds the env's state and every generator) to the
    run's ``resumes.json``: a run resumed twice, perhaps across a change of code, keeps both."""
    path = folder / "resumes.json"
    resumes = json.loads(path.read_text()) if path.is_file() else []
    commit = versions().get("git")
    resumes.append({"from": step, "at": datetime.now(UTC).isoformat(timespec="seconds"),
                    "git": commit, "exact": exact})  # fmt: skip
    write_json(path, resumes)
