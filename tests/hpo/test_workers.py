"""The worker loop: Ctrl-C, dead and stale workers, the time budget, the total over workers,
and what a diverged or failing trial leaves."""

import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import optuna
import pytest
from optuna.trial import TrialState

import hpo.sitting
from algos.core.agent import NonFiniteError
from hpo.sitting import SittingRecord, parse_hours
from hpo.storage import (
    open_storage,
)
from hpo.study import (
    StudySettings,
    ensure_baseline,
    open_study,
    requeue,
    sampler_seed,
)
from hpo.workers import (
    INTERRUPTED,
    OUT_OF_TIME,
    SITTING_KEY,
    TooManyFailures,
    TrialSlots,
    counted_trials,
    run_worker,
    sittings,
    spent_wall_s,
)
from tests.hpo.studies import TINY, load, run

ROOT = Path(__file__).resolve().parents[2]


def test_a_sigint_in_the_held_block_is_raised_once_the_block_ends():
    """What a stopped trial's record is written under: a SIGINT that arrives (or whose handler
    runs) inside ``sigint_held`` does not cut the block short; it is raised after it."""
    import signal

    from algos.runs.processes import sigint_held

    written = []
    with pytest.raises(KeyboardInterrupt), sigint_held():
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.05)  # Python runs the handler here, between bytecodes
        written.append("FAIL")
        written.append("requeued")
    assert written == ["FAIL", "requeued"]
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


@pytest.mark.slow
def test_ctrl_c_of_two_workers_loses_no_trial(tmp_path):
    """Issue 37.9: Ctrl-C (SIGINT to the whole process group, as a terminal sends it) while
    two workers run trials. Every stopped trial ends FAIL with its reason, its config is
    enqueued again and runs first in the rerun, which completes the study's count."""
    import signal

    command = [sys.executable, "-m", "hpo.run", "--out", str(tmp_path), "--timesteps", "8192",
               "--n-evaluations", "2", "--eval-targets", "200", "--n-startup-trials", "2",
               "--seeds", "0", "--n-trials", "6", "--workers", "2"]  # fmt: skip
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                               start_new_session=True)  # fmt: skip
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and process.poll() is None:
        time.sleep(0.5)
        try:
            running = load(tmp_path).get_trials(states=(TrialState.RUNNING,))
        except KeyError:  # the study is not made yet
            continue
        if len(running) == 2:
            break
    time.sleep(1.0)
    os.killpg(process.pid, signal.SIGINT)
    assert process.wait(timeout=300) == 130
    trials = load(tmp_path).get_trials()
    stopped = [t for t in trials if t.state in (TrialState.FAIL, TrialState.RUNNING)]
    assert len(stopped) == 2, [(t.number, t.state) for t in trials]
    # A worker stopped mid-trial records it (FAIL, the reason, its config enqueued); one
    # stopped before it could (as it created the trial) leaves it running, to be reaped.
    rerun = subprocess.run(command, capture_output=True, text=True, timeout=600)
    assert rerun.returncode == 0, rerun.stderr[-2000:]
    after = {t.number: t for t in load(tmp_path).get_trials()}
    for t in stopped:
        assert after[t.number].state == TrialState.FAIL
        assert after[t.number].user_attrs.get("fail_reason"), t.number
    counted = [t for t in after.values() if t.state in (TrialState.COMPLETE, TrialState.PRUNED)]
    assert len(counted) == 6
    ran_again = {t.user_attrs.get("requeued_from") for t in counted}
    assert {t.number for t in stopped} <= ran_again  # each stopped config ran to the end


def test_a_dead_workers_trial_is_failed_with_its_reason_and_its_config_runs_again(tmp_path):
    """A trial left running by a worker that died before it could say so (SIGKILL, or Ctrl-C
    while it was being created) is failed with the reason on its own record and requeued."""
    from hpo.workers import reap_dead_workers

    study = optuna.create_study(storage=open_storage(None, tmp_path)[0], study_name="s")
    trial = study.ask({"x": optuna.distributions.FloatDistribution(0, 1)})
    trial.set_user_attr("worker", f"{socket.gethostname()}:{2**22 + 12345}")  # no such pid
    assert reap_dead_workers(study) == [trial.number]
    (failed,) = study.get_trials(states=(TrialState.FAIL,))
    assert "died" in failed.user_attrs["fail_reason"]
    (waiting,) = study.get_trials(states=(TrialState.WAITING,))
    assert waiting.user_attrs["requeued_from"] == trial.number
    assert waiting.system_attrs["fixed_params"] == failed.params


@pytest.mark.slow
def test_rerun_resumes_to_the_new_total_and_same_seed_same_study(tmp_path):
    RANDOM = ["--n-startup-trials", "10"]  # every trial drawn by the seeded random sampler
    run(tmp_path / "a", "--n-trials", "3", "--workers", "1", *RANDOM)
    first = [(t.params, t.value) for t in load(tmp_path / "a").get_trials()]
    run(tmp_path / "a", "--n-trials", "5", "--workers", "1", *RANDOM)
    held = sittings(load(tmp_path / "a"))  # each command's wall time
    assert len(held) == 2 and all(s["wall_s"] > 0 and not s["interrupted"] for s in held)
    assert all(s["ended"] for s in held)
    assert "over 2 sitting(s)" in (tmp_path / "a" / "kin-panda-ppo" / "summary.md").read_text()
    after = load(tmp_path / "a").get_trials()
    assert len(after) == 5 and [(t.params, t.value) for t in after[:3]] == first
    # the second sitting's sampler is seeded apart from the first's: no config drawn twice
    assert len({json.dumps(t.params, sort_keys=True) for t in after}) == 5
    run(tmp_path / "b", "--n-trials", "3", "--workers", "1", *RANDOM)
    assert [(t.params, t.value) for t in load(tmp_path / "b").get_trials()] == first


def test_time_budgets_are_parsed_with_their_unit_and_bad_ones_named():
    assert parse_hours("4") == parse_hours("4h") == parse_hours("240m") == 4.0
    assert parse_hours("none") is None and parse_hours("0") is None
    for bad in ("-1", "nan", "4d", "", "inf"):
        with pytest.raises(ValueError, match="--time-budget"):
            parse_hours(bad)


@pytest.mark.slow
def test_the_time_budget_stops_the_study_and_a_larger_one_resumes_it(tmp_path, capsys):
    # two workers (the spawned one has its own timer), trials far longer than a 3.6-second
    # budget (about 15 s each): stopped at the budget, not run to their end
    long = ["--timesteps", "60000", "--n-trials", "3", "--workers", "2"]
    start = time.perf_counter()
    assert run(tmp_path, *long, "--time-budget", "0.001h") == 0
    assert time.perf_counter() - start < 60
    study = load(tmp_path)
    stopped = [t for t in study.trials if t.user_attrs.get("fail_reason") == OUT_OF_TIME]
    assert 1 <= len(stopped) <= 2 and all(t.state == TrialState.FAIL for t in stopped)
    queued = [t for t in study.trials if t.state == TrialState.WAITING]
    assert len(study.trials) == len(stopped) + len(queued)  # no other trial started
    # every stopped config is queued again, the baseline keeping its mark (so the next
    # sitting's ensure_baseline finds it waiting and queues no second copy); in the order the
    # two workers stopped, which under load need not be the trials' own
    queued.sort(key=lambda t: t.user_attrs["requeued_from"])
    assert [t.system_attrs["fixed_params"] for t in queued] == [t.params for t in stopped]
    assert [t.user_attrs["requeued_from"] for t in queued] == [t.number for t in stopped]
    baselines = [t.user_attrs.get("baseline", False) for t in stopped]
    assert [t.user_attrs.get("baseline", False) for t in queued] == baselines
    (sitting,) = sittings(study)
    assert sitting["out_of_time"] and sitting["wall_s"] < 60
    assert "time budget (3.6 s over every sitting) is spent" in capsys.readouterr().err
    summary = (tmp_path / "kin-panda-ppo" / "summary.md").read_text()
    assert "Time budget 3.6 s: spent, the study stopped there." in summary
    assert f"{len(stopped)} of the failed were stopped by Ctrl-C, the time budget" in summary
    # spent: a rerun trains nothing and says so
    assert run(tmp_path, *long, "--time-budget", "0.001h") == 0
    trials = load(tmp_path).trials
    ran = [t for t in trials if t.state != TrialState.WAITING]
    assert len(ran) == len(stopped)
    queue = [t for t in trials if t.state == TrialState.WAITING]  # with the baseline now
    assert any(t.user_attrs.get("baseline") for t in queue)
    assert "of its 3.6 s budget spent" in capsys.readouterr().out
    # a larger budget (8 s more than the first sitting took: its wall time includes the spawned
    # worker's start, which can outlast the budget): the queued configs run first, stopped at
    # the new budget; those do not count towards the failure limit (3)
    more = (sitting["wall_s"] + 8) / 3600
    assert run(tmp_path, *long, "--time-budget", f"{more}h") == 0
    trials = load(tmp_path).trials
    again = [t for t in trials if t.number >= len(stopped) and t.state != TrialState.WAITING]
    assert again and again[0].number == queue[0].number  # the queue's head ran first
    assert all(t.user_attrs.get("fail_reason") == OUT_OF_TIME for t in again)
    assert len(sittings(load(tmp_path))) == 2


def sitting(started: str, wall_s: float) -> dict:
    return {"started": started, "wall_s": wall_s}


def test_the_studys_wall_time_is_the_union_of_its_sittings():
    """Issue 50 item 2: two sittings at once were summed (65 s for 42 s of real time)."""
    study = optuna.create_study()
    study.set_user_attr("sittings", [sitting("2026-12-23T10:00:00+00:00", 30.0)])  # a legacy list
    study.set_user_attr(f"{SITTING_KEY}a", sitting("2026-12-23T10:00:10.000+00:00", 30.0))
    study.set_user_attr(f"{SITTING_KEY}b", sitting("2026-12-23T11:00:00.000+00:00", 5.0))
    assert [s["wall_s"] for s in sittings(study)] == [30.0, 30.0, 5.0]
    assert spent_wall_s(study) == pytest.approx(40.0 + 5.0)


def test_a_sitting_is_on_record_from_its_start_and_a_killed_one_keeps_its_time(monkeypatch):
    monkeypatch.setattr(hpo.sitting, "HEARTBEAT_S", 0.05)
    study = optuna.create_study()
    record = SittingRecord(study, workers=1, time_budget_h=0.01)
    (on_record,) = sittings(study)
    assert on_record["wall_s"] < 1 and not on_record["ended"]
    time.sleep(0.3)
    record._stop.set()  # killed: no last record, only the heartbeats
    record._beat.join()
    (killed,) = sittings(study)
    assert 0.2 <= killed["wall_s"] < 1 and not killed["ended"]
    assert spent_wall_s(study) == pytest.approx(killed["wall_s"], abs=0.01)


def _heartbeat_written(folder: Path) -> bool:
    """Whether the study in ``folder`` holds a sitting past its first heartbeat."""
    if not (folder / "kin-panda-ppo" / "journal.log").exists():
        return False
    try:
        study = load(folder)
    except KeyError:  # the journal is there, the study not yet
        return False
    return any(s["wall_s"] >= hpo.sitting.HEARTBEAT_S for s in sittings(study))


@pytest.mark.slow
def test_a_sigkilled_sitting_counts_towards_the_time_budget(tmp_path):
    """Issue 50 item 2: ``--time-budget 1m``, SIGKILL at 45 s, and the rerun said "0 s of its 1
    min budget spent" and trained 60 s more."""
    command = [sys.executable, "-m", "hpo.run", "--out", str(tmp_path), *TINY, "--timesteps",
               "60000", "--n-trials", "3", "--workers", "1", "--time-budget", "1m"]  # fmt: skip
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    beaten = time.monotonic() + 240  # start-up under a loaded CI takes a while: wait for a beat
    while not _heartbeat_written(tmp_path) and time.monotonic() < beaten and process.poll() is None:
        time.sleep(1)
    process.send_signal(signal.SIGKILL)
    process.wait()
    (killed,) = sittings(load(tmp_path))
    assert killed["wall_s"] >= hpo.sitting.HEARTBEAT_S and not killed["ended"]
    rerun = subprocess.run([*command, "--time-budget", "0.1m"], capture_output=True, text=True,
                           timeout=120)  # fmt: skip
    assert rerun.returncode == 0, rerun.stderr
    spent = re.search(r"; ([\d.]+) s of its 6 s budget spent", rerun.stdout)
    assert spent and float(spent.group(1)) >= hpo.sitting.HEARTBEAT_S, rerun.stdout
    assert "time budget (6 s over every sitting) is spent" in rerun.stderr
    assert len(sittings(load(tmp_path))) == 1  # spent: no second sitting ran


def test_the_time_budget_stops_a_trial_run_outside_the_main_thread(tmp_path):
    """The budget stops a trial cooperatively, at the agents' next callback, so a worker in a
    thread (where no signal is delivered) stops at the deadline too, its config queued again."""
    settings = StudySettings(timesteps=200_000, n_evaluations=1, eval_targets=100)
    storage, _ = open_storage(None, tmp_path)
    study = open_study(storage, "s", settings, {})
    ran: list[int] = []
    start = time.perf_counter()
    deadline = time.time() + 2

    def work() -> None:
        ran.append(run_worker(study, settings, 2, tmp_path / "lock", deadline=deadline))

    worker = threading.Thread(target=work)
    worker.start()
    worker.join(timeout=120)
    assert not worker.is_alive() and ran == [0]  # stopped, not counted as run
    assert time.perf_counter() - start < 30  # 200K PPO steps take over a minute here
    (stopped, queued) = study.get_trials()
    assert stopped.state == TrialState.FAIL and stopped.user_attrs["fail_reason"] == OUT_OF_TIME
    assert queued.state == TrialState.WAITING and queued.user_attrs["requeued_from"] == 0


def test_a_resumed_sittings_samplers_are_seeded_apart_from_every_earlier_one():
    settings = StudySettings(sampler_seed=7)
    assert [sampler_seed(settings, w) for w in (0, 1)] == [7, 8]  # a new study: as before
    resumed = {sampler_seed(settings, w, stored) for w in (0, 1) for stored in (6, 8, 40)}
    assert len(resumed) == 6 and not resumed & {7, 8}
    assert sampler_seed(settings, 1, 6) == sampler_seed(StudySettings(sampler_seed=7), 1, 6)


@pytest.mark.slow
def test_two_workers_reach_the_total_with_no_trial_lost_or_run_twice(tmp_path, capfd):
    # trials long enough that the spawned worker is up before the first one has taken them all
    assert run(tmp_path, "--n-trials", "6", "--workers", "2", "--pruner", "none",
               "--timesteps", "4096", "--quiet") == 0  # fmt: skip
    printed = capfd.readouterr()  # --quiet: no progress bar, in either worker (a notebook's page)
    assert printed.err == "" and "| **score (success)** |" in printed.out
    trials = load(tmp_path).get_trials()
    assert len(trials) == 6
    assert all(t.state == TrialState.COMPLETE for t in trials)
    assert sorted(t.number for t in trials) == list(range(6))
    assert len({json.dumps(t.params, sort_keys=True) for t in trials}) == 6
    assert len({t.user_attrs["worker"] for t in trials}) == 2  # both workers took trials


def test_a_diverging_trial_is_pruned_with_its_reason_and_the_study_completes(tmp_path, monkeypatch):
    settings = StudySettings(timesteps=512, n_evaluations=1, eval_targets=100)
    storage, _ = open_storage(None, tmp_path)
    study = open_study(storage, "s", settings, {})
    real = __import__("hpo.trial", fromlist=["objective"]).objective

    def objective(trial, settings, *resume):
        if trial.number == 1:
            raise NonFiniteError("policy loss", 3)
        return real(trial, settings, *resume)

    monkeypatch.setattr("hpo.workers.objective", objective)
    assert run_worker(study, settings, 3, tmp_path / "lock") == 3  # it holds its slot
    states = [t.state for t in study.get_trials()]
    assert states == [TrialState.COMPLETE, TrialState.PRUNED, TrialState.COMPLETE]
    reason = study.trials[1].user_attrs["pruned_reason"]
    assert reason.startswith("diverged: ") and "non-finite policy loss" in reason


def test_a_study_whose_every_trial_fails_stops(tmp_path, monkeypatch):
    settings = StudySettings(timesteps=512, n_evaluations=1, eval_targets=100)
    storage, _ = open_storage(None, tmp_path)
    study = open_study(storage, "s", settings, {})

    def objective(trial, settings, *resume):
        raise RuntimeError("a bug, not a config")

    monkeypatch.setattr("hpo.workers.objective", objective)
    with pytest.raises(TooManyFailures, match="3 trials failed"):
        run_worker(study, settings, 3, tmp_path / "lock")
    assert len(study.trials) == 3 and "a bug" in study.trials[0].user_attrs["fail_reason"]


def test_a_stale_trial_is_run_again_by_requeue_up_to_its_retries():
    """The database heartbeat's stale-trial callback is the study's one re-run mechanism
    (``requeue``): the reason on the study's record, the config enqueued again with a link to
    the stopped trial and none of its attributes, up to ``--retry-stale`` times in a row."""
    from hpo.study import StaleTrialRequeue

    study = optuna.create_study()
    first = study.ask({"gamma": optuna.distributions.FloatDistribution(0.9, 0.999)})
    first.set_user_attr("worker", "elsewhere:1")
    study.tell(first, state=TrialState.FAIL)
    retry = StaleTrialRequeue(max_retry=1)
    retry(study, study.trials[0])
    waiting = study.get_trials(states=(TrialState.WAITING,))
    assert len(waiting) == 1
    assert waiting[0].user_attrs == {"requeued_from": 0, "stale_retries": 1}
    assert waiting[0].system_attrs["fixed_params"] == study.trials[0].params
    again = study.ask()
    assert again.suggest_float("gamma", 0.9, 0.999) == study.trials[0].params["gamma"]
    study.tell(again, state=TrialState.FAIL)
    retry(study, study.trials[again.number])  # stale again: its one retry is spent
    assert not study.get_trials(states=(TrialState.WAITING,))
    assert sorted(study.user_attrs["dead_worker_trials"]) == ["0", str(again.number)]
    StaleTrialRequeue(max_retry=0)(study, study.trials[0])
    assert not study.get_trials(states=(TrialState.WAITING,))


def test_a_dead_workers_trial_is_failed_and_its_slot_run_again(tmp_path):
    settings = StudySettings(timesteps=512, n_evaluations=1, eval_targets=100)
    storage, _ = open_storage(None, tmp_path)
    study = open_study(storage, "s", settings, {})
    dead = subprocess.Popen(["true"])
    dead.wait()
    orphan = study.ask()
    orphan.set_user_attr("worker", f"{socket.gethostname()}:{dead.pid}")
    assert counted_trials(study) == 1
    slots = TrialSlots(study, 2, tmp_path / "lock")
    trial = slots.next()
    assert study.trials[0].state == TrialState.FAIL
    assert "died" in study.user_attrs["dead_worker_trials"]["0"]
    assert trial is not None and counted_trials(study) == 1  # the orphan no longer counts


def test_a_trial_stopped_from_outside_runs_again_before_the_configs_queued_after_it(tmp_path):
    """Issue 50 item 4: Ctrl-C during the baseline, and the rerun ran the enqueued batched-16
    first; the halving pruner then pruned the requeued baseline against it."""
    settings = StudySettings(timesteps=512, n_evaluations=1, eval_targets=100, enqueue=("sb3",))
    storage, _ = open_storage(None, tmp_path)
    study = open_study(storage, "s", settings, {})
    ensure_baseline(study, settings)  # the baseline (0), then the enqueued config (1)
    slots = TrialSlots(study, 3, tmp_path / "lock")
    baseline = slots.next()
    assert baseline.number == 0 and study.trials[0].user_attrs["baseline"]
    baseline.set_user_attr("fail_reason", "interrupted (Ctrl-C)")
    study.tell(baseline, state=TrialState.FAIL)
    requeue(study, study.trials[0])  # as run_worker does on Ctrl-C: trial 2, waiting
    again = slots.next()
    assert again.number == 2 and study.trials[2].user_attrs["requeued_from"] == 0
    assert study.trials[2].user_attrs["baseline"] and again.params == baseline.params
    assert slots.next().number == 1  # then the queue as it was


def test_a_ctrl_c_inside_the_ask_ends_the_trial_stopped_and_queued_again(tmp_path, monkeypatch):
    """CI saw a Ctrl-C land inside Optuna's journal lock release while a worker asked for a
    trial: FileNotFoundError (exit 1, not 130). Held back, it is raised once the asked trial is
    on record as stopped, its config queued again, and the journal's lock file is gone."""
    import signal

    settings = StudySettings(timesteps=512, n_evaluations=1, eval_targets=100)
    storage, _ = open_storage(None, tmp_path)
    study = open_study(storage, "s", settings, {})
    backend = storage._backend
    real = type(backend)._append

    def append(self, text):  # the signal arrives while the record is written, under the lock
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.01)
        real(self, text)

    monkeypatch.setattr(type(backend), "_append", append)
    with pytest.raises(KeyboardInterrupt):
        run_worker(study, settings, 1, tmp_path / "lock")
    monkeypatch.undo()
    (stopped, queued) = study.get_trials()
    assert stopped.state == TrialState.FAIL and stopped.user_attrs["fail_reason"] == INTERRUPTED
    assert queued.state == TrialState.WAITING and queued.user_attrs["requeued_from"] == 0
    assert not Path(backend._lock._lock_file).exists() and not (tmp_path / "lock").exists()
    assert not list(tmp_path.glob("*.rename"))
