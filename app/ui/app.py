"""The planner UI: one viser server, one isolated planning session per browser tab.

:func:`start_ui` starts the server on a session manager. Each tab (viser client) gets a
:class:`TabView`: its own scene (``client.scene``), its own panel (``client.gui``) and its own
backend session. Callbacks run on viser's thread pool and only read values, draw them, or hand
work to the session (whose worker runs the long steps); they never compute a plan step
themselves.
"""

from __future__ import annotations

import threading
import traceback

import viser

from app.ui import scene as draw
from app.ui.panel import Panel, build_panel
from app.ui.preop import PreopView, builtin_preop_view
from sim.reference import GROUPS


class TabView:
    """The scene and panel of one browser tab, bound to its own session."""

    def __init__(self, client: viser.ClientHandle, preop: PreopView, manager=None):
        self.client = client
        self.preop = preop
        self.manager = manager
        self.lock = threading.Lock()
        self.panel: Panel = build_panel(client.gui, GROUPS)
        self.muscles: dict[str, viser.BatchedMeshHandle] = {}
        self._draw_preop()
        self._bind_view_controls()
        self.panel.status.content = "**glossplan** · partial glossectomy planner · lengths in mm"

    # drawing

    def _draw_preop(self) -> None:
        s, p, v = self.client.scene, self.panel, self.preop
        with self.client.atomic():
            draw.draw_surface(s, "/palate", v.palate.vertices, v.palate.faces, color=draw.PALATE)
            self.tongue = draw.draw_surface(s, "/preop/tongue", v.surface.vertices, v.surface.faces)
            self.fe_mesh = draw.draw_fe_mesh(
                s, "/preop/fe_mesh", v.voxel.mesh.nodes, v.boundary_quads, visible=False
            )
            draw.draw_attachments(s, "/preop/attachments", v.jaw, v.hyoid)
            self.muscles = draw.draw_muscles(
                s, "/preop/muscles", v.glyphs, visible=p.show_muscles.value
            )

    def _bind_view_controls(self) -> None:
        p, s = self.panel, self.client.scene

        def visibility(checkbox, name):
            @checkbox.on_update
            def _(_event) -> None:
                handle = s.get_handle_by_name(name)
                if handle is not None:
                    handle.visible = checkbox.value

        visibility(p.show_tongue, "/preop/tongue")
        visibility(p.show_fe_mesh, "/preop/fe_mesh")
        visibility(p.show_attachments, "/preop/attachments")
        visibility(p.show_palate, "/palate")

        def update_muscles(_event=None) -> None:
            with self.client.atomic():
                for name, handle in self.muscles.items():
                    group = self.preop.glyphs.groups[self.preop.glyphs.bundle_names.index(name)]
                    handle.visible = p.show_muscles.value and p.muscle_groups[group].value

        p.show_muscles.on_update(update_muscles)
        for box in p.muscle_groups.values():
            box.on_update(update_muscles)

    # errors

    def notify_error(self, title: str, exc: BaseException) -> None:
        """Show a backend error as a readable notification (the traceback goes to the log)."""
        traceback.print_exception(exc)
        self.client.add_notification(title, str(exc), color="red", auto_close_seconds=10.0)


def start_ui(
    manager=None, host: str = "127.0.0.1", port: int = 8080, *, verbose: bool = False
) -> viser.ViserServer:
    """Start the planner UI on ``host:port`` and return the running server (``.stop()`` it).

    ``manager`` is the session manager every tab creates its session with."""
    preop = builtin_preop_view()
    server = viser.ViserServer(host=host, port=port, label="glossplan", verbose=verbose)
    server.scene.set_up_direction("+z")
    position, look_at = draw.view_of(preop.bounds)
    server.initial_camera.position = position
    server.initial_camera.look_at = look_at
    server.initial_camera.up = (0.0, 0.0, 1.0)
    tabs: dict[int, TabView] = {}

    @server.on_client_connect
    def _(client: viser.ClientHandle) -> None:
        tabs[client.client_id] = TabView(client, preop, manager)

    @server.on_client_disconnect
    def _(client: viser.ClientHandle) -> None:
        tabs.pop(client.client_id, None)

    server.tabs = tabs  # the live views, by client id (read by tests)
    return server
