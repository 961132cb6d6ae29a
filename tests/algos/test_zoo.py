"""rl-zoo3's hyperparameter files in (issue 52 item 4): ``--config FILE.yml:ENTRY`` and
``resolve_config`` read an entry of rl-zoo3's published files (copied, with their source, in
tests/data/rl_zoo3/), map what both sides share, and refuse anything else by name."""

import json
from pathlib import Path

import pytest

from algos.pendulum import ZOO
from algos.registry import resolve_config
from algos.train import main as train_main

DATA = Path(__file__).resolve().parents[1] / "data" / "rl_zoo3"


def entry(algo: str, name: str, file: str | None = None):
    return resolve_config(algo, f"{DATA}/{file or algo}.yml:{name}")


@pytest.mark.parametrize("algo", ["ppo", "sac"])
def test_the_pendulum_entries_are_the_settings_the_pendulum_table_trains_on(algo):
    """``algos.pendulum``'s rl-zoo3 settings, typed in by hand, are the published entry's."""
    steps, fields = ZOO[algo]
    assert entry(algo, "Pendulum-v1") == resolve_config(algo, "sb3", fields)
    assert steps == {"ppo": 100_000, "sac": 20_000}[algo]


def test_lin_schedules_become_linear_schedules_over_the_entrys_n_timesteps():
    config = entry("ppo", "CartPole-v1")
    assert (config.learning_rate, config.learning_rate_schedule) == (0.001, "linear")
    assert (config.clip_range, config.clip_range_schedule) == (0.2, "linear")
    assert config.schedule_timesteps == 100_000
    assert (config.n_envs, config.n_steps, config.batch_size, config.gamma) == (8, 32, 256, 0.98)


def test_sacs_temperature_policy_kwargs_and_schedule_are_sb3s_meanings():
    lunar = entry("sac", "LunarLanderContinuous-v2")
    assert lunar.learn_ent_coef and lunar.ent_coef == 1.0  # 'auto': learned from 1.0
    assert lunar.net_arch == (400, 300) and lunar.learning_rate == 7.3e-4
    assert lunar.learning_rate_schedule == "linear" and lunar.schedule_timesteps == 500_000
    car = entry("sac", "MountainCarContinuous-v0")
    assert not car.learn_ent_coef and car.ent_coef == 0.1  # a number: a fixed temperature
    assert car.net_arch == (64, 64) and car.log_std_init == -3.67 and car.use_sde
    assert (car.train_freq, car.gradient_steps, car.learning_starts) == (32, 32, 0)


def write(tmp_path, text: str) -> str:
    path = tmp_path / "zoo.yml"
    path.write_text("Env-v0:\n  n_timesteps: 1000\n  policy: 'MlpPolicy'\n" + text)
    return f"{path}:Env-v0"


@pytest.mark.parametrize(
    ("algo", "text", "says"),
    [
        ("ppo", "  policy_kwargs: \"dict(net_arch=[dict(pi=[64], vf=[32])])\"\n",
         "share one list of widths"),
        ("ppo", "  policy_kwargs: \"dict(activation_fn=nn.GELU)\"\n", "activation_fn nn.GELU"),
        ("sac", "  policy_kwargs: \"dict(n_critics=3)\"\n",
         "policy_kwargs n_critics is not a field"),
        ("ppo", "  policy_kwargs: \"dict(net_arch=__import__('os'))\"\n", "not a literal"),
        ("ppo", "  ent_coef: auto\n", "ent_coef='auto' is not a number this algorithm takes"),
        ("ppo", "  frame_stack: 4\n", "frame_stack is an rl-zoo3 setting"),
        ("sac", "  learning_rate: lin_abc\n", "'abc' is not a number"),
        ("ppo", "  policy_kwargs: \"dict(ortho_init=False, log_std_init=-2)\"\n", None),
        ("ppo", "  policy_kwargs: \"dict(net_arch=dict(pi=[32, 32], vf=[32, 32]), "
         "activation_fn=th.nn.ReLU)\"\n", None),
    ],
)  # fmt: skip
def test_what_cannot_be_taken_is_refused_by_name(tmp_path, algo, text, says):
    source = write(tmp_path, text)
    if says is None:
        config = resolve_config(algo, source)
        assert config != resolve_config(algo, "sb3")
        return
    with pytest.raises(ValueError, match=says.replace("(", r"\(").replace("[", r"\[")):
        resolve_config(algo, source)


@pytest.mark.parametrize(
    ("name", "says"),
    [
        ("MountainCarContinuous-v0", "normalize is an rl-zoo3 setting this project does not take"),
        ("Nope-v0", "the file has no entry 'Nope-v0'"),
    ],
)
def test_a_published_entry_this_project_cannot_train_is_refused_by_name(name, says):
    with pytest.raises(ValueError, match=says):
        entry("ppo", name)
    with pytest.raises(ValueError, match="only MlpPolicy is taken"):
        entry("sac", "FetchReach-v1")
    with pytest.raises(ValueError, match="does not exist"):
        resolve_config("sac", "no/such/sac.yml:Pendulum-v1")


def test_the_pendulum_command_trains_on_rl_zoo3s_entry(tmp_path):
    """rl-zoo3's conventions from the command line: ``--env`` the env, ``--config`` its entry;
    the variant is named after the file and the entry, and its config is the entry's."""
    argv = ["--algo", "ppo", "--env", "Pendulum-v1", "--config", f"{DATA}/ppo.yml:Pendulum-v1",
            "--set", "n_steps=64", "--timesteps", "256", "--eval-episodes", "2", "--quiet",
            "--no-tensorboard", "--out", str(tmp_path)]  # fmt: skip
    assert train_main(argv) == 0
    (root,) = tmp_path.iterdir()
    assert root.name == "ppo-Pendulum-v1-ppo-Pendulum-v1-set-n_steps"
    (config_file,) = root.glob("*/seed_0/config.json")
    config = json.loads(config_file.read_text())["config"]
    assert (config["gamma"], config["use_sde"], config["n_envs"], config["n_steps"]) == (
        0.9, True, 4, 64)  # fmt: skip


def test_sb3s_agent_on_a_scheduled_entry_needs_the_schedule_over_its_budget(tmp_path, capsys):
    """SB3 schedules over its ``learn`` call (``--timesteps``): a horizon other than that would
    train SB3's agent on another schedule than ours, so it is refused before anything runs."""
    pytest.importorskip("stable_baselines3")
    argv = ["--algo", "ppo", "--config", f"{DATA}/ppo.yml:CartPole-v1", "--library", "sb3",
            "--timesteps", "1000", "--quiet", "--out", str(tmp_path)]  # fmt: skip
    with pytest.raises(SystemExit):
        train_main(argv)
    assert "schedule_timesteps=100,000, but SB3's schedules run over" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []
