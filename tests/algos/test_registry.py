"""The algorithm table: each entry declares what the runner and the tuner need, and no module of
the runner or the tuner names an algorithm (a new algorithm is one file and one entry)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest
import stable_baselines3 as sb3

from algos.registry import ALGOS, algorithm, resolve_config
from hpo.study import StudySettings, search_space

ROOT = Path(__file__).resolve().parents[2]
MAY_NAME = (
    "algos/ppo/", "algos/sac/", "algos/td3/",  # an algorithm's own package
    "algos/registry.py",  # the table of them
    "algos/bench/", "algos/pendulum.py", "hpo/bench.py",  # benches
)  # fmt: skip
"""The modules that may name an algorithm, or import one: its own package, the registry, and the
benchmarks, which measure named algorithms against their peers."""
ALGORITHM_PACKAGES = tuple(f"algos.{algo}" for algo in ALGOS)
GENERIC = sorted(
    str(path.relative_to(ROOT))
    for folder in ("kin_panda", "algos", "hpo")
    for path in (ROOT / folder).rglob("*.py")
    if not str(path.relative_to(ROOT)).startswith(MAY_NAME)
)
"""Every other module: the env, the shared maths, and what trains, tunes, validates and reports
any algorithm (a new module is checked as soon as it exists)."""


def names_in_code(path: Path) -> list[tuple[int, str]]:
    """(line, name) of every string constant that is an algorithm's name, docstrings aside, and
    (line, module) of every import of an algorithm's package, inside functions too."""
    tree = ast.parse(path.read_text())
    docstrings = {
        id(node.body[0].value)
        for node in ast.walk(tree)
        if isinstance(node, ast.Module | ast.ClassDef | ast.FunctionDef | ast.AsyncFunctionDef)
        and node.body
        and isinstance(node.body[0], ast.Expr)
        and isinstance(node.body[0].value, ast.Constant)
    }
    imports = [
        (node.lineno, module)
        for node in ast.walk(tree)
        if isinstance(node, ast.Import | ast.ImportFrom)
        for module in (
            [a.name for a in node.names]
            if isinstance(node, ast.Import)
            else [node.module or ""] + [f"{node.module}.{a.name}" for a in node.names]
        )
        if any(module == p or module.startswith(p + ".") for p in ALGORITHM_PACKAGES)
    ]
    return imports + [
        (node.lineno, node.value)
        for node in ast.walk(tree)
        if isinstance(node, ast.Constant) and node.value in ALGOS and id(node) not in docstrings
    ]


@pytest.mark.parametrize("module", GENERIC)
def test_no_generic_module_names_an_algorithm(module):
    """Issue 51: hpo.validate imported ``algos.sac.ENGINES`` for a SAC-only ``--engine``; a
    generic module asks ``algos.registry`` (``--set engine=numpy`` now)."""
    assert names_in_code(ROOT / module) == [], f"{module} names an algorithm: use algos.registry"


def test_the_modules_that_may_name_an_algorithm_exist_and_the_rest_are_many():
    assert all((ROOT / module).exists() for module in MAY_NAME)
    many = {"algos/runs/trainer.py", "algos/runs/pool.py", "hpo/study.py", "algos/__init__.py"}
    assert many <= set(GENERIC)  # the subpackages' modules too


def test_the_check_finds_a_name_in_code_and_an_import(tmp_path):
    probe = ROOT / "algos" / "registry.py"  # the table itself names every algorithm
    assert {name for _, name in names_in_code(probe)} >= set(ALGOS)
    (tmp_path / "generic.py").write_text("def f():\n    from algos.sac.config import ENGINES\n")
    assert names_in_code(tmp_path / "generic.py") == [(2, "algos.sac.config"),
                                                      (2, "algos.sac.config.ENGINES")]  # fmt: skip


@pytest.mark.parametrize("algo", sorted(ALGOS))
def test_each_entry_declares_what_the_runner_and_tuner_need(algo):
    entry = algorithm(algo)
    assert entry.agent_class.algo == algo
    assert resolve_config(algo, "sb3") == entry.agent_class.config_class()  # SB3's defaults
    for name in entry.presets:
        resolve_config(algo, name)  # every preset is a valid config
    assert entry.default_space in entry.spaces
    for space in entry.spaces:
        settings = StudySettings.for_algo(algo, space=space)
        assert settings.space == space and search_space(settings) == entry.space(space)
        assert entry.study(space).n_trials >= 1
    assert entry.sb3_class is None or hasattr(sb3, entry.sb3_class)
    assert entry.replay_buffer == ("include_buffer" in entry.agent_class.resume_options)
    with pytest.raises(ValueError, match="unknown search space 'nope'"):
        entry.study("nope")


def test_an_unknown_algorithm_is_named():
    with pytest.raises(ValueError, match="unknown algorithm 'a2c'"):
        algorithm("a2c")
