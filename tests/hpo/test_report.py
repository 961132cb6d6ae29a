"""hpo.report: the paper's table, our cells against it, the quick pipeline end to end."""

import json
from pathlib import Path

import pytest

from algos.stats import aggregate
from hpo.report import cli as report
from hpo.report import provenance as report_provenance
from hpo.report import render as report_render
from hpo.report import rows as report_rows
from hpo.report.cli import main, parse_tuned
from hpo.report.render import success_table
from hpo.report.rows import PAPER_TABLE5, Row, differs, paper_value, same_config

ROOT = Path(__file__).resolve().parents[2]


def test_paper_values_come_from_table_5():
    assert paper_value("ppo", "paper-default", 20_000) == 8.72
    assert paper_value("ppo", "tuned", 100_000) == 89.41
    assert paper_value("sac", "paper-best", 20_000) == 79.69
    assert paper_value("sac", "sb3-agent-paper-default", 50_000) == 74.64
    assert paper_value("sac", "sb3", 5_000) is None  # the paper has no such column
    protocol_md = ROOT.parent / "shared" / "PROTOCOL.md"  # beside the checkout, where present
    protocol = protocol_md.read_text() if protocol_md.is_file() else ""
    if "| SAC TPE |" in protocol:  # the table as PROTOCOL.md prints it
        for (algo, row), values in PAPER_TABLE5.items():
            name = f"| {algo.upper()} {'TPE' if row == 'tpe' else 'default'} |"
            line = next(x for x in protocol.splitlines() if x.startswith(name))
            assert [float(v) for v in line.strip("|").split("|")[1:]] == list(values)


def test_a_cell_differs_when_the_paper_is_outside_our_interval():
    ours = aggregate([0.85, 0.86, 0.87, 0.88, 0.86])
    assert not differs(ours, 86.5)
    assert differs(ours, 89.5)
    assert differs(aggregate([0.5]), 60.0) and not differs(aggregate([0.5]), 50.4)


def _row(algo, config, values, checkpoint=100_000):
    success = aggregate(values).to_dict()
    summary = {
        "checkpoints": [checkpoint],
        "variants": {config: {"seeds": list(range(len(values))), "success": {
            str(checkpoint): success}}},
    }  # fmt: skip
    return Row(algo, config, Path("."), {"request": {}}, summary, [])


def test_success_table_puts_the_paper_beside_each_cell_and_explains_differences():
    rows = [
        _row("ppo", "paper-default", [0.86, 0.87, 0.88, 0.89, 0.90]),
        _row("ppo", "tuned", [0.95, 0.96, 0.97]),
    ]
    lines, notes = success_table(rows, ceiling=0.92)
    assert "(paper 87.29)" in lines[2] and "†" not in lines[2]
    assert "(paper 89.41) †" in lines[3]
    assert lines[-1].startswith("| oracle ceiling | - | 92.00")
    assert len(notes) == 2  # two reasons for the one cell that differs
    assert all(note.startswith("- tuned 100K (96.00 vs 89.41): ") for note in notes)
    assert "our own study" in notes[0] and "above the paper" in notes[1]


def test_duplicate_presets_are_detected():
    assert same_config("ppo", "sb3", "paper-default")  # PPO's table 3 defaults are SB3's
    assert not same_config("sac", "sb3", "paper-default")


def test_rows_under_their_old_names_are_taken_and_renamed(tmp_path, capsys):
    args = report.build_parser().parse_args(["--configs", "sb3-library", "sb3-library-sb3"])
    assert args.configs == ["sb3-agent-paper-default", "sb3-agent-sb3"]
    assert "'sb3-library' is now called 'sb3-agent-paper-default'" in capsys.readouterr().err
    old = tmp_path / "sac" / "sb3-library" / "paper-default" / "seed_0"
    old.mkdir(parents=True)
    (old / "result.json").write_text("{}")
    taken = tmp_path / "sac" / "sb3-library-sb3"
    taken.mkdir()
    (tmp_path / "sac" / "sb3-agent-sb3").mkdir()  # the new name is taken: nothing is moved
    moved = report_rows.migrate_row_folders(tmp_path, "sac")
    assert len(moved) == 1 and "renamed to sb3-agent-paper-default" in moved[0]
    new = tmp_path / "sac" / "sb3-agent-paper-default" / "paper-default" / "seed_0"
    assert (new / "result.json").read_text() == "{}" and not old.exists() and taken.is_dir()
    assert report_rows.migrate_row_folders(tmp_path, "sac") == []  # once
    assert report_rows.migrate_row_folders(tmp_path / "absent", "ppo") == []


def test_tuned_must_point_at_a_study(tmp_path):
    with pytest.raises(ValueError, match="expected ALGO=PATH"):
        parse_tuned(["results/hpo-default-ppo"])
    with pytest.raises(ValueError, match="unknown algorithm"):
        parse_tuned(["dqn=results/hpo-default-ppo"])
    with pytest.raises(ValueError, match=r"no best_config\.json"):
        parse_tuned([f"ppo={tmp_path}"])
    assert parse_tuned([f"ppo={ROOT / 'results' / 'hpo-default-ppo'}"])["ppo", "tuned"].is_dir()
    sac = ROOT / "results" / "hpo-default-sac"
    keys = set(parse_tuned([f"sac={sac}", f"sac.batched={sac}"]))
    assert keys == {("sac", "tuned"), ("sac", "tuned-batched")}
    with pytest.raises(ValueError, match="unknown search space 'batched'"):
        parse_tuned([f"ppo.batched={ROOT / 'results' / 'hpo-default-ppo'}"])


def test_a_batched_studys_pick_is_a_row_beside_the_paper_spaces(tmp_path):
    """``--tuned sac.batched=`` adds the tuned-batched row: its own runs, study section and
    hyperparameter column beside the tuned row's; PPO has no such row and lists none."""
    picks = {
        "paper": {"learning_starts": 50, "batch_size": 16},
        "batched": {"preset": "batched-64", "learning_starts": 64, "batch_size": 32},
    }
    for name, config in picks.items():
        (tmp_path / name).mkdir()
        (tmp_path / name / "best_config.json").write_text(json.dumps({"config": config}))
        (tmp_path / name / "summary.md").write_text(f"study {name}\n")
    out = tmp_path / "report"
    tiny = ["--algo", "sac", "--configs", "tuned", "tuned-batched", "--timesteps", "128",
            "--checkpoints", "128", "--seeds", "0", "--eval-targets", "50", "--jobs", "1",
            "--out", str(out)]  # fmt: skip
    given = [
        "--tuned",
        f"sac={tmp_path / 'paper'}",
        "--tuned",
        f"sac.batched={tmp_path / 'batched'}",
    ]
    assert main([*tiny, *given]) == 0
    for row, batch, n_envs in (("tuned", 16, 1), ("tuned-batched", 32, 64)):
        record = json.loads((out / "sac" / row / "experiment.json").read_text())
        config = record["request"]["configs"][row]
        assert (config["batch_size"], config["n_envs"]) == (batch, n_envs)
    assert (out / "sac" / "study-batched" / "summary.md").read_text() == "study batched\n"
    text = (out / "report.md").read_text()
    assert "### The study of the tuned-batched row" in text
    assert "| field | paper default | paper best | ours (tuned) | ours (tuned-batched) |" in text
    assert "| n_envs | 1 | 1 | 1 | 64 |" in text and "| batch_size | 256 | 104 | 16 | 32 |" in text
    assert "tuned-batched" not in text.split("## SAC")[0]  # PPO's section: no such row


def test_bad_arguments_fail_before_anything_is_written(tmp_path, capsys):
    out = tmp_path / "report"
    for argv in (["--tuned", "ppo"], ["--seeds", "4-1"], ["--configs", "nope"]):
        with pytest.raises(SystemExit) as exit_info:
            main([*argv, "--out", str(out)])
        assert exit_info.value.code == 2
    assert not out.exists()
    assert "runs backwards" in capsys.readouterr().err


@pytest.mark.slow
def test_quick_report_end_to_end_and_resume(tmp_path, capsys):
    """What CI runs: every step on tiny budgets (a study per algorithm included), then a rerun
    that trains nothing, then a changed request refused."""
    out = tmp_path / "report"
    assert main(["--quick", "--out", str(out)]) == 0
    text = (out / "report.md").read_text()
    needles = ("## PPO", "## SAC", "oracle ceiling", "### Convergence", "### The study",
               "### Hyperparameters", "sb3-agent-paper-default", "Ours against SB3", "Versions:",
               "95% Student t interval", "95% Welch t interval")  # fmt: skip
    for needle in needles:
        assert needle in text, needle
    assert "| sb3 |" in text.split("## SAC")[1]  # SAC's sb3 preset is its own row
    assert "| sb3 |" not in text.split("## SAC")[0].split("### Steps")[0]  # PPO's is a duplicate
    for algo in ("ppo", "sac"):
        assert (out / algo / "curves.png").is_file()
        assert (out / algo / "study" / "parallel_coordinate.png").is_file()
        assert json.loads((out / algo / "tuned.json").read_text())["study"] == "study"
    assert "| sb3-agent-sb3 |" in text.split("## SAC")[1]  # SB3's agent on SB3's defaults
    assert "| sb3-agent-sb3 |" not in text.split("## SAC")[0]  # PPO: it is sb3-agent-paper-default
    assert "both on `sb3`" in text.split("## SAC")[1]  # and the comparison with ours on sb3
    results = sorted(out.glob("*/*/*/seed_*/result.json"))
    assert len(results) == 2 * (4 + 6)  # seeds 0-1: PPO 4 rows, SAC 6
    stamps = [p.stat().st_mtime_ns for p in results]
    capsys.readouterr()

    assert main(["--quick", "--out", str(out)]) == 0
    assert [p.stat().st_mtime_ns for p in results] == stamps  # nothing trained again
    assert len(json.loads((out / "report.json").read_text())["history"]) == 2
    assert main(["--render-only", "--out", str(out)]) == 0  # draws, trains nothing, logs nothing
    assert len(json.loads((out / "report.json").read_text())["history"]) == 2

    with pytest.raises(SystemExit):
        main(["--quick", "--out", str(out), "--timesteps", "2000", "--checkpoints", "2000"])
    assert "differ" in capsys.readouterr().err
    assert [p.stat().st_mtime_ns for p in results] == stamps


def test_quick_settings_are_small():
    assert int(report.QUICK["timesteps"]) <= 2000 and report.QUICK["eval_targets"] <= 1000


def test_a_config_both_libraries_fail_on_is_blamed_on_the_config():
    rows = [
        _row("sac", "paper-default", [0.003, 0.003, 0.004]),
        _row("sac", "sb3-agent-paper-default", [0.005, 0.004, 0.006]),
    ]
    _, notes = success_table(rows, ceiling=None)
    both = [n for n in notes if "both libraries" in n]
    assert (
        len(both) == 1
        and "paper-default 100K" in both[0]
        and "sb3-agent-paper-default 100K" in both[0]
    )
    _, alone = success_table(rows[:1], ceiling=None)  # without SB3's row there is no evidence
    assert not any("both libraries" in n for n in alone)
    assert "fixed temperature of 0.2" in both[0]

    # On SB3's own defaults the peers are sb3 and sb3-agent-sb3, and the cause named is not
    # the paper-default's fixed temperature.
    rows = [_row("sac", "sb3", [0.04, 0.05, 0.06], 50_000),
            _row("sac", "sb3-agent-sb3", [0.05, 0.06, 0.07], 50_000)]  # fmt: skip
    _, notes = success_table(rows, ceiling=None)
    both = [n for n in notes if "both libraries" in n]
    assert len(both) == 1 and "sb3 50K" in both[0] and "sb3-agent-sb3 50K" in both[0]
    assert "fixed temperature of 0.2" not in both[0]


def test_the_report_lists_the_verdicts_the_t_interval_moved():
    # Five seeds around 90.08: the old percentile bootstrap [89.54, 90.56] left out the paper's
    # 89.41 (a †); the t interval [89.26, 90.90] holds it.
    row = _row("ppo", "tuned", [0.891, 0.899, 0.902, 0.903, 0.909])
    (line,) = report_rows.method_changes([row])
    assert line == (
        "PPO tuned 100K: the paper's 89.41 is inside the t interval [89.26, 90.90], not the "
        "bootstrap's [89.54, 90.56] (no longer †)"
    )
    assert report_rows.method_changes([_row("ppo", "tuned", [0.80, 0.81, 0.82])]) == []


def test_the_tuned_row_comes_only_from_a_study_the_command_names(tmp_path, monkeypatch, capsys):
    # A small study lying in the default folder is named, with its size, and not adopted.
    monkeypatch.chdir(tmp_path)
    study = tmp_path / "runs" / "hpo" / "kin-panda-ppo"
    study.mkdir(parents=True)
    (study / "best_config.json").write_text(json.dumps({"config": {}, "settings": {
        "timesteps": 2000}}))  # fmt: skip
    (study / "trials.csv").write_text("number,value\n0,0.1\n1,0.2\n2,0.1\n3,0.3\n")
    out = tmp_path / "report"
    assert main(["--algo", "ppo", "--configs", "tuned", "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert "ppo: no tuned config: give --tuned ppo=STUDY_FOLDER" in err
    assert "holds a study: 4 trials of 2,000 steps) or --run-study; its row is left out" in err
    assert not (out / "ppo" / "tuned.json").exists()


def test_a_tuned_row_of_another_pick_is_kept_aside_not_mixed_or_refused(tmp_path, capsys):
    # The report's tuned row was study A's pick; told of study B, it shows B's and keeps A's.
    picks = {"a": {"n_steps": 64, "batch_size": 32}, "b": {"n_steps": 64, "batch_size": 64}}
    for name, config in picks.items():
        (tmp_path / name).mkdir()
        (tmp_path / name / "best_config.json").write_text(json.dumps({"config": config}))
        (tmp_path / name / "summary.md").write_text(f"study {name}\n")
    out = tmp_path / "report"
    tiny = ["--algo", "ppo", "--configs", "tuned", "--timesteps", "128", "--checkpoints", "128",
            "--seeds", "0", "--eval-targets", "50", "--jobs", "1", "--out", str(out)]  # fmt: skip
    assert main([*tiny, "--tuned", f"ppo={tmp_path / 'a'}"]) == 0
    row = out / "ppo" / "tuned"
    first = json.loads((row / "experiment.json").read_text())["request"]["configs"]["tuned"]
    assert first["batch_size"] == 32
    result_a = (row / "tuned" / "seed_0" / "result.json").read_bytes()
    assert main([*tiny, "--tuned", f"ppo={tmp_path / 'b'}"]) == 0
    assert "ppo: the tuned row there was another pick than" in capsys.readouterr().out
    now = json.loads((row / "experiment.json").read_text())["request"]["configs"]["tuned"]
    assert now["batch_size"] == 64
    assert (out / "ppo" / "study" / "summary.md").read_text() == "study b\n"
    (kept,) = (out / "ppo" / "retired").iterdir()
    assert (kept / "tuned" / "tuned" / "seed_0" / "result.json").read_bytes() == result_a
    assert (kept / "study" / "summary.md").read_text() == "study a\n"
    assert json.loads((kept / "tuned.json").read_text())["config"]["batch_size"] == 32
    # The same pick again: nothing is moved, nothing retrained.
    assert main([*tiny, "--tuned", f"ppo={tmp_path / 'b'}"]) == 0
    assert len(list((out / "ppo" / "retired").iterdir())) == 1
    assert "was given as a file that names no study" in (out / "report.md").read_text()


def test_a_garbage_tuned_config_moves_and_writes_nothing(tmp_path, capsys):
    """Issue 37.4-5: a bad ``--tuned`` file is refused naming the file given, before the good
    tuned row is moved aside or its tuned.json overwritten; a bad --stack-seeds is refused."""
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "best_config.json").write_text(json.dumps({"config": {"n_steps": 64}}))
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "best_config.json").write_text('{"config": {"n_steps": "many"}}')
    out = tmp_path / "report"
    tiny = ["--algo", "ppo", "--configs", "tuned", "--timesteps", "128", "--checkpoints", "128",
            "--seeds", "0", "--eval-targets", "50", "--jobs", "1", "--out", str(out)]  # fmt: skip
    assert main([*tiny, "--tuned", f"ppo={tmp_path / 'a'}"]) == 0
    before = {p: p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()}
    capsys.readouterr()
    for args, message in [
        (["--tuned", f"ppo={tmp_path / 'bad'}"], f"--tuned ppo={tmp_path / 'bad'}: "),
        (["--tuned", f"ppo={tmp_path / 'a'}", "--stack-seeds", "0"], "--stack-seeds=0"),
    ]:
        with pytest.raises(SystemExit) as exit_info:
            main([*tiny, *args])
        err = capsys.readouterr().err
        assert exit_info.value.code == 2 and message in err, err
    assert "n_steps='many'" in main_error(tiny, tmp_path, capsys)
    after = {p: p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()}
    assert after == before  # nothing moved, nothing written


def main_error(tiny, tmp_path, capsys) -> str:
    with pytest.raises(SystemExit):
        main([*tiny, "--tuned", f"ppo={tmp_path / 'bad'}"])
    return capsys.readouterr().err


def test_without_sb3_the_report_says_what_to_install(tmp_path, monkeypatch, capsys):
    """Issue 38.6: the main command installs only ``.``; SB3's rows then name the extra that
    brings it, on the console and in report.md, instead of "rerun the row's command"."""
    monkeypatch.setattr(report_render, "sb3_available", lambda: False)
    lines = report_render.missing_rows(tmp_path, "sac", [])
    sb3_rows = [line for line in lines if "sb3-agent" in line]
    assert sb3_rows and all('pip install -e ".[bench]"' in line for line in sb3_rows)
    import algos.peers.sb3

    monkeypatch.setattr(algos.peers.sb3, "sb3_available", lambda: False)
    out = tmp_path / "report"
    assert main(["--algo", "ppo", "--configs", "sb3-agent-sb3", "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert "needs Stable-Baselines3, which is not installed: pip install -e" in err


def test_study_plots_name_the_score():
    from hpo.study_files import score_name

    assert score_name({"metric": "success", "eval_targets": 10_000}) == (
        "success (5-step, 10,000 targets)"
    )
    assert score_name({"metric": "reward"}).startswith("training reward")


def test_provenance_names_the_runs_that_were_resumed():
    row = _row("sac", "sb3", [0.88, 0.89])
    row.results.extend([{"seed": 1, "resumed_from": None, "wall_s": 10.0,
                         "training_wall_s": 3600.0},
                        {"seed": 0, "resumed_from": 30_000, "wall_s": 20.0,
                         "training_wall_s": 7200.0}])  # fmt: skip
    lines = report_provenance.provenance([], [row])
    assert any("runs took 3.00 h in all, their wall times summed over all their sittings" in line
               for line in lines)  # fmt: skip
    (line,) = [line for line in lines if line.startswith("- `sac/sb3`")]
    assert line.endswith("not bit-identical to an uninterrupted run: seed 0 from 30,000 steps")
    row.experiment = {"versions": {"git": "a" * 40}}
    row.results[1]["resumes"] = [{"from": 20_000, "git": "a" * 40},
                                 {"from": 30_000, "git": "b" * 40}]  # fmt: skip
    (line,) = [
        line for line in report_provenance.provenance([], [row]) if line.startswith("- `sac/sb3`")
    ]
    assert line.endswith(f"seed 0 from 20,000 steps and 30,000 steps (git {'b' * 12})")
    row.results[1]["resumes"] = [{"from": 20_000, "git": "a" * 40, "exact": True}]
    (line,) = [
        line for line in report_provenance.provenance([], [row]) if line.startswith("- `sac/sb3`")
    ]
    assert "not bit-identical" not in line  # a resume that restored the env and generators
    assert line.endswith("bit-identical to an uninterrupted run on this machine): seed 0 from "
                         "20,000 steps")  # fmt: skip
    clean = _row("sac", "paper-default", [0.01, 0.02])
    clean.results.append({"seed": 0, "resumed_from": None, "wall_s": 5.0, "training_wall_s": 5.0})
    assert not any("interrupted" in line for line in report_provenance.provenance([], [clean]))


def test_a_result_older_than_training_wall_s_gets_it_from_its_folder(tmp_path):
    """Runs committed before result.json had the field: their sittings, from metrics.csv."""
    (tmp_path / "result.json").write_text(json.dumps({"seed": 0, "wall_s": 30.0}))
    (tmp_path / "metrics.csv").write_text("timesteps,wall_s\n1000,50.0\n2000,100.0\n3000,25.0\n")
    (tmp_path / "resumes.json").write_text(json.dumps([{"from": 2000}]))
    assert report_rows.run_result(tmp_path)["training_wall_s"] == 100.0 + 30.0


def test_rows_not_yet_in_the_report_are_listed_with_their_progress(tmp_path):
    root = tmp_path / "sac" / "paper-best"
    request = {"variants": [{"label": "paper-best"}], "seeds": [0, 1, 2]}
    root.mkdir(parents=True)
    (root / "experiment.json").write_text(json.dumps({"request": request, "command": "cmd"}))
    (root / "paper-best" / "seed_0" / "eval").mkdir(parents=True)
    for step in (20_000, 50_000):
        (root / "paper-best" / "seed_0" / "eval" / f"step_{step}.json").write_text("{}")
    (root / "paper-best" / "seed_1").mkdir()
    present = [_row("sac", "paper-default", [0.01, 0.02])]
    lines = report_render.missing_rows(tmp_path, "sac", present)
    assert lines == [
        "- `sb3`: not started",
        "- `paper-best`: under way (seed 0 evaluated up to 50K; seed 1 started; seed 2 not "
        "started): `cmd`",
        "- `tuned`: not started",
        "- `tuned-batched`: not started",
        "- `sb3-agent-paper-default`: not started",
        "- `sb3-agent-sb3`: not started",
    ]
    # PPO's sb3 preset is paper-default: not a gap once paper-default is in; nor is a row of a
    # search space PPO has not (tuned-batched).
    ppo = report_render.missing_rows(tmp_path, "ppo", [_row("ppo", "paper-default", [0.9, 0.91])])
    assert not any("`sb3`" in line or "sb3-agent-sb3" in line for line in ppo)
    assert not any("tuned-batched" in line for line in ppo)


def test_a_tuned_row_that_falls_past_its_studys_horizon_says_so(tmp_path):
    (tmp_path / "tuned.json").write_text(json.dumps({"settings": {"timesteps": 10_000}}))
    checkpoints = [20_000, 50_000, 100_000]
    values = {20_000: [0.22, 0.25, 0.20], 50_000: [0.07, 0.08, 0.09], 100_000: [0.2, 0.23, 0.21]}
    success = {str(c): aggregate(v).to_dict() for c, v in values.items()}
    summary = {"checkpoints": checkpoints,
               "variants": {"tuned": {"seeds": [0, 1, 2], "success": success}}}  # fmt: skip
    row = Row("sac", "tuned", tmp_path / "tuned", {"request": {}}, summary, [])
    _, notes = success_table([row], ceiling=None)
    fall = [n for n in notes if "never saw this config" in n]
    assert len(fall) == 1 and fall[0].startswith("- tuned 50K (8.00 vs 85.12): ")
    assert "after 10,000 env steps" in fall[0] and "(22.33 at 20K, 8.00 at 50K)" in fall[0]
    # 100K overlaps 20K's interval: no fall claimed there; nor without the study's record.
    (tmp_path / "tuned.json").unlink()
    _, notes = success_table([row], ceiling=None)
    assert not any("never saw" in n for n in notes)


def test_convergence_against_a_baseline_that_never_learned_is_flagged():
    def row(config, success, steps):
        summary = {"checkpoints": [100_000], "variants": {config: {
            "seeds": [0, 1, 2], "success": {"100000": aggregate(success).to_dict()},
            "convergence_steps": aggregate(steps).to_dict()}}}  # fmt: skip
        return Row("sac", config, Path("."), {"request": {}}, summary, [])

    tuned = row("tuned", [0.86, 0.87, 0.88], [13_000, 13_000, 14_000])
    lines = report_render.convergence_table(
        "sac", [row("paper-default", [0.003] * 3, [8_000] * 3), tuned]
    )
    assert "| tuned | 13333 [11899, 14768] | -66.7% | 80.39% |" in lines  # t interval
    assert "`paper-default` ends at 0.30% success here" in lines[-1]
    assert "(it reached 86.59% at 100K)" in lines[-1]
    learned = row("paper-default", [0.85, 0.86, 0.87], [40_000] * 3)
    assert not any(
        "has not learned" in x for x in report_render.convergence_table("sac", [learned, tuned])
    )
