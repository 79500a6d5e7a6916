"""Planning sessions: the only place where glossplan keeps mutable state.

A :class:`Session` holds one plan: the completed steps, in the order of
:func:`app.steps.registry` (pre-op model, delineation, resection volume, resection, ...), each
with its recorded inputs and a small JSON summary of its result. Both the HTTP API
(:mod:`app.api`) and the viser UI call this module in-process; neither keeps plan state of its
own.

Python API (all methods are thread-safe)::

    store = Store(data_dir)                       # app.store
    manager = SessionManager(store)
    session_id, token = manager.create()
    session = manager.get(session_id, token)      # NotFound for an unknown id or wrong token
    manager.evict_idle()     # idle sessions leave memory (also done by a background thread);
                             # get() loads one again from the store (see SessionManager)

    job = session.run_step("preop", {"element_volume_mm3": 141})
    # light steps (StepSpec.heavy False) wait for the result; heavy ones return at once with a
    # queued Job: job.wait(), job.status, job.to_dict(), or events (below). wait=True/False
    # overrides.
    session.state()          # dict: steps done, step_reached, next_step, busy, jobs
    session.undo()           # drop the last step -> state
    session.plan()           # the plan as a case file (dict, cases/schema.json)
    job = session.replay(case)   # replace the plan by a case's steps (atomic; a Job)
    session.cancel(job_id)   # cooperative: the task stops at its next progress report
    session.value("preop")   # the step's value (recomputed from the inputs if not cached;
                             # that runs on the worker, after any job queued before it)
    session.values()         # {step name: value} of every done step, in plan order
    session.jobs(), session.job(job_id)   # job dicts; session.live_job(job_id) -> Job | None
    session.exports()        # [{step, artifact, formats, description}]
    session.export("preop", "surface", "stl")  -> (bytes, media type); files in mm
    session.results(), session.results_csv()
    unsubscribe = session.subscribe(callback)  # callback(event: dict) on the worker thread

Errors are :class:`SessionError` subclasses with a stable ``code`` and the HTTP ``status`` the
API answers with: :class:`NotFound` (404), :class:`Conflict` (409: ``busy``,
``step_out_of_order``, ``nothing_to_undo``, ``job_finished``, ``would_deadlock``,
``plan_from_other_version``),
:class:`InvalidInput` (422), :class:`JobFailed` (500, a bug). Their ``message`` is meant for
people (a UI can show it as is).

Events: ``{"type": "job", "job": {...}}`` on every status or progress change,
``{"type": "frame", "job_id": ..., "frame": {...}}`` for streamed frames, and
``{"type": "plan", "state": {...}}`` after a step is added, undone or replayed. Callbacks run on
the emitting thread (usually the session worker): they must be quick (enqueue, don't compute)
and must not block; calls that wait for the worker (``run_step`` of a light step or with
``wait=True``, ``replay(wait=True)``, ``value``/``values``/``export`` of an uncached step) raise
:class:`Conflict` ``would_deadlock`` there.

Rules: a plan is a prefix of the step order; a step runs only as the next one (else
:class:`Conflict` ``step_out_of_order``); while a step or replay job is queued or running the
plan is busy (:class:`Conflict` ``busy`` for run_step, undo and replay); bad inputs raise
:class:`InvalidInput` and change nothing. All computation of one session happens on its
:class:`app.worker.SessionWorker` thread. Step values (meshes) are not stored: they are cached
in memory and recomputed from the recorded inputs when missing (after a restart), which the
steps guarantee is deterministic.

A stored plan whose steps are not a prefix of this version's step order (saved by another
version of glossplan into the same data directory) is kept as saved and read-only: its
state, plan (case file) and results read as stored, and everything that would compute or
change it raises :class:`Conflict` ``plan_from_other_version`` (``Session.plan_problem``
says why).
"""

from __future__ import annotations

import csv
import hashlib
import hmac
import io
import json
import logging
import math
import os
import re
import secrets
import threading
import time
import weakref
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jsonschema

from app.steps import registry
from app.steps.export_meshes import MEDIA_TYPES, mesh_file
from app.steps.spec import StepSpec
from app.store import JobRecord, StepRecord, Store
from app.worker import INTERNAL_ERROR, Job, Progress, SessionWorker

log = logging.getLogger(__name__)

ID_PATTERN = r"[A-Za-z0-9_-]{16}"
"""Session and job ids: 16 URL-safe characters (``secrets.token_urlsafe(12)``)."""
ID_RE = re.compile(ID_PATTERN)
TOKEN_RE = re.compile(r"[A-Za-z0-9_-]{16,128}")
CASE_SCHEMA_PATH = Path(__file__).resolve().parents[1] / "cases" / "schema.json"
CASE_FORMAT = "glossplan-case"
CASE_VERSION = 1


class SessionError(Exception):
    """A request that cannot be honoured; nothing was changed. ``status`` is the HTTP status
    the API answers with, ``code`` a stable machine-readable name."""

    status = 400
    code = "bad_request"

    def __init__(self, message: str, code: str | None = None):
        super().__init__(message)
        self.message = message
        if code is not None:
            self.code = code


class NotFound(SessionError):
    status = 404
    code = "not_found"


class Conflict(SessionError):
    status = 409
    code = "conflict"


class InvalidInput(SessionError):
    status = 422
    code = "invalid_input"


class JobFailed(SessionError):
    status = 500
    code = "internal"


def _new_id() -> str:
    return secrets.token_urlsafe(12)


def _digest(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


_NO_DIGEST = "0" * 64
"""Compared against when a session id is unknown, so that the work is the same."""


def load_case_schema() -> dict:
    return json.loads(CASE_SCHEMA_PATH.read_text())


def validate_case(case: Any, steps: Sequence[StepSpec], schema: dict) -> list[tuple]:
    """Check a case file against ``cases/schema.json`` and the step registry; returns
    ``[(spec, normalized inputs), ...]`` or raises :class:`InvalidInput` naming the problem."""
    if not isinstance(case, dict):
        raise InvalidInput("a case file must be a JSON object")
    error = jsonschema.exceptions.best_match(
        jsonschema.Draft202012Validator(schema).iter_errors(case)
    )
    if error is not None:
        where = "/".join(str(p) for p in error.absolute_path) or "(case)"
        raise InvalidInput(f"case file: {where}: {error.message}")
    out = []
    for i, item in enumerate(case["steps"]):
        if i >= len(steps):
            raise InvalidInput(
                f"case file: steps/{i}: the plan has only {len(steps)} steps "
                f"({', '.join(s.name for s in steps)})"
            )
        if item["step"] != steps[i].name:
            known = ", ".join(s.name for s in steps)
            raise InvalidInput(
                f"case file: steps/{i}: expected step '{steps[i].name}', got "
                f"'{item['step']}' (the plan's steps, in order: {known})"
            )
        try:
            out.append((steps[i], steps[i].normalize(item.get("inputs", {}))))
        except ValueError as exc:
            raise InvalidInput(f"case file: steps/{i}: {exc}") from None
    return out


class _SubProgress:
    """Maps a task part's progress [0, 1] onto [lo, hi] of the job's progress."""

    def __init__(self, progress: Progress, lo: float, hi: float, prefix: str):
        self._p, self._lo, self._hi, self._prefix = progress, lo, hi, prefix

    def check(self) -> None:
        self._p.check()

    @property
    def stop_event(self):
        return self._p.stop_event

    def __call__(self, fraction: float, message: str = "", frame: dict | None = None) -> None:
        text = f"{self._prefix}: {message}" if message else self._prefix
        self._p(self._lo + (self._hi - self._lo) * float(fraction), text, frame)


class SessionManager:
    """Creates and finds sessions of one :class:`app.store.Store`.

    ``steps``: the step registry (default :func:`app.steps.registry`); ``max_parallel``:
    how many sessions may compute at once (default: CPU count); ``idle_timeout``: seconds
    before an idle session worker thread ends; ``max_cached_sessions``: how many sessions
    keep their step values (meshes) in memory; the least recently used others drop them and
    recompute them when next needed.

    Sessions in memory: ``session_idle_s`` (default 600 s; None: never) is how long a session
    may go unused before it is evicted from memory, ``max_live_sessions`` (default 256) how many
    stay loaded at most (beyond it, the least recently used are evicted). Nothing is lost: the
    plan and jobs are in the store, and the next :meth:`get` with the session's token loads it
    again (its step values are recomputed when needed). A session is never evicted while it has
    a queued or running job or an event subscriber (an open browser tab or event stream); and
    while anything still holds an evicted :class:`Session` object, :meth:`get` returns that same
    object, so one session never has two objects (or workers) in a process. A background thread
    evicts idle sessions every ``min(session_idle_s / 4, 30)`` s; :meth:`evict_idle` does it at
    once. ``clock`` (default ``time.monotonic``) tells the idle time.
    """

    def __init__(
        self,
        store: Store,
        steps: Sequence[StepSpec] | None = None,
        max_parallel: int | None = None,
        idle_timeout: float = 30.0,
        max_cached_sessions: int = 32,
        session_idle_s: float | None = 600.0,
        max_live_sessions: int = 256,
        clock: Callable[[], float] = time.monotonic,
    ):
        if session_idle_s is not None and not session_idle_s > 0:
            raise ValueError(f"session_idle_s must be positive or None, got {session_idle_s}")
        if int(max_live_sessions) < 1:
            raise ValueError(f"max_live_sessions must be at least 1, got {max_live_sessions}")
        self.store = store
        self._max_cached = max(1, int(max_cached_sessions))
        self.steps = tuple(registry() if steps is None else steps)
        self.case_schema = load_case_schema()
        self._slots = threading.Semaphore(max_parallel or os.cpu_count() or 1)
        self._idle_timeout = idle_timeout
        self._session_idle = session_idle_s
        self._max_live = int(max_live_sessions)
        self._clock = clock
        self._sessions: dict[str, Session] = {}  # loaded: held here
        self._alive: weakref.WeakValueDictionary[str, Session] = weakref.WeakValueDictionary()
        self._lock = threading.Lock()
        self._closing = threading.Event()
        if session_idle_s is not None:
            _start_janitor(self, min(session_idle_s / 4, 30.0))

    def create(self) -> tuple[str, str]:
        """A new empty session: ``(session_id, token)``. Keep the token: it is the only way
        to reach the session and is not stored (only its hash is)."""
        session_id, token = _new_id(), secrets.token_urlsafe(32)
        self.store.create_session(session_id, _digest(token))
        return session_id, token

    def get(self, session_id: str, token: str) -> Session:
        """The session, if ``token`` is its token; :class:`NotFound` otherwise (an unknown id
        and a wrong token are indistinguishable, also in time: the token is hashed and
        compared in constant time either way). Loads an evicted session again."""
        not_found = NotFound(f"no session '{session_id}' for this token")
        if not isinstance(session_id, str) or not ID_RE.fullmatch(session_id):
            raise not_found
        if not isinstance(token, str) or not TOKEN_RE.fullmatch(token):
            raise not_found
        digest = _digest(token)
        stored = self.store.token_sha256(session_id)
        match = hmac.compare_digest(_NO_DIGEST if stored is None else stored, digest)
        if stored is None or not match:
            raise not_found
        with self._lock:
            session = self._sessions.get(session_id) or self._alive.get(session_id)
            if session is None:
                session = Session(self, session_id)
                self._alive[session_id] = session
            self._sessions[session_id] = session
            session._last_used = self._clock()
            over = len(self._sessions) > self._max_live
        if over:
            self._evict(over_cap_only=True, keep=session)
        return session

    @property
    def loaded_session_ids(self) -> list[str]:
        """The ids of the sessions held in memory now (for monitoring and tests)."""
        with self._lock:
            return list(self._sessions)

    def evict_idle(self) -> list[str]:
        """Evict the sessions unused for ``session_idle_s`` and the least recently used
        beyond ``max_live_sessions`` (never a busy or subscribed one); returns their ids."""
        return self._evict(over_cap_only=False)

    def _evict(self, over_cap_only: bool, keep: Session | None = None) -> list[str]:
        now = self._clock()
        idle = self._session_idle
        evicted = []
        with self._lock:
            oldest_first = sorted(self._sessions.values(), key=lambda s: s._last_used)
            for s in oldest_first:
                over_cap = len(self._sessions) > self._max_live
                too_idle = not over_cap_only and idle is not None and now - s._last_used >= idle
                if (over_cap or too_idle) and s is not keep and s._release():
                    del self._sessions[s.id]
                    evicted.append(s.id)
        if evicted:
            log.debug("evicted %d idle session(s) from memory", len(evicted))
        return evicted

    def close(self, timeout: float | None = 5.0) -> None:
        """Stop every session worker (running jobs finish their current step or are left
        running in the store, to be reported interrupted on the next start)."""
        self._closing.set()
        with self._lock:
            sessions = list({**self._alive, **self._sessions}.values())
        for s in sessions:
            s._worker.stop()
        deadline = None if timeout is None else time.monotonic() + timeout
        for s in sessions:
            s._worker.join(None if deadline is None else max(0.0, deadline - time.monotonic()))

    def _evict_values(self) -> None:
        """Drop the cached values of idle sessions beyond the ``max_cached_sessions`` most
        recently used."""
        with self._lock:
            sessions = list(self._sessions.values())
        cached = sorted(
            (s for s in sessions if s.cached_step_count), key=lambda s: s._last_used, reverse=True
        )
        for s in cached[self._max_cached :]:
            s._drop_values()


def _start_janitor(manager: SessionManager, interval: float) -> None:
    """A daemon thread that calls ``manager.evict_idle()`` every ``interval`` s until the
    manager closes or is garbage (it holds the manager only weakly)."""
    ref = weakref.ref(manager)
    closing = manager._closing

    def run() -> None:
        while not closing.wait(interval):
            m = ref()
            if m is None:
                return
            try:
                m.evict_idle()
            except Exception:  # noqa: BLE001 -- the janitor must outlive one bad sweep
                log.exception("evicting idle sessions failed")
            del m

    threading.Thread(target=run, name="glossplan-session-janitor", daemon=True).start()


class Session:
    """One plan and its jobs. Get it from :meth:`SessionManager.get`; see the module
    docstring for the API."""

    def __init__(self, manager: SessionManager, session_id: str):
        self.id = session_id
        self._store = manager.store
        self._steps = manager.steps
        self._spec_by_name = {s.name: s for s in self._steps}
        self._case_schema = manager.case_schema
        self._evict = manager._evict_values
        self._clock = manager._clock
        self._last_used = self._clock()
        self._lock = threading.RLock()
        self._records: list[StepRecord] = [self._as_now(r) for r in self._store.steps(session_id)]
        self.plan_problem: str | None = _plan_problem(self._records, self._steps)
        self._values: list[Any] = []
        self._revision = 0
        self._active: Job | None = None
        self._jobs: dict[str, Job] = {}
        self._subscribers: list[Callable[[dict], None]] = []
        self._worker = SessionWorker(
            session_id,
            self._persist_job,
            self._job_finished,
            self._emit,
            manager._slots,
            manager._idle_timeout,
        )

    # reading

    def state(self) -> dict:
        """``session_id``, ``steps`` (done, with inputs and summaries), ``step_reached``
        (the last done step or None), ``next_step`` (or None when complete), ``plan_steps``
        (the full order), ``busy``, ``active_job`` and ``last_job`` (job dicts or None; a job
        whose process died reads ``interrupted``)."""
        self._last_used = self._clock()
        with self._lock:
            records = list(self._records)
            busy_with = self._busy_with()
            active = busy_with.to_dict() if busy_with else None
        jobs = self.jobs()
        return {
            "session_id": self.id,
            "steps": [_record_dict(r) for r in records],
            "step_reached": records[-1].name if records else None,
            "next_step": self._steps[len(records)].name
            if len(records) < len(self._steps)
            else None,
            "plan_steps": [s.name for s in self._steps],
            "busy": active is not None,
            "active_job": active,
            "last_job": jobs[-1] if jobs else None,
        }

    def plan(self) -> dict:
        """The plan as a case file (see cases/README.md)."""
        with self._lock:
            records = list(self._records)
        return {
            "format": CASE_FORMAT,
            "version": CASE_VERSION,
            "steps": [{"step": r.name, "inputs": self._recorded(r)} for r in records],
        }

    def _recorded(self, record) -> dict:
        """A record's inputs as computed (:meth:`app.steps.spec.StepSpec.recorded`)."""
        spec = self._spec_by_name.get(record.name)
        return record.inputs if spec is None else spec.recorded(record.inputs)

    def jobs(self) -> list[dict]:
        """Every job of this session, oldest first (this process's live view where there
        is one, else the stored record)."""
        with self._lock:
            live = dict(self._jobs)
        out = []
        for rec in self._store.jobs(self.id):
            job = live.get(rec.id)
            out.append(job.to_dict() if job else _job_record_dict(rec))
        return out

    def job(self, job_id: str) -> dict:
        with self._lock:
            job = self._jobs.get(job_id)
        if job is not None:
            return job.to_dict()
        for rec in self._store.jobs(self.id):
            if rec.id == job_id:
                return _job_record_dict(rec)
        raise NotFound(f"no job '{job_id}' in this session")

    def live_job(self, job_id: str) -> Job | None:
        """The in-process :class:`Job` (for waiting on it), or None for a job of an earlier
        process or of another session."""
        with self._lock:
            return self._jobs.get(job_id)

    # changing the plan

    def run_step(self, name: str, inputs: Any = None, wait: bool | None = None) -> Job:
        """Run plan step ``name`` with ``inputs`` (a dict, millimetres; missing optional
        fields take their defaults) as the next step. Waits for the result if ``wait`` (default:
        for light steps); a waited job that failed raises :class:`InvalidInput` (bad inputs
        found by the computation) or :class:`JobFailed`. Raises :class:`NotFound` for an
        unknown step, :class:`Conflict` when out of order or busy, :class:`InvalidInput` for
        inputs that break the step's schema."""
        spec = self._spec_by_name.get(name)
        if spec is None:
            raise NotFound(f"no plan step '{name}'; the steps are: {', '.join(self._spec_by_name)}")
        with self._lock:  # busy or out of order says more than a schema error (checked again)
            self._check_readable()
            self._check_idle()
            self._check_order(name, len(self._records))
        try:
            normalized = spec.normalize({} if inputs is None else inputs)
        except ValueError as exc:
            raise InvalidInput(str(exc)) from None
        wait = (not spec.heavy) if wait is None else wait
        if wait:
            self._refuse_wait_on_worker()
        self._last_used = self._clock()
        with self._lock:
            self._check_idle()
            index = len(self._records)
            self._check_order(name, index)
            job = self._new_job("step", name, normalized)
            revision = self._revision
            done = list(self._records)

        def task(progress: Progress) -> None:
            # half the bar for restoring the earlier steps' values where some must be
            # recomputed; none where all are in memory (the bar jumped to 50 % at a suture's
            # first frame)
            with self._lock:
                split = 0.0 if len(self._values) >= index else 0.5
            values = self._ensure_values(
                index, revision, _SubProgress(progress, 0, split, "restoring")
            )
            previous = {r.name: v for r, v in zip(done, values, strict=True)}
            value = spec.compute(normalized, previous, _SubProgress(progress, split, 1.0, name))
            record = StepRecord(name, normalized, spec.summarize(value))

            def commit() -> None:
                self._store.commit_step(self.id, index, record, job.id, job.updated)
                self._adopt(done + [record], values + [value])

            job.finish_done(commit)
            self._evict()

        # a light step whose earlier steps are all light (so restoring them is quick too)
        return self._run(job, task, wait, slot=any(s.heavy for s in self._steps[: index + 1]))

    def undo(self, last: str | None = None) -> dict:
        """Remove the last step; returns the new state. ``last``: the step the caller means
        to remove (a confirmed dialog), refused with :class:`Conflict` ``plan_changed`` if
        the plan's last step is another by now. :class:`Conflict` ``nothing_to_undo`` on an
        empty plan, ``busy`` while a job changes the plan."""
        with self._lock:
            self._check_readable()
            self._check_idle()
            if not self._records:
                raise Conflict("nothing to undo: the plan is empty", "nothing_to_undo")
            if last is not None and self._records[-1].name != last:
                raise Conflict(
                    f"the plan changed: its last step is now {self._records[-1].name!r}, not "
                    f"{last!r}; nothing was undone",
                    "plan_changed",
                )
            self._store.delete_step(self.id, len(self._records) - 1)
            self._records.pop()
            del self._values[len(self._records) :]
            self._revision += 1
        state = self.state()
        self._emit({"type": "plan", "state": state})
        return state

    def replay(self, case: Any, wait: bool = False) -> Job:
        """Replace the plan by the steps of ``case`` (a case-file dict), recomputing them in
        order; atomic: if any step fails, the plan stays as it was. Steps equal to the
        current plan's (same name and inputs) reuse their cached values."""
        self._check_readable()  # (loading a case over it would replace what was saved)
        planned = validate_case(case, self._steps, self._case_schema)
        if wait:
            self._refuse_wait_on_worker()
        with self._lock:
            self._check_idle()
            job = self._new_job("replay", None, case)
            revision = self._revision

        def task(progress: Progress) -> None:
            with self._lock:
                current = list(self._records)
            keep = 0
            while (
                keep < min(len(current), len(planned))
                and current[keep].name == planned[keep][0].name
                and planned[keep][0].recorded(current[keep].inputs) == planned[keep][1]
            ):  # (as computed: a saved old suture's plan file says unload_gravity false)
                keep += 1
            n = max(len(planned), 1)
            values = self._ensure_values(
                keep, revision, _SubProgress(progress, 0, keep / n, "restoring")
            )
            records = [StepRecord(r.name, r.inputs, r.summary) for r in current[:keep]]
            for i in range(keep, len(planned)):
                spec, inputs = planned[i]
                previous = {r.name: v for r, v in zip(records, values, strict=True)}
                part = _SubProgress(progress, i / n, (i + 1) / n, spec.name)
                value = spec.compute(inputs, previous, part)
                records.append(StepRecord(spec.name, inputs, spec.summarize(value)))
                values.append(value)

            def commit() -> None:
                self._store.replace_plan(self.id, records, job.id, job.updated)
                self._adopt(records, values)

            job.finish_done(commit)
            self._evict()

        return self._run(job, task, wait)

    def cancel(self, job_id: str) -> dict:
        """Ask a job to stop; returns its dict. :class:`Conflict` ``job_finished`` if it
        already finished, :class:`NotFound` if it is not a live job of this session."""
        with self._lock:
            job = self._jobs.get(job_id)
        if job is None:
            self.job(job_id)  # NotFound unless it is a finished job of an earlier process
            raise Conflict(f"job '{job_id}' already finished", "job_finished")
        if not job.request_cancel():
            raise Conflict(f"job '{job_id}' already finished ({job.status})", "job_finished")
        return job.to_dict()

    # values, exports and results

    def value(self, name: str) -> Any:
        """The value of a done step, recomputed on the session worker if not cached."""
        return self.values(name)[name]

    def values(self, upto: str | None = None) -> dict[str, Any]:
        """The values of the done steps (up to and including ``upto``), by step name, in plan
        order; missing ones are recomputed on the session worker."""
        self._last_used = self._clock()
        with self._lock:
            self._check_readable()
            names = [r.name for r in self._records]
            if upto is not None and upto not in names:
                raise NotFound(f"step '{upto}' is not done in this session")
            n = len(names) if upto is None else names.index(upto) + 1
            if n <= len(self._values):
                return dict(zip(names[:n], self._values[:n], strict=True))
            self._refuse_wait_on_worker()
            job = Job(id=_new_id(), kind="restore", step=names[n - 1], inputs={})
            self._jobs[job.id] = job
            revision = self._revision
            restored = list(self._records[:n])
        result: dict[str, Any] = {}

        def task(progress: Progress) -> None:
            values = self._ensure_values(n, revision, progress)
            job.finish_done(lambda: result.update(zip(names[:n], values, strict=True)))

        self._run(job, task, wait=True)
        with self._lock:
            changed = self._records[:n] != restored
        if changed:  # an undo or a new plan meanwhile: the values are not the plan's
            raise Conflict(
                "the plan changed while its values were being restored; retry", "plan_changed"
            )
        return result

    def exports(self) -> list[dict]:
        """The downloadable meshes of the done steps: ``step, artifact, formats,
        description``."""
        with self._lock:
            self._check_readable()
            names = [r.name for r in self._records]
        return [
            {
                "step": n,
                "artifact": a.name,
                "formats": list(a.formats),
                "description": a.description,
            }
            for n in names
            for a in self._spec_by_name[n].artifacts
        ]

    def export(self, step: str, artifact: str, fmt: str) -> tuple[bytes, str]:
        """One mesh file (coordinates in millimetres): ``(data, media type)``."""
        spec = self._spec_by_name.get(step)
        art = spec.artifact(artifact) if spec else None
        if art is None:
            raise NotFound(f"no export '{artifact}' of step '{step}'")
        if fmt not in art.formats:
            raise NotFound(
                f"export '{step}/{artifact}' comes as {', '.join(art.formats)}, not '{fmt}'"
            )
        values = self.values(step)
        mesh = art.build(values.pop(step), values)
        return mesh_file(mesh, fmt, self._store.scratch_dir), MEDIA_TYPES[fmt]

    def results(self) -> dict:
        """Every done step's inputs and result summary (JSON, millimetres)."""
        with self._lock:
            records = list(self._records)
        return {"session_id": self.id, "steps": [_record_dict(r) for r in records]}

    def results_csv(self) -> str:
        """The results as CSV rows ``step, quantity, value`` (lists flattened as
        ``name[i]``)."""
        out = io.StringIO()
        writer = csv.writer(out, lineterminator="\n")
        writer.writerow(["step", "quantity", "value"])
        for step in self.results()["steps"]:
            for kind in ("inputs", "summary"):
                for key, value in _flatten(step[kind]):
                    writer.writerow([step["step"], f"{kind}.{key}", value])
        return out.getvalue()

    # events

    def subscribe(self, callback: Callable[[dict], None]) -> Callable[[], None]:
        """Call ``callback(event)`` for every event of this session; returns the function that
        unsubscribes."""
        with self._lock:
            self._subscribers.append(callback)

        def unsubscribe() -> None:
            with self._lock:
                if callback in self._subscribers:
                    self._subscribers.remove(callback)

        return unsubscribe

    # internals

    def _emit(self, event: dict) -> None:
        with self._lock:
            subscribers = list(self._subscribers)
        for callback in subscribers:
            try:
                callback(event)
            except Exception:  # noqa: BLE001 -- one bad subscriber must not stop the others
                log.exception("event subscriber failed")
        job = event.get("job") if event["type"] == "job" else None
        if job and job["status"] == "done" and job["kind"] != "restore":
            self._emit({"type": "plan", "state": self.state()})

    def _busy_with(self) -> Job | None:
        """The job the plan is busy with, or None. A job reads done once its commit ran,
        a moment before the worker has published its final event and cleared ``_active``; it
        no longer holds the plan then (a caller polling the job saw it done and may go on)."""
        job = self._active
        return job if job is not None and not job.finished else None

    def _as_now(self, record: StepRecord) -> StepRecord:
        """A stored record with its summary as this version states it
        (:meth:`StepSpec.saved_summary`; the store keeps what was saved)."""
        spec = self._spec_by_name.get(record.name)
        summary = record.summary if spec is None else spec.saved_summary(record.summary)
        if summary is record.summary:
            return record
        return StepRecord(record.name, record.inputs, summary)

    def _check_readable(self) -> None:
        if self.plan_problem is not None:
            raise Conflict(self.plan_problem, "plan_from_other_version")

    def _check_idle(self) -> None:
        job = self._busy_with()
        if job is not None:
            raise Conflict(
                f"the session is busy with job '{job.id}' ({job.kind}"
                f"{' ' + job.step if job.step else ''}); wait for it or "
                "cancel it",
                "busy",
            )

    def _check_order(self, name: str, index: int) -> None:
        done = [r.name for r in self._records]
        if name in done:
            raise Conflict(
                f"step '{name}' is already done; undo back to it to change it",
                "step_out_of_order",
            )
        expected = self._steps[index].name
        if name != expected:
            raise Conflict(
                f"step '{name}' cannot run yet: the next step is '{expected}'",
                "step_out_of_order",
            )

    def _new_job(self, kind: str, step: str | None, inputs: dict) -> Job:
        """A persisted job that changes the plan (caller holds the lock)."""
        job = Job(id=_new_id(), kind=kind, step=step, inputs=inputs)
        self._store.add_job(
            JobRecord(
                job.id,
                self.id,
                kind,
                step,
                inputs,
                job.status,
                job.message,
                None,
                job.created,
                job.updated,
            )
        )
        self._jobs[job.id] = job
        self._active = job
        return job

    def _adopt(self, records: list[StepRecord], values: list[Any]) -> None:
        """Make ``records`` (already saved) the plan, with their ``values``; called by a
        plan-changing job's commit, while the plan is busy with that job."""
        with self._lock:
            self._records = records
            self._values = values
            self._revision += 1

    def _run(self, job: Job, task, wait: bool, slot: bool = True) -> Job:
        """Hand ``task`` to the worker as ``job``; with ``wait``, wait for it (raising its
        failure). ``slot=False``: a light step, which runs without waiting for one of the
        manager's computation slots."""
        self._submit(job, task, slot)
        if wait:
            self._wait_or_raise(job)
        return job

    def _submit(self, job: Job, task, slot: bool = True) -> None:
        try:
            self._worker.submit(job, task, slot)
        except RuntimeError as exc:
            self._persist_job(job)
            with self._lock:
                if self._active is job:
                    self._active = None
            raise Conflict(str(exc), "closed") from None

    def _refuse_wait_on_worker(self) -> None:
        if self._worker.on_worker_thread():
            raise Conflict(
                "cannot wait for a job from inside a session event callback (it runs on the "
                "session worker); pass wait=False or hand the work to another thread",
                "would_deadlock",
            )

    def _wait_or_raise(self, job: Job) -> None:
        job.wait()
        if job.status == "failed":
            error = job.error or "failed"
            if job.error_code != INTERNAL_ERROR:
                raise InvalidInput(error)  # the job keeps its own error_code
            raise JobFailed(f"internal error ({job.error_type}): {error}")
        if job.status != "done":  # cancelled (by a request or the server stopping)
            raise Conflict(
                f"job '{job.id}' ({job.kind}) was {job.status} before it finished: "
                f"{job.message or job.status}; retry",
                job.status,
            )

    def _ensure_values(self, n: int, revision: int, progress) -> list[Any]:
        """Values of the first ``n`` steps, computing the uncached ones (worker thread
        only); the cache is updated only if the plan did not change meanwhile."""
        with self._lock:
            records = list(self._records[:n])
            values = list(self._values[:n])
        if len(records) < n:
            raise ValueError("the plan changed while its values were being restored; retry")
        missing = n - len(values)
        for k, i in enumerate(range(len(values), n)):
            spec = self._spec_by_name[records[i].name]
            previous = {r.name: v for r, v in zip(records[:i], values, strict=True)}
            part = _SubProgress(progress, k / missing, (k + 1) / missing, records[i].name)
            values.append(spec.compute(records[i].inputs, previous, part))
            if not _summaries_agree(spec.summarize(values[-1]), records[i].summary):
                log.warning(
                    "session %s: step '%s' recomputed from its recorded inputs differs from "
                    "its saved summary (did the simulation code change?)",
                    self.id,
                    records[i].name,
                )
        with self._lock:
            if self._revision == revision and len(self._values) < n:
                self._values = list(values)
        if missing:
            self._evict()
        return values

    @property
    def cached_step_count(self) -> int:
        """How many of the done steps have their values in memory (for monitoring)."""
        with self._lock:
            return len(self._values)

    def _drop_values(self) -> None:
        with self._lock:
            if self._active is None:
                self._values = []

    def _release(self) -> bool:
        """Whether the session may leave memory now: no queued or running job (of any kind)
        and no event subscriber; if so its cached values are dropped at once."""
        with self._lock:
            if self._active is not None or self._subscribers:
                return False
            if any(not job.finished for job in self._jobs.values()):
                return False
            self._values = []
            return True

    def _persist_job(self, job: Job) -> None:
        if job.kind != "restore":
            self._store.update_job(
                job.id, job.status, job.message, job.error, job.error_code, job.error_type
            )

    def _job_finished(self, job: Job) -> None:
        with self._lock:
            if self._active is job:
                self._active = None
            if job.kind == "restore":
                self._jobs.pop(job.id, None)


def _plan_problem(records: Sequence[StepRecord], steps: Sequence[StepSpec]) -> str | None:
    """Why this version cannot compute the stored plan ``records`` (not a prefix of the step
    order ``steps``, or a step whose inputs this version's schema refuses), or None when it
    can."""
    names = [s.name for s in steps]
    problem = None
    for i, r in enumerate(records[: len(names)]):
        if r.name != names[i]:
            known = "" if r.name in names else ", a step this version does not know"
            problem = (
                f"its step {i + 1} is {r.name!r}{known}, where this version's step {i + 1} is "
                f"{names[i]!r}"
            )
            break
        try:  # the same step with inputs of another version (computing them failed: a 500)
            steps[i].normalize(r.inputs)
        except ValueError as exc:
            problem = f"its step {i + 1} ({r.name!r}) has inputs this version does not take: {exc}"
            break
    if problem is None and len(records) > len(names):
        problem = f"it has {len(records)} steps, where this version's plan has {len(names)}"
    if problem is None:
        return None
    return (
        f"this plan was saved by another version of glossplan and cannot be opened by this "
        f"one: {problem}. It is kept as it was saved: open it with the version that saved it "
        "(its plan can still be downloaded as a case file)"
    )


def _record_dict(r: StepRecord) -> dict:
    return {"step": r.name, "inputs": r.inputs, "summary": r.summary}


def _job_record_dict(rec: JobRecord) -> dict:
    return {
        "job_id": rec.id,
        "kind": rec.kind,
        "step": rec.step,
        "status": rec.status,
        "progress": 1.0 if rec.status == "done" else 0.0,
        "message": rec.message,
        "error": rec.error,
        "error_code": rec.error_code,
        "error_type": rec.error_type,
        "created": rec.created,
        "updated": rec.updated,
    }


def _summaries_agree(a: dict, b: dict, rtol: float = 1e-6) -> bool:
    """Whether a recomputed summary ``a`` says what the saved one ``b`` said: every key of
    ``b`` in ``a`` with the same value, numbers equal to ``rtol`` (recomputed floats may
    differ in the last bits across machines). Keys that only ``a`` has (quantities a newer
    version also reports) do not count."""
    fa, fb = dict(_flatten(a)), dict(_flatten(b))
    if not fb.keys() <= fa.keys():
        return False
    for key, y in fb.items():
        x = fa[key]
        if isinstance(x, int | float) and isinstance(y, int | float):
            if not math.isclose(x, y, rel_tol=rtol, abs_tol=1e-12):
                return False
        elif x != y:
            return False
    return True


def _flatten(value: Any, prefix: str = ""):
    if isinstance(value, dict):
        for k, v in value.items():
            yield from _flatten(v, f"{prefix}.{k}" if prefix else str(k))
    elif isinstance(value, list):
        for i, v in enumerate(value):
            yield from _flatten(v, f"{prefix}[{i}]")
    else:
        yield prefix, value
