"""Plan step ``preop``: the pre-operative model, the built-in tongue's smooth surface and its
voxel hex FE mesh of the chosen element volume (paper: 16, 39 or 141 mm^3)."""

from __future__ import annotations

from dataclasses import dataclass

import trimesh

from app.steps.export_meshes import voxel_fe_mesh
from app.steps.spec import Artifact, StepSpec
from sim.voxel import VoxelMesh

MM = 1e-3
MM3 = 1e-9


@dataclass(frozen=True)
class PreopModel:
    """The value of the ``preop`` step: ``surface`` (read-only, m) and ``voxel`` (its FE
    mesh)."""

    surface: trimesh.Trimesh
    voxel: VoxelMesh


INPUT_SCHEMA = {
    "type": "object",
    "properties": {
        "element_volume_mm3": {
            "type": "number",
            "minimum": 1.0,
            "maximum": 1000.0,
            "default": 16.0,
            "description": "volume of each cubic FE element, mm^3 (paper: 16, 39, 141)",
        },
    },
    "additionalProperties": False,
}


def compute(inputs: dict, previous: dict, progress) -> PreopModel:
    from sim.tongue import preop_surface, preop_voxel_mesh

    progress(0.0, "smooth surface")
    surface = preop_surface()
    progress(0.5, "voxel FE mesh")
    voxel = preop_voxel_mesh(inputs["element_volume_mm3"] * MM3)
    return PreopModel(surface=surface, voxel=voxel)


def summarize(value: PreopModel) -> dict:
    vm = value.voxel
    tip = vm.tip.positions(vm.mesh.hexes, vm.mesh.nodes)[0]
    return {
        "element_count": int(vm.mesh.element_count),
        "node_count": int(vm.mesh.node_count),
        "fixed_node_count": int(len(vm.mesh.fixed)),
        "element_edge_mm": float(vm.spacing / MM),
        "fe_volume_mm3": float(vm.volume / MM3),
        "surface_volume_mm3": float(value.surface.volume / MM3),
        "surface_triangle_count": int(len(value.surface.faces)),
        "tip_position_mm": (tip / MM).tolist(),
    }


STEP = StepSpec(
    name="preop",
    title="Pre-operative model",
    heavy=False,
    input_schema=INPUT_SCHEMA,
    compute=compute,
    summarize=summarize,
    artifacts=(
        Artifact("surface", "surface", "smooth tongue surface", lambda v, previous: v.surface),
        Artifact(
            "fe_mesh",
            "volume",
            "voxel hex FE mesh with attachment nodes",
            lambda v, previous: voxel_fe_mesh(v.voxel),
        ),
    ),
)
