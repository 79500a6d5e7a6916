"""A failed job says why over the API: the domain error's code (or ``invalid_input`` /
``internal_error``), its message in words and, for a bug, the exception's type; the same after
the server restarts on its data directory. A database of the version before those fields
gains them on open, its old jobs reading null."""

from __future__ import annotations

import sqlite3

import jsonschema
from test_api_client import Client, api_server, load_case

import sim.resection
from app.api import openapi
from app.store import DB_NAME, Store
from sim.resection.errors import DegenerateChainError

CASE = load_case("example_lateral_border.json")
PREOP = CASE["steps"][0]["inputs"]
CHAIN = CASE["steps"][1]["inputs"]["points_mm"]


def test_failed_jobs_carry_code_and_message_across_a_restart(tmp_path, monkeypatch):
    with api_server(tmp_path) as (url, manager):
        session_id, c = Client(url).new_session()
        assert c.run_step(session_id, "preop", PREOP)["status"] == "done"
        # the chain's points coincide: the resection code's own error
        r = c.post(f"/api/sessions/{session_id}/steps/delineation", {"points_mm": [CHAIN[0]] * 4})
        assert r.status == 422 and r.error_code == "invalid_input", r.body
        refused = r.json()["error"]["message"]

        def fails(*args, **kwargs):
            raise KeyError("border vertex 17")

        monkeypatch.setattr(sim.resection, "delineate", fails)
        r = c.post(f"/api/sessions/{session_id}/steps/delineation", {"points_mm": CHAIN})
        assert r.status == 500 and r.error_code == "internal", r.body
        assert "KeyError" in r.json()["error"]["message"]
        live = c.get(f"/api/sessions/{session_id}/jobs").json()["jobs"]
        schema = openapi(manager)["components"]["schemas"]["Job"]
    monkeypatch.undo()

    bad, broken = live[-2:]
    assert (bad["status"], bad["error_code"], bad["error_type"]) == (
        "failed",
        DegenerateChainError.code,
        None,
    )
    assert bad["error"] == refused and "on one line" in bad["error"]
    assert (broken["status"], broken["error_code"], broken["error_type"]) == (
        "failed",
        "internal_error",
        "KeyError",
    )
    assert broken["error"] == str(KeyError("border vertex 17"))
    for job in live:
        jsonschema.validate(job, schema)

    with api_server(tmp_path) as (url, _):
        c = Client(url, c.token)
        stored = c.get(f"/api/sessions/{session_id}/jobs").json()["jobs"]
        one = c.get(f"/api/sessions/{session_id}/jobs/{bad['job_id']}").json()
        state = c.get(f"/api/sessions/{session_id}").json()
    keys = ("job_id", "status", "message", "error", "error_code", "error_type")
    assert [{k: j[k] for k in keys} for j in stored] == [{k: j[k] for k in keys} for j in live]
    assert {k: one[k] for k in keys} == {k: bad[k] for k in keys}
    assert state["last_job"]["error_code"] == "internal_error"
    assert state["step_reached"] == "preop"


def test_a_database_of_the_older_version_gains_the_error_columns(tmp_path):
    conn = sqlite3.connect(tmp_path / DB_NAME)
    conn.executescript(
        """
        CREATE TABLE sessions (id TEXT PRIMARY KEY, token_sha256 TEXT NOT NULL,
                               created REAL NOT NULL);
        CREATE TABLE jobs (id TEXT PRIMARY KEY, session_id TEXT NOT NULL REFERENCES sessions(id),
                           kind TEXT NOT NULL, step TEXT, inputs TEXT NOT NULL,
                           status TEXT NOT NULL, message TEXT NOT NULL DEFAULT '', error TEXT,
                           created REAL NOT NULL, updated REAL NOT NULL);
        INSERT INTO sessions VALUES ('s', 'x', 1.0);
        INSERT INTO jobs VALUES ('j', 's', 'step', 'delineation', '{}', 'failed', 'failed',
                                 'internal error: KeyError(1)', 1.0, 2.0);
        """
    )
    conn.commit()
    conn.close()
    store = Store(tmp_path)
    try:
        (old,) = store.jobs("s")
        assert (old.status, old.error, old.error_code, old.error_type) == (
            "failed",
            "internal error: KeyError(1)",
            None,
            None,
        )
        store.update_job("j", "failed", "failed", "gone", "internal_error", "KeyError")
        (new,) = store.jobs("s")
        assert (new.error, new.error_code, new.error_type) == ("gone", "internal_error", "KeyError")
    finally:
        store.close()
    Store(tmp_path).close()  # opening it again adds nothing twice
