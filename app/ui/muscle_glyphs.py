"""Muscle directions as glyphs: one short cylinder per element muscle entry, coloured by muscle
group (paper Figure 2). A value built from a voxel mesh's element muscles
(:func:`sim.muscles.elements.element_muscles`)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim.muscles.elements import ElementMuscles
from sim.voxel import VoxelMesh

GROUP_COLOURS: dict[str, tuple[int, int, int]] = {
    "GGP": (31, 119, 180),
    "GGM": (23, 190, 207),
    "GGA": (44, 160, 44),
    "STY": (214, 39, 40),
    "GH": (148, 103, 189),
    "MH": (140, 86, 75),
    "HG": (227, 119, 194),
    "VERT": (255, 127, 14),
    "TRANS": (188, 189, 34),
    "IL": (255, 215, 0),
    "SL": (0, 0, 128),
}
"""RGB colour of each muscle group (both sides share a colour)."""


def group_of(bundle: str) -> str:
    """The muscle group of a bundle name (``GGP_L`` -> ``GGP``, ``SL`` -> ``SL``)."""
    return bundle.rsplit("_", 1)[0] if bundle.endswith(("_L", "_R")) else bundle


@dataclass(frozen=True)
class MuscleGlyphs:
    """Element muscle directions for display.

    ``centres``: (n, 3) float, m; ``directions``: (n, 3) float, unit; ``bundle``: (n,) int into
    ``bundle_names``; ``length``: glyph length, m. An element that carries several bundles has
    one glyph per bundle.
    """

    centres: np.ndarray
    directions: np.ndarray
    bundle: np.ndarray
    bundle_names: tuple[str, ...]
    length: float

    def of_bundle(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """(centres, directions) of the glyphs of one bundle."""
        try:
            k = self.bundle_names.index(name)
        except ValueError:
            raise KeyError(f"no muscle bundle {name!r}; known: {self.bundle_names}") from None
        keep = self.bundle == k
        return self.centres[keep], self.directions[keep]


def element_glyphs(voxel: VoxelMesh, muscles: ElementMuscles) -> MuscleGlyphs:
    """Glyphs at the centroids of the elements that carry muscle, along their fibres, 0.8 of an
    element edge long."""
    centroids = voxel.mesh.centroids()
    return MuscleGlyphs(
        centres=centroids[muscles.element],
        directions=np.asarray(muscles.direction, dtype=float),
        bundle=np.asarray(muscles.bundle),
        bundle_names=tuple(muscles.bundle_names),
        length=0.8 * float(voxel.spacing),
    )


def z_to_direction_wxyz(directions: np.ndarray) -> np.ndarray:
    """(n, 4) unit quaternions (w, x, y, z) rotating +z onto each unit direction (n, 3).

    Fibre directions have no sign, so each is first flipped into the upper half-space; the
    half-angle formula q = (1 + z.d, z x d) is then never singular."""
    d = np.asarray(directions, dtype=float)
    d = np.where(d[:, 2:3] < 0, -d, d)
    q = np.stack([1.0 + d[:, 2], -d[:, 1], d[:, 0], np.zeros(len(d))], axis=1)
    return q / np.linalg.norm(q, axis=1, keepdims=True)
