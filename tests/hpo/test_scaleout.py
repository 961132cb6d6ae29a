"""Scale-out and faults: workers against PostgreSQL and the journal file, kills, Ctrl-C.

The PostgreSQL tests need a server: ``.ci/run`` starts one (``.ci/postgres.sh``) and sets
``KIN_PANDA_POSTGRES_URL`` and ``KIN_PANDA_REQUIRE_POSTGRES=1``, so CI never skips them; on a
machine without a server they are skipped with the reason printed.
"""

import json
import os
import signal
import socket
import subprocess
import sys
import time
import uuid
from pathlib import Path

import optuna
import pytest
from optuna.trial import TrialState

from hpo.storage import HeartbeatOptions, open_storage
from hpo.study import StudySettings, open_study
from hpo.workers import TrialSlots

ROOT = Path(__file__).resolve().parents[2]
TINY = ["--timesteps", "2048", "--n-evaluations", "2", "--eval-targets", "200",
        "--n-startup-trials", "2", "--seeds", "0", "--pruner", "none"]  # fmt: skip


@pytest.fixture
def postgres_url():
    url = os.environ.get("KIN_PANDA_POSTGRES_URL")
    if url is None:
        if os.environ.get("KIN_PANDA_REQUIRE_POSTGRES") == "1":
            pytest.fail("KIN_PANDA_REQUIRE_POSTGRES=1 but KIN_PANDA_POSTGRES_URL is not set")
        pytest.skip("no PostgreSQL server: set KIN_PANDA_POSTGRES_URL (.ci/postgres.sh start)")
    return url


def command(out, *extra):
    return [sys.executable, "-m", "hpo.run", *TINY, "--out", str(out), *extra]


def env():
    return {**os.environ, "PYTHONPATH": str(ROOT)}


def load(storage, folder, name):
    backend, _ = open_storage(storage, folder)
    return optuna.load_study(study_name=name, storage=backend)


def study_exists(storage, folder, name):
    if storage is None and not (folder / "journal.log").exists():
        return False
    backend, _ = open_storage(storage, folder)
    summaries = optuna.get_all_study_summaries(backend)
    return any(s.study_name == name and "settings" in s.user_attrs for s in summaries)


def check_total(study, total):
    """The total is reached, each finished trial once, and nothing is left running."""
    trials = study.get_trials()
    done = [t for t in trials if t.state in (TrialState.COMPLETE, TrialState.PRUNED)]
    assert len(done) == total
    assert not [t for t in trials if t.state in (TrialState.RUNNING, TrialState.WAITING)]
    assert len({t.number for t in trials}) == len(trials)
    return trials


def test_workers_on_postgres_reach_the_total(postgres_url, tmp_path):
    name = f"pg-{uuid.uuid4().hex[:8]}"
    argv = command(tmp_path, "--storage", postgres_url, "--study-name", name, "--n-trials", "6",
                   "--workers", "2")  # fmt: skip
    done = subprocess.run(argv, capture_output=True, text=True, env=env(), timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    trials = check_total(load(postgres_url, tmp_path / name, name), 6)
    assert len({t.user_attrs["worker"] for t in trials}) == 2
    assert f"optuna-dashboard {postgres_url}" in done.stdout


@pytest.mark.parametrize("where", ["user:password@", "?password="])
def test_a_password_is_never_printed_recorded_or_passed_on_the_command_line(
    where, postgres_url, tmp_path
):
    """A study on a password-protected role: the URL is given through $KIN_PANDA_STORAGE (as
    the scale-out recipe does) and, once, with --storage; the password is in no console line,
    no output file and no stored attribute (the server here trusts loopback, so the password
    is carried through every layer without being checked)."""
    import sqlalchemy
    from sqlalchemy.engine import make_url

    password, role = f"pw-{uuid.uuid4().hex}", f"kp_{uuid.uuid4().hex[:8]}"
    admin = sqlalchemy.create_engine(postgres_url, isolation_level="AUTOCOMMIT")
    with admin.connect() as connection:
        connection.execute(sqlalchemy.text(f"CREATE ROLE {role} LOGIN PASSWORD '{password}'"))
        for grant in (
            "SCHEMA public",
            "ALL TABLES IN SCHEMA public",
            "ALL SEQUENCES IN SCHEMA public",
        ):  # Optuna's tables may exist already
            connection.execute(sqlalchemy.text(f"GRANT ALL ON {grant} TO {role}"))
    admin.dispose()
    if where == "user:password@":
        url = make_url(postgres_url).set(username=role, password=password)
        secret_url = url.render_as_string(hide_password=False)
    else:  # libpq's and psycopg's query parameter (issue 37.8)
        url = make_url(postgres_url).set(username=role, password=None)
        url = url.update_query_dict({"password": password})
        secret_url = url.render_as_string(hide_password=False)
    assert password in secret_url
    name = f"pw-{uuid.uuid4().hex[:8]}"
    from_env = subprocess.run(
        command(tmp_path, "--study-name", name, "--n-trials", "2", "--workers", "2"),
        capture_output=True, text=True, env={**env(), "KIN_PANDA_STORAGE": secret_url},
        timeout=600,
    )  # fmt: skip
    assert from_env.returncode == 0, from_env.stderr[-2000:]
    assert "***" in from_env.stdout and 'optuna-dashboard "$KIN_PANDA_STORAGE"' in from_env.stdout
    on_command_line = subprocess.run(
        command(tmp_path, "--storage", secret_url, "--study-name", name, "--n-trials", "3",
                "--workers", "1"),
        capture_output=True, text=True, env=env(), timeout=600,
    )  # fmt: skip
    assert on_command_line.returncode == 0, on_command_line.stderr[-2000:]
    for done in (from_env, on_command_line):
        assert password not in done.stdout and password not in done.stderr
    for path in (tmp_path / name).rglob("*"):
        if path.is_file():
            assert password.encode() not in path.read_bytes(), path
    study = load(secret_url, tmp_path / name, name)
    assert len(study.trials) == 3
    stored = json.dumps(
        [study.user_attrs, [(t.user_attrs, t.system_attrs) for t in study.trials]], default=str
    )
    assert password not in stored


def test_workers_started_at_once_create_the_study_once(postgres_url, tmp_path):
    name = f"pg-{uuid.uuid4().hex[:8]}"
    argv = command(tmp_path, "--storage", postgres_url, "--study-name", name, "--n-trials", "4",
                   "--workers", "1")  # fmt: skip
    processes = [subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                  text=True, env=env()) for _ in range(3)]  # fmt: skip
    for process in processes:
        _, err = process.communicate(timeout=600)
        assert process.returncode == 0, err[-2000:]
    backend, _ = open_storage(postgres_url, tmp_path)
    assert [s.study_name for s in optuna.get_all_study_summaries(backend)].count(name) == 1
    check_total(load(postgres_url, tmp_path / name, name), 4)


@pytest.mark.parametrize("kind", ["journal", "postgres"])
@pytest.mark.slow
def test_sigkill_of_a_worker_mid_trial(kind, tmp_path, request):
    """Two commands share one study; one is killed with SIGKILL inside a trial. The other
    fails the dead worker's trial, runs its slot again and reaches the total."""
    if kind == "postgres":
        storage = request.getfixturevalue("postgres_url")
        name = f"pg-{uuid.uuid4().hex[:8]}"
        extra = ["--storage", storage, "--study-name", name]
    else:
        storage, name, extra = None, "kin-panda-ppo", []
    folder = tmp_path / name
    argv = command(tmp_path, *extra, "--n-trials", "10", "--workers", "1")
    survivor = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                text=True, env=env())  # fmt: skip
    deadline = time.monotonic() + 120
    while not study_exists(storage, folder, name):  # the survivor creates it
        assert time.monotonic() < deadline and survivor.poll() is None
        time.sleep(0.1)
    victim = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                              env=env())  # fmt: skip
    owner = f"{socket.gethostname()}:{victim.pid}"
    killed = None
    while killed is None:
        assert time.monotonic() < deadline, "the victim never started a trial"
        assert victim.poll() is None, "the victim ended before it started a trial"
        for t in load(storage, folder, name).get_trials(states=(TrialState.RUNNING,)):
            if t.user_attrs.get("worker") == owner:
                victim.send_signal(signal.SIGKILL)
                killed = t.number
        time.sleep(0.05)
    victim.wait(timeout=60)
    _, err = survivor.communicate(timeout=600)
    assert survivor.returncode == 0, err[-2000:]
    trials = check_total(load(storage, folder, name), 10)
    dead = trials[killed]
    assert dead.state == TrialState.FAIL
    study = load(storage, folder, name)
    assert "died" in study.user_attrs["dead_worker_trials"][str(killed)]


@pytest.mark.slow
def test_ctrl_c_keeps_finished_trials_and_the_rerun_resumes(tmp_path):
    # More trials than can finish before the Ctrl-C lands, however slowly this test polls on a
    # loaded machine (with 5, all had finished once before the signal: exit 0, not 130).
    argv = command(tmp_path, "--n-trials", "40", "--workers", "2")
    process = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                               text=True, env=env())  # fmt: skip
    folder = tmp_path / "kin-panda-ppo"
    deadline = time.monotonic() + 300
    while True:
        assert time.monotonic() < deadline, "no trial finished"
        if study_exists(None, folder, "kin-panda-ppo"):  # the file comes before the study
            study = load(None, folder, "kin-panda-ppo")
            if study.get_trials(states=(TrialState.COMPLETE,)):
                break
        time.sleep(0.2)
    process.send_signal(signal.SIGINT)
    _, err = process.communicate(timeout=120)
    assert process.returncode == 130, err[-2000:]
    assert "rerun the same command to resume" in err
    study = load(None, folder, "kin-panda-ppo")
    kept = {t.number: t.value for t in study.get_trials(states=(TrialState.COMPLETE,))}
    assert kept and not study.get_trials(states=(TrialState.RUNNING,))
    total = max(5, len(kept) + 2)  # the rerun resumes to a total it can reach quickly
    rerun_argv = command(tmp_path, "--n-trials", str(total), "--workers", "2")
    rerun = subprocess.run(rerun_argv, capture_output=True, text=True, env=env(), timeout=600)
    assert rerun.returncode == 0, rerun.stderr[-2000:]
    trials = check_total(load(None, folder, "kin-panda-ppo"), total)
    assert {n: trials[n].value for n in kept} == kept  # finished trials kept as they were


@pytest.mark.filterwarnings("ignore:Heartbeat of storage:UserWarning")  # the test asks by hand
def test_a_silent_worker_on_another_machine_is_failed_by_the_heartbeat(postgres_url, tmp_path):
    name = f"pg-{uuid.uuid4().hex[:8]}"
    beat = HeartbeatOptions(interval=1, grace=2, retry=1)
    storage, _ = open_storage(postgres_url, tmp_path, beat)
    settings = StudySettings(timesteps=256, n_evaluations=1, eval_targets=50, seeds=(0,))
    study = open_study(storage, name, settings, {})
    orphan = study.ask({"gamma": optuna.distributions.FloatDistribution(0.95, 0.999)})
    orphan.set_user_attr("worker", "another-machine:1234")  # the pid check cannot see it
    storage.record_heartbeat(orphan._trial_id)
    time.sleep(3.5)
    slots = TrialSlots(study, 5, tmp_path / "lock")
    trial = slots.next()
    assert study.trials[orphan.number].state == TrialState.FAIL
    retried = study.get_trials(states=(TrialState.WAITING, TrialState.RUNNING))
    assert any(t.system_attrs.get("fixed_params", {}).get("gamma") == orphan.params["gamma"]
               and t.user_attrs["requeued_from"] == orphan.number for t in retried)  # fmt: skip
    reason = study.user_attrs["dead_worker_trials"][str(orphan.number)]
    assert reason == "worker another-machine:1234 stopped beating (stale heartbeat)"
    assert trial is not None


@pytest.mark.parametrize(
    ("url", "message"),
    [
        ("postgresql://postgres@127.0.0.1:1/none", "cannot be opened"),
        ("mysql://u@127.0.0.1/x", "needs a database driver"),
        ("sqlite:///{tmp}/a_file/x.db", "cannot be opened"),  # its folder cannot be made
        ("notaurl", "neither a URL"),
    ],
)
def test_a_storage_that_cannot_be_opened_is_one_clear_error(url, message, tmp_path, capsys):
    from hpo.run import main

    out = tmp_path / "out"
    (tmp_path / "a_file").write_text("not a folder")
    with pytest.raises(SystemExit) as exit_info:
        main(["--storage", url.format(tmp=tmp_path), "--out", str(out), *TINY])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
    assert not out.exists()
    json.dumps(err)  # one plain message


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--no-such-flag"], "unrecognized arguments: --no-such-flag"),
        (["--timesteps", "lots"], "--timesteps 'lots' is not an integer"),
        (["--workers", "0"], "--workers=0: must be >= 1"),
        (["--timesteps", "4", "--n-evaluations", "5"], "n_evaluations=5: must be in 1..timesteps"),
        (
            ["--heartbeat-interval", "60", "--grace-period", "30"],
            "need interval >= 1, grace > interval",
        ),
        (["--algo", "dqn"], "invalid choice: 'dqn'"),
    ],
)
def test_bad_command_lines_are_one_clear_error(args, message, tmp_path, capsys):
    from hpo.run import main

    with pytest.raises(SystemExit) as exit_info:
        main(["--out", str(tmp_path), *args])
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().err
    assert not any(tmp_path.iterdir())
