"""``glossplan serve`` refuses bad arguments and a data dir that another process uses, with
a one-line error and exit status 2."""

from __future__ import annotations

from app.cli import main
from app.store import Store


def test_same_port_for_ui_and_api_is_refused(tmp_path, capsys):
    assert main(["serve", "--port", "9000", "--api-port", "9000", "--data-dir", str(tmp_path)]) == 2
    assert "must differ" in capsys.readouterr().err


def test_port_out_of_range_is_refused(tmp_path, capsys):
    assert main(["serve", "--api-port", "70000", "--data-dir", str(tmp_path)]) == 2
    assert "0..65535" in capsys.readouterr().err


def test_bad_session_limits_are_refused(tmp_path, capsys):
    for args, words in (
        (["--session-idle", "0"], "--session-idle"),
        (["--session-idle", "nan"], "--session-idle"),
        (["--session-idle", "inf"], "--session-idle"),
        (["--max-sessions", "0"], "--max-sessions"),
    ):
        assert main(["serve", "--api-port", "0", "--data-dir", str(tmp_path), *args]) == 2
        err = capsys.readouterr().err
        assert words in err and "Traceback" not in err
    assert not (tmp_path / "glossplan.sqlite3").exists()  # refused before the store opened


def test_data_dir_in_use_is_refused(tmp_path, capsys):
    store = Store(tmp_path)
    try:
        assert main(["serve", "--api-port", "0", "--data-dir", str(tmp_path)]) == 2
        err = capsys.readouterr().err
        assert "in use" in err and "Traceback" not in err
    finally:
        store.close()


def test_a_data_dir_that_is_a_file_is_refused(tmp_path, capsys):
    """It said "[Errno 17] File exists"."""
    plan = tmp_path / "plan.json"
    plan.write_text("{}")
    assert main(["serve", "--api-port", "0", "--data-dir", str(plan)]) == 2
    assert "is a file, not a folder" in capsys.readouterr().err
    assert plan.read_text() == "{}"  # untouched
