"""MkDocs hooks: the Benchmarks page is the repository's BENCHMARKS.md, read at build time,
and the notebook pages' maths renderer is shipped with the site.

BENCHMARKS.md links to folders beside it (``results/...``) that are not part of the site; those
links become the paths they name, so ``mkdocs build --strict`` still fails on every other
broken link.

The notebook pages load MathJax 2 (nbconvert's template, through mkdocs-jupyter's
``custom_mathjax_url``) from ``assets/mathjax/`` of the site itself: no CDN, so the maths renders
offline and from disk. The files are the ones the ``jupyter-server-mathjax`` package ships (the
docs extra installs it), copied at build time; :data:`LOCAL_CONFIG` picks its STIX web fonts (it
ships no TeX fonts).

The executed notebooks are cached by mkdocs-jupyter under a key of the notebook's bytes and the
plugin's options, not the environment: a quick build (``KIN_PANDA_QUICK=1``, tiny budgets) keeps
its pages in a cache folder of its own, so a full build after it executes the notebooks at their
real budgets instead of serving the quick pages (:func:`on_config`).
"""

import os
import re
import shutil
from pathlib import Path

REPO_LINK = re.compile(r"\[([^\]]+)\]\(((?:results|notebooks|algos|hpo|kin_panda|tests)/[^)]*)\)")


ROLE = re.compile(r":(?:py:)?(?:class|func|meth|mod|attr|data|obj|exc):\s*<code>~?([^<]+)</code>")


def on_config(config):
    """Quick and full builds of the notebooks in separate caches (see the module's docstring)."""
    if os.environ.get("KIN_PANDA_QUICK") == "1":
        plugin = config["plugins"]["mkdocs-jupyter"]
        plugin.config["cache_dir"] = plugin.config["cache_dir"].rstrip("/") + "-quick"
    return config


def on_post_page(output: str, page, config) -> str:
    """The API page: our docstrings' Sphinx roles (``:class:`X```), which mkdocstrings shows as
    text, become links to the object's entry on the page where it has one (its anchor is its
    dotted path: the role's target, or the one entry whose path ends with it), else code."""
    if page.file.src_uri != "api.md":
        return output
    anchors = set(re.findall(r'id="([A-Za-z_][\w.]*)"', output))

    def link(match: re.Match) -> str:
        target = match.group(1).strip().removesuffix("()")
        found = [a for a in anchors if a == target or a.endswith("." + target)]
        if len(found) == 1:
            return f'<a href="#{found[0]}"><code>{match.group(1)}</code></a>'
        return f"<code>{match.group(1)}</code>"

    return ROLE.sub(link, output)


ENV_ROW = re.compile(
    r"\| \[env\]\(#environment\) \| ([0-9.]+)x panda-gym \(single env\); ([0-9.]+M) "
)


def env_figures(benchmarks: str) -> dict[str, str]:
    """The env's speed figures as BENCHMARKS.md's summary row gives them: ``{"env_speedup":
    "116x", "env_batched": "6.0M env-steps/s"}``. The docs home page takes them from there (the
    README's copy is checked against it by tests/test_docs.py), so no page quotes another."""
    match = ENV_ROW.search(benchmarks)
    if match is None:
        raise ValueError("BENCHMARKS.md has no env summary row ('| [env](#environment) | ...')")
    return {"env_speedup": f"{float(match.group(1)):g}x",
            "env_batched": f"{match.group(2)} env-steps/s"}  # fmt: skip


def on_page_markdown(markdown: str, page, config, files) -> str:
    benchmarks = (Path(config["config_file_path"]).parent / "BENCHMARKS.md").read_text()
    for key, value in env_figures(benchmarks).items():
        markdown = markdown.replace("{{ " + key + " }}", value)
    if page.file.src_uri != "benchmarks.md":
        return markdown
    text = (Path(config["config_file_path"]).parent / "BENCHMARKS.md").read_text()
    return REPO_LINK.sub(lambda m: f"{m.group(1)} (`{m.group(2)}` in the repository)", text)


MATHJAX_PARTS = ("MathJax.js", "LICENSE", "config", "extensions", "jax", "fonts")
"""What the pages need of jupyter-server-mathjax's MathJax (its 2 MB of translations aside)."""
LOCAL_CONFIG = """MathJax.Hub.Config({
  "HTML-CSS": {availableFonts: ["STIX-Web"], preferredFont: "STIX-Web", webFont: "STIX-Web",
               imageFont: null}
});
MathJax.Ajax.loadComplete("[MathJax]/config/local/kin-panda.js");
"""


def on_post_build(config) -> None:
    import jupyter_server_mathjax

    source = Path(jupyter_server_mathjax.__file__).parent / "static"
    target = Path(config["site_dir"]) / "assets" / "mathjax"
    for part in MATHJAX_PARTS:
        if (source / part).is_dir():
            shutil.copytree(source / part, target / part, dirs_exist_ok=True)
        else:
            target.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(source / part, target / part)
    (target / "config" / "local").mkdir(parents=True, exist_ok=True)
    (target / "config" / "local" / "kin-panda.js").write_text(LOCAL_CONFIG)
