"""The HTTP JSON API over :mod:`app.session`, on the standard library's ``http.server``.

Every route is listed in :data:`ROUTES`; ``GET /api/openapi.json`` is generated from that
table and from the step registry, so it describes exactly what is served. Session routes need
``Authorization: Bearer <token>`` (the token returned by ``POST /api/sessions``); a session
of another token answers 404, like one that does not exist.

Errors are JSON ``{"error": {"code": ..., "message": ...}}`` with a 4xx status for anything the
client can fix: 400 ``bad_json``/``bad_request``/``bad_host``, 401 ``unauthorized``, 403
``cross_origin``, 404 ``not_found``/``unknown_route``/``unknown_step``, 405
``method_not_allowed`` (also HEAD, OPTIONS and TRACE, which no route serves), 409 ``busy``/
``step_out_of_order``/``nothing_to_undo``/``job_finished``/``cancelled``/``plan_changed``/
``plan_from_other_version`` (a stored plan that another version of glossplan saved: its
state, plan and results read as saved, nothing computes or changes it), 411
``length_required``, 413 ``body_too_large``, 415 ``unsupported_media_type``, 421 ``bad_host``,
422 ``invalid_input``. The route and the step are checked before the body, the plan's order
before the inputs. A refused request changes nothing; a step whose computation finds its
inputs unworkable (a 422 after it ran) leaves the plan as it was and is recorded as a failed
job, with the computation's own ``error_code``. Messages are cut at
:data:`MAX_MESSAGE_CHARS`.

Cross-site requests: a request with an ``Origin`` header (which browsers add to requests that
a web page makes of another origin) is served only if that origin is this server itself, so
no other site open in the surgeon's browser can create sessions or run steps here; scripts and
the planner's own UI send no ``Origin``.

No request string is ever used to build a file path: ids and names are matched against
fixed patterns and looked up in the session and the step registry, and every response body is
built in memory. The request path is never percent-decoded or normalised (``%2e%2e`` and
``..`` are literal characters that no route matches).

DNS rebinding: a request is served only if its ``Host`` (or an absolute-form target's
authority) names this server with its port: ``localhost``, ``127.0.0.1``, ``[::1]`` or the
address it is bound to (bound to all interfaces: also this machine's host name and any IP
address). Any other host name answers 421 ``bad_host``, a missing or repeated ``Host`` 400
``bad_host``.

Server-sent events (``text/event-stream``): each event is ``event: <type>`` plus
``data: <json>``; types ``state`` (first event of a session stream), ``job``, ``frame`` and
``plan`` (see :mod:`app.session`). Comment lines (``: keepalive``) keep idle streams open.
"""

from __future__ import annotations

import ipaddress
import json
import logging
import queue
import re
import socket
import threading
from collections.abc import Callable
from dataclasses import dataclass
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from urllib.parse import urlsplit

from app import __version__
from app.session import ID_PATTERN, Session, SessionError, SessionManager
from app.steps.export_meshes import MEDIA_TYPES

log = logging.getLogger(__name__)

MAX_BODY_BYTES = 1 << 20
"""Largest accepted request body (1 MiB): a case file is a few kB."""
MAX_JSON_DEPTH = 32
"""Deepest nesting of arrays and objects accepted in a request body (a case file nests 6
deep): deeper input is refused before any schema sees it, since the schema validator's own
messages recurse into the value."""
MAX_MESSAGE_CHARS = 2000
"""Longest error message sent: one that quotes a huge input is cut there."""
DRAIN_LIMIT_BYTES = 16 << 20
"""A refused body up to this size is read and discarded to keep the connection usable; a
larger one closes it."""
SSE_KEEPALIVE_S = 10.0
SSE_QUEUE_LIMIT = 512
STEP_PATTERN = r"[a-z][a-z0-9_]{0,63}"
FORMAT_PATTERN = r"[a-z0-9]{1,8}"
LOOPBACK_HOSTS = ("localhost", "127.0.0.1", "[::1]")
"""Host names always accepted (with the server's port)."""
WILDCARD_ADDRESSES = ("", "0.0.0.0", "::")
HOST_RE = re.compile(r"(?P<name>\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9._-]+)(?::(?P<port>[0-9]{1,5}))?")


class ApiError(SessionError):
    """An HTTP-level error (route, headers, body) with its status and code."""

    def __init__(self, status: int, code: str, message: str, headers: dict | None = None):
        super().__init__(message, code)
        self.status = status
        self.headers = headers or {}


@dataclass(frozen=True)
class Route:
    method: str
    template: str  # OpenAPI path template
    handler: str  # name of an ApiHandler method
    summary: str
    auth: bool = True
    body: str | None = None  # "inputs" | "case" | None
    success: int = 200
    media: str = "application/json"

    @property
    def regex(self) -> re.Pattern:
        patterns = {
            "session_id": ID_PATTERN,
            "job_id": ID_PATTERN,
            "step": STEP_PATTERN,
            "artifact": STEP_PATTERN,
            "format": FORMAT_PATTERN,
        }
        out = re.escape(self.template)
        for name, pat in patterns.items():
            out = out.replace(re.escape("{" + name + "}"), f"(?P<{name}>{pat})")
        return re.compile(out)


S = "/api/sessions/{session_id}"
ROUTES: tuple[Route, ...] = (
    Route("GET", "/api/openapi.json", "openapi", "this OpenAPI description", auth=False),
    Route(
        "GET",
        "/api/steps",
        "steps",
        "the plan's steps in order, with their input schemas",
        auth=False,
    ),
    Route(
        "POST",
        "/api/sessions",
        "create",
        "create a session: its id and its token",
        auth=False,
        success=201,
    ),
    Route("GET", S, "state", "the session's state: steps done, step reached, jobs"),
    Route(
        "POST",
        S + "/steps/{step}",
        "run_step",
        "run a plan step as the next step (light steps: 200 with the state; heavy steps: "
        "202 with the job)",
        body="inputs",
    ),
    Route("POST", S + "/undo", "undo", "undo the last step"),
    Route("GET", S + "/plan", "get_plan", "the plan as a case file"),
    Route(
        "PUT",
        S + "/plan",
        "put_plan",
        "replace the plan by a case file's steps, replayed as a job (atomic)",
        body="case",
        success=202,
    ),
    Route("GET", S + "/jobs", "jobs", "every job of the session, oldest first"),
    Route("GET", S + "/jobs/{job_id}", "job", "one job: status, progress, error"),
    Route("POST", S + "/jobs/{job_id}/cancel", "cancel", "ask a running job to stop", success=202),
    Route(
        "GET",
        S + "/jobs/{job_id}/events",
        "job_events",
        "server-sent events of one job; the stream ends when the job does",
        media="text/event-stream",
    ),
    Route(
        "GET",
        S + "/events",
        "events",
        "server-sent events of the session (open-ended)",
        media="text/event-stream",
    ),
    Route("GET", S + "/exports", "exports", "the meshes that can be downloaded"),
    Route(
        "GET",
        S + "/exports/{step}/{artifact}.{format}",
        "export",
        "a mesh file of a done step (coordinates in mm): STL, PLY, OBJ surfaces; VTU FE meshes",
        media="model/stl",  # and the other formats' types (MEDIA_TYPES)
    ),
    Route("GET", S + "/results.json", "results_json", "inputs and results of every done step"),
    Route(
        "GET",
        S + "/results.csv",
        "results_csv",
        "the results as CSV (step, quantity, value)",
        media="text/csv",
    ),
)


_JOB = {
    "type": "object",
    "required": [
        "job_id",
        "kind",
        "step",
        "status",
        "progress",
        "message",
        "error",
        "error_code",
        "error_type",
    ],
    "properties": {
        "job_id": {"type": "string"},
        "kind": {"enum": ["step", "replay", "restore"]},
        "step": {"type": ["string", "null"]},
        "status": {"enum": ["queued", "running", "done", "failed", "cancelled", "interrupted"]},
        "progress": {"type": "number", "minimum": 0, "maximum": 1},
        "message": {"type": "string"},
        "error": {
            "type": ["string", "null"],
            "description": "why a failed job failed, in words (null unless failed)",
        },
        "error_code": {
            "type": ["string", "null"],
            "description": "stable code of the failure (null unless failed): the domain "
            "error's own (e.g. too_few_points, surface_split), invalid_input for other inputs "
            "the computation found bad, internal_error for a bug (see the server log); "
            "jobs stored by an older version read null",
        },
        "error_type": {
            "type": ["string", "null"],
            "description": "exception class name of an internal_error (null otherwise)",
        },
        "created": {"type": "number", "description": "Unix time, s"},
        "updated": {"type": "number", "description": "Unix time, s"},
    },
}
_STEP_RECORD = {
    "type": "object",
    "required": ["step", "inputs", "summary"],
    "properties": {
        "step": {"type": "string"},
        "inputs": {"type": "object", "description": "recorded inputs, mm, defaults filled in"},
        "summary": {"type": "object", "description": "results, mm (keys carry unit suffixes)"},
    },
}
_JOB_OR_NULL = {"oneOf": [{"$ref": "#/components/schemas/Job"}, {"type": "null"}]}
RESPONSE_SCHEMAS: dict[str, dict] = {
    "Job": _JOB,
    "State": {
        "type": "object",
        "required": [
            "session_id",
            "steps",
            "step_reached",
            "next_step",
            "plan_steps",
            "busy",
            "active_job",
            "last_job",
        ],
        "properties": {
            "session_id": {"type": "string"},
            "steps": {"type": "array", "items": _STEP_RECORD},
            "step_reached": {"type": ["string", "null"]},
            "next_step": {"type": ["string", "null"]},
            "plan_steps": {"type": "array", "items": {"type": "string"}},
            "busy": {"type": "boolean"},
            "active_job": _JOB_OR_NULL,
            "last_job": _JOB_OR_NULL,
        },
    },
    "SessionCreated": {
        "type": "object",
        "required": ["session_id", "token", "state"],
        "properties": {
            "session_id": {"type": "string"},
            "token": {"type": "string", "description": "send as 'Authorization: Bearer'"},
            "state": {"$ref": "#/components/schemas/State"},
        },
    },
    "StepResult": {
        "type": "object",
        "required": ["job"],
        "properties": {
            "job": {"$ref": "#/components/schemas/Job"},
            "state": {"$ref": "#/components/schemas/State"},
        },
    },
    "JobAccepted": {
        "type": "object",
        "required": ["job"],
        "properties": {"job": {"$ref": "#/components/schemas/Job"}},
    },
    "JobList": {
        "type": "object",
        "required": ["jobs"],
        "properties": {"jobs": {"type": "array", "items": {"$ref": "#/components/schemas/Job"}}},
    },
    "Results": {
        "type": "object",
        "required": ["session_id", "steps"],
        "properties": {
            "session_id": {"type": "string"},
            "steps": {"type": "array", "items": _STEP_RECORD},
        },
    },
    "Exports": {
        "type": "object",
        "required": ["exports"],
        "properties": {
            "exports": {
                "type": "array",
                "items": {
                    "type": "object",
                    "required": ["step", "artifact", "formats", "description", "urls"],
                    "properties": {
                        "step": {"type": "string"},
                        "artifact": {"type": "string"},
                        "formats": {"type": "array", "items": {"type": "string"}},
                        "description": {"type": "string"},
                        "urls": {"type": "object", "additionalProperties": {"type": "string"}},
                    },
                },
            }
        },
    },
}
"""Component schemas of JSON responses, by name."""
RESPONSE_OF_HANDLER = {
    "create": "SessionCreated",
    "state": "State",
    "run_step": "StepResult",
    "undo": "State",
    "get_plan": "Case",
    "put_plan": "JobAccepted",
    "jobs": "JobList",
    "job": "Job",
    "cancel": "Job",
    "exports": "Exports",
    "results_json": "Results",
}


class ApiServer(ThreadingHTTPServer):
    """The API server: ``ApiServer((host, port), manager)``; port 0 picks a free port
    (read ``server_address``). Call :meth:`stop` to end it and its event streams."""

    daemon_threads = True
    allow_reuse_address = True
    request_queue_size = 128

    def __init__(
        self,
        address: tuple[str, int],
        manager: SessionManager,
        sse_keepalive: float = SSE_KEEPALIVE_S,
    ):
        self.manager = manager
        self.sse_keepalive = sse_keepalive
        self.stopping = threading.Event()
        super().__init__(address, ApiHandler)
        self.host_names, self.any_ip_host = accepted_hosts(address[0])

    def accepts_host(self, authority: str) -> bool:
        """Whether a ``Host`` value (``name[:port]``, port 80 if none) names this server."""
        m = HOST_RE.fullmatch(authority)
        if m is None or int(m["port"] or 80) != self.server_address[1]:
            return False
        name = m["name"].lower()
        return name in self.host_names or (self.any_ip_host and _is_ip(name))

    @property
    def url(self) -> str:
        host, port = self.server_address[:2]
        return f"http://{host}:{port}"

    def stop(self) -> None:
        self.stopping.set()
        self.shutdown()
        self.server_close()


class ApiHandler(BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"
    timeout = 120  # s: idle keep-alive connections and stalled clients are dropped
    server_version = f"glossplan/{__version__}"
    server: ApiServer

    # dispatch

    def do_GET(self) -> None:
        self._dispatch("GET")

    def do_POST(self) -> None:
        self._dispatch("POST")

    def do_PUT(self) -> None:
        self._dispatch("PUT")

    def do_DELETE(self) -> None:
        self._dispatch("DELETE")

    def do_PATCH(self) -> None:
        self._dispatch("PATCH")

    def do_HEAD(self) -> None:
        self._dispatch("HEAD")

    def do_OPTIONS(self) -> None:
        self._dispatch("OPTIONS")

    def do_TRACE(self) -> None:
        self._dispatch("TRACE")

    def _dispatch(self, method: str) -> None:
        self._body_read = False
        try:
            path = self._target_path()
            self._check_origin()
            route, params = self._match(method, path)
            if "step" in params:  # a path's step names a plan step: 404 before the body is read
                self._check_step(params["step"])
            session = self._session(params["session_id"]) if route.auth else None
            try:
                body = self._read_body(route.body is not None)
            except TimeoutError:  # a client that stalled mid-body: drop it, nothing to answer
                self.close_connection = True
                return
            getattr(self, "h_" + route.handler)(session=session, body=body, **params)
        except SessionError as exc:
            self._error(exc.status, exc.code, exc.message, getattr(exc, "headers", None))
        except (BrokenPipeError, ConnectionResetError):
            self.close_connection = True
        except Exception:  # noqa: BLE001 -- answer 500 rather than drop the connection
            log.exception("internal error on %s %s", method, self.path)
            self._error(500, "internal", "internal server error")

    def _target_path(self) -> str:
        """The path of the request target (never decoded), once its host is checked: an
        origin-form target (``/path?query``) against the ``Host`` header, an absolute-form one
        (``http://host:port/path``) against its authority."""
        target = self.path
        if target.startswith("/"):
            hosts = self.headers.get_all("Host") or []
            if len(hosts) != 1:
                raise ApiError(
                    400,
                    "bad_host",
                    f"a request needs exactly one Host header, got {len(hosts)}",
                )
            self._check_host(hosts[0].strip())
            return target.partition("?")[0].partition("#")[0]
        try:
            parts = urlsplit(target)
        except ValueError:  # e.g. an unclosed IPv6 bracket
            parts = None
        if parts is not None and parts.scheme.lower() == "http" and parts.netloc:
            self._check_host(parts.netloc)
            return parts.path or "/"
        raise ApiError(
            400,
            "bad_request",
            f"the request target must be a path starting with '/' (or an http:// URL of this "
            f"server), not {target[:80]!r}",
        )

    def _check_host(self, authority: str) -> None:
        if not self.server.accepts_host(authority):
            port = self.server.server_address[1]
            names = ", ".join(f"{n}:{port}" for n in sorted(self.server.host_names))
            raise ApiError(
                421,
                "bad_host",
                f"host {authority[:100]!r} is not this server (use {names}); requests for "
                "other host names are refused to block DNS rebinding",
            )

    def _check_origin(self) -> None:
        """Refuse a request that a web page of another origin sent (browsers add ``Origin``
        to cross-origin requests; headless clients send none): no other site may create
        sessions or run steps through a surgeon's browser. The API's own origin is allowed."""
        origin = self.headers.get("Origin")
        if origin is None:
            return
        try:
            parts = urlsplit(origin.strip())
        except ValueError:
            parts = None
        if (
            parts is None
            or parts.scheme.lower() != "http"
            or not self.server.accepts_host(parts.netloc)
        ):
            raise ApiError(
                403,
                "cross_origin",
                f"requests from web pages of other origins are refused (Origin "
                f"{origin[:100]!r}); call the API from a script or the planner's own UI",
            )

    def _match(self, method: str, path: str) -> tuple[Route, dict]:
        allowed = []
        for route in ROUTES:
            m = route.regex.fullmatch(path)
            if m is None:
                continue
            if route.method == method:
                return route, {k: v for k, v in m.groupdict().items()}
            allowed.append(route.method)
        if allowed:
            raise ApiError(
                405,
                "method_not_allowed",
                f"{method} is not allowed on {path[:200]}; use {', '.join(allowed)}",
                {"Allow": ", ".join(allowed)},
            )
        raise ApiError(
            404, "unknown_route", f"no route {method} {path[:200]} (see /api/openapi.json)"
        )

    def _check_step(self, step: str) -> None:
        names = [s.name for s in self.server.manager.steps]
        if step not in names:
            raise ApiError(
                404, "unknown_step", f"no plan step '{step}'; the steps are: {', '.join(names)}"
            )

    def _session(self, session_id: str) -> Session:
        header = self.headers.get("Authorization")
        if header is None:
            raise ApiError(
                401,
                "unauthorized",
                "missing 'Authorization: Bearer <token>' header",
                {"WWW-Authenticate": "Bearer"},
            )
        scheme, _, token = header.partition(" ")
        if scheme.lower() != "bearer" or not token.strip():
            raise ApiError(
                401,
                "unauthorized",
                "the Authorization header must read 'Bearer <token>'",
                {"WWW-Authenticate": "Bearer"},
            )
        return self.server.manager.get(session_id, token.strip())

    def _read_body(self, wanted: bool):
        """The parsed JSON body (None when empty) for routes that take one. A route that
        takes none accepts an empty body, ``{}`` or ``null``, and refuses anything else (400)
        before it acts."""
        if "chunked" in self.headers.get("Transfer-Encoding", "").lower():
            self.close_connection = True
            raise ApiError(
                411,
                "length_required",
                "chunked request bodies are not accepted; send Content-Length",
            )
        lengths = self.headers.get_all("Content-Length") or []
        if len(lengths) > 1:
            self.close_connection = True
            raise ApiError(400, "bad_request", "a request may have one Content-Length header")
        raw_length = (lengths[0] if lengths else "0").strip() or "0"
        if not (raw_length.isascii() and raw_length.isdigit()):
            self.close_connection = True
            raise ApiError(400, "bad_request", f"invalid Content-Length {raw_length!r}")
        length = int(raw_length)
        if length > MAX_BODY_BYTES:
            raise ApiError(
                413,
                "body_too_large",
                f"request body of {length} bytes is over the limit of {MAX_BODY_BYTES} bytes",
            )
        data = self.rfile.read(length) if length else b""
        self._body_read = True
        if not wanted:
            if data.strip() not in (b"", b"{}", b"null"):
                raise ApiError(
                    400, "bad_request", "this route takes no request body; send none (or {})"
                )
            return None
        if not data:
            return None
        ctype = self.headers.get("Content-Type", "application/json").split(";")[0].strip()
        if ctype.lower() != "application/json":
            raise ApiError(
                415,
                "unsupported_media_type",
                f"request bodies must be application/json, not {ctype!r}",
            )
        try:
            value = json.loads(data.decode("utf-8"), parse_constant=_reject_constant)
        except UnicodeDecodeError:
            raise ApiError(400, "bad_json", "the request body is not UTF-8") from None
        except RecursionError:
            raise ApiError(
                400, "bad_json", "the request body's JSON is nested too deeply"
            ) from None
        except json.JSONDecodeError as exc:
            raise ApiError(400, "bad_json", f"the request body is not valid JSON: {exc}") from None
        except ValueError as exc:
            raise ApiError(400, "bad_json", f"the request body is not valid JSON: {exc}") from None
        if json_depth(value) > MAX_JSON_DEPTH:
            raise ApiError(
                400,
                "bad_json",
                f"the request body's JSON is nested more than {MAX_JSON_DEPTH} levels deep",
            )
        if value is None:
            raise ApiError(
                422,
                "invalid_input",
                "the request body must be a JSON object, not null (send no body, or {}, for "
                "the defaults)",
            )
        return value

    # responses

    def _send(self, status: int, data: bytes, media: str, headers: dict | None = None) -> None:
        self.send_response(status)
        self.send_header("Content-Type", media)
        self.send_header("Content-Length", str(len(data)))
        self.send_header("Cache-Control", "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")
        for k, v in (headers or {}).items():
            self.send_header(k, v)
        if self.close_connection:
            self.send_header("Connection", "close")
        self.end_headers()
        if self.command != "HEAD":  # a HEAD answer has headers only
            self.wfile.write(data)

    def _json(self, status: int, value, headers: dict | None = None) -> None:
        data = json.dumps(value, allow_nan=False).encode()
        self._send(status, data, "application/json", headers)

    def _error(self, status: int, code: str, message: str, headers: dict | None = None) -> None:
        if not self._body_read:
            self._discard_body()
        if len(message) > MAX_MESSAGE_CHARS:
            message = message[:MAX_MESSAGE_CHARS] + " … (cut)"
        try:
            self._json(status, {"error": {"code": code, "message": message}}, headers)
        except (BrokenPipeError, ConnectionResetError):
            self.close_connection = True

    def _discard_body(self) -> None:
        raw = self.headers.get("Content-Length", "0").strip() or "0"
        length = int(raw) if raw.isascii() and raw.isdigit() else DRAIN_LIMIT_BYTES + 1
        if "chunked" in self.headers.get("Transfer-Encoding", "").lower():
            length = DRAIN_LIMIT_BYTES + 1
        if length > DRAIN_LIMIT_BYTES:
            self.close_connection = True
            return
        while length > 0:
            chunk = self.rfile.read(min(length, 1 << 16))
            if not chunk:
                break
            length -= len(chunk)
        self._body_read = True

    def send_error(self, code: int, message: str | None = None, explain: str | None = None):
        """JSON errors also for what http.server rejects itself (bad request lines, unknown
        methods)."""
        self.close_connection = True
        self._body_read = True
        self.request_version = "HTTP/1.1"  # answer with a status line even to non-HTTP input
        codes = {
            400: "bad_request",
            414: "uri_too_long",
            431: "headers_too_large",
            501: "not_implemented",
            505: "bad_request",
        }
        try:
            self._json(
                code,
                {
                    "error": {
                        "code": codes.get(code, "bad_request"),
                        "message": message or self.responses.get(code, ("",))[0],
                    }
                },
            )
        except (BrokenPipeError, ConnectionResetError):
            pass

    def log_message(self, format: str, *args) -> None:  # noqa: A002 -- http.server's name
        log.debug("%s %s", self.address_string(), format % args)

    # route handlers: h_<Route.handler>(session, body, **path parameters)

    def h_openapi(self, session, body) -> None:
        self._json(200, openapi(self.server.manager))

    def h_steps(self, session, body) -> None:
        self._json(
            200,
            {
                "steps": [
                    {"name": s.name, "title": s.title, "heavy": s.heavy, "inputs": s.input_schema}
                    for s in self.server.manager.steps
                ]
            },
        )

    def h_create(self, session, body) -> None:
        session_id, token = self.server.manager.create()
        state = self.server.manager.get(session_id, token).state()
        self._json(
            201,
            {"session_id": session_id, "token": token, "state": state},
            {"Location": f"/api/sessions/{session_id}"},
        )

    def h_state(self, session, body, session_id) -> None:
        self._json(200, session.state())

    def h_run_step(self, session, body, session_id, step) -> None:
        job = session.run_step(step, {} if body is None else body)
        if job.finished:
            self._json(200, {"job": job.to_dict(), "state": session.state()})
        else:
            self._json(
                202,
                {"job": job.to_dict()},
                {"Location": f"/api/sessions/{session_id}/jobs/{job.id}"},
            )

    def h_undo(self, session, body, session_id) -> None:
        self._json(200, session.undo())

    def h_get_plan(self, session, body, session_id) -> None:
        self._json(200, session.plan())

    def h_put_plan(self, session, body, session_id) -> None:
        if body is None:
            raise ApiError(400, "bad_request", "PUT plan needs a case file as its JSON body")
        job = session.replay(body)
        self._json(
            202, {"job": job.to_dict()}, {"Location": f"/api/sessions/{session_id}/jobs/{job.id}"}
        )

    def h_jobs(self, session, body, session_id) -> None:
        self._json(200, {"jobs": session.jobs()})

    def h_job(self, session, body, session_id, job_id) -> None:
        self._json(200, session.job(job_id))

    def h_cancel(self, session, body, session_id, job_id) -> None:
        self._json(202, session.cancel(job_id))

    def h_exports(self, session, body, session_id) -> None:
        items = session.exports()
        for item in items:
            base = f"/api/sessions/{session_id}/exports/{item['step']}/{item['artifact']}"
            item["urls"] = {f: f"{base}.{f}" for f in item["formats"]}
        self._json(200, {"exports": items})

    def h_export(self, session, body, session_id, step, artifact, format) -> None:  # noqa: A002
        data, media = session.export(step, artifact, format)
        self._send(
            200,
            data,
            media,
            {"Content-Disposition": f'attachment; filename="{step}_{artifact}.{format}"'},
        )

    def h_results_json(self, session, body, session_id) -> None:
        self._json(200, session.results())

    def h_results_csv(self, session, body, session_id) -> None:
        self._send(
            200,
            session.results_csv().encode(),
            "text/csv; charset=utf-8",
            {"Content-Disposition": 'attachment; filename="results.csv"'},
        )

    def h_events(self, session, body, session_id) -> None:
        self._stream(session, lambda: {"type": "state", "state": session.state()}, None)

    def h_job_events(self, session, body, session_id, job_id) -> None:
        session.job(job_id)  # 404 before the stream starts
        live = session.live_job(job_id)

        def first() -> dict:
            return {"type": "job", "job": session.job(job_id)}

        def ended(event: dict | None) -> bool:
            if event is not None and event["type"] == "job" and event["job"]["job_id"] == job_id:
                return event["job"]["status"] in ("done", "failed", "cancelled", "interrupted")
            return live is None or live.finished

        self._stream(session, first, ended, job_id)

    def _stream(
        self,
        session: Session,
        first: Callable[[], dict],
        ended: Callable[[dict | None], bool] | None,
        job_id: str | None = None,
    ) -> None:
        events: queue.Queue = queue.Queue(SSE_QUEUE_LIMIT)

        def enqueue(event: dict) -> None:
            if (
                job_id is not None
                and event.get("job_id", event.get("job", {}).get("job_id")) != job_id
            ):
                return
            try:
                events.put_nowait(event)
            except queue.Full:
                log.warning("event stream of session %s is behind; dropping an event", session.id)

        unsubscribe = session.subscribe(enqueue)
        self.close_connection = True
        try:
            self.send_response(200)
            self.send_header("Content-Type", "text/event-stream")
            self.send_header("Cache-Control", "no-store")
            self.send_header("Connection", "close")
            self.end_headers()
            event = first()
            self._sse(event)
            if ended is not None and ended(event):
                return
            while not self.server.stopping.is_set():
                try:
                    event = events.get(timeout=self.server.sse_keepalive)
                except queue.Empty:
                    self.wfile.write(b": keepalive\n\n")
                    self.wfile.flush()
                    if ended is not None and ended(None):
                        self._sse(first())
                        return
                    continue
                self._sse(event)
                if ended is not None and ended(event):
                    return
        except (BrokenPipeError, ConnectionResetError):
            pass
        finally:
            unsubscribe()

    def _sse(self, event: dict) -> None:
        data = json.dumps(event, allow_nan=False)
        self.wfile.write(f"event: {event['type']}\ndata: {data}\n\n".encode())
        self.wfile.flush()


def accepted_hosts(bound: str) -> tuple[frozenset[str], bool]:
    """The host names (lower case; IPv6 in brackets) a server bound to address ``bound``
    answers to, and whether it answers to any IP address too (bound to all interfaces:
    an IP address in ``Host`` cannot be rebound to another server, only a name can)."""
    names = set(LOOPBACK_HOSTS)
    wildcard = bound in WILDCARD_ADDRESSES
    if wildcard:
        names.update(n.lower() for n in (socket.gethostname(), socket.getfqdn()) if n)
    else:
        name = bound.lower()
        names.add(f"[{name}]" if ":" in name else name)
    return frozenset(names), wildcard


def _is_ip(name: str) -> bool:
    try:
        ipaddress.ip_address(name[1:-1] if name.startswith("[") else name)
    except ValueError:
        return False
    return True


def json_depth(value) -> int:
    """How deeply arrays and objects nest in a parsed JSON value (a scalar: 0), counted
    without recursion."""
    deepest, stack = 0, [(value, 1)]
    while stack:
        item, depth = stack.pop()
        children = (
            item.values() if isinstance(item, dict) else item if isinstance(item, list) else None
        )
        if children is None:
            continue
        deepest = max(deepest, depth)
        stack.extend((c, depth + 1) for c in children if isinstance(c, dict | list))
    return deepest


def _reject_constant(name: str):
    raise ValueError(f"{name} is not a JSON number")


def openapi(manager: SessionManager) -> dict:
    """The OpenAPI 3.1 description of :data:`ROUTES` (step routes one per registered step)."""
    error = {"$ref": "#/components/schemas/Error"}
    paths: dict = {}
    for route in ROUTES:
        templates = [(route.template, None)]
        if "{step}" in route.template and route.handler == "run_step":
            templates = [(route.template.replace("{step}", s.name), s) for s in manager.steps]
        for template, spec in templates:
            op: dict = {
                "summary": route.summary
                if spec is None
                else f"{spec.title}: run as the next plan step ("
                + ("heavy: 202 with a job to follow" if spec.heavy else "light: 200 with the state")
                + ")",
                "operationId": route.handler if spec is None else f"run_step_{spec.name}",
                "parameters": [
                    {"name": p, "in": "path", "required": True, "schema": {"type": "string"}}
                    for p in re.findall(r"{(\w+)}", template)
                ],
                "responses": {
                    str(route.success): {
                        "description": "success",
                        "content": {
                            media: (
                                {
                                    "schema": {
                                        "$ref": "#/components/schemas/"
                                        + RESPONSE_OF_HANDLER[route.handler]
                                    }
                                }
                                if route.handler in RESPONSE_OF_HANDLER
                                else {}
                            )
                            for media in (
                                sorted(set(MEDIA_TYPES.values()))  # by the file's format
                                if route.handler == "export"
                                else [route.media]
                            )
                        },
                    },
                    "4XX": {
                        "description": "the request was refused; nothing changed",
                        "content": {"application/json": {"schema": error}},
                    },
                },
            }
            if route.auth:
                op["security"] = [{"bearer": []}]
            else:
                op["security"] = []
            if spec is not None:
                op["requestBody"] = {
                    "required": False,
                    "content": {
                        "application/json": {
                            "schema": {"$ref": f"#/components/schemas/{spec.name}_inputs"}
                        }
                    },
                }
                op["responses"]["202"] = {
                    "description": "heavy step: queued as a job",
                    "content": {
                        "application/json": {"schema": {"$ref": "#/components/schemas/StepResult"}}
                    },
                }
            elif route.body == "case":
                op["requestBody"] = {
                    "required": True,
                    "content": {
                        "application/json": {"schema": {"$ref": "#/components/schemas/Case"}}
                    },
                }
            paths.setdefault(template, {})[route.method.lower()] = op
    schemas = {
        "Error": {
            "type": "object",
            "required": ["error"],
            "properties": {
                "error": {
                    "type": "object",
                    "required": ["code", "message"],
                    "properties": {"code": {"type": "string"}, "message": {"type": "string"}},
                }
            },
        },
        "Case": {k: v for k, v in manager.case_schema.items() if k not in ("$schema", "$id")},
        **RESPONSE_SCHEMAS,
    }
    for spec in manager.steps:
        schemas[f"{spec.name}_inputs"] = spec.input_schema
    return {
        "openapi": "3.1.0",
        "info": {
            "title": "glossplan planning API",
            "version": __version__,
            "description": "Sessions, plans, jobs and exports of the glossectomy "
            "planner. Lengths in millimetres.",
        },
        "paths": paths,
        "components": {
            "schemas": schemas,
            "securitySchemes": {"bearer": {"type": "http", "scheme": "bearer"}},
        },
    }


def start_api(manager: SessionManager, host: str, port: int) -> tuple[ApiServer, threading.Thread]:
    """Start the API server on a daemon thread; returns the server and its thread."""
    server = ApiServer((host, port), manager)
    thread = threading.Thread(
        target=server.serve_forever,
        kwargs={"poll_interval": 0.1},
        name="glossplan-api",
        daemon=True,
    )
    thread.start()
    return server, thread
