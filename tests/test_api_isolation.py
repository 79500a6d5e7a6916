"""Token isolation: a session is invisible to every other token (404, as if it did not exist),
and nothing another token sends changes it."""

from __future__ import annotations

from test_api_client import Client, load_case, server  # noqa: F401 -- fixture

CASE = load_case("example_lateral_border.json")


def test_other_tokens_see_nothing_and_change_nothing(server):  # noqa: F811
    url, _ = server
    a_id, a = Client(url).new_session()
    b_id, b = Client(url).new_session()
    assert a.token != b.token and len(a.token) >= 40 and a_id != b_id
    a.run_step(a_id, "preop", CASE["steps"][0]["inputs"])
    job_id = a.get(f"/api/sessions/{a_id}").json()["last_job"]["job_id"]
    before = a.get(f"/api/sessions/{a_id}").json()
    attempts = [
        ("GET", f"/api/sessions/{a_id}", None),
        ("GET", f"/api/sessions/{a_id}/plan", None),
        ("PUT", f"/api/sessions/{a_id}/plan", {**CASE, "steps": CASE["steps"][:1]}),
        ("POST", f"/api/sessions/{a_id}/steps/delineation", CASE["steps"][1]["inputs"]),
        ("POST", f"/api/sessions/{a_id}/undo", None),
        ("GET", f"/api/sessions/{a_id}/jobs", None),
        ("GET", f"/api/sessions/{a_id}/jobs/{job_id}", None),
        ("POST", f"/api/sessions/{a_id}/jobs/{job_id}/cancel", None),
        ("GET", f"/api/sessions/{a_id}/jobs/{job_id}/events", None),
        ("GET", f"/api/sessions/{a_id}/events", None),
        ("GET", f"/api/sessions/{a_id}/exports", None),
        ("GET", f"/api/sessions/{a_id}/exports/preop/surface.stl", None),
        ("GET", f"/api/sessions/{a_id}/results.json", None),
        ("GET", f"/api/sessions/{a_id}/results.csv", None),
    ]
    for method, path, body in attempts:
        r = b.request(method, path, body)
        assert r.status == 404 and r.error_code == "not_found", (method, path, r.body)
        # same answer as for a session that does not exist
        missing = b.request(method, path.replace(a_id, "Z" * 16), body)
        assert missing.status == 404 and missing.json() == {
            "error": {
                "code": "not_found",
                "message": r.json()["error"]["message"].replace(a_id, "Z" * 16),
            }
        }
    # b's own job ids are not a's either
    r = a.get(f"/api/sessions/{b_id}/jobs/{job_id}")
    assert r.status == 404
    r = a.get(f"/api/sessions/{a_id}/jobs/{job_id}")
    assert r.status == 200
    after = a.get(f"/api/sessions/{a_id}").json()
    assert after["steps"] == before["steps"] and after["last_job"] == before["last_job"]
    assert b.get(f"/api/sessions/{b_id}").json()["steps"] == []


def test_job_of_another_session_is_not_found_with_own_token(server):  # noqa: F811
    url, _ = server
    a_id, a = Client(url).new_session()
    b_id, b = Client(url).new_session()
    a.run_step(a_id, "preop", CASE["steps"][0]["inputs"])
    job_id = a.get(f"/api/sessions/{a_id}").json()["last_job"]["job_id"]
    r = b.get(f"/api/sessions/{b_id}/jobs/{job_id}")
    assert r.status == 404 and r.error_code == "not_found"
    r = b.post(f"/api/sessions/{b_id}/jobs/{job_id}/cancel")
    assert r.status == 404
