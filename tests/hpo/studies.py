"""What the study tests share: a tiny study's options, and running and loading one."""

import optuna

from hpo.run import main
from hpo.storage import open_storage

TINY = ["--timesteps", "1024", "--n-evaluations", "2", "--eval-targets", "200",
        "--n-startup-trials", "2", "--seeds", "0"]  # fmt: skip
"""A study of tiny trials: 1,024 env steps, 2 evaluations on 200 targets, seed 0."""


def run(tmp_path, *extra):
    return main(["--out", str(tmp_path), *TINY, *extra])


def load(tmp_path, name="kin-panda-ppo"):
    storage, _ = open_storage(None, tmp_path / name)
    return optuna.load_study(study_name=name, storage=storage)
