"""The post-operative model (paper, "Post-operative model"): a new voxel FE mesh of the
sutured surface, element muscles from the muscle field as the suture deformed it (no samples
survive where tissue was removed, so no muscle is made there), and fibrosis.

Fibrosis: every element whose centroid lies within ``fibrosis_extent`` of the sutured wound
(the wound walls, pressed together inside the tongue, and the seam of the suture line) is
scar tissue: its Mooney-Rivlin coefficients and bulk modulus are multiplied by
``fibrosis_factor`` (paper: 7 or 14 mm; 6, 12 or 24 times) and it is flagged for display.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from sim.muscles.model import TongueModel, builtin_sigma_max, voxel_model_from
from sim.tongue import reference_attachments
from sim.voxel import Attachments, VoxelMesh, voxelize


class PostopError(ValueError):
    """The post-operative model cannot be built with these inputs."""


@dataclass(frozen=True)
class PostopModel:
    """The post-op tongue: ``tongue`` (a voxel :class:`TongueModel` of the sutured surface),
    ``fibrosis`` (E,) bool flags, ``fibrosis_extent`` m, ``fibrosis_factor``, and
    ``scar_distance`` (E,) m from each element centroid to the sutured wound."""

    tongue: TongueModel
    fibrosis: np.ndarray
    fibrosis_extent: float
    fibrosis_factor: float
    scar_distance: np.ndarray

    @property
    def voxel(self) -> VoxelMesh:
        return self.tongue.voxel

    @property
    def fibrosis_count(self) -> int:
        return int(self.fibrosis.sum())

    def fibrosis_scale(self) -> np.ndarray:
        """(E,) stiffness multiplier of fibrosis alone (factor in scar elements, else 1)."""
        return np.where(self.fibrosis, self.fibrosis_factor, 1.0)

    def stiffness_scale(self, excitation: np.ndarray) -> np.ndarray:
        """(E,) stiffness multiplier for a simulation with bundle excitations ``excitation``
        (B,): fibrosis times the tongue's activation stiffening."""
        return self.fibrosis_scale() * self.tongue.stiffness_scale(excitation)


def scar_distances(centroids: np.ndarray, scar_points: np.ndarray) -> np.ndarray:
    """(E,) distance from each centroid to the nearest scar point (K, 3), m."""
    if len(scar_points) == 0:
        raise PostopError("the sutured wound has no points to measure fibrosis from")
    dist, _ = cKDTree(scar_points).query(centroids)
    return dist


def build_postop(
    sutured,
    element_volume: float,
    fibrosis_extent_m: float,
    fibrosis_factor: float,
    attachments: Attachments | None = None,
    sigma_max: np.ndarray | None = None,
    strings=None,
) -> PostopModel:
    """The post-op model of a :class:`sim.suture.SutureResult` ``sutured``.

    ``element_volume`` m^3 (paper: 16 mm^3 = 1.6e-8); ``fibrosis_extent_m`` >= 0 m (0: no
    fibrosis); ``fibrosis_factor`` >= 1 (1: as stiff as healthy tissue, so no fibrosis
    either). ``attachments``: jaw/hyoid/tip reference points
    (default: the built-in tongue's); ``sigma_max`` (B,) Pa per bundle (default: the pre-op
    calibration); ``strings``: string muscles in space (default: the reference
    styloglossus). Raises :class:`PostopError` for bad parameters (and
    :class:`sim.voxel.VoxelMeshError` for an unusable element volume).
    """
    if not (np.isfinite(fibrosis_extent_m) and fibrosis_extent_m >= 0):
        raise PostopError(f"fibrosis extent must be >= 0 mm, got {fibrosis_extent_m * 1e3!r} mm")
    if not (np.isfinite(fibrosis_factor) and fibrosis_factor >= 1):
        raise PostopError(f"fibrosis stiffness factor must be >= 1, got {fibrosis_factor!r}")
    attachments = reference_attachments() if attachments is None else attachments
    voxel = voxelize(sutured.vertices, sutured.faces, element_volume, attachments)
    sigma = builtin_sigma_max() if sigma_max is None else np.asarray(sigma_max, dtype=float)
    tongue = voxel_model_from(voxel, sutured.field, sigma, strings)
    distance = scar_distances(voxel.mesh.centroids(), sutured.scar_points)
    fibrosis = (  # a factor of 1 is tissue as stiff as healthy tissue: no scar to flag
        distance <= fibrosis_extent_m
        if fibrosis_extent_m > 0 and fibrosis_factor > 1
        else np.zeros_like(distance, dtype=bool)
    )
    return PostopModel(tongue, fibrosis, float(fibrosis_extent_m), float(fibrosis_factor), distance)
