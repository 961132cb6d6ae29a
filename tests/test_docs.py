"""The docs site builds strictly, with the four notebooks executed (tiny budgets: this is the test
that runs them end to end) and their figures shown."""

import contextlib
import functools
import html
import http.server
import importlib.util
import json
import os
import re
import shutil
import subprocess
import sys
import threading
from pathlib import Path

import matplotlib.image
import pytest

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted(p.stem for p in (ROOT / "notebooks").glob("*.ipynb"))
CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
                  "--no-first-run", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync"]  # fmt: skip


def hooks():
    sys.path.insert(0, str(ROOT / "docs"))
    try:
        import hooks as module
    finally:
        sys.path.pop(0)
    return module


def test_the_readme_quotes_the_env_figures_benchmarks_md_holds():
    """The docs home page takes them from BENCHMARKS.md at build time; the README's copy is
    held to the same numbers (issue 38: the home page said 100x where the README said 116x)."""
    figures = hooks().env_figures((ROOT / "BENCHMARKS.md").read_text())
    readme = (ROOT / "README.md").read_text()
    assert f"({figures['env_speedup']} panda-gym's steps per second" in readme
    assert "{{ env_speedup }}" in (ROOT / "docs" / "index.md").read_text()


def test_benchmarks_md_holds_todays_figures_not_a_lab_notebook():
    """Issue 36: at most 12,000 characters, its History at most 2,000: the detail lives in
    docs/performance.md and the committed results' own reports."""
    text = (ROOT / "BENCHMARKS.md").read_text()
    assert len(text) <= 12_000, len(text)
    assert len(text[text.index("## History") :]) <= 2_000


def test_a_quick_build_caches_its_notebook_pages_apart_from_a_full_one(monkeypatch):
    """mkdocs-jupyter keys its cache on the notebook's bytes, not on KIN_PANDA_QUICK: without
    a folder of its own, a full build after a quick one served the quick pages."""
    config_module = pytest.importorskip("mkdocs.config")
    monkeypatch.setenv("KIN_PANDA_QUICK", "1")
    config = config_module.load_config(str(ROOT / "mkdocs.yml"))
    full = config["plugins"]["mkdocs-jupyter"].config["cache_dir"]
    quick = hooks().on_config(config)["plugins"]["mkdocs-jupyter"].config["cache_dir"]
    assert quick == full + "-quick"
    monkeypatch.delenv("KIN_PANDA_QUICK")
    config = config_module.load_config(str(ROOT / "mkdocs.yml"))
    assert hooks().on_config(config)["plugins"]["mkdocs-jupyter"].config["cache_dir"] == full


@contextlib.contextmanager
def served(site: Path):
    """The site served over http on loopback for the block: its base URL."""
    handler = functools.partial(http.server.SimpleHTTPRequestHandler, directory=str(site))
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}/"
    finally:
        server.shutdown()


def chromium_run(chromium: str, tmp_path: Path, *args: str) -> subprocess.CompletedProcess:
    done = subprocess.run(
        [chromium, *CHROMIUM_FLAGS, f"--user-data-dir={tmp_path / 'chromium'}",
         "--virtual-time-budget=20000", *args],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:]
    return done


def rendered_dom(site: Path, page: str, chromium: str, tmp_path: Path) -> str:
    """The page's DOM after its scripts ran, in headless Chromium, served over http."""
    with served(site) as base:
        return chromium_run(chromium, tmp_path, "--dump-dom", base + page).stdout


def screenshot(site: Path, page: str, chromium: str, tmp_path: Path, out: Path) -> None:
    """A 1280x900 screenshot of the page, served over http, in headless Chromium."""
    with served(site) as base:
        chromium_run(chromium, tmp_path, "--window-size=1280,900", f"--screenshot={out}",
                     base + page)  # fmt: skip
    assert out.is_file(), out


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
    pages = {name: (site / "notebooks" / name / "index.html").read_text() for name in NOTEBOOKS}
    for name, page in pages.items():
        assert page.count('src="data:image/png;base64,') >= 1, f"{name}: no figure rendered"
        assert "Traceback" not in page, name
        # quiet pages (issue 38): no stderr block, no warning, not even tqdm's IProgress one
        assert not re.search(r'<div[^>]*data-mime-type="application/vnd\.jupyter\.stderr"',
                             page), f"{name}: stderr on the page"  # fmt: skip
        assert "TqdmWarning" not in page and "UserWarning" not in page, name
    # what they teach, on the tiny budgets too: reports as tables, an arm that reaches
    assert "<table>" in pages["02_ppo_from_the_inside"] and "<table>" in pages["04_tuning_with_tpe"]
    assert "reached: True" in pages["02_ppo_from_the_inside"]
    assert "Student t interval" in (site / "benchmarks" / "index.html").read_text()
    api = (site / "api" / "index.html").read_text()
    assert "KinPandaReachVectorEnv" in api
    assert not re.search(r":(class|func|meth|mod|attr):\s*<code>", api)  # no Sphinx role text
    assert '<a href="#kin_panda.reach.KinPandaReachEnv"><code>' in api  # resolved, linked
    assert not (site / "hooks").exists() and not (site / "hooks.py").exists()
    home = (site / "index.html").read_text()
    assert "116x panda-gym" in home and "{{" not in home
    # The maths: MathJax from the site itself, on every notebook page.
    for name in NOTEBOOKS:
        page = site / "notebooks" / name / "index.html"
        (src,) = re.findall(r'<script src="([^"]*MathJax\.js[^"]*)"', page.read_text())
        assert not src.startswith("http"), src
        assert (page.parent / src.split("?")[0]).resolve().is_file(), src
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        if os.environ.get("KIN_PANDA_REQUIRE_DOCS") == "1":
            pytest.fail("KIN_PANDA_REQUIRE_DOCS=1 but chromium is not installed (.ci/run does)")
        return
    dom = rendered_dom(site, "notebooks/02_ppo_from_the_inside/", chromium, tmp_path)
    typeset = dom.count('class="MathJax"')
    assert typeset >= 4, f"{typeset} formulas typeset"
    text = html.unescape(re.sub(r"<script.*?</script>|<[^>]+>", " ", dom, flags=re.S))
    assert "\\delta_t" not in text.replace("MathJax", "")  # no raw TeX left on the page
    # As a newcomer sees them (issue 53 item 7): the home page, a notebook page and the API,
    # drawn (not blank), with no raw TeX or Sphinx role outside code, and one title each.
    for page in ("", "notebooks/04_tuning_with_tpe/", "api/"):
        dom = rendered_dom(site, page, chromium, tmp_path)
        prose = re.sub(r"<(script|pre|code|style)\b.*?</\1>|<[^>]+>", " ", dom, flags=re.S)
        prose = html.unescape(prose)
        for raw in ("\\(", "_{", ":class:", ":func:", ":meth:"):
            assert raw not in prose, f"{page or 'home'}: {raw!r} shows on the page"
        assert len(re.findall(r"<h1\b", dom)) == 1, f"{page or 'home'}: not one title"
        shot = tmp_path / f"{page.strip('/').replace('/', '_') or 'home'}.png"
        screenshot(site, page, chromium, tmp_path, shot)
        pixels = matplotlib.image.imread(shot)
        assert pixels.shape[0] >= 600 and pixels[..., :3].std() > 0.05, f"{shot.name}: blank"


def test_every_committed_json_file_is_strict_json():
    """Issue 52 item 7 of the attack: ``"iqm": NaN`` is not JSON (``jq`` and JavaScript refuse
    it); NaN is written as null, and read back as NaN where it is a float field."""

    def refuse(constant: str) -> None:
        raise ValueError(f"{constant} is not JSON")

    files = sorted((ROOT / "results").rglob("*.json"))
    assert files
    for path in files:
        json.loads(path.read_text(), parse_constant=refuse)
