"""The committed default studies: a fresh ``python -m hpo.run`` reproduces their first trials."""

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import optuna
import pytest
from optuna.trial import TrialState

from algos.core.provenance import cpu_model
from hpo.storage import (
    open_storage,
)
from hpo.study import (
    StudySettings,
    settings_match,
)
from tests.hpo.studies import load

ROOT = Path(__file__).resolve().parents[2]


# The committed default studies, and the CPU generation each was made on (a study's float
# results are bit-reproducible on one): a study records it as ``cpu_model()`` gives it, model
# and vector flags; records from before the flags say "AMD EPYC" alone, which an AMD EPYC with
# AVX-512 also is (2026-12-21), and the PPO study's is BENCHMARKS.md's machine of 2026-12-18.
COMMITTED = {"ppo": ("hpo-default-ppo", 2), "sac": ("hpo-batched-sac", 1)}


COMMITTED = {"ppo": ("hpo-default-ppo", 2), "sac": ("hpo-batched-sac", 1)}
MADE_ON = {"AMD EPYC": "AMD EPYC (avx avx2 fma)"}


@pytest.mark.slow
@pytest.mark.parametrize("algo", sorted(COMMITTED))
def test_the_first_trials_of_the_default_study_are_the_committed_studys(algo, tmp_path):
    """What the README cites is what ``python -m hpo.run`` reproduces (issue 38): the first
    trials of a fresh default study, each found in the committed study by its parameters (two
    workers take trials in either order), with the same evaluations and score on the CPU the
    study was made on, with as many cores; elsewhere the parameters alone (TPE's seeded
    draws)."""
    folder, n_trials = COMMITTED[algo]
    shutil.copytree(ROOT / "results" / folder, tmp_path / "committed",
                    ignore=shutil.ignore_patterns("validation*"))  # fmt: skip
    storage, _ = open_storage(None, tmp_path / "committed")
    committed = optuna.load_study(study_name=f"kin-panda-{algo}", storage=storage)
    settings = StudySettings.for_algo(algo)
    assert settings_match(committed.user_attrs["settings"], settings) == []
    # As the README runs it: no thread variables, so NumPy's OpenBLAS takes a thread per core
    # (this suite sets OMP_NUM_THREADS=1, and batched SAC's numbers differ with the count of
    # OpenBLAS threads: docs/runner.md, "Same seed, same numbers").
    env = {k: v for k, v in os.environ.items()
           if k not in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS")}  # fmt: skip
    command = [sys.executable, "-m", "hpo.run", "--algo", algo, "--n-trials", str(n_trials),
               "--workers", "1", "--out", str(tmp_path / "fresh"), "--quiet"]  # fmt: skip
    done = subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-2000:]
    done_states = (TrialState.COMPLETE, TrialState.PRUNED)  # SAC's enqueued second waits
    fresh = load(tmp_path / "fresh", f"kin-panda-{algo}").get_trials(states=done_states)
    assert len(fresh) == n_trials and fresh[0].user_attrs["baseline"]
    cores = re.search(r"(\d+) cores", committed.user_attrs["machine"])
    made_on = committed.user_attrs.get("cpu", "AMD EPYC")
    made_on = MADE_ON.get(made_on, made_on)
    assert "(" in made_on, f"{folder} names no CPU generation: {made_on!r}"
    same_cpu = cpu_model() == made_on and (
        cores is not None and int(cores.group(1)) == os.cpu_count()
    )  # the same CPU generation and as many cores (OpenBLAS's threads)
    # A study made before the agents held their threads (issue 49: no "threads" on record) has
    # floats from OpenBLAS at one thread per core, which today's code never runs: its
    # parameters still hold, its values only once it is made again (issue 49 item 5).
    held = "threads" in committed.user_attrs
    finished = committed.get_trials(states=done_states)
    for trial in fresh:
        (twin,) = [t for t in finished if t.params == trial.params]
        if same_cpu and held:
            assert trial.intermediate_values == twin.intermediate_values, trial.number
            assert trial.value == twin.value, trial.number
