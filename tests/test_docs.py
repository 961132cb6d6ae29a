"""The docs site builds strictly, with the four notebooks executed (tiny budgets: this is the test
that runs them end to end) and their figures shown."""

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted(p.stem for p in (ROOT / "notebooks").glob("*.ipynb"))


@pytest.mark.slow
def test_the_site_builds_strictly_with_the_notebooks_rendered(tmp_path):
    if importlib.util.find_spec("mkdocs") is None:
        if os.environ.get("KIN_PANDA_REQUIRE_DOCS") == "1":
            pytest.fail(
                "KIN_PANDA_REQUIRE_DOCS=1 but mkdocs is not installed (pip install -e .[docs])"
            )
        pytest.skip("mkdocs is not installed: pip install -e '.[docs]'")
    site = tmp_path / "site"
    env = {**os.environ, "KIN_PANDA_QUICK": "1", "PYTHONPATH": str(ROOT),
           "NO_MKDOCS_2_WARNING": "1"}  # fmt: skip
    build = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(site)],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=1200,
    )  # fmt: skip
    assert build.returncode == 0, build.stderr[-3000:]
    assert len(NOTEBOOKS) == 4
    for name in NOTEBOOKS:
        page = (site / "notebooks" / name / "index.html").read_text()
        assert page.count('src="data:image/png;base64,') >= 1, f"{name}: no figure rendered"
        assert "Traceback" not in page, name
    assert "Student t interval" in (site / "benchmarks" / "index.html").read_text()
    assert "KinPandaReachVectorEnv" in (site / "api" / "index.html").read_text()
