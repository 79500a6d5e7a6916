"""Muscle directions as glyphs: one short cylinder per element, coloured by muscle group (paper
Figure 2). A value built from the reference model's bundle elements and fibre segments."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from sim.reference import ReferenceModel, hex_volumes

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


@dataclass(frozen=True)
class MuscleGlyphs:
    """Element muscle directions for display.

    ``centres``: (n, 3) float, m; ``directions``: (n, 3) float, unit; ``bundle``: (n,) int into
    ``bundle_names``; ``groups``: the group of each bundle name; ``length``: glyph length, m.
    """

    centres: np.ndarray
    directions: np.ndarray
    bundle: np.ndarray
    bundle_names: tuple[str, ...]
    groups: tuple[str, ...]
    length: float

    def of_bundle(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """(centres, directions) of the glyphs of one bundle."""
        try:
            k = self.bundle_names.index(name)
        except ValueError:
            raise KeyError(f"no muscle bundle {name!r}; known: {self.bundle_names}") from None
        keep = self.bundle == k
        return self.centres[keep], self.directions[keep]


def reference_glyphs(ref: ReferenceModel) -> MuscleGlyphs:
    """Glyphs at the centroids of every bundle element of the reference model; each element takes
    the direction of its bundle's fibre segment whose midpoint is nearest to the centroid."""
    centroids = ref.nodes[ref.hexes].mean(axis=1)
    centres, directions, bundle = [], [], []
    for k, m in enumerate(ref.muscles):
        seg = m.segments
        a, b = ref.nodes[seg[:, 0]], ref.nodes[seg[:, 1]]
        d = b - a
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        _, nearest = cKDTree(0.5 * (a + b)).query(centroids[m.elements])
        centres.append(centroids[m.elements])
        directions.append(d[nearest])
        bundle.append(np.full(len(m.elements), k))
    edge = np.cbrt(np.median(hex_volumes(ref.nodes, ref.hexes)))
    return MuscleGlyphs(
        centres=np.concatenate(centres),
        directions=np.concatenate(directions),
        bundle=np.concatenate(bundle),
        bundle_names=tuple(m.name for m in ref.muscles),
        groups=tuple(m.group for m in ref.muscles),
        length=0.8 * float(edge),
    )


def z_to_direction_wxyz(directions: np.ndarray) -> np.ndarray:
    """(n, 4) unit quaternions (w, x, y, z) rotating +z onto each unit direction (n, 3).

    Fibre directions have no sign, so each is first flipped into the upper half-space; the
    half-angle formula q = (1 + z.d, z x d) is then never singular."""
    d = np.asarray(directions, dtype=float)
    d = np.where(d[:, 2:3] < 0, -d, d)
    q = np.stack([1.0 + d[:, 2], -d[:, 1], d[:, 0], np.zeros(len(d))], axis=1)
    return q / np.linalg.norm(q, axis=1, keepdims=True)
