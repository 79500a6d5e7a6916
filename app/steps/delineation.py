"""Plan step ``delineation``: the surgeon's chain of surface points (mm) around the tumour and
the surface area it selects (:func:`sim.resection.delineate`)."""

from __future__ import annotations

import numpy as np
import trimesh

from app.steps.spec import MM, Artifact, module_step

INPUT_SCHEMA = {
    "type": "object",
    "required": ["points_mm"],
    "properties": {
        "points_mm": {
            "type": "array",
            "minItems": 3,
            "maxItems": 500,
            "description": "ordered closed chain of points on the tongue surface, mm (each "
            "within 2 mm of the surface; the last joins the first)",
            "items": {
                "type": "array",
                "minItems": 3,
                "maxItems": 3,
                "items": {"type": "number", "minimum": -1000.0, "maximum": 1000.0},
            },
        },
    },
    "additionalProperties": False,
}


def compute(inputs: dict, previous: dict, progress):
    from sim.resection import delineate

    surface = previous["preop"].surface
    progress(0.0, "selecting the enclosed area")
    return delineate(surface, np.asarray(inputs["points_mm"], dtype=float) * MM)


def summarize(selection) -> dict:
    return {
        "point_count": int(len(selection.chain)),
        "max_snap_distance_mm": float(np.max(selection.snap_distance) / MM),
        "selected_face_count": int(len(selection.faces)),
        "border_vertex_count": int(len(selection.border)),
        "area_mm2": float(selection.area / MM**2),
        "area_fraction": float(selection.area_fraction),
        "centre_mm": (np.asarray(selection.centre) / MM).tolist(),
        "normal": np.asarray(selection.normal).tolist(),
    }


def selected_area(selection, surface: trimesh.Trimesh) -> trimesh.Trimesh:
    """The selected faces of the surface as their own (open) mesh, m."""
    return surface.submesh([np.asarray(selection.faces)], append=True)


STEP = module_step(
    __name__,
    "Delineation",
    heavy=False,
    artifacts=(
        Artifact(
            "selected_area",
            "surface",
            "the selected surface area (open patch)",
            lambda selection, previous: selected_area(selection, previous["preop"].surface),
        ),
    ),
)
