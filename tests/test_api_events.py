"""Server-sent events: a session stream reports a heavy step's progress from queued to done,
then the new plan; a job stream ends with its job; cancel stops a job without changing the
plan."""

from __future__ import annotations

import http.client
import json

from test_api_client import Client, load_case, server  # noqa: F401 -- fixture

CASE = load_case("example_lateral_border.json")


def open_stream(c: Client, path: str) -> tuple[http.client.HTTPConnection, object]:
    conn = http.client.HTTPConnection(c.host, c.port, timeout=60)
    conn.request("GET", path, headers={"Authorization": f"Bearer {c.token}"})
    r = conn.getresponse()
    assert r.status == 200
    assert r.getheader("Content-Type") == "text/event-stream"
    return conn, r


def events(response):
    """Parsed events (dicts) of an SSE response, as they arrive."""
    fields: dict = {}
    for raw in response:
        line = raw.decode().rstrip("\r\n")
        if line.startswith(":"):
            continue
        if not line:
            if fields:
                yield {"event": fields["event"], **json.loads(fields["data"])}
            fields = {}
            continue
        key, _, value = line.partition(": ")
        fields[key] = value


def prepared(url: str) -> tuple[str, Client]:
    session_id, c = Client(url).new_session()
    for step in CASE["steps"][:3]:
        assert c.run_step(session_id, step["step"], step["inputs"])["status"] == "done"
    return session_id, c


def test_session_stream_follows_a_heavy_step(server):  # noqa: F811
    url, _ = server
    session_id, c = prepared(url)
    conn, response = open_stream(c, f"/api/sessions/{session_id}/events")
    stream = events(response)
    first = next(stream)
    assert first["event"] == "state" and first["state"]["step_reached"] == "resection_volume"
    r = c.post(f"/api/sessions/{session_id}/steps/resection", {})
    assert r.status == 202
    job_id = r.json()["job"]["job_id"]
    statuses, progress = [], []
    for event in stream:
        if event["event"] == "job":
            assert event["type"] == "job" and event["job"]["job_id"] == job_id
            statuses.append(event["job"]["status"])
            progress.append(event["job"]["progress"])
        if event["event"] == "plan":
            assert event["state"]["step_reached"] == "resection"
            break
    conn.close()
    assert statuses[0] == "running" and statuses[-1] == "done"
    assert set(statuses) <= {"running", "done"}
    assert progress == sorted(progress) and progress[-1] == 1.0


def test_job_stream_ends_with_the_job(server):  # noqa: F811
    url, _ = server
    session_id, c = prepared(url)
    r = c.post(f"/api/sessions/{session_id}/steps/resection", {})
    job_id = r.json()["job"]["job_id"]
    conn, response = open_stream(c, f"/api/sessions/{session_id}/jobs/{job_id}/events")
    got = list(events(response))  # ends when the job does
    conn.close()
    assert got and all(e["event"] == "job" for e in got)
    assert got[-1]["job"]["status"] == "done"
    # a finished job's stream holds just its final state
    conn, response = open_stream(c, f"/api/sessions/{session_id}/jobs/{job_id}/events")
    assert [e["job"]["status"] for e in events(response)] == ["done"]
    conn.close()


def test_cancel_stops_a_job_and_leaves_the_plan(server):  # noqa: F811
    url, _ = server
    session_id, c = prepared(url)
    before = c.get(f"/api/sessions/{session_id}").json()["steps"]
    r = c.post(f"/api/sessions/{session_id}/steps/resection", {})
    job_id = r.json()["job"]["job_id"]
    cancel = c.post(f"/api/sessions/{session_id}/jobs/{job_id}/cancel")
    job = c.wait_job(session_id, job_id)
    state = c.get(f"/api/sessions/{session_id}").json()
    if cancel.status == 202:  # cancelled in time: nothing was saved
        assert job["status"] == "cancelled"
        assert state["steps"] == before and state["next_step"] == "resection"
    else:  # the job had already finished: cancelling is refused, the step stays done
        assert cancel.status == 409 and cancel.error_code == "job_finished"
        assert job["status"] == "done" and state["step_reached"] == "resection"
    again = c.post(f"/api/sessions/{session_id}/jobs/{job_id}/cancel")
    assert again.status == 409 and again.error_code == "job_finished"
