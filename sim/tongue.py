"""The built-in pre-operative tongue: the reference hex mesh, its smooth surface, and voxel
meshes of that surface."""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from sim.hexmesh import HexMesh
from sim.reference import ReferenceModel, load_reference
from sim.surface import tongue_surface
from sim.voxel import Attachments, VoxelMesh, voxelize

MIRROR_TOLERANCE = 1e-5
"""m: how far a node of the built-in tongue may lie from the mirror image of its twin (the
Buchaillard nodes are mirror images about y = 0 to 4.2 µm)."""


def mirror_symmetric(points: np.ndarray, tolerance: float = MIRROR_TOLERANCE) -> np.ndarray:
    """``points`` (N, 3) m made exact mirror images about the mid-sagittal plane y = 0: each
    point and its twin (the point nearest its mirror image, itself on the plane) are
    replaced by their mean position and its mirror image. Raises ``ValueError`` if a point
    has no twin within ``tolerance`` m or the twins do not pair up."""
    x = np.asarray(points, dtype=float)
    flipped = x * np.array([1.0, -1.0, 1.0])
    distance, twin = cKDTree(x).query(flipped)
    if distance.max() > tolerance or not np.array_equal(twin[twin], np.arange(len(x))):
        worst = int(np.argmax(distance))
        raise ValueError(
            f"the points are not mirror images about y = 0: point {worst} lies "
            f"{distance[worst] * 1e3:.3g} mm from its nearest mirror image "
            f"(tolerance {tolerance * 1e3:.3g} mm)"
        )
    return 0.5 * (x + flipped[twin])  # exact: negating y and adding commute


def reference_hexmesh(
    ref: ReferenceModel | None = None, nodes: np.ndarray | None = None
) -> HexMesh:
    """The Buchaillard hex mesh (tissue nodes only) with jaw and hyoid nodes fixed; ``nodes``
    (all the reference's nodes, m) in place of ``ref.nodes`` if given."""
    ref = ref or load_reference()
    nodes = ref.nodes if nodes is None else nodes
    return HexMesh(nodes[: ref.tissue_node_count], ref.hexes, ref.fixed_nodes)


@lru_cache(maxsize=1)
def _symmetric_reference_nodes() -> np.ndarray:
    return mirror_symmetric(load_reference().nodes)


def reference_attachments(ref: ReferenceModel | None = None) -> Attachments:
    """The jaw and hyoid attachment nodes and the tip of the reference model; for the built-in
    model (``ref`` None) made exact mirror images (:func:`mirror_symmetric`), as the
    surface is, so that the voxel meshes fix mirror-image nodes."""
    nodes = _symmetric_reference_nodes() if ref is None else ref.nodes
    ref = ref or load_reference()
    return Attachments(jaw=nodes[ref.jaw_nodes], hyoid=nodes[ref.hyoid_nodes], tip=ref.tip)


@lru_cache(maxsize=1)
def preop_surface() -> trimesh.Trimesh:
    """The smooth surface of the built-in tongue (cached; treat it as read-only): of the
    reference hex mesh with its nodes made exact mirror images about y = 0
    (:func:`mirror_symmetric`), so the surface and its voxel meshes are mirror-symmetric."""
    return tongue_surface(reference_hexmesh(nodes=_symmetric_reference_nodes()))


def preop_voxel_mesh(element_volume: float) -> VoxelMesh:
    """Voxel mesh of the built-in tongue surface; ``element_volume`` in m^3."""
    surface = preop_surface()
    return voxelize(surface.vertices, surface.faces, element_volume, reference_attachments())
