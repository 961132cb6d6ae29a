"""``python -m algos.play``: a trained agent scored and on video, from a run folder or a
checkpoint, ours or SB3's (issue 52 item 1); the clip is read back and checked."""

import pytest
from PIL import Image

from algos.play import main
from algos.registry import ALGOS
from algos.train import main as train

TINY = {"ppo": ["--set", "n_steps=64", "--set", "batch_size=64"],
        "sac": ["--set", "learning_starts=64", "--set", "batch_size=32"],
        "td3": ["--set", "learning_starts=64", "--set", "batch_size=32"]}  # fmt: skip


def run_folder(tmp_path, algo, library="ours"):
    out = tmp_path / library
    assert train(["--algo", algo, "--config", "sb3", *TINY[algo], "--timesteps", "256",
                  "--checkpoints", "128,256", "--eval-targets", "50", "--out", str(out),
                  "--name", "x", "--library", library, "--no-tensorboard",
                  "--quiet"]) == 0  # fmt: skip
    (run,) = (out / "x").glob("*/seed_0")
    return run


def frames(path):
    with Image.open(path) as clip:
        return clip.n_frames, clip.size


@pytest.mark.parametrize("algo", sorted(ALGOS))
def test_a_run_folder_plays_from_its_last_checkpoint_into_a_clip(algo, tmp_path, capsys):
    run = run_folder(tmp_path, algo)
    assert main([str(run), "--targets", "100", "--episodes", "2"]) == 0
    out = capsys.readouterr().out
    assert f"{algo} from {run / 'checkpoints' / 'step_256.pt'}: success " in out
    n, size = frames(run / "clips" / "step_256.gif")
    assert 2 * 2 <= n <= 2 * 6 and size == (400, 400)  # a start and 1-5 steps per target


def test_sb3s_agent_and_one_checkpoint_file_play_too(tmp_path):
    pytest.importorskip("stable_baselines3")
    run = run_folder(tmp_path, "ppo", library="sb3")
    clip = tmp_path / "sb3.gif"
    assert main([str(run / "checkpoints" / "step_128.zip"), "--targets", "100",
                 "--episodes", "3", "--out", str(clip)]) == 0  # fmt: skip
    n, _ = frames(clip)
    assert 3 * 2 <= n <= 3 * 6


@pytest.mark.parametrize(("source", "said"), [("nope", "no such run folder or checkpoint"),
                                                ("empty", "no checkpoints/step_*.pt")])  # fmt: skip
def test_a_bad_source_is_one_line(source, said, tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    with pytest.raises(SystemExit) as exit_info:
        main([str(tmp_path / source)])
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and said in err and err.count("\n") == 1
