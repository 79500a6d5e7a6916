"""What the UI draws of the built-in pre-operative tongue, computed once per server."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

from app.ui.muscle_glyphs import MuscleGlyphs, reference_glyphs
from sim.reference import load_palate, load_reference
from sim.tongue import preop_surface, preop_voxel_mesh
from sim.voxel import VoxelMesh

DISPLAY_ELEMENT_VOLUME = 16e-9
"""Element volume of the FE mesh drawn before any plan step, m^3 (the paper's finest)."""


@dataclass(frozen=True)
class PreopView:
    """The pre-op tongue as drawn: its surface (m), FE mesh, attachment nodes, the palate and
    the muscle glyphs."""

    surface: trimesh.Trimesh
    voxel: VoxelMesh
    boundary_quads: np.ndarray
    palate: trimesh.Trimesh
    glyphs: MuscleGlyphs

    @property
    def jaw(self) -> np.ndarray:
        """(a, 3) float: fixed jaw nodes of the FE mesh, m."""
        return self.voxel.mesh.nodes[self.voxel.jaw_nodes]

    @property
    def hyoid(self) -> np.ndarray:
        """(b, 3) float: fixed hyoid nodes of the FE mesh, m."""
        return self.voxel.mesh.nodes[self.voxel.hyoid_nodes]

    @property
    def bounds(self) -> np.ndarray:
        """(2, 3) float: bounding box of the tongue surface, m."""
        return self.surface.bounds


def builtin_preop_view(element_volume: float = DISPLAY_ELEMENT_VOLUME) -> PreopView:
    """The view of the built-in tongue; ``element_volume`` of the drawn FE mesh in m^3."""
    voxel = preop_voxel_mesh(element_volume)
    return PreopView(
        surface=preop_surface(),
        voxel=voxel,
        boundary_quads=voxel.mesh.boundary_quads(),
        palate=load_palate(),
        glyphs=reference_glyphs(load_reference()),
    )
