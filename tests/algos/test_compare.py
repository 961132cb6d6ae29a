"""``python -m algos.compare A B``: the configs both experiments hold, side by side; a missing
folder is one line, and a config only one of them holds is named, not dropped in silence."""

import json

import pytest

from algos.compare import compare, main


def experiment(root, runs, n_targets=500):
    """An experiment folder as ``algos.train`` leaves it: {label: {seed: success at 1K}}."""
    root.mkdir(parents=True)
    request = {"evaluation": {"n_targets": n_targets, "seed": 7, "max_steps": 5}}
    (root / "experiment.json").write_text(json.dumps({"request": request}))
    for label, seeds in runs.items():
        for seed, success in seeds.items():
            run = root / label / f"seed_{seed}"
            run.mkdir(parents=True)
            evaluations = [{"checkpoint": 1000, "success_rate": success}]
            (run / "result.json").write_text(
                json.dumps({"label": label, "seed": seed, "evaluations": evaluations})
            )
    return root


def test_the_shared_configs_are_compared_and_one_only_one_holds_is_named(tmp_path, capsys):
    a = experiment(tmp_path / "a", {"sb3": {0: 0.5, 1: 0.7}, "batched-8": {0: 0.9, 1: 0.8}})
    b = experiment(tmp_path / "b", {"sb3": {0: 0.4, 1: 0.6}})
    (row,) = compare(a, b)
    assert row["label"] == "sb3" and row["delta"] == pytest.approx(0.1)
    assert row["ci_low"] < 0.1 < row["ci_high"]
    assert main([str(a), str(b)]) == 0
    captured = capsys.readouterr()
    assert "| sb3 | 1K | 60.00 | 50.00 | +10.00" in captured.out
    assert "left out: batched-8 (only in A)" in captured.err  # issue 53 item 5


def test_a_missing_folder_or_other_targets_are_one_line(tmp_path, capsys):
    a = experiment(tmp_path / "a", {"sb3": {0: 0.5, 1: 0.7}})
    for argv, said in (([str(a), str(tmp_path / "nope")], "nope: no such folder"),
                       ([str(a), str(experiment(tmp_path / "c", {"sb3": {0: 0.1}}, 99))],
                        "were evaluated on different targets")):  # fmt: skip
        with pytest.raises(SystemExit) as exit_info:
            main(argv)
        err = capsys.readouterr().err
        assert exit_info.value.code == 2 and said in err and "Traceback" not in err
        assert err.count("\n") == 1
