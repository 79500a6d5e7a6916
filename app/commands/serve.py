"""``glossplan serve``: the planning backend: the HTTP JSON API (``--api-port``) on one
session manager and data directory. ``--port`` is the web UI's port.

Runs until interrupted (Ctrl-C or SIGTERM). Binds 127.0.0.1 unless ``--host`` says otherwise.
"""

from __future__ import annotations

import signal
import threading

from app.cli import CliError


def add_parser(sub) -> None:
    p = sub.add_parser("serve", help="serve the planner: HTTP JSON API (and the web UI)")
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
    p.set_defaults(run=run)


def run(args) -> int:
    from app.api import start_api
    from app.session import SessionManager
    from app.store import Store, StoreError

    for name in ("port", "api_port"):
        value = getattr(args, name)
        if not 0 <= value <= 65535:
            raise CliError(f"--{name.replace('_', '-')} must be in 0..65535, got {value}")
    if args.port == args.api_port and args.port != 0:
        raise CliError(f"--port and --api-port must differ (both {args.port})")
    try:
        store = Store(args.data_dir)
    except StoreError as exc:
        raise CliError(str(exc)) from None
    manager = SessionManager(store)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        api, _ = start_api(manager, args.host, args.api_port)
    except OSError as exc:
        store.close()
        raise CliError(f"cannot listen on {args.host}:{args.api_port}: {exc}") from None

    print(f"glossplan data dir: {store.data_dir}", flush=True)
    if store.recovered_jobs:
        print(
            f"glossplan: {store.recovered_jobs} job(s) of a previous run were interrupted",
            flush=True,
        )
    print(f"glossplan API: {api.url}/api  (OpenAPI: {api.url}/api/openapi.json)", flush=True)
    try:
        stop.wait()
    except KeyboardInterrupt:
        pass
    finally:
        api.stop()
        manager.close()
        store.close()
    return 0
