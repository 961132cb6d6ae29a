"""The README as a newcomer uses it: every Python snippet runs pasted alone, in a process of its
own with no thread variables, and prints what the README says it prints (issue 53 item 1: the
SAC snippet, pasted alone, trained 3 min 24 s and then failed on a name it never imported)."""

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
SNIPPETS = [
    (match.group(1), re.search(r"It prints `([^`]+)`", README[match.end() :]).group(1))
    for match in re.finditer(r"```python\n(.*?)```", README, flags=re.S)
]


def test_the_readme_holds_its_snippets_and_is_short():
    assert len(SNIPPETS) == 2, "the Quickstart's PPO and SAC snippets"
    assert len(README) <= 7_000, len(README)  # it reads in two minutes (issue 53 item 4)


@pytest.mark.slow
@pytest.mark.parametrize(("code", "printed"), SNIPPETS, ids=["ppo", "sac"])
def test_each_readme_snippet_runs_alone_and_prints_what_the_readme_says(code, printed, tmp_path):
    names = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
    env = {k: v for k, v in os.environ.items() if k not in names}
    # from a copy's folder, as a newcomer's clone: its runs/ does not touch this checkout's
    (tmp_path / "results").symlink_to(ROOT / "results")
    done = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=1200)  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    assert printed in done.stdout, done.stdout
