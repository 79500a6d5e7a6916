"""Structured hex meshes of boxes (test problems, benchmarks and examples)."""

from __future__ import annotations

import numpy as np

from sim.hexmesh import HexMesh
from sim.voxel import grid_nodes


def box_mesh(counts: tuple[int, int, int], size: tuple[float, float, float]) -> HexMesh:
    """A box [0, size] (m) split into counts = (nx, ny, nz) equal hexes; no fixed nodes."""
    counts = tuple(int(c) for c in counts)
    if len(counts) != 3 or min(counts) < 1:
        raise ValueError(f"counts must be three positive integers, got {counts}")
    cells = np.argwhere(np.ones(counts, dtype=bool))
    nodes, hexes = grid_nodes(cells, np.zeros(3), 1.0)
    return HexMesh(nodes * np.asarray(size, dtype=float) / np.asarray(counts), hexes)


def nodes_on_plane(mesh: HexMesh, axis: int, value: float, tol: float = 1e-9) -> np.ndarray:
    """(k,) int: nodes whose coordinate ``axis`` equals ``value`` (m) within ``tol``."""
    return np.flatnonzero(np.abs(mesh.nodes[:, axis] - value) <= tol)
