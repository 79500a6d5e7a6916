"""Muscle fields: muscle directions and bundle labels as point samples in space, independent of
any one FE mesh. Surgery moves and removes samples; a new voxel mesh resamples them."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class MuscleField:
    """Dense samples of the muscle architecture.

    ``points``: (S, 3) float, m; ``directions``: (S, 3) float, unit fibre directions;
    ``bundle``: (S,) int index into ``bundle_names`` (-1 = no muscle at this sample).
    """

    points: np.ndarray
    directions: np.ndarray
    bundle: np.ndarray
    bundle_names: tuple[str, ...]

    def __len__(self) -> int:
        return len(self.points)

    def select(self, keep: np.ndarray) -> MuscleField:
        """A new field with only the samples where ``keep`` (S,) bool is true."""
        keep = np.asarray(keep, dtype=bool)
        return MuscleField(
            self.points[keep], self.directions[keep], self.bundle[keep], self.bundle_names
        )

    def moved(self, points: np.ndarray, directions: np.ndarray) -> MuscleField:
        """A new field with the same samples at new positions and directions (normalised)."""
        d = np.asarray(directions, dtype=float)
        n = np.linalg.norm(d, axis=1, keepdims=True)
        return MuscleField(
            np.asarray(points, float), d / np.where(n > 0, n, 1.0), self.bundle, self.bundle_names
        )
