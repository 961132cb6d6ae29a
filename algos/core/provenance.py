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
from functools import cache
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np
import torch

from algos.core.io import write_json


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


@cache
def cpu_info() -> tuple[str, set[str]] | None:
    """(model name, flags) of this CPU from /proc/cpuinfo (``lscpu``'s source); None without
    it."""
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        return None
    model = next((ln.split(":", 1)[1].strip() for ln in lines if ln.startswith("model name")), "?")
    return model, set(next((ln for ln in lines if ln.startswith("flags")), "").split())


BF16_FLAGS = ("avx512_bf16", "amx_bf16")
"""The ``lscpu`` flags of bf16 products in hardware: without one, torch emulates them, slower
than float32 (docs/performance.md, "The figures behind the code")."""


def native_bf16() -> bool | None:
    """Whether this CPU multiplies bf16 in hardware (None: no /proc/cpuinfo to tell)."""
    info = cpu_info()
    return None if info is None else any(flag in info[1] for flag in BF16_FLAGS)


VECTOR_FLAGS = ("avx", "avx2", "fma", "avx512f", "avx512_vnni", "avx512_bf16", "amx_tile",
                "amx_bf16", "amx_int8")  # fmt: skip
"""The ``lscpu`` flags that decide which kernels torch, MKL and OpenBLAS run (so the float
results and the speed of the products), and whether bf16 is native."""


def cpu_model() -> str:
    """This CPU's generation as studies and runs record it: its model name and the
    :data:`VECTOR_FLAGS` it has, ``AMD EPYC (avx avx2 fma)`` (``platform.processor()`` without
    /proc/cpuinfo). Float results are bit-reproducible only on one generation, and the model
    name alone does not tell one apart: an ``AMD EPYC`` with AVX-512 gave another PPO study than
    the ``AMD EPYC`` without it that made the committed one. Older records hold the model name
    alone."""
    info = cpu_info()
    if info is None:
        return platform.processor() or platform.machine()
    model, flags = info
    return f"{model} ({' '.join(f for f in VECTOR_FLAGS if f in flags) or '-'})"


def record_resume(
    folder: Path, step: int, exact: bool, threads: dict[str, Any] | None = None
) -> None:
    """Append this resume (from which step, when, with which code and threads, and whether it
    continues the run exactly: :func:`exact_resume` is the rule) to the run's
    ``resumes.json``: a run resumed twice, perhaps across a change of code, keeps both."""
    path = folder / "resumes.json"
    resumes = json.loads(path.read_text()) if path.is_file() else []
    commit = versions().get("git")
    resumes.append({"from": step, "at": datetime.now(UTC).isoformat(timespec="seconds"),
                    "git": commit, "exact": exact, "cpu": cpu_model(),
                    **({} if threads is None else {"threads": threads})})  # fmt: skip
    write_json(path, resumes)


def numerics(threads: int) -> dict[str, Any]:
    """What decides a run's floats besides its seed and config: the threads it computes with,
    the CPU generation (its vector units pick the kernels) and the torch and NumPy builds. A
    checkpoint records it; a resume is exact only where it is unchanged (docs/runner.md)."""
    return {"threads": threads, "cpu": cpu_model(), "torch": str(torch.__version__),
            "numpy": np.__version__}  # fmt: skip


def exact_resume(restored: bool, saved: dict[str, Any] | None, threads: int) -> bool:
    """The rule for ``resumes.json``'s ``exact``: the resumed run is the uninterrupted one bit
    for bit only where its checkpoint restored the run's state (the env mid-episode, every
    generator) and what decides its floats is unchanged: the same held thread count, CPU
    generation and torch and NumPy builds (:func:`numerics`, as the checkpoint
    recorded it; a file from before that record is not exact). The environment's thread
    variables and the core count are not among them: an agent holds its own threads."""
    return restored and saved is not None and saved == numerics(threads)
