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


def cpu_info() -> tuple[str, set[str]] | None:
    """(model name, flags) of this CPU from /proc/cpuinfo (``lscpu``'s source); None without
    it."""
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        return None
    model = next((ln.split(":", 1)[1].strip() for ln in lines if ln.startswith("model name")), "?")
    return model, set(next((ln for ln in lines if ln.startswith("flags")), "").split())


def cpu_model() -> str:
    """This CPU's model name (``platform.processor()`` without /proc/cpuinfo): float results
    are bit-reproducible only on one CPU generation, so studies and runs record it."""
    info = cpu_info()
    return info[0] if info is not None else (platform.processor() or platform.machine())


def record_resume(folder: Path, step: int, exact: bool) -> None:
    """Append this resume (from which step, when, with which code, and whether it continues
    the run exactly: from a checkpoint that holds the env's state and every generator; bit for
    bit only on the CPU it names) to the run's ``resumes.json``: a run resumed twice, perhaps
    across a change of code, keeps both."""
    path = folder / "resumes.json"
    resumes = json.loads(path.read_text()) if path.is_file() else []
    commit = versions().get("git")
    resumes.append({"from": step, "at": datetime.now(UTC).isoformat(timespec="seconds"),
                    "git": commit, "exact": exact, "cpu": cpu_model()})  # fmt: skip
    write_json(path, resumes)
