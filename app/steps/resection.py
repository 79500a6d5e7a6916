"""Plan step ``resection``: subtract the resection volume from the tongue (manifold3d),
re-voxelise what remains and drop the muscle-field samples inside the volume
(:func:`sim.resection.resect`). Runs as a job (heavy): the built-in muscle field is built on
first use in a process."""

from __future__ import annotations

from app.steps.export_meshes import voxel_fe_mesh
from app.steps.spec import Artifact, StepSpec

MM = 1e-3
MM3 = 1e-9

INPUT_SCHEMA = {
    "type": "object",
    "properties": {
        "element_volume_mm3": {
            "type": "number",
            "minimum": 1.0,
            "maximum": 1000.0,
            "description": "element volume of the new FE mesh, mm^3 (default: the pre-op model's)",
        },
    },
    "additionalProperties": False,
}


def compute(inputs: dict, previous: dict, progress):
    from sim.muscles.model import builtin_field
    from sim.resection import resect
    from sim.tongue import reference_attachments

    preop = previous["preop"]
    element_volume = inputs.get("element_volume_mm3")
    element_volume = preop.voxel.element_volume if element_volume is None else element_volume * MM3
    progress(0.0, "muscle field")
    field = builtin_field()
    progress(0.3, "boolean subtraction and new FE mesh")
    return resect(
        preop.surface, previous["resection_volume"], element_volume, reference_attachments(), field
    )


def summarize(r) -> dict:
    vm = r.voxel_mesh
    return {
        "original_volume_mm3": float(r.original_volume / MM3),
        "removed_volume_mm3": float(r.removed_volume / MM3),
        "remaining_volume_mm3": float(r.surface.volume / MM3),
        "surface_triangle_count": int(len(r.surface.faces)),
        "element_count": int(vm.mesh.element_count),
        "node_count": int(vm.mesh.node_count),
        "element_edge_mm": float(vm.spacing / MM),
        "fe_volume_mm3": float(vm.volume / MM3),
        "muscle_samples_removed": int(r.field_removed),
        "wound_rim_vertex_count": int(len(r.wound_rim)),
    }


STEP = StepSpec(
    name="resection",
    title="Resection",
    heavy=True,
    input_schema=INPUT_SCHEMA,
    compute=compute,
    summarize=summarize,
    artifacts=(
        Artifact(
            "surface", "surface", "the tongue surface after the resection", lambda r, p: r.surface
        ),
        Artifact("removed", "surface", "the resected piece", lambda r, p: r.removed),
        Artifact(
            "fe_mesh",
            "volume",
            "voxel hex FE mesh of the resected tongue",
            lambda r, p: voxel_fe_mesh(r.voxel_mesh),
        ),
    ),
)
