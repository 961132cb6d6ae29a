"""The layers of docs/layout.md, checked on the code: each imports only from the ones above it,
and no module but an algorithm's own file grows past about 400 lines."""

from __future__ import annotations

import ast
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LAYERS = ("the env", "agents", "runs", "studies")
"""Top to bottom: ``kin_panda``; ``algos``; ``algos.runs``; ``hpo``."""
COMMANDS = {"algos.train": "runs"}
"""A layer's command kept where ``python -m`` has always found it (the results record it)."""
OWN_FILES = {"algos/ppo.py", "algos/sac.py", "algos/td3.py"}
"""An algorithm reads top to bottom in its own file, however long."""
MAX_LINES = 420
"""About 400 (issue 36): a module past it holds two jobs."""


def layer_of(module: str) -> str | None:
    """The layer of a dotted module name of this project (None: not this project's)."""
    if module in COMMANDS:
        return COMMANDS[module]
    top = module.split(".")
    if top[0] == "kin_panda":
        return "the env"
    if top[0] == "algos":
        return "runs" if top[1:2] == ["runs"] else "agents"
    return "studies" if top[0] == "hpo" else None


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imported(path: Path) -> list[tuple[int, str]]:
    """(line, module) of every import in ``path``, those inside functions too; ``from algos
    import sb3`` counts as ``algos.sb3``."""
    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.append((node.lineno, node.module))
            if node.module in ("kin_panda", "algos", "hpo", "algos.runs"):
                found += [(node.lineno, f"{node.module}.{alias.name}") for alias in node.names]
    return found


MODULES = sorted(
    path for package in ("kin_panda", "algos", "hpo") for path in (ROOT / package).rglob("*.py")
)


@pytest.mark.parametrize("path", MODULES, ids=lambda p: str(p.relative_to(ROOT)))
def test_a_module_imports_only_from_its_layer_and_the_ones_above(path):
    mine = LAYERS.index(layer_of(module_name(path)))
    below = [
        (line, module)
        for line, module in imported(path)
        if layer_of(module) is not None and LAYERS.index(layer_of(module)) > mine
    ]
    assert below == [], f"{path.relative_to(ROOT)} imports from a layer below its own"


@pytest.mark.parametrize("path", MODULES, ids=lambda p: str(p.relative_to(ROOT)))
def test_no_module_but_an_algorithms_own_file_is_long(path):
    if str(path.relative_to(ROOT)) in OWN_FILES:
        return
    lines = len(path.read_text().splitlines())
    assert lines <= MAX_LINES, f"{path.relative_to(ROOT)}: {lines} lines; split it by what it does"


def test_the_check_sees_each_layer_and_a_violation():
    assert {layer_of(module_name(path)) for path in MODULES} == set(LAYERS)
    assert layer_of("algos.runs.run") == "runs" and layer_of("algos.sac") == "agents"
    assert layer_of("algos.train") == "runs" and layer_of("optuna") is None
    imports = dict((m, line) for line, m in imported(ROOT / "algos" / "runs" / "sb3_run.py"))
    assert "algos.sb3" in imports  # `from algos import sb3` is seen as the module it names


def test_no_source_file_is_ignored_by_git():
    """.gitignore's ``runs/`` (the runs' output folders) once kept ``algos/runs/__init__.py`` out
    of every clone: a new module in an ignored folder never reaches CI."""
    if not (ROOT / ".git").exists() or shutil.which("git") is None:
        pytest.skip("not a git checkout")
    sources = [
        str(path.relative_to(ROOT))
        for package in ("kin_panda", "algos", "hpo", "tests")
        for path in (ROOT / package).rglob("*.py")
        if "__pycache__" not in path.parts
    ]
    ignored = subprocess.run(
        ["git", "check-ignore", "--no-index", "--stdin"], input="\n".join(sources),
        capture_output=True, text=True, cwd=ROOT,
    ).stdout.split()  # fmt: skip
    assert ignored == []


def test_no_module_needs_a_posix_only_lock():
    """Issue 52 item 6: ``FolderLock`` took ``fcntl``, so every command ran on POSIX only; the
    folder lock is ``filelock`` now, and the journal's lock a file made with ``O_EXCL``."""
    posix_only = [(str(path.relative_to(ROOT)), line) for path in MODULES
                  for line, module in imported(path) if module == "fcntl"]  # fmt: skip
    assert posix_only == []
