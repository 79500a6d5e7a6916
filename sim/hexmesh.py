"""Trilinear hex meshes and points embedded in them: immutable values shared by the whole core.

Hex node order (ANSYS/VTK), local coordinates (r, s, t) in [0, 1]^3::

        7-------6          node  r s t
       /|      /|          0     0 0 0     4     0 0 1
      4-------5 |          1     1 0 0     5     1 0 1
      | 3-----|-2          2     1 1 0     6     1 1 1
      |/      |/           3     0 1 0     7     0 1 1
      0-------1

Units: metres.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

HEX_CORNERS = np.array(
    [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]],
    dtype=float,
)
"""(8, 3): local coordinates of the hex nodes, in the order drawn above."""

_G = 0.5 + np.array([-1.0, 1.0]) / (2.0 * np.sqrt(3.0))
GAUSS_POINTS = np.array([[a, b, c] for c in _G for b in _G for a in _G])
"""(8, 3): 2x2x2 Gauss points in [0, 1]^3 (each weight 1/8)."""
GAUSS_WEIGHTS = np.full(8, 1.0 / 8.0)


def trilinear_weights(local: np.ndarray) -> np.ndarray:
    """(P, 8) shape-function values at local coordinates ``local`` (P, 3)."""
    local = np.atleast_2d(local)
    c = HEX_CORNERS[None, :, :]
    p = local[:, None, :]
    return np.prod(np.where(c > 0.5, p, 1.0 - p), axis=2)


def trilinear_gradients(local: np.ndarray) -> np.ndarray:
    """(P, 8, 3) derivatives of the shape functions with respect to (r, s, t)."""
    local = np.atleast_2d(local)
    c = HEX_CORNERS[None, :, :]
    p = local[:, None, :]
    f = np.where(c > 0.5, p, 1.0 - p)  # (P, 8, 3) 1-D factors
    df = np.where(c > 0.5, 1.0, -1.0) * np.ones_like(p)
    out = np.empty((local.shape[0], 8, 3))
    out[..., 0] = df[..., 0] * f[..., 1] * f[..., 2]
    out[..., 1] = f[..., 0] * df[..., 1] * f[..., 2]
    out[..., 2] = f[..., 0] * f[..., 1] * df[..., 2]
    return out


def hex_gauss_jacobians(nodes: np.ndarray, hexes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """det(dX/dr) at the 8 Gauss points of every hex: ((E, 8) float, (8,) weights)."""
    dN = trilinear_gradients(GAUSS_POINTS)  # (8g, 8n, 3)
    X = nodes[hexes]  # (E, 8n, 3)
    J = np.einsum("enx,gnr->egxr", X, dN)
    return np.linalg.det(J), GAUSS_WEIGHTS


@dataclass(frozen=True)
class EmbeddedPoints:
    """Points carried by a hex mesh: position = sum_k weights[p, k] * x[hexes[element[p], k]].

    ``element``: (P,) int; ``weights``: (P, 8) float, each row sums to 1 (entries may be
    negative for a point outside its element: the trilinear map is extrapolated).
    """

    element: np.ndarray
    weights: np.ndarray

    def positions(self, hexes: np.ndarray, x: np.ndarray) -> np.ndarray:
        """(P, 3) positions of the points for nodal positions ``x`` (N, 3)."""
        return np.einsum("pk,pkd->pd", self.weights, x[hexes[self.element]])

    def node_indices(self, hexes: np.ndarray) -> np.ndarray:
        """(P, 8) int: the nodes each point depends on."""
        return hexes[self.element]

    def __len__(self) -> int:
        return len(self.element)


@dataclass(frozen=True)
class HexMesh:
    """A hex FE mesh. ``nodes`` (N, 3) float m, ``hexes`` (E, 8) int, ``fixed`` (k,) int.

    The mesh is a value: methods return new meshes or new arrays and never mutate.
    """

    nodes: np.ndarray
    hexes: np.ndarray
    fixed: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))

    def __post_init__(self) -> None:
        nodes, hexes = np.asarray(self.nodes), np.asarray(self.hexes)
        fixed = np.asarray(self.fixed)
        if nodes.ndim != 2 or nodes.shape[1] != 3 or not np.all(np.isfinite(nodes)):
            raise ValueError(f"nodes must be (N, 3) finite positions in m, got {nodes.shape}")
        if hexes.ndim != 2 or hexes.shape[1] != 8:
            raise ValueError(f"hexes must be (E, 8) node indices, got {hexes.shape}")
        for name, index in (("hexes", hexes), ("fixed", fixed)):
            if index.size and not np.issubdtype(index.dtype, np.integer):
                raise ValueError(f"{name} must hold integer node indices, got {index.dtype}")
            if index.size and (index.min() < 0 or index.max() >= len(nodes)):
                raise ValueError(f"{name} refers to a node outside [0, {len(nodes)})")

    @property
    def node_count(self) -> int:
        return len(self.nodes)

    @property
    def element_count(self) -> int:
        return len(self.hexes)

    def element_volumes(self, x: np.ndarray | None = None) -> np.ndarray:
        """(E,) float: volume of each hex at positions ``x`` (default: rest), m^3."""
        dets, w = hex_gauss_jacobians(self.nodes if x is None else x, self.hexes)
        return dets @ w

    def centroids(self, x: np.ndarray | None = None) -> np.ndarray:
        """(E, 3) float: mean of each hex's nodes."""
        return (self.nodes if x is None else x)[self.hexes].mean(axis=1)

    def with_fixed(self, fixed: np.ndarray) -> HexMesh:
        return HexMesh(self.nodes, self.hexes, np.unique(np.asarray(fixed, dtype=np.int64)))

    def boundary_quads(self) -> np.ndarray:
        """(Q, 4) int: faces used by exactly one hex, ordered with outward normals."""
        faces = self.hexes[:, _HEX_FACES].reshape(-1, 4)
        key = np.sort(faces, axis=1)
        _, inv, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
        return faces[counts[inv.ravel()] == 1]


_HEX_FACES = np.array(
    [[0, 3, 2, 1], [4, 5, 6, 7], [0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7]]
)
"""Hex faces as local node indices, counter-clockwise seen from outside."""
