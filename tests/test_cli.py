"""Every command's --help: its real name, every option explained, every default shown."""

import argparse

import pytest

import algos.bench.cli
import hpo.bench
import kin_panda.bench
from algos.runs.spec import build_parser as train_parser
from hpo.report.cli import build_parser as report_parser
from hpo.run import build_parser as run_parser
from hpo.validate import build_parser as validate_parser


@pytest.mark.parametrize(
    ("parser", "prog"),
    [(train_parser, "python -m algos.train"), (run_parser, "python -m hpo.run"),
     (report_parser, "python -m hpo.report"), (validate_parser, "python -m hpo.validate")],
)  # fmt: skip
def test_every_option_is_explained_with_its_default(parser, prog):
    p = parser()
    assert p.prog == prog and issubclass(p.formatter_class, argparse.ArgumentDefaultsHelpFormatter)
    assert "``" not in (p.description or "")  # reST markup does not reach the terminal
    unexplained = [a.option_strings or a.dest for a in p._actions if not a.help]
    assert unexplained == []
    text = " ".join(p.format_help().split())  # as one line: help wraps long defaults
    for action in p._actions:
        if action.default not in (None, False, argparse.SUPPRESS, []):
            shown = " ".join(f"(default: {action.default})".split())
            assert shown in text, action.option_strings


@pytest.mark.parametrize(
    ("module", "prog"),
    [(algos.bench.cli, "python -m algos.bench"), (hpo.bench, "python -m hpo.bench"),
     (kin_panda.bench, "python -m kin_panda.bench")],
)  # fmt: skip
def test_the_benches_are_named_as_they_are_run(module, prog, capsys):
    with pytest.raises(SystemExit) as exit_info:
        module.main(["--help"])
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith(f"usage: {prog} ") and "(default: " in out and "bench.py" not in out


def test_the_training_budget_accepts_thousands_and_exponents():
    from algos.parsing import parse_int_list

    assert parse_int_list("20k") == parse_int_list("2e4") == parse_int_list("20000") == [20_000]


@pytest.mark.parametrize(
    "argv",
    [["--algo", "ppo", "--set", "clip_range=abc"], ["--algo", "ppo", "--nope"],
     ["--algo", "ppo", "--seeds", "a"]],
)  # fmt: skip
def test_a_command_line_error_is_one_line_and_exit_2(argv, tmp_path, capsys):
    from algos.train import main as train
    from hpo.run import main as tune

    for main in (train, tune):
        with pytest.raises(SystemExit) as exit_info:
            main([*argv, "--out", str(tmp_path / "runs")])
        assert exit_info.value.code == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and ": error: " in err and "--help)" in err, err
    assert not (tmp_path / "runs").exists()


def test_a_command_that_needs_stable_baselines3_says_so_in_its_help(capsys):
    """Issue 53 item 6: ``algos.pendulum --help`` did not say it needs SB3."""
    from algos.pendulum import main

    with pytest.raises(SystemExit):
        main(["--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert 'Needs Stable-Baselines3: pip install -e ".[bench]"' in text
