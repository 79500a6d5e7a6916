"""What the steps that build a voxel FE mesh share: the element-volume input (mm^3; without
it a step takes the pre-op model's), the mesh's summary fields and its download."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Any

from app.steps.export_meshes import voxel_fe_mesh
from app.steps.spec import MM, MM3, Artifact

if TYPE_CHECKING:
    from sim.voxel import VoxelMesh

ELEMENT_VOLUME_RANGE_MM3 = (1.0, 1000.0)


def element_volume_input(description: str, default: float | None = None) -> dict:
    """The JSON schema of an ``element_volume_mm3`` input (a number in
    :data:`ELEMENT_VOLUME_RANGE_MM3`), with ``default`` if given."""
    lo, hi = ELEMENT_VOLUME_RANGE_MM3
    schema: dict = {"type": "number", "minimum": lo, "maximum": hi}
    if default is not None:
        schema["default"] = default
    schema["description"] = description
    return schema


def element_volume_of(inputs: dict, previous: Mapping[str, Any]) -> float:
    """The element volume, m^3, of recorded inputs: ``element_volume_mm3`` or, when it is
    absent, the pre-op model's."""
    volume = inputs.get("element_volume_mm3")
    return previous["preop"].voxel.element_volume if volume is None else volume * MM3


def fe_mesh_summary(vm: VoxelMesh) -> dict:
    """Element and node counts, element edge (mm) and FE volume (mm^3) of a voxel mesh."""
    return {
        "element_count": int(vm.mesh.element_count),
        "node_count": int(vm.mesh.node_count),
        "element_edge_mm": float(vm.spacing / MM),
        "fe_volume_mm3": float(vm.volume / MM3),
    }


def fe_mesh_artifact(description: str, voxel_of: Callable[[Any], VoxelMesh]) -> Artifact:
    """The ``fe_mesh`` download (VTU, with attachment nodes) of the voxel mesh
    ``voxel_of(value)`` of a step's value."""
    return Artifact(
        "fe_mesh", "volume", description, lambda value, previous: voxel_fe_mesh(voxel_of(value))
    )
