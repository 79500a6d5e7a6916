"""Surface self-intersection: which pairs of non-adjacent triangles cross each other.

Two triangles in general position intersect iff an edge of one pierces the other, so every
mesh edge is tested (Moller-Trumbore, vectorised) against the triangles whose bounding boxes
overlap its own and that share no vertex with it. Candidate pairs come from one bulk R-tree
query (rtree) of the edges' boxes against the triangles' boxes.
"""

from __future__ import annotations

import numpy as np
import rtree


def _candidate_edge_face_pairs(vertices: np.ndarray, faces: np.ndarray, edges: np.ndarray):
    tri = vertices[faces]
    lo, hi = tri.min(axis=1), tri.max(axis=1)
    seg = vertices[edges]
    slo, shi = seg.min(axis=1), seg.max(axis=1)
    # bulk R-tree query of every edge's box against the triangles' boxes: the work follows
    # the real overlaps, so long thin triangles (as a boolean leaves them) cost no more
    pad = 1e-12 * float(np.abs(vertices).max() + 1.0)
    props = rtree.index.Property(dimension=3)
    tree = rtree.index.Index(
        ((i, (*lo[i] - pad, *hi[i] + pad), None) for i in range(len(faces))), properties=props
    )
    f_idx, counts = tree.intersection_v(slo - pad, shi + pad)
    e_idx = np.repeat(np.arange(len(edges)), counts.astype(np.int64))
    f_idx = np.asarray(f_idx, dtype=np.int64)
    fv = faces[f_idx]
    shares = (fv == edges[e_idx, :1]).any(axis=1) | (fv == edges[e_idx, 1:]).any(axis=1)
    return e_idx[~shares], f_idx[~shares]


def segments_pierce_triangles(p0, p1, a, b, c, eps: float = 1e-12) -> np.ndarray:
    """(P,) bool: segment p0-p1 crosses triangle abc (arrays of shape (P, 3))."""
    d = p1 - p0
    e1, e2 = b - a, c - a
    h = np.cross(d, e2)
    det = np.einsum("ij,ij->i", e1, h)
    ok = np.abs(det) > eps * np.linalg.norm(e1, axis=1) * np.linalg.norm(e2, axis=1) * (
        np.linalg.norm(d, axis=1)
    )
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    s = p0 - a
    u = inv * np.einsum("ij,ij->i", s, h)
    q = np.cross(s, e1)
    v = inv * np.einsum("ij,ij->i", d, q)
    t = inv * np.einsum("ij,ij->i", e2, q)
    return ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t >= 0) & (t <= 1)


def self_intersecting_faces(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(K, 2) int: pairs (face of the piercing edge, pierced face) of a self-intersecting
    triangle mesh; empty when the surface does not cross itself."""
    vertices = np.asarray(vertices, dtype=float)
    faces = np.asarray(faces, dtype=np.int64)
    all_edges = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    edges, first = np.unique(all_edges, axis=0, return_index=True)
    edge_face = first // 3
    e_idx, f_idx = _candidate_edge_face_pairs(vertices, faces, edges)
    if e_idx.size == 0:
        return np.zeros((0, 2), dtype=np.int64)
    tri = vertices[faces[f_idx]]
    seg = vertices[edges[e_idx]]
    hit = segments_pierce_triangles(seg[:, 0], seg[:, 1], tri[:, 0], tri[:, 1], tri[:, 2])
    return np.stack([edge_face[e_idx[hit]], f_idx[hit]], axis=1)


def count_self_intersections(vertices: np.ndarray, faces: np.ndarray) -> int:
    """Number of distinct intersecting triangle pairs."""
    pairs = self_intersecting_faces(vertices, faces)
    if len(pairs) == 0:
        return 0
    return len(np.unique(np.sort(pairs, axis=1), axis=0))
