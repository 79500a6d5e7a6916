"""A tab's drawing thread: session events arrive on the session worker's thread and viser
callbacks on viser's thread pool; both post small tasks here, so neither waits for drawing and
drawing never races with itself."""

from __future__ import annotations

import threading
from collections.abc import Callable


class Painter:
    """Runs posted tasks one at a time, in order, on its own daemon thread.

    Tasks are keyed: posting a key that is still pending replaces that task (in place), so a
    burst of suturing frames or progress updates collapses to the latest one. ``on_error(exc)``
    is called (on this thread) for an exception a task raises; the thread goes on.
    """

    def __init__(self, name: str, on_error: Callable[[BaseException], None]):
        self._on_error = on_error
        self._pending: dict[str, Callable[[], None]] = {}
        self._cv = threading.Condition()
        self._closed = False
        self._busy = False
        self._thread = threading.Thread(target=self._run, name=f"glossplan-ui-{name}", daemon=True)
        self._thread.start()

    def post(self, key: str, task: Callable[[], None]) -> None:
        with self._cv:
            if self._closed:
                return
            self._pending[key] = task
            self._cv.notify()

    def idle(self, timeout: float | None = None) -> bool:
        """Wait until no task is pending or running; False on timeout."""
        with self._cv:
            return self._cv.wait_for(lambda: not self._pending and not self._busy, timeout)

    def close(self) -> None:
        with self._cv:
            self._closed = True
            self._pending.clear()
            self._cv.notify_all()

    def _run(self) -> None:
        while True:
            with self._cv:
                self._busy = False
                self._cv.notify_all()
                self._cv.wait_for(lambda: self._pending or self._closed)
                if self._closed:
                    return
                key = next(iter(self._pending))
                task = self._pending.pop(key)
                self._busy = True
            try:
                task()
            except Exception as exc:  # noqa: BLE001 -- report it; the tab stays usable
                self._on_error(exc)
