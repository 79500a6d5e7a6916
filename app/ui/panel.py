"""The planner's control panel: GUI elements of one browser tab, grouped by plan stage.

:func:`build_panel` only creates the elements and returns their handles; the session wiring in
:mod:`app.ui.app` attaches the callbacks. Lengths are in millimetres and say so in each label.
"""

from __future__ import annotations

from dataclasses import dataclass

import viser

from app.ui.muscle_glyphs import GROUP_COLOURS

VIEW_MODES = ("pre-op", "post-op", "side by side")
LOOK_FROM = ("front-left", "front-right", "front", "above")
"""The camera views the panel offers (:data:`app.ui.scene.VIEWS`), the default first."""


ELEMENT_VOLUMES_MM3 = ("16", "39", "141")
"""FE element volumes offered for the pre-op model, mm^3 (the paper's three)."""


def volume_sliders() -> dict[str, tuple[float, float, float, float]]:
    """(min, max, step, default) of the resection-volume sliders, in mm (the scale has no
    unit), from :data:`sim.resection.volume.PARAMETER_RANGES` and the parameter defaults."""
    from sim.resection.volume import PARAMETER_RANGES, ResectionParams

    d = ResectionParams()
    out = {}
    for name, step in (("apex_depth", 0.5), ("halfway_scale", 0.05), ("halfway_depth", 0.5)):
        lo, hi = PARAMETER_RANGES[name]
        unit = 1.0 if name == "halfway_scale" else 1e3
        out[name] = (lo * unit, hi * unit, step, getattr(d, name) * unit)
    return out


SUTURE_FORCE_STEP_N = 0.01
"""Resolution of the suture pull-force slider, N (also its lowest value)."""


def suture_force_slider() -> tuple[float, float, float, float]:
    """(min, max, step, default) of the suture pull-force slider, N: the suture step's own
    range and default (:data:`app.steps.suture.INPUT_SCHEMA`; its minimum is exclusive, so
    the slider starts one step above it)."""
    from app.steps.suture import INPUT_SCHEMA

    force = INPUT_SCHEMA["properties"]["force_n"]
    lo = float(force["exclusiveMinimum"]) + SUTURE_FORCE_STEP_N
    return lo, float(force["maximum"]), SUTURE_FORCE_STEP_N, float(force["default"])


@dataclass(frozen=True)
class Panel:
    """Handles of one tab's GUI elements."""

    status: viser.GuiMarkdownHandle
    element_volume: viser.GuiDropdownHandle
    show_tongue: viser.GuiCheckboxHandle
    tongue_opacity: viser.GuiSliderHandle
    show_fe_mesh: viser.GuiCheckboxHandle
    show_attachments: viser.GuiCheckboxHandle
    show_palate: viser.GuiCheckboxHandle
    show_muscles: viser.GuiCheckboxHandle
    view_mode: viser.GuiDropdownHandle
    look_from: viser.GuiDropdownHandle
    muscle_groups: dict[str, viser.GuiCheckboxHandle]
    delineation_info: viser.GuiMarkdownHandle
    volume_info: viser.GuiMarkdownHandle
    undo_point: viser.GuiButtonHandle
    clear_points: viser.GuiButtonHandle
    apex_depth_mm: viser.GuiSliderHandle
    halfway_scale: viser.GuiSliderHandle
    halfway_depth_mm: viser.GuiSliderHandle
    show_handles: viser.GuiCheckboxHandle
    halfway_index: viser.GuiSliderHandle
    resect: viser.GuiButtonHandle
    suture_force_n: viser.GuiSliderHandle
    suture: viser.GuiButtonHandle
    build_postop: viser.GuiButtonHandle
    undo_step: viser.GuiButtonHandle
    cancel: viser.GuiButtonHandle
    progress: viser.GuiProgressBarHandle
    progress_label: viser.GuiMarkdownHandle
    fibrosis_extent_mm: viser.GuiSliderHandle
    fibrosis_stiffness: viser.GuiDropdownHandle
    run_maneuvers: viser.GuiButtonHandle
    chart: viser.GuiImageHandle
    table: viser.GuiHtmlHandle
    outcome_info: viser.GuiMarkdownHandle
    save_plan: viser.GuiButtonHandle
    load_plan: viser.GuiUploadButtonHandle
    plan_code: viser.GuiMarkdownHandle
    resume_code: viser.GuiTextHandle
    resume: viser.GuiButtonHandle
    download_meshes: viser.GuiButtonHandle
    download_report: viser.GuiButtonHandle


def volume_summary(volume) -> str:
    """The draft or recorded resection volume's size, for the Resection volume folder: its
    own volume in mm³ (it rises a little above the surface, so Resect removes somewhat
    less: the part inside the tongue, which Resect reports) and the closure line's length
    and the area's width across it, mm."""
    c = volume.closure
    return (
        f"Resection volume {volume.volume / 1e-9:.0f} mm³ (Resect removes its part inside the "
        f"tongue) · closure line {c.length * 1e3:.0f} mm, area {c.width * 1e3:.0f} mm across it"
    )


def legend_html(groups: tuple[str, ...]) -> str:
    """A colour legend of the muscle groups (paper Figure 2's colours are ours to choose)."""
    items = "".join(
        f'<span style="display:inline-block;margin:0 8px 2px 0;white-space:nowrap">'
        f'<span style="display:inline-block;width:10px;height:10px;margin-right:3px;'
        f'background:rgb{GROUP_COLOURS[g]}"></span>{g}</span>'
        for g in groups
    )
    return f'<div style="font-size:0.8em;line-height:1.4">{items}</div>'


def build_panel(gui: viser.GuiApi, groups: tuple[str, ...]) -> Panel:
    """Create the panel of one tab in ``gui`` (a client's ``client.gui``)."""
    import numpy as np

    sliders = volume_sliders()
    gui.configure_theme(control_layout="floating", control_width="large", dark_mode=False)
    status = gui.add_markdown("**glossplan**: connecting to a new session…")

    with gui.add_folder("Come back to a plan", expand_by_default=False):
        plan_code = gui.add_markdown("")
        resume_code = gui.add_text(
            "Plan code", "", hint="the code this panel showed for a plan, e.g. before a reload"
        )
        resume = gui.add_button("Open the plan", icon=viser.Icon.FOLDER_OPEN)

    with gui.add_folder("View"):
        show_tongue = gui.add_checkbox("Tongue surface", True)
        tongue_opacity = gui.add_slider(
            "Tongue opacity", 0.2, 1.0, 0.05, 1.0, hint="see the resection volume inside"
        )
        show_fe_mesh = gui.add_checkbox("FE mesh", False, hint="outer edges of the hex mesh")
        show_attachments = gui.add_checkbox(
            "Attachments", True, hint="fixed nodes: jaw (blue) and hyoid (green)"
        )
        show_palate = gui.add_checkbox("Palate", True)
        show_muscles = gui.add_checkbox("Muscle directions", False)
        view_mode = gui.add_dropdown("Show", VIEW_MODES, initial_value="pre-op")
        look_from = gui.add_dropdown(
            "Look from",
            LOOK_FROM,
            initial_value=LOOK_FROM[0],
            hint="where the camera looks from (drag in the scene to turn it further)",
        )
        element_volume = gui.add_dropdown(
            "FE element (mm³)",
            ELEMENT_VOLUMES_MM3,
            initial_value="16",
            hint="volume of each hex element of the FE mesh",
        )

    with gui.add_folder("Muscles", expand_by_default=False):
        gui.add_html(legend_html(groups))
        muscle_groups = {g: gui.add_checkbox(g, True) for g in groups}

    with gui.add_folder("Delineation"):
        delineation_info = gui.add_markdown("Click on the tongue to add points.")
        undo_point = gui.add_button("Undo last point", icon=viser.Icon.ARROW_BACK_UP)
        clear_points = gui.add_button("Clear points", icon=viser.Icon.TRASH)

    with gui.add_folder("Resection volume"):
        volume_info = gui.add_markdown("")
        apex_depth_mm = gui.add_slider("Apex depth (mm)", *sliders["apex_depth"])
        halfway_scale = gui.add_slider("Halfway scale", *sliders["halfway_scale"])
        halfway_depth_mm = gui.add_slider("Halfway depth (mm)", *sliders["halfway_depth"])
        show_handles = gui.add_checkbox(
            "Drag handles", True, hint="drag the apex and halfway handles in the scene"
        )
        halfway_index = gui.add_slider(
            "Halfway vertex #", 0, 1, 1, 0, hint="which halfway vertex Phw(i) the handle moves"
        )

    with gui.add_folder("Plan steps"):
        resect = gui.add_button("1. Resect", icon=viser.Icon.SCISSORS)
        force = suture_force_slider()
        suture_force_n = gui.add_slider(
            "Suture pull force (N)",
            *force,
            marks=((force[3], f"{force[3]:g}"),),
            hint="magnitude of each point force pulling the wound's walls together; it fades "
            "within the decay length of its target. The pull stops once the walls touch and "
            "the knots then close the wound, so for most wounds the force changes little",
        )
        suture = gui.add_button("2. Suture", icon=viser.Icon.NEEDLE)
        build_postop = gui.add_button("3. Build post-op model", icon=viser.Icon.CUBE)
        undo_step = gui.add_button("Undo last step", icon=viser.Icon.ARROW_BACK_UP)
        cancel = gui.add_button("Cancel", icon=viser.Icon.PLAYER_STOP, color="red")
        progress_label = gui.add_markdown("")
        progress = gui.add_progress_bar(0.0, visible=False, animated=True)
        outcome_info = gui.add_markdown("")

    with gui.add_folder("Fibrosis"):
        fibrosis_extent_mm = gui.add_slider(
            "Extent (mm)",
            0.0,
            20.0,
            0.5,
            7.0,
            marks=((7.0, "7"), (14.0, "14")),
            hint="elements within this distance of the sutured wound are scar tissue (grey)",
        )
        fibrosis_stiffness = gui.add_dropdown(
            "Stiffness factor",
            ("1", "6", "12", "24"),
            initial_value="6",
            hint="stiffness of scar tissue relative to healthy tissue",
        )

    with gui.add_folder("Outcome"):
        run_maneuvers = gui.add_button("Run maneuvers", icon=viser.Icon.PLAYER_PLAY)
        chart = gui.add_image(np.full((8, 8, 3), 255, np.uint8), visible=False)
        table = gui.add_html("")

    with gui.add_folder("Plan file", expand_by_default=False):
        save_plan = gui.add_button("Save plan", icon=viser.Icon.DEVICE_FLOPPY)
        load_plan = gui.add_upload_button(
            "Load plan", icon=viser.Icon.UPLOAD, mime_type="application/json"
        )
        download_meshes = gui.add_button("Download meshes", icon=viser.Icon.DOWNLOAD)
        download_report = gui.add_button(
            "Download results and report",
            icon=viser.Icon.FILE_TEXT,
            hint="results as JSON and CSV; the HTML report once the maneuvers are done",
        )

    return Panel(
        status=status,
        element_volume=element_volume,
        show_tongue=show_tongue,
        tongue_opacity=tongue_opacity,
        show_fe_mesh=show_fe_mesh,
        show_attachments=show_attachments,
        show_palate=show_palate,
        show_muscles=show_muscles,
        view_mode=view_mode,
        look_from=look_from,
        muscle_groups=muscle_groups,
        delineation_info=delineation_info,
        volume_info=volume_info,
        undo_point=undo_point,
        clear_points=clear_points,
        apex_depth_mm=apex_depth_mm,
        halfway_scale=halfway_scale,
        halfway_depth_mm=halfway_depth_mm,
        show_handles=show_handles,
        halfway_index=halfway_index,
        resect=resect,
        suture_force_n=suture_force_n,
        suture=suture,
        build_postop=build_postop,
        undo_step=undo_step,
        cancel=cancel,
        progress=progress,
        progress_label=progress_label,
        fibrosis_extent_mm=fibrosis_extent_mm,
        fibrosis_stiffness=fibrosis_stiffness,
        run_maneuvers=run_maneuvers,
        chart=chart,
        table=table,
        outcome_info=outcome_info,
        save_plan=save_plan,
        load_plan=load_plan,
        plan_code=plan_code,
        resume_code=resume_code,
        resume=resume,
        download_meshes=download_meshes,
        download_report=download_report,
    )


def set_enabled(button: viser.GuiButtonHandle, enabled: bool, why_not: str) -> None:
    """Enable a control, or disable it with a hint that says why it does not apply."""
    button.disabled = not enabled
    button.hint = None if enabled else why_not
