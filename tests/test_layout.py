"""The house of docs/layout.md, checked on the code: each layer imports only from the ones above
it, no import circle (counting imports inside functions), and no module but an algorithm's own
grows past about 400 lines. No generic module names an algorithm: tests/algos/test_registry.py."""

from __future__ import annotations

import ast
import shutil
import subprocess
from graphlib import CycleError, TopologicalSorter
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LAYERS = ("the env", "agents", "runs", "studies")
"""Top to bottom: ``kin_panda``; ``algos``; ``algos.runs``; ``hpo``."""
COMMANDS = {"algos.train": "runs"}
"""A layer's command kept where ``python -m`` has always found it (the results record it)."""
ALGORITHM_PACKAGES = ("algos.ppo", "algos.sac", "algos.td3")
"""One algorithm each: its config and spaces, its agent, its SB3 builder."""
MAX_LINES = 400
"""Issue 51: a module past it holds two jobs."""
MAX_ALGORITHM_LINES = 500
"""An algorithm's agent reads top to bottom in its own module, config and spaces split out."""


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
    import sb3`` counts as ``algos.peers.sb3``."""
    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.append((node.lineno, node.module))
            if node.module.split(".")[0] in ("kin_panda", "algos", "hpo"):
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


def within(module: str, packages: tuple[str, ...]) -> bool:
    return any(module == p or module.startswith(p + ".") for p in packages)


@pytest.mark.parametrize("path", MODULES, ids=lambda p: str(p.relative_to(ROOT)))
def test_no_module_but_an_algorithms_own_is_long(path):
    cap = MAX_ALGORITHM_LINES if within(module_name(path), ALGORITHM_PACKAGES) else MAX_LINES
    lines = len(path.read_text().splitlines())
    assert lines <= cap, f"{path.relative_to(ROOT)}: {lines} lines; split it by what it does"


def import_graph(paths: list[Path]) -> dict[str, set[str]]:
    """Each project module and the project modules it imports, anywhere in its file (``from
    algos.sac import SAC`` is an edge to ``algos.sac``; ``from algos import registry`` to
    ``algos.registry``). A package's parent, run implicitly first, is not an edge."""
    names = {module_name(path): path for path in paths}
    graph: dict[str, set[str]] = {}
    for name, path in names.items():
        edges = set()
        for _, module in imported(path):
            parts = module.split(".")
            while parts and ".".join(parts) not in names:
                parts.pop()
            if parts and ".".join(parts) != name:
                edges.add(".".join(parts))
        graph[name] = edges
    return graph


def cycle_in(graph: dict[str, set[str]]) -> list[str] | None:
    try:
        tuple(TopologicalSorter(graph).static_order())
    except CycleError as error:
        return list(error.args[1])
    return None


def test_no_import_circle():
    """Issue 51: four circles (registry <-> sb3, sac <-> sac_numpy, run <-> sb3_run, storage <->
    journal/study) were held together by imports placed inside functions."""
    assert cycle_in(import_graph(MODULES)) is None


def test_the_circle_check_sees_a_circle_inside_a_function(tmp_path):
    (tmp_path / "kin_panda").mkdir()
    (tmp_path / "kin_panda" / "a.py").write_text("import kin_panda.b\n")
    (tmp_path / "kin_panda" / "b.py").write_text("def f():\n    from kin_panda import a\n")
    paths = sorted((tmp_path / "kin_panda").glob("*.py"))
    graph = import_graph_in(paths, tmp_path)
    assert sorted(set(cycle_in(graph) or [])) == ["kin_panda.a", "kin_panda.b"]


def module_name_in(path: Path, root: Path) -> str:
    return ".".join(path.relative_to(root).with_suffix("").parts)


def import_graph_in(paths: list[Path], root: Path) -> dict[str, set[str]]:
    names = {module_name_in(p, root) for p in paths}
    return {module_name_in(p, root): {m for _, m in imported(p) if m in names} for p in paths}


def test_the_check_sees_each_layer_and_a_violation():
    assert {layer_of(module_name(path)) for path in MODULES} == set(LAYERS)
    assert layer_of("algos.runs.trainer") == "runs" and layer_of("algos.sac") == "agents"
    assert layer_of("algos.train") == "runs" and layer_of("optuna") is None
    imports = dict((m, line) for line, m in imported(ROOT / "algos" / "runs" / "sb3_run.py"))
    assert "algos.peers.sb3" in imports  # `from algos import sb3` is seen as the module it names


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
