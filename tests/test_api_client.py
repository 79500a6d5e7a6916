"""A small HTTP client for the API tests (imported by the other ``test_api_*`` modules), and
tests of the API's self-description: every route in the OpenAPI document is served."""

from __future__ import annotations

import contextlib
import http.client
import json
import re
import threading
import time
from pathlib import Path

import jsonschema
import pytest

from app.api import ROUTES, ApiServer
from app.session import SessionManager
from app.store import Store

CASES = Path(__file__).resolve().parents[1] / "cases"


class Response:
    def __init__(self, status: int, headers: dict, body: bytes):
        self.status = status
        self.headers = headers
        self.body = body

    def json(self):
        return json.loads(self.body)

    @property
    def error_code(self) -> str | None:
        try:
            return self.json()["error"]["code"]
        except (ValueError, KeyError, TypeError):
            return None


class Client:
    """Loopback HTTP client; ``token`` is sent as ``Authorization: Bearer`` when set."""

    def __init__(self, base: str, token: str | None = None, timeout: float = 60.0):
        m = re.fullmatch(r"http://([^:/]+):(\d+)", base)
        self.host, self.port = m.group(1), int(m.group(2))
        self.token = token
        self.timeout = timeout

    def request(
        self,
        method: str,
        path: str,
        body=None,
        headers: dict | None = None,
        raw: bytes | None = None,
    ) -> Response:
        h = {} if headers is None else dict(headers)
        if self.token is not None and "Authorization" not in h:
            h["Authorization"] = f"Bearer {self.token}"
        data = raw
        if body is not None:
            data = json.dumps(body).encode()
            h.setdefault("Content-Type", "application/json")
        conn = http.client.HTTPConnection(self.host, self.port, timeout=self.timeout)
        try:
            conn.request(method, path, body=data, headers=h)
            r = conn.getresponse()
            return Response(r.status, dict(r.getheaders()), r.read())
        finally:
            conn.close()

    def get(self, path, **kw):
        return self.request("GET", path, **kw)

    def post(self, path, body=None, **kw):
        return self.request("POST", path, body, **kw)

    def put(self, path, body=None, **kw):
        return self.request("PUT", path, body, **kw)

    def new_session(self) -> tuple[str, Client]:
        """Create a session; returns its id and a client carrying its token."""
        r = self.post("/api/sessions")
        assert r.status == 201, r.body
        out = r.json()
        return out["session_id"], Client(
            f"http://{self.host}:{self.port}", out["token"], self.timeout
        )

    def wait_job(self, session_id: str, job_id: str, timeout: float = 120.0) -> dict:
        deadline = time.monotonic() + timeout
        while True:
            r = self.get(f"/api/sessions/{session_id}/jobs/{job_id}")
            assert r.status == 200, r.body
            job = r.json()
            if job["status"] in ("done", "failed", "cancelled", "interrupted"):
                return job
            assert time.monotonic() < deadline, f"job {job_id} still {job['status']}"
            time.sleep(0.02)

    def run_step(self, session_id: str, step: str, inputs: dict) -> dict:
        """POST a step; for a heavy step wait for its job. Returns the final job."""
        r = self.post(f"/api/sessions/{session_id}/steps/{step}", inputs)
        assert r.status in (200, 202), (r.status, r.body)
        job = r.json()["job"]
        return job if r.status == 200 else self.wait_job(session_id, job["job_id"])


@contextlib.contextmanager
def api_server(data_dir: Path, **manager_options):
    """An API server on a free loopback port over a fresh store in ``data_dir``; yields
    ``(base_url, manager)``."""
    store = Store(data_dir)
    manager = SessionManager(store, **manager_options)
    server = ApiServer(("127.0.0.1", 0), manager, sse_keepalive=0.2)
    thread = threading.Thread(
        target=server.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True
    )
    thread.start()
    try:
        yield server.url, manager
    finally:
        server.stop()
        thread.join(10)
        manager.close()
        store.close()


def load_case(name: str) -> dict:
    return json.loads((CASES / name).read_text())


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with api_server(tmp_path_factory.mktemp("api")) as (url, manager):
        yield url, manager


def test_openapi_lists_every_route_and_each_is_served(server):
    url, manager = server
    client = Client(url)
    doc = client.get("/api/openapi.json").json()
    assert doc["openapi"].startswith("3.")
    for route in ROUTES:
        if route.handler == "run_step":
            for spec in manager.steps:
                path = route.template.replace("{step}", spec.name)
                assert route.method.lower() in doc["paths"][path]
                assert f"{spec.name}_inputs" in doc["components"]["schemas"]
        else:
            assert route.method.lower() in doc["paths"][route.template]
    session_id, c = client.new_session()
    fill = {
        "session_id": session_id,
        "job_id": "A" * 16,
        "step": "preop",
        "artifact": "surface",
        "format": "stl",
    }
    for path, ops in doc["paths"].items():
        concrete = re.sub(r"{(\w+)}", lambda m: fill[m.group(1)], path)
        for method in ops:
            if path.endswith("/events"):
                continue  # streams: tested in test_api_events
            r = c.request(method.upper(), concrete, {} if method in ("post", "put") else None)
            assert r.error_code not in ("unknown_route", "method_not_allowed"), (path, r.body)
            assert r.headers["Content-Type"].split(";")[0] in (
                "application/json",
                "text/csv",
                "model/stl",
            )


def test_steps_listing_matches_registry(server):
    url, manager = server
    steps = Client(url).get("/api/steps").json()["steps"]
    assert [s["name"] for s in steps] == [s.name for s in manager.steps]
    assert [s["name"] for s in steps][:4] == [
        "preop",
        "delineation",
        "resection_volume",
        "resection",
    ]


def _check(doc: dict, template: str, method: str, r: Response) -> None:
    """Validate a JSON response against the OpenAPI schema of its route and status."""
    content = doc["paths"][template][method]["responses"][str(r.status)]["content"]
    schema = content["application/json"]["schema"]
    jsonschema.validate(r.json(), {**schema, "components": doc["components"]})


def test_responses_match_their_openapi_schemas(server):
    url, _ = server
    client = Client(url)
    doc = client.get("/api/openapi.json").json()
    r = client.post("/api/sessions")
    _check(doc, "/api/sessions", "post", r)
    sid = r.json()["session_id"]
    c = Client(url, r.json()["token"])
    s = "/api/sessions/{session_id}"
    r = c.post(f"/api/sessions/{sid}/steps/preop", {"element_volume_mm3": 141})
    _check(doc, s + "/steps/preop", "post", r)
    job_id = r.json()["job"]["job_id"]
    for template, method in [
        (s, "get"),
        (s + "/plan", "get"),
        (s + "/jobs", "get"),
        (s + "/jobs/{job_id}", "get"),
        (s + "/exports", "get"),
        (s + "/results.json", "get"),
    ]:
        path = template.replace("{session_id}", sid).replace("{job_id}", job_id)
        r = c.request(method.upper(), path)
        assert r.status == 200, (path, r.body)
        _check(doc, template, method, r)
    r = c.put(f"/api/sessions/{sid}/plan", c.get(f"/api/sessions/{sid}/plan").json())
    assert r.status == 202
    _check(doc, s + "/plan", "put", r)
    c.wait_job(sid, r.json()["job"]["job_id"])
    r = c.post(f"/api/sessions/{sid}/undo")
    _check(doc, s + "/undo", "post", r)
    r = c.post(f"/api/sessions/{sid}/undo")
    assert r.status == 409
    content = doc["paths"][s + "/undo"]["post"]["responses"]["4XX"]["content"]
    jsonschema.validate(
        r.json(), {**content["application/json"]["schema"], "components": doc["components"]}
    )


def test_a_plan_saved_by_another_version_reads_as_saved_and_refuses_changes(tmp_path):
    """The API's side of a plan that another version of glossplan saved into the same data
    directory (see test_session_plan): GET state, plan and results answer 200 with the saved
    steps; running, undoing, replacing and exporting answer 409 plan_from_other_version, and
    the saved steps stay."""
    from app.store import StepRecord

    with api_server(tmp_path) as (url, _):
        session_id, c = Client(url).new_session()
    records = [StepRecord("preop", {"element_volume_mm3": 141.0}, {}), StepRecord("scan", {}, {})]
    store = Store(tmp_path)
    store.replace_plan(session_id, records, "other-version-job")
    store.close()
    with api_server(tmp_path) as (url, _):
        c = Client(url, c.token)
        base = f"/api/sessions/{session_id}"
        for path in ("", "/plan", "/results.json"):
            r = c.get(base + path)
            assert r.status == 200, (path, r.body)
            assert [s["step"] for s in r.json()["steps"]] == ["preop", "scan"], path
        plan = c.get(base + "/plan").json()
        for method, path, body in (
            ("POST", "/steps/delineation", {"points_mm": [[0, 0, 0]] * 3}),
            ("POST", "/undo", None),
            ("PUT", "/plan", plan),
            ("GET", "/exports", None),
            ("GET", "/exports/preop/surface.stl", None),
        ):
            r = c.request(method, base + path, body)
            assert r.status == 409, (path, r.status, r.body)
            err = r.json()["error"]
            assert err["code"] == "plan_from_other_version", (path, err)
            assert "'scan', a step this version does not know" in err["message"], err
    store = Store(tmp_path)
    try:
        assert store.steps(session_id) == records  # nothing saved was lost or changed
    finally:
        store.close()
