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


def run_folder(tmp_path, algo, library="ours", *extra):
    out = tmp_path / library
    assert train(["--algo", algo, "--config", "sb3", *TINY[algo], "--timesteps", "256",
                  "--checkpoints", "128,256", "--eval-targets", "50", "--out", str(out),
                  "--name", "x", "--library", library, "--no-tensorboard",
                  "--quiet", *extra]) == 0  # fmt: skip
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


@pytest.mark.parametrize("library", ["ours", "sb3"])
def test_train_video_records_a_clip_beside_each_checkpoints_evaluation(library, tmp_path):
    """``algos.train --video N``: a clip of N targets for every checkpoint evaluated, ours and
    SB3's agents alike; the clips are read back. A finished run rerun trains and records
    nothing again."""
    if library == "sb3":
        pytest.importorskip("stable_baselines3")
    run = run_folder(tmp_path, "ppo", library, "--video", "2")
    clips = sorted((run / "clips").glob("*.gif"))
    assert [p.name for p in clips] == ["step_128.gif", "step_256.gif"]
    for clip in clips:
        n, size = frames(clip)
        assert 2 * 2 <= n <= 2 * 6 and size == (400, 400)
    stamps = [p.stat().st_mtime_ns for p in clips]
    run_folder(tmp_path, "ppo", library, "--video", "2")
    assert [p.stat().st_mtime_ns for p in clips] == stamps


def test_a_negative_video_is_refused_in_one_line(tmp_path, capsys):
    with pytest.raises(SystemExit):
        train(["--algo", "ppo", "--video", "-1", "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert "--video=-1: must be >= 0 (0: no clips)" in err and not list(tmp_path.iterdir())
