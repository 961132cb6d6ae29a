"""MkDocs hooks: the Benchmarks page is the repository's BENCHMARKS.md, read at build time.

That file links to folders beside it (``results/...``) that are not part of the site; those
links become the paths they name, so ``mkdocs build --strict`` still fails on every other
broken link.
"""

import re
from pathlib import Path

REPO_LINK = re.compile(r"\[([^\]]+)\]\(((?:results|notebooks|algos|hpo|kin_panda|tests)/[^)]*)\)")


def on_page_markdown(markdown: str, page, config, files) -> str:
    if page.file.src_uri != "benchmarks.md":
        return markdown
    text = (Path(config["config_file_path"]).parent / "BENCHMARKS.md").read_text()
    return REPO_LINK.sub(lambda m: f"{m.group(1)} (`{m.group(2)}` in the repository)", text)
