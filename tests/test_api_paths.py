"""No request reaches the filesystem outside what the API builds in memory, links planted in
the data directory are never followed, and requests for other host names (DNS rebinding) are
refused before they change anything."""

from __future__ import annotations

import socket
import sqlite3

import pytest
from test_api_client import Client, load_case, server  # noqa: F401 -- fixture

from app.api import ApiServer, accepted_hosts
from app.session import SessionManager
from app.store import SCRATCH_PREFIX, Store, StoreError

CASE = load_case("example_lateral_border.json")
SECRET = b"glossplan-test-secret-4711"


def _raw(host: str, port: int, request: bytes) -> bytes:
    with socket.create_connection((host, port), timeout=10) as s:
        s.sendall(request)
        reply = b""
        while chunk := s.recv(4096):
            reply += chunk
    return reply


def _session_count(manager) -> int:
    with sqlite3.connect(manager.store.data_dir / "glossplan.sqlite3") as db:
        return db.execute("SELECT COUNT(*) FROM sessions").fetchone()[0]


def test_missing_or_repeated_host_header_is_refused(server):  # noqa: F811
    url, manager = server
    c = Client(url)
    before = _session_count(manager)
    for headers, words in ((b"", b"got 0"), (b"Host: evil.example\r\n" * 2, b"got 2")):
        reply = _raw(
            c.host,
            c.port,
            b"POST /api/sessions HTTP/1.1\r\nConnection: close\r\n"
            + headers
            + b"Content-Length: 0\r\n\r\n",
        )
        assert reply.startswith(b"HTTP/1.1 400"), reply[:200]
        assert b'"bad_host"' in reply and words in reply
    assert _session_count(manager) == before


def test_rebound_host_creates_no_session(server):  # noqa: F811
    url, manager = server
    c = Client(url)
    before = _session_count(manager)
    r = c.post("/api/sessions", headers={"Host": f"rebind.example:{c.port}"})
    assert r.status == 421 and r.error_code == "bad_host"
    assert _session_count(manager) == before
    for host in (f"localhost:{c.port}", f"127.0.0.1:{c.port}", f"LOCALHOST:{c.port}"):
        r = c.get("/api/steps", headers={"Host": host})
        assert r.status == 200, (host, r.body)


def test_accepted_hosts_follow_the_bound_address():
    names, any_ip = accepted_hosts("127.0.0.1")
    assert names == {"localhost", "127.0.0.1", "[::1]"} and not any_ip
    names, any_ip = accepted_hosts("planner.example.org")
    assert "planner.example.org" in names and not any_ip
    names, any_ip = accepted_hosts("0.0.0.0")
    assert socket.gethostname().lower() in names and any_ip


def test_wildcard_bind_accepts_ip_addresses_but_not_other_names(tmp_path):
    store = Store(tmp_path)
    m = SessionManager(store, session_idle_s=None)
    srv = ApiServer(("127.0.0.1", 0), m)
    try:
        srv.host_names, srv.any_ip_host = accepted_hosts("0.0.0.0")  # as if bound to all
        port = srv.server_address[1]
        assert srv.accepts_host(f"192.0.2.7:{port}")
        assert srv.accepts_host(f"[2001:db8::1]:{port}")
        assert srv.accepts_host(f"{socket.gethostname()}:{port}")
        assert not srv.accepts_host(f"evil.example:{port}")
        assert not srv.accepts_host(f"192.0.2.7:{port + 1}")
        assert not srv.accepts_host(f"192.0.2.7.evil.example:{port}")
    finally:
        srv.server_close()
        m.close()
        store.close()


def test_links_in_the_data_dir_are_never_followed(server, tmp_path):  # noqa: F811
    """Links named like route parts, pointing at a secret outside the data dir: every export
    and traversal request answers without it."""
    url, manager = server
    outside = tmp_path / "outside"
    outside.mkdir()
    for name in ("surface.stl", "passwd", "preop_surface.stl"):
        (outside / name).write_bytes(SECRET)
    data_dir = manager.store.data_dir
    for name in ("preop", "exports", "sessions", "api"):
        (data_dir / name).symlink_to(outside, target_is_directory=True)
    try:
        session_id, c = Client(url).new_session()
        assert c.run_step(session_id, "preop", CASE["steps"][0]["inputs"])["status"] == "done"
        s = f"/api/sessions/{session_id}"
        paths = [
            s + "/exports/preop/surface.stl",
            s + "/exports/preop/..%2f..%2fpreop%2fsurface.stl",
            s + "/exports/preop/../../preop/surface.stl",
            "/api/sessions/../../preop/surface.stl",
            "/preop/surface.stl",
            "/api/preop/surface.stl",
            "/exports/passwd",
            s + "/exports/" + str(outside) + "/surface.stl",
        ]
        for path in paths:
            r = c.get(path)
            assert SECRET not in r.body, path
            assert r.status in (200, 404), (path, r.status, r.body)
        r = c.get(paths[0])  # the mesh, built in memory
        assert r.status == 200 and r.headers["Content-Type"] == "model/stl" and r.body
    finally:
        for name in ("preop", "exports", "sessions", "api"):
            (data_dir / name).unlink()
    assert all((outside / n).read_bytes() == SECRET for n in ("surface.stl", "passwd"))


def test_linked_scratch_dir_is_refused_and_its_target_left_alone(tmp_path):
    outside = tmp_path / "outside"
    (outside / "keep").mkdir(parents=True)
    (outside / "keep" / "file").write_bytes(SECRET)
    (outside / "file").write_bytes(SECRET)
    data_dir = tmp_path / "data"
    data_dir.mkdir()
    (data_dir / "scratch").symlink_to(outside, target_is_directory=True)
    with pytest.raises(StoreError, match="scratch.*link"):
        Store(data_dir)
    assert (outside / "file").read_bytes() == SECRET
    assert (outside / "keep" / "file").read_bytes() == SECRET
    assert not (data_dir / "glossplan.sqlite3").exists()  # refused before anything was made


def test_links_left_in_scratch_are_removed_not_followed(tmp_path):
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "file").write_bytes(SECRET)
    Store(tmp_path / "data").close()
    scratch = tmp_path / "data" / "scratch"
    (scratch / f"{SCRATCH_PREFIX}dir_link").symlink_to(outside, target_is_directory=True)
    (scratch / f"{SCRATCH_PREFIX}file_link").symlink_to(outside / "file")
    (scratch / f"{SCRATCH_PREFIX}leftover").mkdir()
    (scratch / f"{SCRATCH_PREFIX}leftover" / "mesh.vtu").write_bytes(b"x")
    Store(tmp_path / "data").close()
    assert list(scratch.iterdir()) == []
    assert (outside / "file").read_bytes() == SECRET


def test_a_data_directory_keeps_files_that_glossplan_did_not_make(tmp_path):
    """An existing folder used as the data directory may have a scratch/ of its own: only
    glossplan's export folders are cleared from it."""
    data_dir = tmp_path / "folder"
    (data_dir / "scratch" / "notes").mkdir(parents=True)
    (data_dir / "scratch" / "notes" / "thesis.txt").write_bytes(SECRET)
    (data_dir / "scratch" / "draft.txt").write_bytes(SECRET)
    Store(data_dir).close()
    Store(data_dir).close()
    assert (data_dir / "scratch" / "notes" / "thesis.txt").read_bytes() == SECRET
    assert (data_dir / "scratch" / "draft.txt").read_bytes() == SECRET
