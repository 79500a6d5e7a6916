"""The muscle field carried by the suture FE mesh: samples move with the deformation through
their trilinear embedding, and their fibre directions turn with the local deformation
gradient (``a = F a0 / |F a0|``)."""

from __future__ import annotations

import numpy as np

from sim.hexmesh import trilinear_gradients
from sim.muscle_field import MuscleField
from sim.voxel import VoxelMesh


def deformed_field(field: MuscleField, voxel: VoxelMesh, x: np.ndarray) -> MuscleField:
    """``field`` moved by the deformation of ``voxel``'s mesh to nodal positions ``x`` (N, 3).

    Samples are embedded in the rest grid (nearest element, extrapolated, for samples outside
    every element), so a sample keeps its position exactly when ``x`` is the rest state."""
    if len(field) == 0:
        return field
    embedding = voxel.embed(field.points)
    hexes = voxel.mesh.hexes
    points = embedding.positions(hexes, x)
    local = (field.points - voxel.origin) / voxel.spacing - voxel.cells[embedding.element]
    grad = trilinear_gradients(local) / voxel.spacing  # (S, 8, 3) dN/dX
    F = np.einsum("snd,snj->sdj", x[hexes[embedding.element]], grad)
    directions = np.einsum("sdj,sj->sd", F, field.directions)
    return field.moved(points, directions)
