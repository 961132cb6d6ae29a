"""Storage URLs: shown and recorded without their credentials; a SQLite folder made, a refused
one writes nothing."""

from pathlib import Path

import pytest

from hpo.run import main
from hpo.storage import (
    StudyError,
    open_storage,
    printable_url,
    redact_argv,
)
from tests.hpo.studies import TINY, run

ROOT = Path(__file__).resolve().parents[2]


def test_storage_urls_are_shown_and_recorded_without_their_password():
    url = "postgresql://kin:s3cret@db.example:5432/studies"
    assert printable_url(url) == "postgresql://kin:***@db.example:5432/studies"
    assert printable_url("postgresql://kin@db/studies") == "postgresql://kin@db/studies"
    assert printable_url("runs/hpo/x/journal.log") == "runs/hpo/x/journal.log"
    assert redact_argv(["--algo", "sac", "--storage", url, "--n-trials", "3"]) == [
        "--algo", "sac", "--storage", "postgresql://kin:***@db.example:5432/studies",
        "--n-trials", "3"]  # fmt: skip
    assert redact_argv([f"--storage={url}"]) == [
        "--storage=postgresql://kin:***@db.example:5432/studies"
    ]
    with pytest.raises(StudyError) as error:  # no driver or no server: masked in the message
        open_storage("postgresql+nodriver://kin:s3cret@127.0.0.1:1/x", Path("."))
    assert "s3cret" not in str(error.value) and "***" in str(error.value)


@pytest.mark.parametrize(
    "url",
    [
        "postgresql://kin@127.0.0.1:1/x?password=s3cret",  # libpq's and psycopg's own
        "postgresql://kin@127.0.0.1:1/x?sslmode=disable&sslpassword=s3cret",
        "postgresql+psycopg://kin@127.0.0.1:1/x?connect_timeout=1&any_future_token=s3cret",
        "postgresql://kin:s3cret@127.0.0.1:1/x?password=s3cret#s3cret",
    ],
)
def test_every_credential_a_url_carries_is_masked_everywhere(url, tmp_path, capsys, monkeypatch):
    """Issue 37.8: a password in the query string (or any parameter that is not a known
    setting) is masked on the console, in errors, and in the stored command."""
    shown = printable_url(url)
    assert "s3cret" not in shown and "***" in shown
    assert "sslmode=disable" in printable_url(url) or "sslmode" not in url  # settings shown
    assert "s3cret" not in " ".join(redact_argv(["--storage", url, f"--storage={url}"]))
    with pytest.raises(StudyError) as error:  # no server on port 1: the error names it masked
        open_storage(url, tmp_path)
    assert "s3cret" not in str(error.value)
    for argv, env in ((["--storage", url], None), ([], url)):  # the command line, or the env
        if env is None:
            monkeypatch.delenv("KIN_PANDA_STORAGE", raising=False)
        else:
            monkeypatch.setenv("KIN_PANDA_STORAGE", env)
        with pytest.raises(SystemExit):
            run(tmp_path, "--n-trials", "1", *argv)
        captured = capsys.readouterr()
        assert "s3cret" not in captured.out + captured.err


def test_a_sqlite_storage_gets_its_folder_and_a_refused_base_writes_nothing(tmp_path, capsys):
    db = tmp_path / "not" / "yet" / "studies.db"
    _, shown = open_storage(f"sqlite:///{db}", tmp_path)
    assert db.parent.is_dir() and shown == f"sqlite:///{db}"
    with pytest.raises(SystemExit) as exit_info:
        main(["--out", str(tmp_path / "runs"), "--base", "nope", *TINY, "--n-trials", "1"])
    assert exit_info.value.code == 2 and "unknown preset 'nope'" in capsys.readouterr().err
    assert not (tmp_path / "runs").exists()  # no journal file left behind
