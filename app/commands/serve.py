"""``glossplan serve``: the planner's servers on one session manager and data directory: the
HTTP JSON API on ``--api-port`` and the web UI on ``--port``.

Each server is started by a starter in :data:`STARTERS`: ``starter(manager, args) ->
Service``. The web UI joins by adding its starter there. Runs until interrupted (Ctrl-C or
SIGTERM); binds 127.0.0.1 unless ``--host`` says otherwise.
"""

from __future__ import annotations

import os
import signal
import threading
from collections.abc import Callable
from dataclasses import dataclass

from app.cli import CliError


@dataclass(frozen=True)
class Service:
    """A started server: its label and address (printed) and how to stop it."""

    name: str
    url: str
    stop: Callable[[], None]


def start_api_service(manager, args) -> Service:
    from app.api import start_api

    server, _ = start_api(manager, args.host, args.api_port)
    return Service(
        "API", f"{server.url}/api  (OpenAPI: {server.url}/api/openapi.json)", server.stop
    )


def start_ui_service(manager, args) -> Service:
    from app.ui.app import start_ui

    server = start_ui(manager, args.host, args.port)
    if args.port != 0 and server.get_port() != args.port:  # viser moved to the next free port
        taken = server.get_port()
        server.stop()
        raise OSError(
            f"the UI port {args.port} is in use (by another program or another glossplan); "
            f"pick another with --port (viser had moved to {taken})"
        )
    return Service("UI", f"http://{args.host}:{server.get_port()}/", server.stop)


STARTERS: tuple[Callable, ...] = (start_api_service, start_ui_service)
"""What ``serve`` starts, in order."""


def add_parser(sub) -> None:
    p = sub.add_parser("serve", help="serve the planner: HTTP JSON API and web UI")
    p.add_argument(
        "--host", default="127.0.0.1", help="address to bind (default 127.0.0.1: this machine only)"
    )
    p.add_argument("--port", type=int, default=8080, help="web UI port (default 8080)")
    p.add_argument(
        "--api-port",
        type=int,
        default=8081,
        help="HTTP JSON API port (default 8081; 0 picks a free port)",
    )
    p.add_argument(
        "--data-dir",
        default=None,
        metavar="DIR",
        help="where sessions and plans are stored (default: the user data dir)",
    )
    p.add_argument(
        "--session-idle",
        type=float,
        default=600.0,
        metavar="S",
        help="a session unused this long leaves memory (its plan stays saved and is loaded "
        "again on its next request), s (default 600)",
    )
    p.add_argument(
        "--max-sessions",
        type=int,
        default=256,
        metavar="N",
        help="most sessions kept in memory; beyond it the least recently used idle ones "
        "leave it (default 256)",
    )
    p.set_defaults(run=run)


def run(args) -> int:
    from app.session import SessionManager
    from app.store import Store, StoreError

    for name in ("port", "api_port"):
        value = getattr(args, name)
        if not 0 <= value <= 65535:
            raise CliError(f"--{name.replace('_', '-')} must be in 0..65535, got {value}")
    if args.port == args.api_port and args.port != 0:
        raise CliError(f"--port and --api-port must differ (both {args.port})")
    if not args.session_idle > 0 or args.session_idle == float("inf"):
        raise CliError(
            f"--session-idle must be a positive number of seconds, got {args.session_idle}"
        )
    if args.max_sessions < 1:
        raise CliError(f"--max-sessions must be at least 1, got {args.max_sessions}")
    if args.data_dir is not None and not args.data_dir.strip():
        raise CliError("--data-dir is empty: name the folder for the saved plans")
    if args.data_dir is not None and os.path.exists(args.data_dir):
        if not os.path.isdir(args.data_dir):  # "[Errno 17] File exists" said nothing
            raise CliError(f"--data-dir {args.data_dir!r} is a file, not a folder")
    try:
        store = Store(args.data_dir)
    except StoreError as exc:
        raise CliError(str(exc)) from None
    manager = SessionManager(
        store, session_idle_s=args.session_idle, max_live_sessions=args.max_sessions
    )
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    services: list[Service] = []
    try:
        for starter in STARTERS:
            try:
                services.append(starter(manager, args))
            except OSError as exc:
                raise CliError(f"cannot start the servers on {args.host}: {exc}") from None
        print(f"glossplan data dir: {store.data_dir}", flush=True)
        if store.recovered_jobs:
            print(
                f"glossplan: {store.recovered_jobs} job(s) of a previous run were interrupted",
                flush=True,
            )
        for service in services:
            print(f"glossplan {service.name}: {service.url}", flush=True)
        stop.wait()
    except KeyboardInterrupt:
        pass
    finally:
        for service in reversed(services):
            service.stop()
        manager.close()
        store.close()
    return 0
