"""Table-driven bad requests: each gets its 4xx JSON error naming the problem, and the
session's plan stays exactly as it was."""

from __future__ import annotations

import http.client
import socket

import pytest
from test_api_client import Client, load_case, server  # noqa: F401 -- fixture

CASE = load_case("example_lateral_border.json")
PREOP = CASE["steps"][0]["inputs"]
CHAIN = CASE["steps"][1]["inputs"]["points_mm"]


@pytest.fixture(scope="module")
def sessions(server):  # noqa: F811
    """Three sessions: 'empty', 'preop' (pre-op model done), 'delineated' (and delineation)."""
    url, _ = server
    out = {}
    for name, steps in (("empty", 0), ("preop", 1), ("delineated", 2)):
        session_id, c = Client(url).new_session()
        for step in CASE["steps"][:steps]:
            assert c.run_step(session_id, step["step"], step["inputs"])["status"] == "done"
        out[name] = (session_id, c)
    return out


J = {"Content-Type": "application/json"}
S = "/api/sessions/{id}"
# (name, session, method, path, json body | None, raw body | None, extra headers, status, code,
#  words the message must contain)
# fmt: off
CASES = [
    ("malformed json", "preop", "POST", S + "/steps/delineation", None, b'{"points_mm": [',
     J, 400, "bad_json", "not valid JSON"),
    ("not utf-8", "preop", "POST", S + "/steps/delineation", None, b'{"a": "\xff"}', J, 400,
     "bad_json", "UTF-8"),
    ("nested too deeply", "empty", "POST", S + "/steps/preop", None,
     b"[" * 200_000 + b"]" * 200_000, J, 400, "bad_json", "nested"),
    ("NaN literal", "empty", "POST", S + "/steps/preop", None, b'{"element_volume_mm3": NaN}',
     J, 400, "bad_json", "NaN"),
    ("body not an object", "empty", "POST", S + "/steps/preop", [1, 2], None, {}, 422,
     "invalid_input", "JSON object"),
    ("wrong type", "empty", "POST", S + "/steps/preop", {"element_volume_mm3": "big"}, None,
     {}, 422, "invalid_input", "element_volume_mm3"),
    ("boolean is no number", "empty", "POST", S + "/steps/preop", {"element_volume_mm3": True},
     None, {}, 422, "invalid_input", "element_volume_mm3"),
    ("out of range low", "empty", "POST", S + "/steps/preop", {"element_volume_mm3": 0.01},
     None, {}, 422, "invalid_input", "minimum"),
    ("out of range high", "empty", "POST", S + "/steps/preop", {"element_volume_mm3": 1e6},
     None, {}, 422, "invalid_input", "maximum"),
    ("unknown field", "empty", "POST", S + "/steps/preop", {"element_volume": 16}, None, {},
     422, "invalid_input", "element_volume"),
    ("missing field", "preop", "POST", S + "/steps/delineation", {}, None, {}, 422,
     "invalid_input", "points_mm"),
    ("too few points", "preop", "POST", S + "/steps/delineation", {"points_mm": CHAIN[:2]},
     None, {}, 422, "invalid_input", "points_mm"),
    ("point of two coordinates", "preop", "POST", S + "/steps/delineation",
     {"points_mm": [p[:2] for p in CHAIN]}, None, {}, 422, "invalid_input", "points_mm"),
    ("points off the surface", "preop", "POST", S + "/steps/delineation",
     {"points_mm": [[p[0], p[1] + 30.0, p[2]] for p in CHAIN]}, None, {}, 422,
     "invalid_input", "mm"),
    ("coincident points", "preop", "POST", S + "/steps/delineation",
     {"points_mm": [CHAIN[0]] * 4}, None, {}, 422, "invalid_input", ""),
    ("apex depth out of range", "delineated", "POST", S + "/steps/resection_volume",
     {"apex_depth_mm": 100}, None, {}, 422, "invalid_input", "apex_depth_mm"),
    ("halfway below apex", "delineated", "POST", S + "/steps/resection_volume",
     {"apex_depth_mm": 5, "halfway_depth_mm": 8}, None, {}, 422, "invalid_input",
     "halfway depth"),
    ("halfway offsets of wrong count", "delineated", "POST", S + "/steps/resection_volume",
     {"halfway_offsets_mm": [[0, 0, 1]]}, None, {}, 422, "invalid_input", "offsets"),
    ("step out of order", "preop", "POST", S + "/steps/resection_volume", {}, None, {}, 409,
     "step_out_of_order", "delineation"),
    ("step already done", "delineated", "POST", S + "/steps/preop", PREOP, None, {}, 409,
     "step_out_of_order", "already done"),
    ("first step skipped", "empty", "POST", S + "/steps/resection", {}, None, {}, 409,
     "step_out_of_order", "preop"),
    ("unknown step", "preop", "POST", S + "/steps/tattoo", {}, None, {}, 404, "unknown_step",
     "tattoo"),
    ("nothing to undo", "empty", "POST", S + "/undo", None, None, {}, 409, "nothing_to_undo",
     "empty"),
    ("body on a route that takes none", "delineated", "POST", S + "/undo", None,
     b'{"points_mm": [', J, 400, "bad_request", "no request body"),
    ("json on a route that takes none", "delineated", "POST", S + "/undo", {"step": "preop"},
     None, {}, 400, "bad_request", "no request body"),
    ("unknown route", "preop", "GET", S + "/nothing", None, None, {}, 404, "unknown_route",
     "/nothing"),
    ("unknown api root", "preop", "GET", "/api/v2/sessions", None, None, {}, 404,
     "unknown_route", ""),
    ("method not allowed", "preop", "DELETE", S, None, None, {}, 405, "method_not_allowed",
     "DELETE"),
    ("path traversal", "preop", "GET", "/api/sessions/../../../etc/passwd", None, None, {},
     404, "unknown_route", ""),
    ("encoded traversal in export", "preop", "GET",
     S + "/exports/preop/..%2F..%2Fglossplan.sqlite3", None, None, {}, 404, "unknown_route",
     ""),
    ("export of a step not done", "preop", "GET", S + "/exports/resection/surface.stl", None,
     None, {}, 404, "not_found", "resection"),
    ("export format not offered", "preop", "GET", S + "/exports/preop/surface.vtu", None,
     None, {}, 404, "not_found", "vtu"),
    ("unknown artifact", "preop", "GET", S + "/exports/preop/secrets.stl", None, None, {},
     404, "not_found", "secrets"),
    ("unknown job", "preop", "GET", S + "/jobs/AAAAAAAAAAAAAAAA", None, None, {}, 404,
     "not_found", "AAAAAAAAAAAAAAAA"),
    ("cancel unknown job", "preop", "POST", S + "/jobs/AAAAAAAAAAAAAAAA/cancel", None, None,
     {}, 404, "not_found", ""),
    ("malformed job id", "preop", "GET", S + "/jobs/x", None, None, {}, 404, "unknown_route",
     ""),
    ("missing token", "preop", "GET", S, None, None, {"Authorization": None}, 401,
     "unauthorized", "Authorization"),
    ("not a bearer token", "preop", "GET", S, None, None, {"Authorization": "Basic dTpw"},
     401, "unauthorized", "Bearer"),
    ("wrong token", "preop", "GET", S, None, None,
     {"Authorization": "Bearer " + "x" * 43}, 404, "not_found", ""),
    ("wrong token on a step", "preop", "POST", S + "/steps/delineation",
     {"points_mm": CHAIN}, None, {"Authorization": "Bearer " + "y" * 43}, 404, "not_found",
     ""),
    ("body too large", "preop", "POST", S + "/steps/delineation", None,
     b"[" + b"0," * (600 * 1024) + b"0]", J, 413, "body_too_large", "limit"),
    ("wrong content type", "preop", "POST", S + "/steps/delineation", None,
     b"points=1", {"Content-Type": "application/x-www-form-urlencoded"}, 415,
     "unsupported_media_type", "application/json"),
    ("put plan without body", "preop", "PUT", S + "/plan", None, None, {}, 400, "bad_request",
     "case file"),
    ("case without format", "preop", "PUT", S + "/plan",
     {"version": 1, "steps": CASE["steps"]}, None, {}, 422, "invalid_input", "format"),
    ("case with steps out of order", "preop", "PUT", S + "/plan",
     {**CASE, "steps": CASE["steps"][1:]}, None, {}, 422, "invalid_input", "expected step"),
    ("case with bad inputs", "preop", "PUT", S + "/plan",
     {**CASE, "steps": [{"step": "preop", "inputs": {"element_volume_mm3": -1}}]}, None, {},
     422, "invalid_input", "element_volume_mm3"),
    ("case with unknown field", "preop", "PUT", S + "/plan", {**CASE, "surgeon": "x"}, None,
     {}, 422, "invalid_input", "surgeon"),
    # DNS rebinding: only this server's own host names, with its port ({port})
    ("rebound host name", "preop", "GET", S, None, None, {"Host": "evil.example:{port}"}, 421,
     "bad_host", "evil.example"),
    ("rebound host name on a step", "preop", "POST", S + "/steps/delineation",
     {"points_mm": CHAIN}, None, {"Host": "evil.example:{port}"}, 421, "bad_host",
     "DNS rebinding"),
    ("rebound host creating a session", "preop", "POST", "/api/sessions", None, None,
     {"Host": "evil.example:{port}"}, 421, "bad_host", "evil.example"),
    ("loopback name with another port", "preop", "GET", S, None, None,
     {"Host": "localhost:1"}, 421, "bad_host", "localhost:1"),
    ("loopback address without its port", "preop", "GET", S, None, None,
     {"Host": "127.0.0.1"}, 421, "bad_host", "127.0.0.1"),
    ("host with user info", "preop", "GET", S, None, None,
     {"Host": "127.0.0.1:{port}@evil.example"}, 421, "bad_host", "evil.example"),
    ("empty host", "preop", "GET", S, None, None, {"Host": ""}, 421, "bad_host", "not this"),
    ("absolute-form target of another host", "preop", "GET",
     "http://evil.example:{port}" + S, None, None, {}, 421, "bad_host", "evil.example"),
    ("absolute-form target of this host", "preop", "GET",
     "http://127.0.0.1:{port}" + S + "/nothing", None, None, {}, 404, "unknown_route",
     "/nothing"),
    ("file URL as target", "preop", "GET", "file:///etc/passwd", None, None, {}, 400,
     "bad_request", "request target"),
    # no request reaches a file: paths are never decoded, only matched
    ("encoded dot segments", "preop", "GET", "/api/sessions/%2e%2e/%2e%2e/glossplan.sqlite3",
     None, None, {}, 404, "unknown_route", "%2e%2e"),
    ("double-encoded traversal in export", "preop", "GET",
     S + "/exports/preop/%252e%252e%252fglossplan.sqlite3", None, None, {}, 404,
     "unknown_route", ""),
    ("backslash traversal in export", "preop", "GET",
     S + "/exports/preop\\..\\..\\glossplan.sqlite3", None, None, {}, 404, "unknown_route",
     ""),
    ("absolute path", "preop", "GET", "/etc/passwd", None, None, {}, 404, "unknown_route",
     "/etc/passwd"),
    ("absolute path in export", "preop", "GET", S + "/exports//etc/passwd.stl", None, None,
     {}, 404, "unknown_route", ""),
    ("NUL byte in export", "preop", "GET", S + "/exports/preop/surface%00.stl", None, None,
     {}, 404, "unknown_route", ""),
    ("data dir file as a route", "preop", "GET", "/glossplan.sqlite3", None, None, {}, 404,
     "unknown_route", ""),
    # found by a review (20 December): each answered 500 or acted on a request it should refuse
    ("nesting just under the parser's limit", "preop", "POST", S + "/steps/delineation", None,
     b'{"points_mm": [[1, 2, 3], [1, 2, 3], ' + b"[" * 980 + b"]" * 980 + b"]}", J, 400,
     "bad_json", "nested more than"),
    ("nested value in a case", "preop", "PUT", S + "/plan", None,
     b'{"format": "glossplan-case", "version": 1, "steps": [{"step": "preop", "inputs": '
     b'{"element_volume_mm3": ' + b"[" * 500 + b"]" * 500 + b"}}]}", J, 400, "bad_json",
     "nested"),
    ("null body on a step", "empty", "POST", S + "/steps/preop", None, b"null", J, 422,
     "invalid_input", "not null"),
    ("unknown step with a form body", "preop", "POST", S + "/steps/tattoo", None, b"a=1",
     {"Content-Type": "application/x-www-form-urlencoded"}, 404, "unknown_step", "tattoo"),
    ("step out of order with bad inputs", "preop", "POST", S + "/steps/resection_volume",
     {"apex_depth_mm": 1000}, None, {}, 409, "step_out_of_order", "delineation"),
    ("a web page of another origin", "preop", "POST", "/api/sessions", None, None,
     {"Origin": "http://evil.example"}, 403, "cross_origin", "evil.example"),
    ("another origin running a step", "preop", "POST", S + "/steps/delineation",
     {"points_mm": CHAIN}, None, {"Origin": "http://localhost:1"}, 403, "cross_origin",
     "origin"),
    ("an opaque origin", "preop", "GET", S, None, None, {"Origin": "null"}, 403,
     "cross_origin", "null"),
    ("OPTIONS is not a method of the API", "preop", "OPTIONS", S, None, None, {}, 405,
     "method_not_allowed", "OPTIONS"),
]
# fmt: on


def _snapshot(c: Client, session_id: str):
    state = c.get(f"/api/sessions/{session_id}").json()
    plan = c.get(f"/api/sessions/{session_id}/plan").json()
    return state["steps"], state["step_reached"], state["busy"], plan


@pytest.mark.parametrize(
    "name,session,method,path,body,raw,headers,status,code,words",
    CASES,
    ids=[c[0] for c in CASES],
)
def test_bad_request(
    sessions, name, session, method, path, body, raw, headers, status, code, words
):
    session_id, c = sessions[session]
    before = _snapshot(c, session_id)
    h = {k: v.replace("{port}", str(c.port)) for k, v in headers.items() if v is not None}
    client = Client(f"http://{c.host}:{c.port}", None if "Authorization" in headers else c.token)
    path = path.replace("{id}", session_id).replace("{port}", str(c.port))
    r = client.request(method, path, body, headers=h, raw=raw)
    assert r.status == status, (r.status, r.body)
    assert r.headers["Content-Type"] == "application/json"
    error = r.json()["error"]
    assert error["code"] == code
    assert words.lower() in error["message"].lower(), error["message"]
    assert _snapshot(c, session_id) == before


def test_chunked_body_refused(sessions):
    session_id, c = sessions["preop"]
    before = _snapshot(c, session_id)
    conn = http.client.HTTPConnection(c.host, c.port, timeout=30)
    conn.putrequest("POST", f"/api/sessions/{session_id}/steps/delineation")
    conn.putheader("Authorization", f"Bearer {c.token}")
    conn.putheader("Transfer-Encoding", "chunked")
    conn.endheaders()
    conn.send(b"2\r\n{}\r\n0\r\n\r\n")
    r = conn.getresponse()
    assert r.status == 411
    conn.close()
    assert _snapshot(c, session_id) == before


def test_garbage_request_line_gets_json_error(sessions):
    _, c = sessions["preop"]
    with socket.create_connection((c.host, c.port), timeout=10) as s:
        s.sendall(b"NOT A REQUEST\r\n\r\n")
        reply = b""
        while chunk := s.recv(4096):
            reply += chunk
    assert reply.startswith(b"HTTP/1.1 400") and b'"error"' in reply


def test_connection_stays_usable_after_refused_body(sessions):
    session_id, c = sessions["preop"]
    conn = http.client.HTTPConnection(c.host, c.port, timeout=30)
    auth = {"Authorization": f"Bearer {c.token}", "Content-Type": "application/json"}
    conn.request(
        "POST", f"/api/sessions/{session_id}/steps/delineation", body=b" " * (1 << 21), headers=auth
    )
    r = conn.getresponse()
    r.read()
    assert r.status == 413
    conn.request("GET", f"/api/sessions/{session_id}", headers=auth)
    r = conn.getresponse()
    assert r.status == 200 and b"step_reached" in r.read()
    conn.close()


def test_a_client_that_stalls_mid_body_is_dropped_quietly(sessions, monkeypatch, capfd):
    """A body of 2 of its 100 bytes: at the timeout the server printed a traceback of the
    read (socket.timeout) and of answering it; now it closes the connection, logs nothing
    and goes on answering."""
    from app.api import ApiHandler

    session_id, c = sessions["preop"]
    monkeypatch.setattr(ApiHandler, "timeout", 0.5)
    head = (
        f"POST /api/sessions/{session_id}/steps/delineation HTTP/1.1\r\n"
        f"Host: {c.host}:{c.port}\r\nAuthorization: Bearer {c.token}\r\n"
        'Content-Type: application/json\r\nContent-Length: 100\r\n\r\n{"'
    )
    reply = _raw(c, head.encode())
    assert reply == b""  # closed unanswered
    assert "Traceback" not in capfd.readouterr().err
    monkeypatch.undo()
    assert c.get(f"/api/sessions/{session_id}").status == 200


def _raw(c: Client, request: bytes) -> bytes:
    with socket.create_connection((c.host, c.port), timeout=10) as s:
        s.sendall(request)
        reply = b""
        while chunk := s.recv(4096):
            reply += chunk
    return reply


def test_invalid_content_length_is_a_400(sessions):
    session_id, c = sessions["preop"]
    before = _snapshot(c, session_id)
    for value in (b"abc", b"-5", "\u00b2".encode("latin-1")):
        reply = _raw(
            c,
            (
                f"POST /api/sessions/{session_id}/steps/delineation HTTP/1.1\r\n"
                f"Host: {c.host}:{c.port}\r\nAuthorization: Bearer {c.token}\r\n".encode()
                + b"Content-Length: "
                + value
                + b"\r\n\r\n{}"
            ),
        )
        assert reply.startswith(b"HTTP/1.1 400"), reply[:200]
        assert b'"bad_request"' in reply and b"Content-Length" in reply
    assert _snapshot(c, session_id) == before


def test_own_origin_is_served(sessions):
    session_id, c = sessions["preop"]
    r = c.get(f"/api/sessions/{session_id}", headers={"Origin": f"http://{c.host}:{c.port}"})
    assert r.status == 200 and r.json()["step_reached"] == "preop"


def test_head_gets_405_and_no_body(sessions):
    session_id, c = sessions["preop"]
    reply = _raw(
        c,
        (
            f"HEAD /api/sessions/{session_id} HTTP/1.1\r\nHost: {c.host}:{c.port}\r\n"
            f"Authorization: Bearer {c.token}\r\nConnection: close\r\n\r\n"
        ).encode(),
    )
    head, _, rest = reply.partition(b"\r\n\r\n")
    assert head.startswith(b"HTTP/1.1 405") and b"Allow: GET" in head, head
    assert rest == b""


def test_malformed_absolute_target_is_a_400(sessions):
    _, c = sessions["preop"]
    for target in ("http://[::1/api/steps", f"http://127.0.0.1:{c.port}]/api/steps"):
        head = f"GET {target} HTTP/1.1\r\nHost: {c.host}:{c.port}\r\nConnection: close\r\n"
        reply = _raw(c, head.encode() + b"\r\n")
        assert reply.startswith(b"HTTP/1.1 400"), reply[:200]
        assert b'"bad_request"' in reply


def test_two_content_lengths_are_a_400_and_the_connection_closes(sessions):
    _, c = sessions["preop"]
    second = b"POST /api/sessions HTTP/1.1\r\nHost: x\r\nContent-Length: 0\r\n\r\n"
    reply = _raw(
        c,
        f"POST /api/sessions HTTP/1.1\r\nHost: {c.host}:{c.port}\r\n".encode()
        + b"Content-Length: 2\r\nContent-Length: %d\r\n\r\n{}" % (2 + len(second))
        + second,
    )
    assert reply.startswith(b"HTTP/1.1 400") and b"one Content-Length" in reply, reply[:300]
    assert reply.count(b"HTTP/1.1 ") == 1  # the rest of the body was not read as a request


def test_error_messages_do_not_echo_huge_input(sessions):
    session_id, c = sessions["preop"]
    r = c.get("/api/" + "x" * 20_000)
    assert r.status == 404 and len(r.json()["error"]["message"]) < 500
    r = c.post(f"/api/sessions/{session_id}/steps/delineation", {"points_mm": ["y" * 50_000]})
    assert r.status == 422 and len(r.json()["error"]["message"]) <= 2100
