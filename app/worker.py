"""One worker thread per session: runs the session's computations one at a time, off the
caller's thread, with progress, cooperative cancellation and events.

- :class:`Job`: one unit of work (a plan step, a replay, a restore of cached values). Its
  ``status`` goes ``queued`` -> ``running`` -> ``done`` | ``failed`` | ``cancelled``;
  ``interrupted`` is only ever read back from the store (the process died mid-job).
- :class:`Progress`: handed to the task; ``progress(fraction, message, frame=None)`` reports
  progress (and optionally a frame: a small JSON-able dict, e.g. deformed vertices during
  suturing) and raises :class:`Cancelled` once a cancel was requested, so a task stops at its
  next report. ``progress.check()`` only checks; ``progress.stop_event`` is set by a cancel,
  for computations that can stop between their own reports (the suture's time steps).
- :class:`SessionWorker`: a FIFO of jobs served by one thread, started on demand and ended
  after ``idle_timeout`` seconds without work (so idle sessions hold no thread). A shared
  semaphore bounds how many sessions compute at once.

A task commits its own result: it calls ``job.finish_done(commit)``, which runs ``commit``
under the job's lock only if no cancel was requested, so a job is cancelled or done, never
both.

A failed job says why in three fields: ``error`` (the exception's own message, ``str(exc)``),
``error_code`` (stable and machine-readable: the exception's ``code`` attribute where it has
one, e.g. the resection errors of :mod:`sim.resection.errors`; ``invalid_input`` for any other
:class:`ValueError`, i.e. inputs the computation found bad; ``internal_error`` for anything
else, a bug) and ``error_type`` (the exception's class name, only for ``internal_error``;
details are in the server log). A job that did not fail has all three ``None``.
"""

from __future__ import annotations

import contextlib
import logging
import queue
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field

log = logging.getLogger(__name__)

FINAL_STATUSES = ("done", "failed", "cancelled", "interrupted")
INVALID_INPUT = "invalid_input"
"""``error_code`` of a job failed by a :class:`ValueError` without a code of its own."""
INTERNAL_ERROR = "internal_error"
"""``error_code`` of a job failed by an unexpected exception (not a :class:`ValueError`)."""


class Cancelled(Exception):
    """Raised inside a task once its job was asked to cancel."""


@dataclass
class Job:
    """A unit of work of one session. Mutable; read it through :meth:`to_dict`."""

    id: str
    kind: str  # "step" | "replay" | "restore"
    step: str | None
    inputs: dict
    status: str = "queued"
    progress: float = 0.0
    message: str = ""
    error: str | None = None
    error_code: str | None = None
    error_type: str | None = None
    created: float = field(default_factory=time.time)
    updated: float = field(default_factory=time.time)
    cancel_requested: bool = False
    cancel_event: threading.Event = field(default_factory=threading.Event, repr=False)
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)
    _finished: threading.Event = field(default_factory=threading.Event, repr=False)

    def to_dict(self) -> dict:
        """JSON view: ``job_id, kind, step, status, progress (0..1), message, error,
        error_code, error_type, created, updated`` (see the module docstring)."""
        return {
            "job_id": self.id,
            "kind": self.kind,
            "step": self.step,
            "status": self.status,
            "progress": self.progress,
            "message": self.message,
            "error": self.error,
            "error_code": self.error_code,
            "error_type": self.error_type,
            "created": self.created,
            "updated": self.updated,
        }

    @property
    def finished(self) -> bool:
        return self.status in FINAL_STATUSES

    def wait(self, timeout: float | None = None) -> bool:
        """Block until the job is finished; False on timeout."""
        return self._finished.wait(timeout)

    def request_cancel(self) -> bool:
        """Ask the job to stop; False if it already finished."""
        with self._lock:
            if self.finished:
                return False
            self.cancel_requested = True
            self.cancel_event.set()
            return True

    def finish_done(self, commit: Callable[[], None]) -> None:
        """Run ``commit`` and mark the job done, unless a cancel was requested (then raise
        :class:`Cancelled` and commit nothing). ``updated`` is set before ``commit`` runs, so
        that the commit can store the very time the job reports."""
        with self._lock:
            if self.cancel_requested:
                raise Cancelled
            self.updated = time.time()
            commit()
            self.status = "done"
            self.progress = 1.0


class Progress:
    """Progress reporter handed to a task (see the module docstring)."""

    def __init__(self, job: Job, emit: Callable[[dict], None]):
        self._job = job
        self._emit = emit

    def check(self) -> None:
        if self._job.cancel_requested:
            raise Cancelled

    @property
    def stop_event(self) -> threading.Event:
        """Set once a cancel was requested (for a computation's own stop checks)."""
        return self._job.cancel_event

    def __call__(self, fraction: float, message: str = "", frame: dict | None = None) -> None:
        self.check()
        job = self._job
        job.progress = min(max(float(fraction), 0.0), 1.0)
        job.message = message
        job.updated = time.time()
        self._emit({"type": "job", "job": job.to_dict()})
        if frame is not None:
            self._emit({"type": "frame", "job_id": job.id, "frame": frame})


Task = Callable[[Progress], None]


class SessionWorker:
    """Runs one session's jobs in order on its own thread.

    ``persist(job)`` saves a job's status change (not called for ``done``: the task's commit
    does that atomically with its result); ``finished(job)`` is called once a job reached its
    final status, before its waiters wake; ``emit(event)`` publishes an event dict (a job's
    final event, and what subscribers emit in answer to it, also come before its waiters wake,
    so a caller that waited sees every event of the job before its own next ones); ``slots``
    bounds concurrent computations across sessions (a job submitted with ``slot=False``, a
    light step of milliseconds that a request waits for, runs without one, so other sessions'
    long jobs do not hold it up).
    """

    def __init__(
        self,
        name: str,
        persist: Callable[[Job], None],
        finished: Callable[[Job], None],
        emit: Callable[[dict], None],
        slots: threading.Semaphore,
        idle_timeout: float = 30.0,
    ):
        self._name = name
        self._persist = persist
        self._on_finished = finished
        self._emit = emit
        self._slots = slots
        self._idle_timeout = idle_timeout
        self._queue: queue.Queue[tuple[Job, Task] | None] = queue.Queue()
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._closed = False

    @property
    def thread_alive(self) -> bool:
        """Whether the worker thread exists now (it ends after ``idle_timeout`` idle)."""
        with self._lock:
            return self._thread is not None

    def on_worker_thread(self) -> bool:
        """Whether the caller runs on this worker's thread (where waiting on a job of the
        same worker would never end)."""
        with self._lock:
            return self._thread is threading.current_thread()

    def submit(self, job: Job, task: Task, slot: bool = True) -> None:
        with self._lock:
            if self._closed:
                raise RuntimeError("the session worker is closed")
            self._queue.put((job, task, slot))
            if self._thread is None:
                self._thread = threading.Thread(
                    target=self._run, name=f"glossplan-worker-{self._name}", daemon=True
                )
                self._thread.start()

    def close(self, timeout: float | None = None) -> None:
        """Stop after the current job (queued jobs are cancelled) and wait up to
        ``timeout`` s for it."""
        self.stop()
        self.join(timeout)

    def stop(self) -> None:
        """Accept no more jobs; the thread ends after the current one."""
        with self._lock:
            self._closed = True
            self._queue.put(None)

    def join(self, timeout: float | None = None) -> None:
        with self._lock:
            thread = self._thread
        if thread is not None:
            thread.join(timeout)

    def _run(self) -> None:
        while True:
            try:
                item = self._queue.get(timeout=self._idle_timeout)
            except queue.Empty:
                with self._lock:
                    if self._queue.empty():
                        self._thread = None
                        return
                continue
            if item is None:
                self._drain()
                return
            try:
                self._execute(*item)
            except Exception:  # noqa: BLE001 -- recording or announcing a job failed
                self._abandon(item[0])

    def _abandon(self, job: Job) -> None:
        """After a failure outside the task (saving the job's status, or an event's
        subscriber reading an unreadable plan): the job ends as failed if it had not ended,
        its waiters wake, and the worker goes on to the next job (its thread died, the
        request hung and every later job stayed queued)."""
        log.error("job %s could not be recorded:\n%s", job.id, traceback.format_exc())
        with job._lock:
            if job.status in ("queued", "running"):
                job.status, job.message = "failed", "failed"
                job.error = "the planner could not record this job (details in the server log)"
                job.error_code, job.error_type = INTERNAL_ERROR, None
                job.updated = time.time()
        # the session's bookkeeping and the final event, each as far as it goes (without the
        # event a UI kept the job running, and its buttons waiting, until a reload)
        for announce in (
            self._on_finished,
            lambda j: self._emit({"type": "job", "job": j.to_dict()}),
        ):
            try:
                announce(job)
            except Exception:  # noqa: BLE001 -- logged; the waiters must still wake
                log.error("job %s: %s", job.id, traceback.format_exc())
        job._finished.set()

    def _drain(self) -> None:
        while True:
            try:
                item = self._queue.get_nowait()
            except queue.Empty:
                return
            if item is not None:
                item[0].request_cancel()
                self._finish(item[0], "cancelled", "cancelled: the server is stopping")

    def _execute(self, job: Job, task: Task, slot: bool = True) -> None:
        if job.cancel_requested:
            self._finish(job, "cancelled", "cancelled before it started")
            return
        with self._slots if slot else contextlib.nullcontext():
            with job._lock:
                if job.cancel_requested:
                    cancelled = True
                else:
                    cancelled = False
                    job.status = "running"
                    job.updated = time.time()
            if cancelled:
                self._finish(job, "cancelled", "cancelled before it started")
                return
            self._persist(job)
            self._emit({"type": "job", "job": job.to_dict()})
            try:
                task(Progress(job, self._emit))
            except Cancelled:
                self._finish(job, "cancelled", "cancelled")
                return
            except Exception as exc:  # noqa: BLE001 -- a failed job must not kill the worker
                code, error_type = error_code_of(exc)
                if code == INTERNAL_ERROR:
                    log.error("job %s failed:\n%s", job.id, traceback.format_exc())
                message = str(exc).strip() or f"{type(exc).__name__} without a message"
                self._finish(job, "failed", "failed", message, code, error_type)
                return
        if job.status != "done":
            self._finish(
                job, "failed", "failed", "the task ended without its result", INTERNAL_ERROR
            )
            return
        job.message = "done"
        self._on_finished(job)
        self._emit({"type": "job", "job": job.to_dict()})
        job._finished.set()

    def _finish(
        self,
        job: Job,
        status: str,
        message: str,
        error: str | None = None,
        error_code: str | None = None,
        error_type: str | None = None,
    ) -> None:
        with job._lock:
            job.status = status
            job.message = message
            job.error = error
            job.error_code = error_code
            job.error_type = error_type
            job.updated = time.time()
        self._persist(job)
        self._on_finished(job)
        self._emit({"type": "job", "job": job.to_dict()})
        job._finished.set()


def error_code_of(exc: BaseException) -> tuple[str, str | None]:
    """``(error_code, error_type)`` of a job failed by ``exc`` (see the module docstring)."""
    code = getattr(exc, "code", None)
    if isinstance(code, str) and code:  # a domain failure that names itself (e.g. no_equilibrium)
        return code, None
    if isinstance(exc, ValueError):
        return INVALID_INPUT, None
    return INTERNAL_ERROR, type(exc).__name__
