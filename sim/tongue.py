"""The built-in pre-operative tongue: the reference hex mesh, its smooth surface, and voxel
meshes of that surface."""

from __future__ import annotations

from functools import lru_cache

import trimesh

from sim.hexmesh import HexMesh
from sim.reference import ReferenceModel, load_reference
from sim.surface import tongue_surface
from sim.voxel import Attachments, VoxelMesh, voxelize


def reference_hexmesh(ref: ReferenceModel | None = None) -> HexMesh:
    """The Buchaillard hex mesh (tissue nodes only) with jaw and hyoid nodes fixed."""
    ref = ref or load_reference()
    return HexMesh(ref.nodes[: ref.tissue_node_count], ref.hexes, ref.fixed_nodes)


def reference_attachments(ref: ReferenceModel | None = None) -> Attachments:
    ref = ref or load_reference()
    return Attachments(jaw=ref.nodes[ref.jaw_nodes], hyoid=ref.nodes[ref.hyoid_nodes], tip=ref.tip)


@lru_cache(maxsize=1)
def preop_surface() -> trimesh.Trimesh:
    """The smooth surface of the built-in tongue (cached; treat it as read-only)."""
    return tongue_surface(reference_hexmesh())


def preop_voxel_mesh(element_volume: float) -> VoxelMesh:
    """Voxel mesh of the built-in tongue surface; ``element_volume`` in m^3."""
    surface = preop_surface()
    return voxelize(surface.vertices, surface.faces, element_volume, reference_attachments())
