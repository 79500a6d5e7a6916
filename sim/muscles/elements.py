"""Element muscles: a muscle field resampled onto a hex mesh.

Each element looks up the field sample nearest its centroid. If that sample is farther than
``cutoff`` (default: one element edge) the element gets no muscle (tissue where the field has
no samples, e.g. where surgery removed them). Otherwise every sample at that same position
contributes one entry: the element takes the sample's bundle and fibre direction. Samples of
overlapping bundles share positions, so an element can carry several bundles.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from sim.hexmesh import HexMesh
from sim.muscle_field import MuscleField
from sim.voxel import VoxelMesh

SAME_POSITION_TOL = 1e-9
"""Samples within this distance (m) of the nearest one count as the same position."""


@dataclass(frozen=True)
class ElementMuscles:
    """Muscle entries of a hex mesh: entry ``i`` puts bundle ``bundle[i]`` (index into
    ``bundle_names``) with unit rest fibre direction ``direction[i]`` (3,) in element
    ``element[i]``. Arrays: ``element`` (M,) int, ``direction`` (M, 3) float, ``bundle`` (M,)
    int."""

    element: np.ndarray
    direction: np.ndarray
    bundle: np.ndarray
    bundle_names: tuple[str, ...]

    def __len__(self) -> int:
        return len(self.element)

    def of_bundles(self, names) -> ElementMuscles:
        """The entries of the named bundles only (unknown names raise ``KeyError``)."""
        idx = [self.bundle_index(n) for n in names]
        keep = np.isin(self.bundle, idx)
        return ElementMuscles(
            self.element[keep], self.direction[keep], self.bundle[keep], self.bundle_names
        )

    def without_bundles(self, names) -> ElementMuscles:
        """All entries except those of the named bundles."""
        idx = [self.bundle_index(n) for n in names]
        keep = ~np.isin(self.bundle, idx)
        return ElementMuscles(
            self.element[keep], self.direction[keep], self.bundle[keep], self.bundle_names
        )

    def bundle_index(self, name: str) -> int:
        try:
            return self.bundle_names.index(name)
        except ValueError:
            raise KeyError(f"no bundle {name!r} in {self.bundle_names}") from None

    def membership(self, element_count: int) -> np.ndarray:
        """(E, B) bool: which bundles each element carries."""
        out = np.zeros((element_count, len(self.bundle_names)), dtype=bool)
        out[self.element, self.bundle] = True
        return out


def _mesh_of(mesh: VoxelMesh | HexMesh) -> tuple[HexMesh, float]:
    if isinstance(mesh, VoxelMesh):
        return mesh.mesh, float(mesh.spacing)
    if isinstance(mesh, HexMesh):
        return mesh, float(np.cbrt(np.mean(mesh.element_volumes())))
    raise TypeError(f"expected a VoxelMesh or HexMesh, got {type(mesh).__name__}")


def element_muscles(
    mesh: VoxelMesh | HexMesh, field: MuscleField, cutoff: float | None = None
) -> ElementMuscles:
    """Element muscles of ``mesh`` from ``field`` (see the module docstring).

    ``cutoff``: largest centroid-to-sample distance, m; default one element edge (the voxel
    spacing, or the cube root of the mean element volume of a general hex mesh).
    """
    hexmesh, edge = _mesh_of(mesh)
    cutoff = edge if cutoff is None else float(cutoff)
    if not cutoff > 0:
        raise ValueError(f"cutoff must be positive, got {cutoff!r} m")
    empty = ElementMuscles(
        np.zeros(0, dtype=np.int64),
        np.zeros((0, 3)),
        np.zeros(0, dtype=np.int64),
        field.bundle_names,
    )
    has = field.bundle >= 0
    if not has.any():
        return empty
    pts, dirs, bun = field.points[has], field.directions[has], field.bundle[has]
    tree = cKDTree(pts)
    centroids = hexmesh.centroids()
    dist, nearest = tree.query(centroids, distance_upper_bound=cutoff)
    elems = np.flatnonzero(np.isfinite(dist))
    if elems.size == 0:
        return empty
    groups = tree.query_ball_point(pts[nearest[elems]], r=SAME_POSITION_TOL)
    counts = np.fromiter((len(g) for g in groups), dtype=np.int64, count=len(groups))
    element = np.repeat(elems, counts)
    sample = np.concatenate([np.asarray(g, dtype=np.int64) for g in groups])
    # one entry per (element, bundle): if a bundle has two samples at the same distance, the
    # first one wins
    key = element * (len(field.bundle_names) + 1) + bun[sample]
    _, first = np.unique(key, return_index=True)
    element, sample = element[first], sample[first]
    return ElementMuscles(element, dirs[sample], bun[sample], field.bundle_names)
