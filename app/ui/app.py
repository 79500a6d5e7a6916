"""The planner UI: one viser server, one isolated planning session per browser tab.

:func:`start_ui` starts the server on a :class:`app.session.SessionManager`. Each tab (viser
client) gets a :class:`TabView`: its own scene (``client.scene``), its own panel
(``client.gui``) and its own session, created through the manager exactly as the HTTP API
creates one; it shows another session instead when the surgeon opens a plan by its code, or
loads a plan file over a plan with steps (into a new session, so that the plan shown stays
saved as it is). Every plan change goes through the session shown (``run_step``, ``undo``,
``replay``, ``cancel``); the tab keeps no plan state, only the draft the surgeon is still
editing (the clicked points, the volume parameters and drags of the next steps) and what it
has drawn.

Live previews of a draft run the plan step's own computation (``StepSpec.compute``, the code
``run_step`` runs) on the values of the done steps, without recording anything; see
:meth:`TabView.preview`.

Threads: viser runs callbacks on its thread pool and the session emits events on its worker
thread. Both only post tasks to the tab's :class:`app.ui.painter.Painter`, which owns the draft,
talks to the session and draws; long steps run on the session worker, so nothing here waits for
them.
"""

from __future__ import annotations

import contextlib
import html
import io
import json
import logging
import re
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from itertools import count
from typing import Any

import numpy as np
import viser

from app.report import coarse_mesh_note
from app.session import Conflict, Session, SessionError, SessionManager, validate_case
from app.steps.maneuvers import PAPER_VARIANTS
from app.steps.maneuvers import warnings_of as maneuver_warnings
from app.steps.resection import warnings_of as resection_warnings
from app.steps.suture import warnings_of as suture_warnings
from app.ui import scene as draw
from app.ui.muscle_glyphs import group_of, z_to_direction_wxyz
from app.ui.painter import Painter
from app.ui.panel import ELEMENT_VOLUMES_MM3, Panel, build_panel, set_enabled, volume_summary
from app.worker import INTERNAL_ERROR
from sim.reference import GROUPS, load_palate

log = logging.getLogger(__name__)

MM = 1e-3
DRAFT_STEPS = ("delineation", "resection_volume")
"""Steps the tab edits as a draft with live preview, then records when the surgeon resects."""


@dataclass(frozen=True)
class StepButton:
    """A plan-step button: the plan step it runs and the panel attribute of its button."""

    step: str
    attribute: str


STEP_BUTTONS = (
    StepButton("resection", "resect"),
    StepButton("suture", "suture"),
    StepButton("postop", "build_postop"),
    StepButton("maneuvers", "run_maneuvers"),
)
POSTOP_STAGES = ("resection", "suture", "postop")
"""Steps whose result is drawn in its own group under ``/postop``; only the latest shows."""
TONGUES = (
    "/preop/tongue",
    "/postop/resected/tongue",
    "/postop/sutured/tongue",
    "/postop/suture/tongue",
    "/postop/model/tongue",
)
"""Every tongue surface node (the opacity slider applies to all)."""
FE_MESHES = ("/preop/fe_mesh", "/postop/resected/fe_mesh", "/postop/model/fe_mesh")
FORCE_ARROW_MM = 6.0
"""Drawn length of the largest point force of a suture's first frame, mm."""


def _no_progress(fraction: float, message: str = "", frame: dict | None = None) -> None:
    """Progress sink of a preview (previews are short and not jobs)."""


JOB_LABELS = {"replay": "loading the plan", "restore": "restoring the plan"}
"""How the panel names a job that is not one step's (by its kind); a step's job is named by
its step."""


CONTROL_LABELS = {
    "apex_depth_mm": "Apex depth (mm)",
    "halfway_scale": "Halfway scale",
    "halfway_depth_mm": "Halfway depth (mm)",
    "halfway_offsets_mm": "A dragged halfway vertex",
    "force_n": "Suture pull force (N)",
    "fibrosis_extent_mm": "Extent (mm), under Fibrosis",
    "fibrosis_factor": "Stiffness factor, under Fibrosis",
    "element_volume_mm3": "FE element (mm³)",
}
"""The panel's label of each step input it sets (:func:`app.ui.panel.build_panel`), for
messages about them."""


def in_panel_words(message: str) -> str:
    """A step's input message in the panel's words: "inputs of step 'resection_volume':
    apex_depth_mm: 100.0 is greater than the maximum of 40.0" names the slider, "Apex depth
    (mm): 100.0 is greater than the maximum of 40.0"; other messages are kept."""
    found = re.match(r"inputs of step '\w+': (\w+)(?:/\S*)?: (.*)", message, re.DOTALL)
    if found is None or found.group(1) not in CONTROL_LABELS:
        return message
    return f"{CONTROL_LABELS[found.group(1)]}: {found.group(2)}"


EARLIER_CODES = 3
"""How many codes of plans shown before the panel lists."""


def _code_pieces(code: str) -> str:
    """A plan code in pieces that wrap in the panel (one 60-character word ran out of it);
    pasted back, the spaces between them do not count."""
    return " ".join(f"`{code[i : i + 20]}`" for i in range(0, len(code), 20))


def plan_code(session_id: str, token: str) -> str:
    """The code a surgeon keeps to come back to a plan (:meth:`TabView._resume`): the session
    id and its token, joined by a dot (neither contains one)."""
    return f"{session_id}.{token}"


@dataclass
class _PendingLoad:
    """A plan file loading into a new session (:meth:`TabView._load_as_new_plan`)."""

    name: str
    session: Session
    session_id: str
    code: str
    job_id: str = ""
    unsubscribe: Callable[[], None] = lambda: None


class TabView:
    """The scene, the panel and the session of one browser tab."""

    def __init__(self, client: viser.ClientHandle, manager: SessionManager):
        self.client = client
        self.manager = manager
        self.scene = client.scene
        self.specs = {s.name: s for s in manager.steps}
        self.frame_bounds = load_palate().bounds
        """(2, 3) m: the box the camera frames (the pre-op tongue once it is drawn)."""
        self.painter = Painter(str(client.client_id), self._report_error)
        self.panel: Panel = build_panel(client.gui, GROUPS)
        self.session_id, token = manager.create()
        self.session: Session = manager.get(self.session_id, token)
        self.plan_code = plan_code(self.session_id, token)
        """What brings a tab back to this session (:meth:`_resume`): its id and token."""
        self.earlier_codes: list[str] = []
        """The codes of the plans this tab showed before the one shown, the latest first."""
        self.drawn: dict[str, dict] = {}
        """Recorded inputs of each done plan step whose value is drawn, by step name."""
        self.points: list[np.ndarray] = []
        """Draft delineation: the clicked surface points (3,) m, in order."""
        self.halfway_offsets: np.ndarray | None = None
        """Draft drags of the halfway ring, (k, 3) m, or None."""
        self.selection = None
        self.volume = None
        """The selection and resection volume on show (preview or recorded), or None."""
        self.draft_error: str | None = None
        self.dialog: tuple | None = None
        """The last confirmation dialog (an undo, a load over a plan): (modal, confirm, keep)
        handles."""
        self.maneuver_inputs: dict = {}
        """Inputs of the ``maneuvers`` step that "Run maneuvers" records: those of the last
        maneuvers drawn in this tab (a loaded plan's own maneuvers and variants, kept over an
        undo), else {} (the paper's six maneuvers and six fibrosis variants); the planned
        post-op model's fibrosis is added where it is none of them
        (:meth:`planned_maneuver_inputs`)."""
        self.outcomes: dict[str, str] = {}
        """What each drawn surgical stage (:data:`POSTOP_STAGES`) says of its result; the
        panel lists them in order, so the suture's checks stay in view beside the post-op
        model's."""
        self._see_through = False  # the tongue was made translucent for the first volume
        self.muscles: dict[str, viser.BatchedMeshHandle] = {}
        self._frame_faces: np.ndarray | None = None
        self._streaming: str | None = None
        """The id of the running job whose suture frames are drawn (None: none runs)."""
        self._loading = False
        """That job loads a plan (its frames are the new plan's, the rest shown the old)."""
        self._pending_load: _PendingLoad | None = None
        """A plan file loading as a new plan (:meth:`_load_as_new_plan`), or None."""
        self._force_mm_per_n: float | None = None
        """Arrow length (mm) per newton of the suture being streamed."""
        self._state: dict | None = None
        self._dragging = False
        self._actions = count()
        self._unsubscribe = self.session.subscribe(self._on_event)
        self._draw_context()
        self._bind()
        self._show_session()
        self.act("start", self._start)

    def _show_session(self) -> None:
        # a reload, or the planner's restart under an open tab, starts a new empty plan: say
        # where the saved ones are (a surgeon's audit found the switch silent)
        self.panel.status.content = (
            f"**glossplan** · plan `{self.session_id}` · lengths in mm. A plan saved earlier "
            "opens by its code (Come back to a plan)."
        )
        earlier = (
            " The plans this tab showed before it, the latest first: "
            + "; ".join(_code_pieces(c) for c in self.earlier_codes)
            + "."
            if self.earlier_codes
            else ""
        )
        self.panel.plan_code.content = (
            f"This plan's code: {_code_pieces(self.plan_code)}. It is saved as each step "
            "completes (the clicked points and the volume's settings once you press Resect); "
            "after a reload of the page or a restart of the planner, paste the code below to "
            f"come back to it. Keep it to yourself: it opens the plan.{earlier}"
        )

    # running things

    def act(self, what: str, fn: Callable[[], Any]) -> None:
        """Run ``fn`` on the painter thread, after what is already posted; a session error or
        bad input becomes a notification titled "Cannot <what>"."""

        def task() -> None:
            try:
                fn()
            except SessionError as exc:
                if exc.code == "busy":  # a second click while the first one's step runs
                    self.notify(f"Cannot {what} yet", self._busy_message(), error=False)
                else:
                    self.notify(f"Cannot {what}", in_panel_words(exc.message))
            except ValueError as exc:
                self.notify(f"Cannot {what}", in_panel_words(str(exc)))

        self.painter.post(f"action-{next(self._actions)}", task)

    def _busy_message(self) -> str:
        """What the tab's session is busy with, in words (not the job's id)."""
        job = self._session_state()["active_job"]
        doing = "a step" if job is None else JOB_LABELS.get(job["kind"], job["step"] or "a step")
        return f"the planner is still working on {doing}: wait for it, or press Cancel"

    def notify(self, title: str, body: str, *, error: bool = True) -> None:
        self.client.add_notification(
            title,
            body,
            color="red" if error else "blue",
            auto_close_seconds=12.0 if error else 5.0,
        )

    def warn(self, title: str, warnings: list[str]) -> None:
        """A notification listing what to check in a result (kept up longer than news)."""
        if warnings:  # sentences: the notification shows no line breaks (they ran together)
            body = " ".join(f"{w[:1].upper()}{w[1:]}." for w in warnings)
            self.client.add_notification(title, body, color="yellow", auto_close_seconds=30.0)

    def _report_error(self, exc: BaseException) -> None:
        log.error("UI task failed", exc_info=exc)
        self.notify("Internal error", f"{type(exc).__name__}: {exc}")

    def close(self) -> None:
        self._unsubscribe()
        pending, self._pending_load = self._pending_load, None
        if pending is not None:  # a load nobody will see: stop it and let its session go
            pending.unsubscribe()
            with contextlib.suppress(SessionError):
                pending.session.cancel(pending.job_id)
        self.painter.close()

    def _start(self) -> None:
        volume = float(self.panel.element_volume.value)
        self.session.run_step("preop", {"element_volume_mm3": volume}, wait=False)

    def state(self) -> dict:
        """The session's state as last read by :meth:`sync_plan`."""
        if self._state is None:
            self._state = self._session_state()
        return self._state

    def _session_state(self) -> dict:
        """The session's state, busy with a plan file that loads as a new plan meanwhile
        (the plan shown stays as it is until that is done)."""
        state = self.session.state()
        pending = self._pending_load
        if pending is not None and not state["busy"]:
            job = pending.session.job(pending.job_id) if pending.job_id else None
            state = {**state, "busy": True, "active_job": job}
        return state

    def done(self) -> list[str]:
        return [s["step"] for s in self.state()["steps"]]

    def preview(self, name: str, inputs: dict, values: dict):
        """The value plan step ``name`` would have with ``inputs`` after the steps whose
        ``values`` are given, computed by the step's own code and recorded nowhere. Raises
        ``ValueError`` for invalid inputs, as ``run_step`` would."""
        spec = self.specs[name]
        return spec.compute(spec.normalize(inputs), values, _no_progress)

    # session events (on the worker thread: post, never draw or wait here)

    def _on_event(self, event: dict) -> None:
        kind = event.get("type")
        if kind == "job":
            job = event["job"]
            self.painter.post("job", lambda: self._show_job(job))
        elif kind == "plan":
            self.painter.post("plan", self.sync_plan)
        elif kind == "frame":
            frame, job_id = event["frame"], event.get("job_id")
            if "surface_faces" in frame:  # only the first frame has them: keep them now
                self._frame_faces = np.asarray(frame["surface_faces"], dtype=np.uint32)
            self.painter.post("frame", lambda: self._draw_frame(frame, job_id))

    def _show_job(self, job: dict) -> None:
        p = self.panel
        status = job["status"]
        label = JOB_LABELS.get(job["kind"], job["step"] or job["kind"])
        if job["kind"] == "restore":
            return
        streamed = job["step"] == "suture" or job["kind"] == "replay"  # suture frames
        if streamed:  # frames of no running job are not drawn (see _draw_frame)
            self._streaming = job["job_id"] if status in ("queued", "running") else None
            self._loading = job["kind"] == "replay" and self._streaming is not None
        if status in ("queued", "running"):
            p.progress.visible = True
            p.progress.value = 100.0 * float(job["progress"])
            said = job["message"] or status
            if job["kind"] == "step" and said.startswith(f"{job['step']}: "):  # said once
                said = said[len(job["step"]) + 2 :]
            p.progress_label.content = f"**{label}** · {said}" + (
                " (until it is done, the plan shown is the one before)"
                if job["kind"] == "replay"
                else ""
            )
        else:
            p.progress.visible = False
            p.progress_label.content = f"**{label}** · {status}"
            if status == "failed" and job["kind"] == "replay":
                self.notify(
                    "Cannot load the plan",
                    f"{readable_error(job).rstrip('.')}. The plan shown before was kept.",
                )
            elif status == "failed":
                spec = self.specs.get(job["step"] or "")
                title = spec.title if spec is not None else label.capitalize()
                self.notify(f"{title} failed", readable_error(job))
            elif status == "cancelled" and job["kind"] == "replay":
                self.notify(
                    f"{label.capitalize()} cancelled",
                    "The plan shown before was kept.",
                    error=False,
                )
            elif status == "cancelled":  # (its message said "cancelled" once more)
                spec = self.specs.get(job["step"] or "")
                title = spec.title if spec is not None else label.capitalize()
                self.notify(f"{title} cancelled", "The plan is as it was before it.", error=False)
            if streamed:
                self._force_mm_per_n = None  # the next suture scales its arrows afresh
            if status != "done" and streamed:  # a cancelled load's frames belong to no plan
                self.scene.remove_by_name("/postop/suture")
                self._show_latest_postop()
                self._show_outcome()
        self._state = self._session_state()
        if status == "done":  # the plan's own line (a loaded plan's kept "loading · done")
            self._show_plan_line()
        self._update_controls()

    # the plan

    def sync_plan(self) -> None:
        """Bring the scene up to the session's plan: take back the steps that were undone or
        replaced, and every drawn step after the first of them, as its value depends on the
        ones before (a loaded plan with the same later inputs left the old plan's resection
        and outcome drawn); their inputs become the draft again. Then draw the new ones and
        refresh the preview of the draft."""
        self._state = self._session_state()
        done = {s["step"]: s["inputs"] for s in self._state["steps"]}
        drawn = list(self.drawn)  # in plan order
        changed = [i for i, n in enumerate(drawn) if done.get(n) != self.drawn[n]]
        for name in reversed(drawn[changed[0] :] if changed else []):
            inputs = self.drawn.pop(name)
            DRAWERS[name].clear(self, inputs)
        new = [n for n in done if n not in self.drawn and n in DRAWERS]
        if new:
            missing = len(done) - self.session.cached_step_count
            if missing > 0:  # (a plan saved before a restart: minutes at 16 mm³, say so)
                self.panel.progress_label.content = (
                    f"**restoring the plan** · recomputing {missing} step(s) from their saved "
                    "inputs; this takes as long as computing them did"
                )
            values = self.session.values()
            for name in new:
                DRAWERS[name].draw(self, values[name], done[name])
                self.drawn[name] = done[name]
        self._show_latest_postop()
        self.refresh_draft()
        self._show_plan_line()
        self._update_controls()

    def _show_plan_line(self) -> None:
        """The progress line, while no job runs: the plan's last done step and the next one
        (it kept the last job's words, e.g. "resection · done" after the resection was
        undone, or another plan's)."""
        state = self.state()
        if state["busy"]:
            return
        done, nxt = self.done(), state["next_step"]
        line = f"**{self.specs[done[-1]].title}** · done" if done else "no step done yet"
        if nxt is not None:
            line += f" · next: {self.specs[nxt].title.lower()}"
        self.panel.progress_label.content = line

    def _update_controls(self) -> None:
        p = self.panel
        state = self.state()
        busy = state["busy"]
        done = self.done()
        nxt = state["next_step"]
        for b in STEP_BUTTONS:
            button = getattr(p, b.attribute)
            if b.step not in self.specs:
                why = f"not available yet: the planner has no '{b.step}' step"
            elif busy:
                why = "wait for the running step or cancel it"
            elif b.step in done:
                why = f"the {self.specs[b.step].title.lower()} is done; undo it to change it"
            elif b.step == "resection" and nxt in DRAFT_STEPS and self.draft_error:
                why = self.draft_error
            elif b.step != nxt and not (b.step == "resection" and nxt in DRAFT_STEPS):
                why = f"first the {self.specs[nxt].title.lower()}" if nxt else "the plan is done"
            else:
                why = ""
            set_enabled(button, not why, why)
        editing = not busy and "delineation" not in done and "preop" in done
        set_enabled(p.undo_point, editing and bool(self.points), "no point to take back")
        set_enabled(p.clear_points, editing and bool(self.points), "no point to clear")
        shaping = not busy and "resection_volume" not in done
        for slider in (p.apex_depth_mm, p.halfway_scale, p.halfway_depth_mm):
            set_enabled(slider, shaping, "the resection volume is recorded; undo to change it")
        set_enabled(
            p.undo_step,
            len(done) > 1 and not busy,
            "wait for the running step" if busy else "nothing to undo",
        )
        set_enabled(p.cancel, busy, "no step is running")
        set_enabled(
            p.element_volume,
            done == ["preop"] and not busy,
            "undo back to the pre-op model to change the element size",
        )
        if "suture" in done:
            why = "the suture is recorded; undo it to change its force"
        else:
            why = "wait for the running step" if busy else ""
        set_enabled(p.suture_force_n, not why, why)
        set_enabled(p.download_meshes, bool(done), "no step is done yet")
        set_enabled(p.save_plan, bool(done), "no step is done yet")
        for control in (p.fibrosis_extent_mm, p.fibrosis_stiffness):
            if "postop" not in self.specs:
                why = "not available yet: the planner has no 'postop' step"
            elif "postop" in done:
                why = "the post-op model is built; undo it to change its fibrosis"
            else:
                why = "wait for the running step" if busy else ""
            set_enabled(control, not why, why)
        set_enabled(
            p.download_report,
            bool(done),
            "no step is done yet",
        )

    # the draft: delineation and resection volume before they are recorded

    def refresh_draft(self) -> None:
        """Preview the draft steps that are not done: the selection of the clicked points and
        the volume under it; say what is wrong with the draft, if anything. The new selection
        and volume replace the shown ones together, at the end."""
        done = self.done()
        if "preop" not in done or "resection_volume" in done:
            return
        selection, volume, error, volume_error = self.selection, None, None, None
        if "delineation" not in done:
            draw.draw_delineation(self.scene, "/plan/delineation", np.reshape(self.points, (-1, 3)))
            values = self.session.values("preop")
            selection = None
            if len(self.points) < 3:
                error = f"click at least 3 points ({len(self.points)} so far)"
            else:
                try:
                    inputs = {"points_mm": self._points_mm()}
                    selection = self.preview("delineation", inputs, values)
                except ValueError as exc:
                    error = str(exc)
            values = {**values, "delineation": selection}
        else:
            values = self.session.values("delineation")
        if selection is not None:
            try:
                volume = self.preview("resection_volume", self.volume_inputs(selection), values)
            except ValueError as exc:
                volume_error = in_panel_words(str(exc))
        self.selection, self.volume = selection, volume
        self._set_draft_error(error, volume_error)
        self._draw_selection()
        self._draw_volume()

    def _set_draft_error(self, message: str | None, volume_message: str | None = None) -> None:
        """Record what keeps the draft from being resected (None: nothing) and say it: what is
        wrong with the delineation under it, with the volume in the Resection volume folder
        (where its sliders are; it was shown under the delineation, often out of view)."""
        self.draft_error = message or volume_message
        self._show_volume(volume_message)
        n = len(self.points)
        if "delineation" in self.done():
            info = "Delineation recorded; undo the steps back to it to change it."
        elif self.selection is not None:
            info = (
                f"{n} points · selected area {self.selection.area / MM**2:.0f} mm² · "
                f"{len(self.selection.border)} border vertices"
            )
        else:
            info = f"{n} point{'s' if n != 1 else ''} · click around the tumour on the tongue"
        if message and n >= 3:
            info += f"\n\n⚠ {message}"
        self.panel.delineation_info.content = info
        self._update_controls()

    def _show_volume(self, message: str | None = None) -> None:
        """The Resection volume folder's line: what is wrong with the draft volume, else the
        shown volume's size (nothing without one)."""
        if message:
            text = f"⚠ {message}"
        else:
            text = "" if self.volume is None else volume_summary(self.volume)
        self.panel.volume_info.content = text

    def _points_mm(self) -> list[list[float]]:
        return (np.reshape(self.points, (-1, 3)) / MM).tolist()

    def volume_inputs(self, selection=None) -> dict:
        """The draft inputs of the ``resection_volume`` step (mm) for ``selection`` (default:
        the shown one); drags of another selection's halfway ring are dropped."""
        p = self.panel
        selection = self.selection if selection is None else selection
        offsets = self.halfway_offsets
        if offsets is not None and (selection is None or len(offsets) != len(selection.border)):
            offsets = self.halfway_offsets = None
        return {
            "apex_depth_mm": float(p.apex_depth_mm.value),
            "halfway_scale": float(p.halfway_scale.value),
            "halfway_depth_mm": float(p.halfway_depth_mm.value),
            "halfway_offsets_mm": None if offsets is None else (offsets / MM).tolist(),
        }

    def add_point(self, point: np.ndarray) -> None:
        """Append a surface point (3,) m to the draft delineation (painter thread)."""
        if "delineation" in self.done():
            raise ValueError("the delineation is recorded; undo the steps back to it to edit it")
        self.points.append(np.asarray(point, dtype=float))
        self.halfway_offsets = None
        self.refresh_draft()

    def _draw_selection(self) -> None:
        sel = self.selection
        preop = self.session.values("preop")["preop"]
        mask = np.zeros(len(preop.surface.faces), dtype=bool)
        if sel is not None:
            mask[np.asarray(sel.faces)] = True
        handle = draw.draw_selection(
            self.scene, "/plan/selection", preop.surface.vertices, preop.surface.faces, mask
        )
        if handle is not None and "delineation" not in self.done():
            handle.on_click(self._on_tongue_click)  # it covers the tongue where it shows

    def _draw_volume(self) -> None:
        s = self.scene
        vol = self.volume
        if vol is None:
            for name in ("/plan/volume", "/plan/closure_line", "/plan/handles"):
                s.remove_by_name(name)
            return
        if not self._see_through and self.panel.tongue_opacity.value == 1.0:
            self._see_through = True
            self.panel.tongue_opacity.value = 0.6
            self._apply_opacity()
        with self.client.atomic():
            handle = draw.draw_resection_volume(
                s, "/plan", vol.vertices, vol.faces, np.stack([vol.closure.start, vol.closure.end])
            )
            if "delineation" not in self.done():
                handle.on_click(self._on_tongue_click)  # its top lies just above the tongue
            self._place_handles(editable="resection_volume" not in self.done())

    def _place_handles(self, editable: bool) -> None:
        """The apex handle (moves along the area normal only) and the halfway handle at
        Phw(i) for the chosen i, as transform controls; hidden when not editable."""
        p, s, vol = self.panel, self.scene, self.volume
        show = editable and p.show_handles.value and vol is not None
        if not show:
            s.remove_by_name("/plan/handles")
            return
        if self._dragging:
            return
        k = len(vol.halfway)
        if p.halfway_index.max != k - 1:
            p.halfway_index.max = k - 1
        i = min(int(p.halfway_index.value), k - 1)
        apex = s.add_transform_controls(
            "/plan/handles/apex",
            scale=8.0,
            wxyz=z_to_direction_wxyz(np.reshape(vol.normal, (1, 3)))[0],
            position=draw.to_mm(vol.apex),
            active_axes=(False, False, True),
            disable_rotations=True,
            disable_sliders=True,
            depth_test=False,
        )
        half = s.add_transform_controls(
            "/plan/handles/halfway",
            scale=6.0,
            position=draw.to_mm(vol.halfway[i]),
            disable_rotations=True,
            depth_test=False,
        )
        apex.on_update(lambda e: self._on_drag(e, "apex"))
        half.on_update(lambda e: self._on_drag(e, "halfway"))

    def _on_drag(self, event, which: str) -> None:
        """Transform-control callback (viser thread): post the drag to the painter."""
        phase = event.phase
        point = draw.to_m(event.target.position)
        self._dragging = phase != "end"
        self.painter.post("drag", lambda: self._apply_drag(which, point, phase))

    def _apply_drag(self, which: str, point: np.ndarray, phase: str) -> None:
        from sim.resection.volume import dragged_apex, dragged_halfway

        vol = self.volume
        if vol is None or "resection_volume" in self.done():
            return
        p = self.panel
        if which == "apex":
            depth_mm = dragged_apex(vol, point).apex_depth / MM
            lo, hi = p.apex_depth_mm.min, p.apex_depth_mm.max
            p.apex_depth_mm.value = float(np.clip(depth_mm, lo, hi))
        else:
            i = min(int(p.halfway_index.value), len(vol.halfway) - 1)
            self.halfway_offsets = np.asarray(dragged_halfway(vol, i, point).halfway_offsets)
        if phase == "end":
            self._dragging = False
        self.refresh_draft()

    # drawing recorded steps

    def _draw_context(self) -> None:
        palate = load_palate()
        with self.client.atomic():
            draw.configure_lighting(self.scene)
            self.scene.add_frame("/preop", show_axes=False)
            self.scene.add_frame("/plan", show_axes=False)
            self.scene.add_frame("/postop", show_axes=False)
            draw.draw_surface(
                self.scene, "/palate", palate.vertices, palate.faces, color=draw.PALATE
            )

    def draw_preop(self, value, inputs: dict) -> None:
        s, p = self.scene, self.panel
        vm = value.voxel
        self.frame_bounds = value.surface.bounds
        recorded = f"{inputs.get('element_volume_mm3', vm.element_volume / MM**3):g}"
        # a loaded plan's size that the dropdown does not offer (1 mm^3) is shown, while it is
        options = tuple(sorted({*ELEMENT_VOLUMES_MM3, recorded}, key=float))
        if tuple(p.element_volume.options) != options:
            p.element_volume.options = options
        p.element_volume.value = recorded
        with self.client.atomic():
            tongue = draw.draw_surface(
                s,
                "/preop/tongue",
                value.surface.vertices,
                value.surface.faces,
                visible=p.show_tongue.value,
            )
            self._apply_opacity()
            tongue.on_click(self._on_tongue_click)
            draw.draw_fe_mesh(
                s,
                "/preop/fe_mesh",
                vm.mesh.nodes,
                vm.mesh.boundary_quads(),
                visible=p.show_fe_mesh.value,
            )
            draw.draw_attachments(
                s,
                "/preop/attachments",
                vm.mesh.nodes[vm.jaw_nodes],
                vm.mesh.nodes[vm.hyoid_nodes],
                visible=p.show_attachments.value,
            )
        self._clear_muscles()
        if p.show_muscles.value:
            self._draw_muscles()

    def clear_preop(self, inputs: dict) -> None:
        for name in ("/preop/tongue", "/preop/fe_mesh", "/preop/attachments"):
            self.scene.remove_by_name(name)
        self._clear_muscles()

    def draw_delineation(self, selection, inputs: dict) -> None:
        self.points = [np.asarray(q) * MM for q in inputs["points_mm"]]
        self.selection = selection
        draw.draw_delineation(self.scene, "/plan/delineation", np.asarray(selection.chain))
        self._draw_selection()
        self._set_draft_error(None)
        self._face_side(inputs["points_mm"])

    def _face_side(self, points_mm) -> None:
        """Turn a front-left or front-right view to the delineated side (a loaded plan of a
        right-sided tumour was seen from the left, through the tongue); other views stay."""
        from app.evaluate import resected_side

        side = resected_side(points_mm)
        p = self.panel
        if side != "midline" and p.look_from.value in ("front-left", "front-right"):
            p.look_from.value = f"front-{side}"

    def clear_delineation(self, inputs: dict) -> None:
        """Undone: the recorded points become the draft again."""
        self.points = [np.asarray(q) * MM for q in inputs["points_mm"]]
        self.selection = None
        self._draw_selection()

    def draw_resection_volume(self, volume, inputs: dict) -> None:
        p = self.panel
        p.apex_depth_mm.value = inputs["apex_depth_mm"]
        p.halfway_scale.value = inputs["halfway_scale"]
        p.halfway_depth_mm.value = inputs["halfway_depth_mm"]
        offsets = inputs["halfway_offsets_mm"]
        self.halfway_offsets = None if offsets is None else np.asarray(offsets) * MM
        self.volume = volume
        self._draw_volume()
        self._show_volume()

    def clear_resection_volume(self, inputs: dict) -> None:
        """Undone: the recorded parameters stay in the sliders as the draft."""
        self.volume = None
        self._draw_volume()
        self._show_volume()

    def draw_resection(self, resection, inputs: dict) -> None:
        s, p = self.scene, self.panel
        surface = resection.surface
        wound = np.zeros(len(surface.faces), dtype=bool)
        wound[np.asarray(resection.wound_faces)] = True
        vm = resection.voxel_mesh
        with self.client.atomic():
            s.add_frame("/postop/resected", show_axes=False)
            draw.draw_surface(s, "/postop/resected/tongue", surface.vertices, surface.faces)
            draw.draw_selection(
                s,
                "/postop/resected/wound",
                surface.vertices,
                surface.faces,
                wound,
                color=draw.WOUND,
            )
            draw.draw_fe_mesh(
                s,
                "/postop/resected/fe_mesh",
                vm.mesh.nodes,
                vm.mesh.boundary_quads(),
                visible=p.show_fe_mesh.value,
            )
            self._apply_opacity()
        warnings = resection_warnings(resection)
        self._show_outcome(
            "resection",
            f"Resected {resection.removed_volume / MM**3:.0f} mm³ of "
            f"{resection.original_volume / MM**3:.0f} mm³; new FE mesh "
            f"{vm.mesh.element_count} elements of {vm.spacing / MM:.2f} mm."
            + "".join(f"\n\n**Check:** {w}." for w in warnings),
        )
        self.warn("Check the resection", warnings)
        if p.view_mode.value == "pre-op":
            p.view_mode.value = "side by side"
            self._apply_view_mode()

    def clear_resection(self, inputs: dict) -> None:
        """Undone: nothing is left to show beside the pre-op model, so the view goes back to
        it (an empty right half stayed in the side-by-side view)."""
        self.scene.remove_by_name("/postop/resected")
        self._show_outcome("resection", None)
        if self.panel.view_mode.value != "pre-op":
            self.panel.view_mode.value = "pre-op"
            self._apply_view_mode()

    def _show_outcome(self, stage: str | None = None, text: str | None = None) -> None:
        """Record what ``stage`` says of its result (None: it is taken back), then show every
        drawn stage's words in plan order."""
        if stage is not None:
            if text is None:
                self.outcomes.pop(stage, None)
            else:
                self.outcomes[stage] = text
        shown = [self.outcomes[n] for n in POSTOP_STAGES if n in self.outcomes]
        self.panel.outcome_info.content = "\n\n".join(shown)

    def _draw_frame(self, frame: dict, job_id: str | None) -> None:
        """One streamed suturing frame (paper Figure 6): the deforming surface, each point
        force as an arrow from where it acts along its force vector (drawn
        ``self._force_mm_per_n`` mm per newton: the largest force of the suture's first frame
        is :data:`FORCE_ARROW_MM` long, so the arrows shrink as the forces decay near their
        targets), the targets as dots, the knots as segments. A frame of a job that has
        ended is dropped: the painter may run it after the job's last event, which took an
        earlier place in its queue, and it drew a cancelled suture back."""
        s = self.scene
        faces = self._frame_faces
        if faces is None or job_id != self._streaming:
            return
        vertices = np.asarray(frame["surface_vertices_mm"], dtype=np.float32)
        points = np.asarray(frame["force_points_mm"], dtype=float).reshape(-1, 3) * MM
        forces = np.asarray(frame["forces_n"], dtype=float).reshape(-1, 3)
        targets = np.asarray(frame["targets_mm"], dtype=float).reshape(-1, 3) * MM
        knots = np.asarray(frame["knots_mm"], dtype=np.float32).reshape(-1, 2, 3)
        if len(forces) and self._force_mm_per_n is None:
            largest = float(np.linalg.norm(forces, axis=1).max())
            self._force_mm_per_n = FORCE_ARROW_MM / largest if largest > 0 else 0.0
        with self.client.atomic():
            handle = s.get_handle_by_name("/postop/suture/tongue")
            if handle is not None and len(handle.vertices) == len(vertices):
                handle.vertices = vertices
            else:
                s.add_frame("/postop/suture", show_axes=False)
                s.add_mesh_simple("/postop/suture/tongue", vertices, faces, color=draw.TONGUE)
                self._show_latest_postop()
                self._apply_opacity()
            if len(points):
                draw.draw_forces(
                    s,
                    "/postop/suture",
                    points,
                    forces,
                    targets,
                    mm_per_newton=self._force_mm_per_n or 0.0,
                )
            else:
                s.remove_by_name("/postop/suture/forces")
                s.remove_by_name("/postop/suture/targets")
            if len(knots):
                s.add_line_segments(
                    "/postop/suture/knots",
                    knots,
                    draw.KNOT,
                    thickness=3.0,
                    thickness_units="screen",
                )
        # (a plan being loaded streams its own suture: the resection shown is the old plan's)
        resected = None if self._loading else self.outcomes.get("resection")
        self.panel.outcome_info.content = "\n\n".join(
            t for t in (resected, suture_status(frame)) if t
        )

    def draw_suture(self, result, inputs: dict) -> None:
        """The sutured surface; the pull-force slider shows the recorded force (a loaded
        plan's own force widens the slider's range if it lies outside)."""
        p = self.panel
        force = float(inputs["force_n"])
        p.suture_force_n.min = min(p.suture_force_n.min, force)
        p.suture_force_n.max = max(p.suture_force_n.max, force)
        p.suture_force_n.value = force
        with self.client.atomic():
            self.scene.remove_by_name("/postop/suture")
            self.scene.add_frame("/postop/sutured", show_axes=False)
            draw.draw_surface(self.scene, "/postop/sutured/tongue", result.vertices, result.faces)
            self._apply_opacity()
        warnings = suture_warnings(result)
        self._show_outcome(
            "suture",
            (
                f"Sutured with {result.knot_count} knots; largest gap before closing "
                f"{result.max_gap_m / MM:.2f} mm; closed volume {result.volume / MM**3:.0f} mm³."
            )
            + "".join(f"\n\n**Check:** {w}." for w in warnings),
        )
        self.warn("Check the suture", warnings)

    def clear_suture(self, inputs: dict) -> None:
        self.scene.remove_by_name("/postop/sutured")
        self.scene.remove_by_name("/postop/suture")
        self._show_outcome("suture", None)

    def draw_postop(self, model, inputs: dict) -> None:
        """The post-op model: its surface, its fibrotic elements as grey cubes (paper
        Figure 9; the inner ones show through a translucent tongue) and its FE mesh. The
        fibrosis controls show the recorded values."""
        s, p = self.scene, self.panel
        vm = model.voxel
        p.fibrosis_extent_mm.value = float(inputs["fibrosis_extent_mm"])
        factor = f"{inputs['fibrosis_factor']:g}"
        if factor not in p.fibrosis_stiffness.options:  # a loaded plan's own factor
            p.fibrosis_stiffness.options = sorted(
                (*p.fibrosis_stiffness.options, factor), key=float
            )
        p.fibrosis_stiffness.value = factor
        with self.client.atomic():
            s.add_frame("/postop/model", show_axes=False)
            draw.draw_surface(s, "/postop/model/tongue", vm.surface_vertices, vm.surface_faces)
            draw.draw_fibrosis(
                s,
                "/postop/model/fibrosis",
                vm.mesh.centroids()[np.asarray(model.fibrosis, dtype=bool)],
                vm.spacing,
            )
            draw.draw_fe_mesh(
                s,
                "/postop/model/fe_mesh",
                vm.mesh.nodes,
                vm.mesh.boundary_quads(),
                visible=p.show_fe_mesh.value,
            )
            self._apply_opacity()
        self._show_outcome(
            "postop",
            f"Post-op model: {vm.mesh.element_count} elements of {vm.spacing / MM:.2f} mm, "
            f"{model.fibrosis_count} fibrotic (grey: within {model.fibrosis_extent / MM:g} mm "
            f"of the wound, stiffness × {model.fibrosis_factor:g}).",
        )

    def clear_postop(self, inputs: dict) -> None:
        self.scene.remove_by_name("/postop/model")
        self._show_outcome("postop", None)

    def draw_maneuvers(self, result, inputs: dict) -> None:
        from app.report import travel_chart_png

        self.maneuver_inputs = self._without_planned_fibrosis(inputs)  # for a run after undo
        p = self.panel
        distances = result.distances_mm()
        p.chart.image = png_pixels(travel_chart_png(distances, figsize=(5, 4.6), legend_columns=3))
        p.chart.visible = True
        warnings = maneuver_warnings(result)
        p.table.content = "".join(
            [
                '<p style="font-size:0.8em"><i>postop</i>: the post-op model without fibrosis; '
                "<i>7mm_x6</i>: with fibrosis 7 mm around the wound, 6 times as stiff (the "
                "variants run, the post-op model's own fibrosis among them).</p>",
                travel_table(distances),
                travel_table(result.deviations_mm(), "Deviation off the maneuver's direction, mm"),
                '<p style="font-size:0.8em">The travelled distance is how far the tip moves in '
                "the maneuver's direction from its own rest position, as the paper measured it; "
                "a tip that moves crooked also deviates off that direction (second table). "
                "The report and results.csv give the straight-line displacement too.</p>",
                *(
                    f'<p style="font-size:0.8em"><b>Check:</b> {html.escape(w)}.</p>'
                    for w in warnings
                ),
                *(
                    f'<p style="font-size:0.8em"><b>{html.escape(note)}.</b></p>'
                    for note in [coarse_mesh_note(self._element_volume_mm3())]
                    if note
                ),
            ]
        )
        self.warn("Check the maneuvers", warnings)

    def _element_volume_mm3(self) -> float | None:
        """The plan's FE element volume, mm^3 (its pre-op model's), or None."""
        steps = self.state()["steps"]
        return steps[0]["inputs"].get("element_volume_mm3") if steps else None

    def clear_maneuvers(self, inputs: dict) -> None:
        self.panel.chart.visible = False
        self.panel.table.content = ""

    def _show_latest_postop(self) -> None:
        """Show only the latest surgical stage under ``/postop`` (a suture in progress counts
        as the latest)."""
        groups = {
            "resection": "/postop/resected",
            "suture": "/postop/sutured",
            "postop": "/postop/model",
        }
        latest = [groups[n] for n in POSTOP_STAGES if n in self.drawn]
        if self.scene.get_handle_by_name("/postop/suture") is not None:
            latest.append("/postop/suture")
        for name in (*groups.values(), "/postop/suture"):
            handle = self.scene.get_handle_by_name(name)
            if handle is not None:
                handle.visible = bool(latest) and name == latest[-1]

    # muscles

    def _draw_muscles(self) -> None:
        from app.ui.muscle_glyphs import element_glyphs
        from sim.muscles.elements import element_muscles
        from sim.muscles.model import builtin_field

        if "preop" not in self.done():
            return
        note = self.client.add_notification(
            "Muscle directions",
            "sampling the muscle field onto the FE mesh…",
            loading=True,
            with_close_button=False,
        )
        try:
            voxel = self.session.value("preop").voxel
            glyphs = element_glyphs(voxel, element_muscles(voxel, builtin_field()))
            with self.client.atomic():
                self.muscles = draw.draw_muscles(self.scene, "/preop/muscles", glyphs)
                self._apply_muscle_visibility()
        finally:
            note.remove()

    def _clear_muscles(self) -> None:
        self.scene.remove_by_name("/preop/muscles")
        self.muscles = {}

    def _apply_muscle_visibility(self) -> None:
        p = self.panel
        for name, handle in self.muscles.items():
            handle.visible = p.show_muscles.value and p.muscle_groups[group_of(name)].value

    # input

    def _on_tongue_click(self, event) -> None:
        """Click on the pre-op tongue, or on what covers it (viser thread): the point is where
        the click's ray first meets the tongue surface, added on the painter."""
        origin, direction = event.ray_origin, event.ray_direction

        def task() -> None:
            surface = self.session.values("preop")["preop"].surface
            hit = draw.ray_hit(surface, origin, direction)
            if hit is not None:
                self.add_point(hit[0])

        self.act("add a point", task)

    def _bind(self) -> None:
        p, s = self.panel, self.scene

        def visibility(checkbox, *names):
            def update(_event) -> None:
                for name in names:
                    handle = s.get_handle_by_name(name)
                    if handle is not None:
                        handle.visible = checkbox.value

            checkbox.on_update(update)

        visibility(p.show_tongue, "/preop/tongue")
        visibility(p.show_fe_mesh, *FE_MESHES)
        visibility(p.show_attachments, "/preop/attachments")
        visibility(p.show_palate, "/palate")

        @p.show_muscles.on_update
        def _(_event) -> None:
            if p.show_muscles.value and not self.muscles:
                self.painter.post("muscles", self._draw_muscles)
            else:
                self.painter.post("muscle-visibility", self._apply_muscle_visibility)

        for box in p.muscle_groups.values():
            box.on_update(
                lambda _e: self.painter.post("muscle-visibility", self._apply_muscle_visibility)
            )

        p.view_mode.on_update(lambda _e: self.painter.post("view", self._apply_view_mode))
        p.look_from.on_update(lambda _e: self.painter.post("view", self._apply_view_mode))
        p.tongue_opacity.on_update(lambda _e: self._apply_opacity())

        @p.element_volume.on_update
        def _(_event) -> None:
            self.act("change the element size", self._rebuild_preop)

        @p.undo_point.on_click
        def _(_event) -> None:
            self.act("undo the point", self._undo_point)

        @p.clear_points.on_click
        def _(_event) -> None:
            self.act("clear the points", self._clear_points)

        for slider in (p.apex_depth_mm, p.halfway_scale, p.halfway_depth_mm):
            slider.on_update(lambda _e: self.painter.post("preview", self.refresh_draft))
        p.halfway_index.on_update(lambda _e: self.painter.post("preview", self.refresh_draft))
        p.show_handles.on_update(lambda _e: self.painter.post("preview", self.refresh_draft))

        @p.resect.on_click
        def _(_event) -> None:
            self.act("resect", self._resect)

        @p.suture.on_click
        def _(_event) -> None:
            self.act(
                "suture", lambda: self.session.run_step("suture", self.suture_inputs(), wait=False)
            )

        @p.build_postop.on_click
        def _(_event) -> None:
            self.act("build the post-op model", self._build_postop)

        @p.run_maneuvers.on_click
        def _(_event) -> None:
            self.act(
                "run the maneuvers",
                lambda: self.session.run_step(
                    "maneuvers", self.planned_maneuver_inputs(), wait=False
                ),
            )

        @p.undo_step.on_click
        def _(_event) -> None:
            self.act("undo", self._ask_undo)

        @p.cancel.on_click
        def _(_event) -> None:
            self.act("cancel", self._cancel)

        @p.save_plan.on_click
        def _(event) -> None:
            self.act("save the plan", lambda: self._save_plan(event.client))

        @p.resume.on_click
        def _(_event) -> None:
            code = str(p.resume_code.value)
            self.act("open the plan", lambda: self._resume(code))

        @p.load_plan.on_upload
        def _(_event) -> None:
            upload = p.load_plan.value
            self.act("load the plan", lambda: self._ask_load(upload.name, upload.content))

        @p.download_meshes.on_click
        def _(event) -> None:
            self.act("download the meshes", lambda: self._download_meshes(event.client))

        @p.download_report.on_click
        def _(event) -> None:
            self.act("download the results", lambda: self._download_results(event.client))

    def _ask_undo(self) -> None:
        """Undo the last step; a heavy one (resection, suture, post-op model, maneuvers:
        seconds to minutes of computing) only once the surgeon confirms it in a dialog (one
        stray click took a minute of maneuvers away)."""
        done = self.done()
        if not done:
            raise ValueError("the plan has no step to undo")
        spec = self.specs[done[-1]]
        if not spec.heavy:
            self.session.undo()
            return
        self._ask(
            f"Undo the {spec.title.lower()}?",
            f"This takes the {spec.title.lower()} and its results out of the saved plan; "
            "computing them again takes time. Save the plan file first to keep a copy.",
            ("Undo it", "Keep it"),
            "undo",
            lambda: self.session.undo(last=spec.name),  # that step, not whatever is last then
        )

    def _ask(self, title: str, text: str, answers: tuple[str, str], what: str, fn) -> None:
        """A dialog: ``answers[0]`` (red) runs ``fn`` as :meth:`act` does (``what`` names it),
        ``answers[1]`` closes it and changes nothing. One dialog at a time: a new one closes
        the last; and a dialog answers once (a double click on "Undo it" undid two steps)."""
        if self.dialog is not None:
            self._close_dialog()
        gui = self.client.gui
        modal = gui.add_modal(title)
        with modal:
            gui.add_markdown(text)
            confirm = gui.add_button(answers[0], color="red")
            keep = gui.add_button(answers[1])
        dialog = self.dialog = (modal, confirm, keep)

        @confirm.on_click
        def _(_event) -> None:
            if self.dialog is dialog:  # not answered yet
                self._close_dialog()
                self.act(what, fn)

        @keep.on_click
        def _(_event) -> None:
            if self.dialog is dialog:
                self._close_dialog()

    def _close_dialog(self) -> None:
        modal = self.dialog[0]
        self.dialog = None
        modal.close()

    def _undo_point(self) -> None:
        if "delineation" in self.done():
            raise ValueError("the delineation is recorded; undo the steps back to it to edit it")
        if self.points:
            self.points.pop()
            self.halfway_offsets = None
        self.refresh_draft()

    def _clear_points(self) -> None:
        if "delineation" in self.done():
            raise ValueError("the delineation is recorded; undo the steps back to it to edit it")
        self.points = []
        self.halfway_offsets = None
        self.refresh_draft()

    def _resect(self) -> None:
        """Record the draft delineation and volume (light steps, in order) and start the
        resection job."""
        done = [st["step"] for st in self._session_state()["steps"]]
        if "delineation" not in done:
            self.session.run_step("delineation", {"points_mm": self._points_mm()})
        if "resection_volume" not in done:
            self.session.run_step("resection_volume", self.volume_inputs())
        self.session.run_step("resection", {}, wait=False)

    def suture_inputs(self) -> dict:
        """The suture step's inputs from the panel (the pull force, N); the other inputs
        take the step's defaults."""
        return {"force_n": float(self.panel.suture_force_n.value)}

    def planned_maneuver_inputs(self) -> dict:
        """The maneuvers step's inputs for "Run maneuvers": :attr:`maneuver_inputs`, with the
        fibrosis of the recorded post-op model (the one the surgeon built) added after their
        variants (the paper's six where they give none) when it is none of them and has scar
        tissue (the report's ``postop`` column is the post-op model without fibrosis; the
        paper's variants alone left the planned fibrosis out of the outcome)."""
        inputs = dict(self.maneuver_inputs)
        planned = self._planned_fibrosis()
        if planned is None:
            return inputs
        variants = [dict(v) for v in inputs.get("fibrosis_variants", PAPER_VARIANTS)]
        same = [v for v in variants if _variant_name(v) == _variant_name(planned)]
        if planned["extent_mm"] > 0 and planned["factor"] > 1 and not same:
            inputs["fibrosis_variants"] = [*variants, planned]
        return inputs

    def _planned_fibrosis(self) -> dict | None:
        """The recorded post-op model's fibrosis as a maneuvers variant (``extent_mm``,
        ``factor``), or None before the post-op model."""
        postop = {s["step"]: s["inputs"] for s in self.state()["steps"]}.get("postop")
        if postop is None:
            return None
        return {
            "extent_mm": float(postop["fibrosis_extent_mm"]),
            "factor": float(postop["fibrosis_factor"]),
        }

    def _without_planned_fibrosis(self, inputs: dict) -> dict:
        """Maneuvers inputs without the variant :meth:`planned_maneuver_inputs` appended for
        the recorded post-op model's fibrosis (the last one, where it is that fibrosis), so
        that a run after the post-op model is rebuilt adds the new one instead of keeping
        both (and a run on the same post-op model adds it back: the same inputs)."""
        planned = self._planned_fibrosis()
        variants = list(inputs.get("fibrosis_variants", []))
        if planned is None or not variants:
            return dict(inputs)
        if _variant_name(variants[-1]) != _variant_name(planned):
            return dict(inputs)
        return {**inputs, "fibrosis_variants": variants[:-1]}

    def _build_postop(self) -> None:
        p = self.panel
        inputs = {
            "fibrosis_extent_mm": float(p.fibrosis_extent_mm.value),
            "fibrosis_factor": float(p.fibrosis_stiffness.value),
        }
        self.session.run_step("postop", inputs, wait=False)

    def _apply_opacity(self) -> None:
        value = float(self.panel.tongue_opacity.value)
        for name in TONGUES:
            handle = self.scene.get_handle_by_name(name)
            if handle is not None:
                handle.opacity = None if value >= 1.0 else value

    def _apply_view_mode(self) -> None:
        """Show the chosen models from the chosen side; side by side, the post-op frame
        stands to the right of the pre-op one in that view (clear of the palate)."""
        mode = self.panel.view_mode.value
        direction = draw.VIEWS[self.panel.look_from.value]
        beside = draw.beside_offset(load_palate().bounds, direction)
        pre = self.scene.get_handle_by_name("/preop")
        plan = self.scene.get_handle_by_name("/plan")
        post = self.scene.get_handle_by_name("/postop")
        with self.client.atomic():
            pre.visible = plan.visible = mode != "post-op"
            post.visible = mode != "pre-op"
            post.position = beside if mode == "side by side" else (0.0, 0.0, 0.0)
            position, look_at = draw.view_of(
                self.frame_bounds, beside if mode == "side by side" else None, direction
            )
            self.client.camera.position = position
            self.client.camera.look_at = look_at

    def _rebuild_preop(self) -> None:
        volume = float(self.panel.element_volume.value)
        state = self._session_state()
        steps = state["steps"]
        if steps and steps[0]["inputs"].get("element_volume_mm3") == volume:
            return  # the model has this element size (the dropdown shows the recorded one)
        if state["busy"]:
            raise ValueError("wait for the running step, then choose the element size again")
        if [st["step"] for st in steps] != ["preop"]:
            raise ValueError("undo back to the pre-op model to change the element size")
        self.session.undo()
        self.session.run_step("preop", {"element_volume_mm3": volume}, wait=False)

    def _cancel(self) -> None:
        pending = self._pending_load
        if pending is not None:
            with contextlib.suppress(Conflict):  # (finished meanwhile: it shows as it ends)
                pending.session.cancel(pending.job_id)
            return
        job = self.session.state()["active_job"]
        if job is None:
            raise ValueError("no step is running")
        self.session.cancel(job["job_id"])

    def _resume(self, code: str) -> None:
        """Show the plan (session) that ``code`` (:func:`plan_code`) names instead of this
        tab's: the tab leaves its own session as it is (saved, reachable by its code) and
        draws the other's steps; a running step of the other plan streams on here."""
        code = "".join(code.split())  # as copied from the panel's pieces
        session_id, sep, token = code.partition(".")
        if not sep or not session_id or not token:
            raise ValueError(
                "a plan code is the session id, a dot and its key, as this panel showed it"
            )
        if code == self.plan_code:
            raise ValueError("this tab shows that plan already")
        try:
            session = self.manager.get(session_id, token)
        except SessionError:
            raise ValueError(
                "no saved plan has this code: check that it was copied whole"
            ) from None
        if session.plan_problem is not None:  # saved by another version: kept, not shown
            raise ValueError(session.plan_problem)
        if self._pending_load is not None:
            raise ValueError("a plan file is loading as a new plan: wait for it, or press Cancel")
        self._switch_to(session, session_id, code)
        self.panel.resume_code.value = ""
        job = self.state()["active_job"]
        if job is not None:
            self._show_job(job)
        if not self.done() and not self.state()["busy"]:
            self._start()  # a plan with no step yet (left before its pre-op model was made)

    def _switch_to(self, session: Session, session_id: str, code: str) -> None:
        """Show ``session`` (its plan code ``code``) instead of this tab's session, which
        stays as it is, saved: the drawn steps and the draft go, the other's are drawn. The
        panel lists the codes of the plans this tab showed before (a surgeon who had not
        kept the code of the plan before a load could not come back to it)."""
        self.earlier_codes = [self.plan_code] + [
            c for c in self.earlier_codes if c not in (self.plan_code, code)
        ][: EARLIER_CODES - 1]
        self._unsubscribe()
        for name in reversed(list(self.drawn)):
            DRAWERS[name].clear(self, self.drawn.pop(name))
        self.points, self.halfway_offsets = [], None
        self.selection = self.volume = None
        self.draft_error = None
        self.session, self.session_id, self.plan_code = session, session_id, code
        self._state = None
        self._unsubscribe = session.subscribe(self._on_event)
        self._show_session()
        self.sync_plan()

    def _load_as_new_plan(self, name: str, case: dict) -> None:
        """Load a plan file into a new session, leaving the plan shown (and its code) as it
        is: a load over a plan replaced it in its session, so the code the surgeon kept for
        it opened the loaded plan instead, and its own steps were gone. The tab shows the
        loaded plan once it has loaded; until then, the plan before (a failed or cancelled
        load leaves the tab as it was)."""
        session_id, token = self.manager.create()
        session = self.manager.get(session_id, token)
        pending = _PendingLoad(name, session, session_id, plan_code(session_id, token))
        # (listening before the load starts: its only job, which may end at once)
        pending.unsubscribe = session.subscribe(lambda event: self._on_load_event(pending, event))
        self._pending_load = pending
        try:
            pending.job_id = session.replay(case).id
        except Exception:
            self._pending_load = None
            pending.unsubscribe()
            raise
        self._state = None
        self._show_job(session.job(pending.job_id))

    def _on_load_event(self, pending: _PendingLoad, event: dict) -> None:
        kind = event.get("type")
        if kind == "job" and event["job"]["kind"] == "replay":  # the new session's only job
            job = event["job"]  # (its own key: a job event of the plan shown, posted as
            # "job", would take the place of the load's last one, and the tab stay busy)
            self.painter.post("load-job", lambda: self._show_load_job(pending, job))
        # (its suture frames are not drawn: over the plan shown they mixed two plans, the
        # loaded plan's suture over the shown plan's wound)

    def _show_load_job(self, pending: _PendingLoad, job: dict) -> None:
        if self._pending_load is not pending:
            return  # (an event of a load that has ended)
        if job["status"] in ("queued", "running"):
            self._show_job(job)
            return
        self._pending_load = None
        pending.unsubscribe()
        self._state = None
        self._show_job(job)  # a failed or cancelled one says the plan shown was kept: it was
        if job["status"] != "done":
            self._show_plan_line()  # (the line kept the load's words)
            return
        self._switch_to(pending.session, pending.session_id, pending.code)
        self.client.add_notification(  # kept up: it says where the plan before went
            f"Loaded {pending.name} as a new plan",
            "It has its own plan code. The plan shown before is unchanged and stays saved: "
            "its code is under Come back to a plan.",
            color="blue",
        )

    def _save_plan(self, client: viser.ClientHandle) -> None:
        data = json.dumps(self.session.plan(), indent=2).encode()
        client.send_file_download("glossplan-plan.json", data, save_immediately=True)

    def _ask_load(self, name: str, content: bytes) -> None:
        """Load the plan file; over a plan with steps beyond the pre-op model, only once the
        surgeon confirms it (it replaced a finished plan, maneuvers and all, unasked)."""
        case = read_plan_file(name, content)
        # refused before the question, not after it was answered: a bad plan, a busy session
        validate_case(case, self.manager.steps, self.manager.case_schema)
        if self.state()["busy"]:
            self.notify("Cannot load the plan yet", self._busy_message(), error=False)
            return
        if not [n for n in self.done() if n != "preop"]:  # nothing recorded but the model
            drops_points = any(st["step"] == "delineation" for st in case.get("steps", []))
            if not (self.points and drops_points):
                self.session.replay(case)
                return
            self._ask(
                f"Load {name}?",
                f"The {len(self.points)} point(s) clicked so far are not recorded yet (they "
                "are once you press Resect), so they are dropped for the loaded plan.",
                ("Load it", "Keep the points"),
                "load the plan",
                lambda: self.session.replay(case),
            )
            return
        self._ask(
            f"Load {name}?",
            "The loaded plan opens as a new plan, with its own plan code. The plan shown is "
            "not changed: it stays saved under its code (Come back to a plan).",
            ("Load it", "Keep the plan shown"),
            "load the plan",
            lambda: self._load_as_new_plan(name, case),
        )

    def _download_meshes(self, client: viser.ClientHandle) -> None:
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
            for item in self.session.exports():
                fmt = "stl" if "stl" in item["formats"] else item["formats"][0]
                data, _ = self.session.export(item["step"], item["artifact"], fmt)
                z.writestr(f"{item['step']}_{item['artifact']}_mm.{fmt}", data)
        client.send_file_download("glossplan-meshes.zip", buf.getvalue(), save_immediately=True)

    def _download_results(self, client: viser.ClientHandle) -> None:
        """The results (JSON, CSV) of the done steps; with the maneuvers done, the patient
        report too (the same HTML as ``glossplan evaluate``)."""
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
            z.writestr("session.json", json.dumps(self.session.results(), indent=2))
            z.writestr("session.csv", self.session.results_csv())
            if "maneuvers" in self.done():
                from app.evaluate import session_report
                from app.report import results_csv

                results, report = session_report(self.session)
                z.writestr("results.json", json.dumps(results, indent=2))
                z.writestr("results.csv", results_csv(results))  # as glossplan evaluate's
                z.writestr("report.html", report)
        client.send_file_download("glossplan-results.zip", buf.getvalue(), save_immediately=True)


@dataclass(frozen=True)
class StepDrawer:
    """How a tab draws the value of a recorded plan step, and takes it back when the step is
    undone or replaced (both get the step's recorded inputs)."""

    draw: Callable[[TabView, Any, dict], None]
    clear: Callable[[TabView, dict], None]


DRAWERS: dict[str, StepDrawer] = {
    "preop": StepDrawer(TabView.draw_preop, TabView.clear_preop),
    "delineation": StepDrawer(TabView.draw_delineation, TabView.clear_delineation),
    "resection_volume": StepDrawer(TabView.draw_resection_volume, TabView.clear_resection_volume),
    "resection": StepDrawer(TabView.draw_resection, TabView.clear_resection),
    "suture": StepDrawer(TabView.draw_suture, TabView.clear_suture),
    "postop": StepDrawer(TabView.draw_postop, TabView.clear_postop),
    "maneuvers": StepDrawer(TabView.draw_maneuvers, TabView.clear_maneuvers),
}


def _variant_name(variant: dict) -> str:
    """The name a fibrosis variant of the maneuvers step's inputs runs under (``7mm_x6``):
    two variants of one name are one (the step refuses both)."""
    from app.evaluate import variant_of

    return variant_of(variant).name


def suture_status(frame: dict) -> str:
    """The panel's line for a streamed suture frame (its JSON dict, mm and N): the stage and
    step, and while pulling the farthest point's distance to its target and the largest
    force; while settling the widest knot (the pull's distance stays as stage 1 left it,
    which read as a frozen number)."""
    forces = np.asarray(frame["forces_n"], dtype=float).reshape(-1, 3)
    knots = np.asarray(frame["knots_mm"], dtype=float).reshape(-1, 2, 3)
    force = f" · largest force {np.linalg.norm(forces, axis=1).max():.3f} N" if len(forces) else ""
    if frame["stage"] == "pull":  # pull step 0 is the rest state, before the forces act
        where = f"pulling · step {frame['step']}" if frame["step"] else "pulling · at rest"
        how = f"farthest point {frame['max_target_distance_mm']:.2f} mm from its target"
    else:
        where = f"settling · step {frame['step'] + 1}"
        gap = np.linalg.norm(knots[:, 0] - knots[:, 1], axis=1).max() if len(knots) else 0.0
        how = f"widest knot {gap:.2f} mm"
    return f"Suturing · {where} · {how}{force}"


def readable_error(job: dict) -> str:
    """A failed job (its JSON dict) as a notification says it: its ``error`` message on one
    line, and for an unexpected error (``error_code`` ``internal_error``) with its
    ``error_type``, pointing to the server log; never a traceback."""
    error = " ".join(str(job.get("error") or "").split())
    if not error:
        return "the step failed without a message; see the server log"
    if job.get("error_code") == INTERNAL_ERROR:
        return f"{error} ({job.get('error_type') or 'unexpected error'}; details in the server log)"
    return error


def travel_table(
    distances: dict[str, dict[str, float]],
    title: str = "Travelled distance of the tongue tip in the maneuver's direction, mm",
) -> str:
    """An HTML table of the travelled distance (or another quantity, mm) per model variant (rows)
    and maneuver (columns), in a box that scrolls sideways where the panel is too narrow
    (nine variants as columns ran out of it, the stiffest fibrosis hidden)."""
    maneuvers = list(distances)
    variants = list(next(iter(distances.values()))) if distances else []
    cell = 'style="padding:1px 5px;text-align:right"'
    head = "".join(f"<th {cell}>{html.escape(m)}</th>" for m in maneuvers)
    rows = "".join(
        f'<tr><th style="padding:1px 5px;text-align:left">{html.escape(v)}</th>'
        + "".join(f"<td {cell}>{distances[m][v]:.1f}</td>" for m in maneuvers)
        + "</tr>"
        for v in variants
    )
    return (
        f'<div style="font-size:0.8em"><b>{html.escape(title)}</b>'
        '<div style="overflow-x:auto"><table style="border-collapse:collapse;white-space:nowrap">'
        f'<tr><th style="padding:1px 5px;text-align:left">variant</th>{head}</tr>{rows}'
        "</table></div></div>"
    )


def read_plan_file(name: str, content: bytes) -> dict:
    """The case a plan file holds, parsed; a file that is not one is refused in words (an
    image or an empty file gave "Expecting value: line 1 column 1 (char 0)")."""
    try:
        case = json.loads(content.decode("utf-8-sig"))  # a BOM (Windows editors) is fine
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError):
        raise ValueError(
            f"{name} is not a glossplan plan file (one is JSON, saved by Save plan)"
        ) from None
    if not isinstance(case, dict) or "format" not in case:
        raise ValueError(
            f'{name} is not a glossplan plan file: it has no "format" entry (a plan file is '
            "saved by Save plan)"
        )
    return case


def png_pixels(png: bytes) -> np.ndarray:
    """(H, W, 3) uint8 pixels of a PNG image."""
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))


def start_ui(
    manager: SessionManager, host: str = "127.0.0.1", port: int = 8080, *, verbose: bool = False
) -> viser.ViserServer:
    """Start the planner UI on ``host:port`` on ``manager`` and return the running server
    (``server.stop()`` ends it). Each browser tab that connects gets its own new session."""
    from sim.tongue import preop_surface

    server = viser.ViserServer(host=host, port=port, label="glossplan", verbose=verbose)
    server.scene.set_up_direction("+z")
    position, look_at = draw.view_of(preop_surface().bounds)
    server.initial_camera.position = position
    server.initial_camera.look_at = look_at
    server.initial_camera.up = (0.0, 0.0, 1.0)
    tabs: dict[int, TabView] = {}

    @server.on_client_connect
    def _(client: viser.ClientHandle) -> None:
        tabs[client.client_id] = TabView(client, manager)

    @server.on_client_disconnect
    def _(client: viser.ClientHandle) -> None:
        view = tabs.pop(client.client_id, None)
        if view is not None:
            view.close()

    server.tabs = tabs  # the live tab views by client id, for tests and diagnostics
    return server
