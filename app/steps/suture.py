"""Plan step ``suture``: close the wound of the resection (:func:`sim.suture.stream.suture`):
point forces pull the walls to the virtual plane, virtual knots tie the edges, the tissue
settles under gravity, is relieved of it (``unload_gravity``: the post-op model sags again) and
the remaining hole is closed. Runs as a job (heavy) and streams one
frame per simulation step (:func:`frame_event`): the embedded surface's vertices, the point
forces and their targets (paper Figure 6) and the knots, in mm and N, so a browser can watch."""

from __future__ import annotations

import contextlib
from dataclasses import replace

import numpy as np
import trimesh

from app.steps.spec import Artifact, StepSpec
from sim.suture.stream import SETTLE_STALLED, UNLOAD_FAILED, SutureParams

MM = 1e-3
MM3 = 1e-9
_DEFAULTS = SutureParams()

INPUT_SCHEMA = {
    "type": "object",
    "properties": {
        "force_n": {
            "type": "number",
            "exclusiveMinimum": 0.0,
            "maximum": 1.0,
            "default": _DEFAULTS.force_magnitude,
            "description": "magnitude of each point force pulling the walls together, N",
        },
        "decay_length_mm": {
            "type": "number",
            "minimum": 0.05,
            "maximum": 20.0,
            "default": _DEFAULTS.decay_length / MM,
            "description": "the point forces fall off exponentially within this distance of "
            "their targets, mm",
        },
        "pull_steps": {
            "type": "integer",
            "minimum": 1,
            "maximum": 500,
            "default": _DEFAULTS.pull_steps,
            "description": "most simulation steps of stage 1 (pulling), "
            f"{_DEFAULTS.time_step * 1e3:g} ms each",
        },
        "target_tolerance_mm": {
            "type": "number",
            "minimum": 0.01,
            "maximum": 5.0,
            "default": _DEFAULTS.target_tolerance / MM,
            "description": "stage 1 ends when every point is this close to its target, mm",
        },
        "settle_seconds": {
            "type": "number",
            "minimum": 0.0,
            "maximum": 10.0,
            "default": _DEFAULTS.settle_seconds,
            "description": "simulated seconds of stage 2 (knots tied, gravity alone)",
        },
        "unload_gravity": {
            "type": "boolean",
            "default": _DEFAULTS.unload_gravity,
            "description": "relieve the settled tongue of gravity before the post-op model "
            "takes its shape as stress-free (false: the paper's method, which counts gravity "
            "twice in the post-op model)",
        },
    },
    "additionalProperties": False,
}

FRAME_DECIMALS = 3
"""Frame positions are sent in mm rounded to this many decimals (1 um)."""
FORCE_DECIMALS = 6
"""Frame forces are sent in N rounded to this many decimals (1 uN)."""


def as_computed(inputs: dict) -> dict:
    """Recorded inputs as computed: a plan recorded before ``unload_gravity`` existed was
    sutured by the paper's method (false), though the input's default is now true."""
    return {"unload_gravity": False, **inputs}


def params_of(inputs: dict):
    """The :class:`sim.suture.stream.SutureParams` (SI) of recorded inputs."""
    inputs = as_computed(inputs)
    return replace(
        _DEFAULTS,
        force_magnitude=float(inputs["force_n"]),
        decay_length=inputs["decay_length_mm"] * MM,
        pull_steps=int(inputs["pull_steps"]),
        target_tolerance=inputs["target_tolerance_mm"] * MM,
        settle_seconds=float(inputs["settle_seconds"]),
        unload_gravity=bool(inputs["unload_gravity"]),
    )


def frame_event(frame, faces: np.ndarray | None) -> dict:
    """A :class:`sim.suture.stream.SutureFrame` as a JSON-able frame; the surface's ``faces``
    are included when given (the first frame).

    Keys: ``stage`` ("pull" or "settle"), ``step``, ``time_s``, ``progress`` (0..1),
    ``max_target_distance_mm``, ``surface_vertices_mm`` (V, 3), ``force_points_mm`` (P, 3)
    where the point forces act, ``forces_n`` (P, 3) their vectors in N, ``targets_mm`` (P, 3)
    the point each one pulls towards (P = 0 while settling: the forces are released),
    ``knots_mm`` (K, 2, 3) the ends of each knot (K = 0 while pulling)."""
    out = {
        "stage": frame.stage,
        "step": int(frame.step),
        "time_s": float(frame.time),
        "progress": float(frame.progress),
        "max_target_distance_mm": float(frame.max_target_distance / MM),
        "surface_vertices_mm": np.round(frame.surface_vertices / MM, FRAME_DECIMALS).tolist(),
        "force_points_mm": np.round(frame.force_points / MM, FRAME_DECIMALS).tolist(),
        "forces_n": np.round(frame.force_vectors, FORCE_DECIMALS).tolist(),
        "targets_mm": np.round(frame.targets / MM, FRAME_DECIMALS).tolist(),
        "knots_mm": np.round(frame.knots / MM, FRAME_DECIMALS).tolist(),
    }
    if faces is not None:
        out["surface_faces"] = np.asarray(faces).tolist()
    return out


def compute(inputs: dict, previous: dict, progress):
    from sim.suture.stream import SutureResult, suture

    resection = previous["resection"]
    faces = np.asarray(resection.voxel_mesh.surface_faces)
    progress(0.0, "building the suture model")
    result = None
    first = True
    # a session's cancel also stops the stream inside a time step, not only at a frame
    stop = getattr(progress, "stop_event", None)
    with contextlib.closing(suture(resection, params_of(inputs), stop_event=stop)) as frames:
        for item in frames:
            if isinstance(item, SutureResult):
                result = item
                break
            message = f"{'pulling' if item.stage == 'pull' else 'settling'}, step {item.step + 1}"
            progress(0.95 * item.progress, message, frame_event(item, faces if first else None))
            first = False
    if result is None:
        if stop is not None and stop.is_set():
            progress.check()  # raises the session's Cancelled
        raise RuntimeError("the suture stopped without a result")
    progress(1.0, "wound closed")
    return result


def sutured_surface(result) -> trimesh.Trimesh:
    """The closed sutured surface, m."""
    return trimesh.Trimesh(result.vertices, result.faces, process=False)


#: a gap (mm) across the suture line, before the hole is closed, above which the summary warns
GAP_WARNING_MM = 1.0


def warnings_of(result) -> list[str]:
    """What a surgeon should check in a suture result: edges left far apart (the closure
    bridges them) or a sutured surface that intersects itself (the post-op model is still
    built from it)."""
    out = []
    gap = result.max_gap_m / MM
    if gap > GAP_WARNING_MM:
        out.append(
            f"the wound edges stay up to {gap:.1f} mm apart before the hole is closed: raise "
            "the pull force or make the resection volume smaller"
        )
    settle = [s for s in result.stalls if s.startswith(SETTLE_STALLED)]
    if settle:
        out.append(
            f"the sutured tongue did not settle ({settle[0]}): the knots may not have reached "
            "their force, so the post-op shape and its predicted motion are uncertain; try "
            "another pull force or element size"
        )
    if any(stall.startswith(UNLOAD_FAILED) for stall in result.stalls):
        out.append(
            "the sutured tongue could not be relieved of gravity, so the post-op model counts "
            "gravity twice (the README's honest comparison): its predicted motion is biased"
        )
    if result.self_intersections:
        out.append(
            f"the sutured surface intersects itself ({result.self_intersections} triangle "
            "pairs), and the post-op model is built from it: try a finer element size or a "
            "smaller resection volume"
        )
    return out


def summarize(result) -> dict:
    surface = sutured_surface(result)
    return {
        "warnings": warnings_of(result),
        "max_gap_mm": float(result.max_gap_m / MM),
        "self_intersections": int(result.self_intersections),
        "watertight": bool(surface.is_watertight),
        "volume_mm3": float(result.volume / MM3),
        "wound_volume_mm3": float(result.wound_volume / MM3),
        "knot_count": int(result.knot_count),
        "pull_steps": int(result.pull_steps),
        "settle_steps": int(result.settle_steps),
        "stalls": list(result.stalls),
        "max_target_distance_mm": float(result.max_target_distance / MM),
        "surface_triangle_count": int(len(result.faces)),
    }


STEP = StepSpec(
    name="suture",
    title="Suture",
    heavy=True,
    input_schema=INPUT_SCHEMA,
    compute=compute,
    summarize=summarize,
    as_computed=as_computed,
    artifacts=(
        Artifact(
            "surface",
            "surface",
            "the sutured, closed tongue surface",
            lambda r, p: sutured_surface(r),
        ),
    ),
)
