"""A full disk is a stop from outside, like Ctrl-C (issue 50 item 3): the trials it stopped run
again first once there is space, none counts as failed, and each command says so in one line.

The disk is a real one: a small tmpfs, mounted for the test (root only; skipped with the reason
where the machine cannot mount one)."""

import shutil
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest
from optuna.trial import TrialState

from tests.hpo.studies import TINY, load

ROOT = Path(__file__).resolve().parents[2]
SIZE = "192k"
"""Room for a tiny study's journal and its first trial's resume points, not its three trials'."""


@pytest.fixture
def small_disk(tmp_path):
    """``path``: a folder on a tmpfs of :data:`SIZE`; ``remount(size)`` gives it more space."""
    mount = tmp_path / "disk"
    mount.mkdir()
    if shutil.which("mount") is None:
        pytest.skip("no mount command")
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={SIZE}", "tmpfs", str(mount)],
                          capture_output=True, text=True)  # fmt: skip
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.strip()}")

    def remount(size: str) -> None:
        subprocess.run(["mount", "-o", f"remount,size={size}", str(mount)], check=True)

    try:
        yield SimpleNamespace(path=mount, remount=remount)
    finally:
        subprocess.run(["umount", "-l", str(mount)], capture_output=True)


def no_traceback(text: str) -> None:
    assert "Traceback" not in text, text[-3000:]


@pytest.mark.slow
def test_a_study_stopped_by_a_full_disk_completes_when_rerun_with_space(small_disk):
    command = [sys.executable, "-m", "hpo.run", "--out", str(small_disk.path), *TINY,
               "--n-trials", "3", "--workers", "1", "--resume-every", "256",
               "--quiet"]  # fmt: skip
    full = subprocess.run(command, capture_output=True, text=True, cwd=ROOT, timeout=600)
    no_traceback(full.stderr)
    assert full.returncode == 1, full.stderr
    (line,) = [line for line in full.stderr.splitlines() if line.startswith("error:")]
    assert "the disk is full" in line and "rerun the same command" in line
    small_disk.remount("200m")
    study = load(small_disk.path)
    stopped = [t for t in study.trials if t.state == TrialState.FAIL]
    assert all("disk is full" in t.user_attrs.get("fail_reason", "disk is full") for t in stopped)
    again = subprocess.run(command, capture_output=True, text=True, cwd=ROOT, timeout=600)
    no_traceback(again.stderr)
    assert again.returncode == 0, again.stderr
    study = load(small_disk.path)
    done = study.get_trials(states=(TrialState.COMPLETE, TrialState.PRUNED))
    assert len(done) == 3 and any(t.user_attrs.get("baseline") for t in done)
    assert (small_disk.path / "kin-panda-ppo" / "trials.csv").is_file()


@pytest.mark.slow
def test_a_training_run_stopped_by_a_full_disk_says_so_in_one_line_and_resumes(small_disk):
    command = [sys.executable, "-m", "algos.train", "--algo", "ppo", "--config", "batched-8",
               "--timesteps", "4096", "--checkpoints", "2048,4096", "--eval-targets", "200",
               "--out", str(small_disk.path), "--name", "run", "--no-tensorboard",
               "--quiet"]  # fmt: skip
    full = subprocess.run(command, capture_output=True, text=True, cwd=ROOT, timeout=600)
    no_traceback(full.stderr)
    assert full.returncode == 1, full.stderr
    assert "stopped: the disk is full" in full.stderr and "rerun the same command" in full.stderr
    small_disk.remount("200m")
    again = subprocess.run(command, capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert again.returncode == 0, again.stderr
    assert (small_disk.path / "run" / "batched-8" / "seed_0" / "result.json").is_file()
