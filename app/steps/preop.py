"""Plan step ``preop``: the pre-operative model, the built-in tongue's smooth surface and its
voxel hex FE mesh of the chosen element volume (paper: 16, 39 or 141 mm^3)."""

from __future__ import annotations

from dataclasses import dataclass

import trimesh

from app.steps.fe_mesh import element_volume_input, fe_mesh_artifact
from app.steps.spec import MM, MM3, Artifact, module_step
from sim.voxel import VoxelMesh


@dataclass(frozen=True)
class PreopModel:
    """The value of the ``preop`` step: ``surface`` (read-only, m) and ``voxel`` (its FE
    mesh)."""

    surface: trimesh.Trimesh
    voxel: VoxelMesh


INPUT_SCHEMA = {
    "type": "object",
    "properties": {
        "element_volume_mm3": element_volume_input(
            "volume of each cubic FE element, mm^3 (paper: 16, 39, 141)", default=16.0
        ),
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


STEP = module_step(
    __name__,
    "Pre-operative model",
    heavy=False,
    artifacts=(
        Artifact("surface", "surface", "smooth tongue surface", lambda v, previous: v.surface),
        fe_mesh_artifact("voxel hex FE mesh with attachment nodes", lambda v: v.voxel),
    ),
)
