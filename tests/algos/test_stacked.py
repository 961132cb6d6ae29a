"""Stacked seeds (algos.sac.stacked): each seed trains as if alone, stops alone, resumes alone."""

import json
import math

import pytest
import torch

import kin_panda
from algos import compare, train
from algos.runs.job import RunJob
from algos.runs.pool import stack_jobs
from algos.sac import SAC, sac_config
from algos.sac.stacked import StackedSAC

SMALL = {"learning_starts": 50, "batch_size": 48, "net_arch": (64, 64), "buffer_size": 2_000}
CASES = {
    "learned temperature": {},
    "gsde, fixed temperature, target interval": {
        "use_sde": True, "learn_ent_coef": False, "ent_coef": 0.05, "gradient_steps": 3,
        "target_update_interval": 2, "train_freq": 2,
    },
    "2 envs, all collected, counted over calls": {
        "n_envs": 2, "gradient_steps": -1, "target_update_per_call": False,
        "target_update_interval": 3,
    },
    "bf16 products": {"compute_dtype": "bfloat16"},
}  # fmt: skip


def agents(seeds, **fields):
    return [SAC(sac_config("sb3", seed=s, **{**SMALL, **fields}), env=kin_panda.ENV_ID)
            for s in seeds]  # fmt: skip


def weights(agent: SAC) -> dict[str, torch.Tensor]:
    state = {f"actor.{k}": v for k, v in agent.actor.state_dict().items()}
    state |= {f"critic.{k}": v for k, v in agent.critic.state_dict().items()}
    state |= {f"target.{k}": v for k, v in agent.critic_target.state_dict().items()}
    return state | {"log_ent_coef": agent.log_ent_coef.detach()}


def assert_same_run(solo: SAC, member: SAC, rows_solo, rows_member, tol: float = 1e-4) -> None:
    """Weights, buffers, counters and metrics agree up to float rounding (a batched product or
    a vectorised elementwise op may round an ulp apart from the single one; training then
    carries such differences on, so the runs here are short)."""
    assert (member.num_timesteps, member.num_gradient_steps, member.num_updates) == (
        solo.num_timesteps, solo.num_gradient_steps, solo.num_updates)  # fmt: skip
    for name, value in weights(solo).items():
        torch.testing.assert_close(weights(member)[name], value, rtol=tol, atol=tol, msg=name)
    size = solo.buffer.size
    torch.testing.assert_close(member.buffer.rows[:size], solo.buffer.rows[:size], rtol=tol,
                               atol=tol)  # fmt: skip
    assert len(rows_member) == len(rows_solo)
    for a, b in zip(rows_solo, rows_member, strict=True):
        for key in ("timesteps", "gradient_steps", "episodes", "critic_loss", "ent_coef"):
            assert math.isclose(a[key], b[key], rel_tol=1e-3, abs_tol=1e-4) or (
                math.isnan(a[key]) and math.isnan(b[key])), key  # fmt: skip


def train_alone(seeds, steps, **fields):
    solo, rows = [], {}
    for agent in agents(seeds, **fields):
        rows[agent.seed] = []
        agent.learn(steps, callback=lambda a, m: rows[a.seed].append(m), log_interval=25)
        solo.append(agent)
    return solo, rows


def train_stacked(members, steps):
    rows = {m.seed: [] for m in members}
    group = StackedSAC(members)
    group.learn(steps, callback=lambda a, m: rows[a.seed].append(m), log_interval=25)
    return group, rows


@pytest.mark.parametrize("fields", CASES.values(), ids=CASES.keys())
def test_each_stacked_seed_trains_as_it_would_alone(fields):
    seeds = (0, 1, 2)
    solo, rows_solo = train_alone(seeds, 150, **fields)
    members = agents(seeds, **fields)
    group, rows = train_stacked(members, 150)
    assert group.errors == {}
    for alone, member in zip(solo, members, strict=True):
        assert_same_run(alone, member, rows_solo[alone.seed], rows[member.seed])
    # Seeds apart: the members are not copies of one another.
    assert not torch.allclose(weights(members[0])["actor.head.bias"],
                              weights(members[1])["actor.head.bias"])  # fmt: skip


def test_stacked_training_is_deterministic_and_resumes_exactly(tmp_path):
    """The same seeds stacked give the same numbers, bit for bit; members saved mid-run and
    stacked again go on exactly as the uninterrupted group (and each file loads alone)."""
    straight = agents((3, 4))
    StackedSAC(straight).learn(160)
    first = agents((3, 4))
    StackedSAC(first).learn(110)
    paths = []
    for member in first:
        paths.append(tmp_path / f"seed_{member.seed}.pt")
        member.save(paths[-1], **member.resume_options)
    resumed = [SAC.load(path, env=kin_panda.ENV_ID) for path in paths]
    assert all(m.run_state_restored for m in resumed)
    StackedSAC(resumed).learn(50)
    for a, b in zip(straight, resumed, strict=True):
        for name, value in weights(a).items():
            assert torch.equal(weights(b)[name], value), name
        assert torch.equal(a.buffer.rows[: a.buffer.size], b.buffer.rows[: b.buffer.size])
        assert a.generator.get_state().equal(b.generator.get_state())


def test_a_member_saved_from_a_group_goes_on_alone_as_a_solo_run(tmp_path):
    (solo,), rows_solo = train_alone((5,), 160)
    members = agents((5, 6))
    StackedSAC(members).learn(100)
    members[0].save(tmp_path / "m.pt", **members[0].resume_options)
    alone = SAC.load(tmp_path / "m.pt", env=kin_panda.ENV_ID)
    rows = []
    alone.learn(60, callback=lambda a, m: rows.append(m), log_interval=25)
    assert_same_run(solo, alone, rows_solo[5][-len(rows) :], rows)


def test_a_diverging_seed_stops_alone_and_the_others_train_on():
    (solo,), rows_solo = train_alone((7,), 150)
    members = agents((7, 8))

    def poison(agent, metrics):
        if agent.seed == 8 and agent.num_timesteps == 100:
            with torch.no_grad():
                agent.critic.q.weights[0].fill_(float("nan"))  # a view of the group's weights
        return None

    rows = {7: [], 8: []}

    def callback(agent, metrics):
        rows[agent.seed].append(metrics)
        return poison(agent, metrics)

    group = StackedSAC(members)
    group.learn(150, callback=callback, log_interval=25)
    assert list(group.errors) == [1]
    assert "critic loss" in str(group.errors[1]) and "diverged" in str(group.errors[1])
    assert members[1].num_timesteps == 101 and len(rows[8]) == 4  # as alone: step, update, NaN
    assert members[1].group is None and not torch.isfinite(members[1].critic.q.weights[0]).all()
    assert_same_run(solo, members[0], rows_solo[7], rows[7])


def test_a_callback_returning_false_stops_its_seed_only_in_the_state_it_stopped_in():
    (solo,), rows_solo = train_alone((1,), 50)
    members = agents((0, 1))
    rows = []

    def callback(agent, metrics):
        if agent.seed == 1:
            rows.append(metrics)
        return agent.seed != 1 or agent.num_timesteps < 50

    StackedSAC(members).learn(100, callback=callback, log_interval=25)
    assert [m.num_timesteps for m in members] == [100, 50]
    assert members[1].group is None  # released: a solo agent again, which the group left alone
    assert_same_run(solo, members[1], rows_solo[1], rows)


def test_a_released_member_trains_on_alone():
    (solo,), rows_solo = train_alone((2,), 160)
    members = agents((2, 3))
    group = StackedSAC(members)
    group.learn(100)
    group.release()
    assert all(m.group is None for m in members)
    rows = []
    members[0].learn(60, callback=lambda a, m: rows.append(m), log_interval=25)
    assert_same_run(solo, members[0], rows_solo[2][-len(rows) :], rows)


def test_what_cannot_be_stacked_is_refused_by_name():
    with pytest.raises(ValueError, match="configs differ"):
        StackedSAC(agents((0,)) + agents((1,), batch_size=32))
    ahead = agents((0, 1))
    ahead[1].learn(10)
    with pytest.raises(ValueError, match="same step"):
        StackedSAC(ahead)
    twice = agents((0,))
    with pytest.raises(ValueError, match="twice"):
        StackedSAC(twice * 2)
    with pytest.raises(ValueError, match="at least one"):
        StackedSAC([])
    grouped = agents((0, 1))
    StackedSAC(grouped)
    with pytest.raises(ValueError, match="another StackedSAC"):
        StackedSAC(grouped)
    with pytest.raises(RuntimeError, match="StackedSAC"):
        grouped[0].learn(10)  # its weights are the group's now


def job(seed, label="a", algo="sac", **config):
    return RunJob(algo=algo, label=label, seed=seed, config={"seed": seed, **config},
                  timesteps=1, checkpoints=(1,), n_targets=1, eval_seed=0,
                  folder=f"{label}/seed_{seed}", tensorboard=False, progress_bar=False,
                  torch_threads=1)  # fmt: skip


def test_jobs_are_stacked_by_config_up_to_the_given_count():
    jobs = [job(0), job(1), job(2), job(0, "b"), job(1, "b", batch_size=3)]
    tasks = stack_jobs(jobs, 2)
    assert [[j.folder for j in t] for t in tasks] == [
        ["a/seed_0", "a/seed_1"],
        ["a/seed_2"],
        ["b/seed_0"],
        ["b/seed_1"],
    ]  # fmt: skip (b's seeds differ in more than the seed: not stacked)
    with_other = stack_jobs(jobs[:2] + [job(0, "p", algo="ppo"), job(1, "p", algo="ppo")], 3)
    assert [len(t) for t in with_other] == [2, 1, 1]
    assert [len(t) for t in stack_jobs(jobs, 1)] == [1] * 5


@pytest.mark.slow
def test_train_stacks_seeds_records_it_and_resumes(tmp_path, capsys):
    argv = ["--algo", "sac", "--config", "sb3", "--set", "learning_starts=100",
            "--set", "batch_size=32", "--set", "net_arch=[32,32]", "--timesteps", "600",
            "--checkpoints", "300,600", "--seeds", "0-2", "--eval-targets", "50",
            "--stack-seeds", "2", "--out", str(tmp_path), "--name", "s",
            "--no-tensorboard"]  # fmt: skip
    assert train.main(argv) == 0
    root = tmp_path / "s"
    (variant,) = [p for p in root.iterdir() if p.is_dir()]
    results = {s: json.loads((variant / f"seed_{s}/result.json").read_text()) for s in (0, 1, 2)}
    assert [results[s].get("stacked_with") for s in (0, 1, 2)] == [[0, 1], [0, 1], None]
    assert all(r["status"] == "complete" and len(r["evaluations"]) == 2 for r in results.values())
    assert train.main(argv) == 0  # complete: read back, nothing trained
    alone = [{"s": "alone", "2": "1"}.get(a, a) for a in argv]  # the same runs, each alone
    assert train.main(alone) == 0
    rows = compare.compare(root, tmp_path / "alone")
    assert [r["checkpoint"] for r in rows] == [300, 600]
    assert all(len(r["a"]) == len(r["b"]) == 3 and set(r["pairs"]) == {0, 1, 2} for r in rows)
    assert compare.main([str(root), str(tmp_path / "alone")]) == 0
    assert "| A - B [95% CI] |" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        train.main(["--algo", "ppo", "--stack-seeds", "2", "--out", str(tmp_path)])
    assert "only our SAC trains stacked" in capsys.readouterr().err


def test_runs_at_different_steps_go_on_stacked_from_their_common_step(tmp_path, capsys):
    """Seed 0 trained alone to a checkpoint, seed 1 not at all: they train stacked from step 0
    (seed 0 goes back, with one line), so nothing a stacked run records comes from a solo one."""
    from algos.runs.pool import train_stacked
    from algos.runs.trainer import train_run

    def make(seed, timesteps, checkpoints):
        config = {"seed": seed, "learning_starts": 100, "batch_size": 32, "net_arch": [32, 32]}
        return RunJob(algo="sac", label="a", seed=seed, config=config, timesteps=timesteps,
                      checkpoints=checkpoints, n_targets=20, eval_seed=0,
                      folder=str(tmp_path / f"seed_{seed}"), tensorboard=False,
                      progress_bar=False, torch_threads=1)  # fmt: skip

    train_run(make(0, 300, (300,)))  # seed 0 alone to 300 steps: a checkpoint there
    (tmp_path / "seed_0" / "result.json").unlink()
    results = train_stacked([make(0, 400, (300, 400)), make(1, 400, (300, 400))])
    assert "seed 0 goes on from 0 env steps, not from its 300" in capsys.readouterr().err
    for folder, result in results.items():
        assert result["status"] == "complete" and result["stacked_with"] == [0, 1], folder
        assert [e["checkpoint"] for e in result["evaluations"]] == [300, 400]
        assert result["resumes"] == []
    alone = SAC.load(tmp_path / "seed_0" / "checkpoints" / "step_300.pt", env=kin_panda.ENV_ID)
    assert alone.saved_in_group == (0, 1)  # made again by the group


def test_a_stacked_process_counts_its_training_time_once():
    from algos.runs.folder import process_wall_s

    alone = [{"label": "a", "seed": s, "training_wall_s": 10.0} for s in (0, 1)]
    stacked = [{"label": "b", "seed": s, "stacked_with": [0, 1, 2], "training_wall_s": 30.0}
               for s in (0, 1, 2)]  # fmt: skip
    assert process_wall_s(alone) == 20.0
    assert process_wall_s(stacked) == 30.0
    assert process_wall_s(alone + stacked) == 50.0


def test_the_stack_drives_its_members_through_public_hooks_only():
    """Issue 51: StackedSAC was a second off-policy loop on eight private members of SAC
    (``_env_step``, ``_due_gradient_steps``, ...); it drives its members through the loop's
    public hooks (``collect_step``, ``due_gradient_steps``, ``metrics_row``, ...) as SB3's
    ``collect_rollouts`` and ``train`` are."""
    import ast
    from pathlib import Path

    import algos.sac.stacked

    tree = ast.parse(Path(algos.sac.stacked.__file__).read_text())
    private = sorted(
        {
            node.attr
            for node in ast.walk(tree)
            if isinstance(node, ast.Attribute)
            and node.attr.startswith("_")
            and not node.attr.startswith("__")
            and not (isinstance(node.value, ast.Name) and node.value.id == "self")
        }
    )
    assert private == []
