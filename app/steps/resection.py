"""Plan step ``resection``: subtract the resection volume from the tongue (manifold3d),
re-voxelise what remains and drop the muscle-field samples inside the volume
(:func:`sim.resection.resect`). Runs as a job (heavy): the built-in muscle field is built on
first use in a process."""

from __future__ import annotations

from app.steps.fe_mesh import (
    element_volume_input,
    element_volume_of,
    fe_mesh_artifact,
    fe_mesh_summary,
)
from app.steps.spec import MM3, Artifact, module_step

INPUT_SCHEMA = {
    "type": "object",
    "properties": {
        "element_volume_mm3": element_volume_input(
            "element volume of the new FE mesh, mm^3 (default: the pre-op model's)"
        ),
    },
    "additionalProperties": False,
}


def compute(inputs: dict, previous: dict, progress):
    from sim.muscles.model import builtin_field
    from sim.resection import resect
    from sim.tongue import reference_attachments

    element_volume = element_volume_of(inputs, previous)
    progress(0.0, "muscle field")
    field = builtin_field()
    progress(0.3, "boolean subtraction and new FE mesh")
    return resect(
        previous["preop"].surface,
        previous["resection_volume"],
        element_volume,
        reference_attachments(),
        field,
    )


def warnings_of(r) -> list[str]:
    """What a surgeon should check in a resection: a volume that leaves the tongue again (a
    tunnel, whose far opening the suture closes too) or that reaches past the midline."""
    from sim.resection import midline_crossing, wound_openings

    out = []
    openings = wound_openings(r)
    if openings > 1:
        out.append(
            f"the resection volume leaves the tongue again: the wound opens the surface in "
            f"{openings} places, not only where it was delineated (a tunnel, e.g. out of the "
            "other side); make the apex and halfway depths shallower"
        )
    crossing = midline_crossing(r)
    if crossing > 0.0:
        out.append(
            f"the resection reaches {crossing / 1e-3:.0f} mm past the midline into the other "
            "half of the tongue"
        )
    return out


def summarize(r) -> dict:
    return {
        "warnings": warnings_of(r),
        "original_volume_mm3": float(r.original_volume / MM3),
        "removed_volume_mm3": float(r.removed_volume / MM3),
        "remaining_volume_mm3": float(r.surface.volume / MM3),
        "surface_triangle_count": int(len(r.surface.faces)),
        **fe_mesh_summary(r.voxel_mesh),
        "muscle_samples_removed": int(r.field_removed),
        "wound_rim_vertex_count": int(len(r.wound_rim)),
    }


STEP = module_step(
    __name__,
    "Resection",
    heavy=True,
    artifacts=(
        Artifact(
            "surface", "surface", "the tongue surface after the resection", lambda r, p: r.surface
        ),
        Artifact("removed", "surface", "the resected piece", lambda r, p: r.removed),
        fe_mesh_artifact("voxel hex FE mesh of the resected tongue", lambda r: r.voxel_mesh),
    ),
)
