"""The rim of the wound: the closed edge loop where the wound walls meet the remaining tongue
surface, split into the two edges that the suture brings together."""

from __future__ import annotations

import numpy as np

from sim.suture.targets import SuturePlane, WoundError


def rim_loops(faces: np.ndarray, wound_faces: np.ndarray) -> list[np.ndarray]:
    """Ordered vertex loops (each (n,) int) along the edges shared by a wound face and a
    non-wound face, longest first."""
    faces = np.asarray(faces, dtype=np.int64)
    wound_faces = np.asarray(wound_faces, dtype=bool)
    edges = faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    owner = np.repeat(wound_faces, 3)
    key = np.sort(edges, axis=1)
    wound_keys = {tuple(k) for k in key[owner]}
    rim = {tuple(k) for k in key[~owner] if tuple(k) in wound_keys}
    if not rim:
        raise WoundError("the wound faces share no edge with the rest of the surface")
    neighbours: dict[int, list[int]] = {}
    for u, v in rim:
        neighbours.setdefault(u, []).append(v)
        neighbours.setdefault(v, []).append(u)
    if any(len(n) != 2 for n in neighbours.values()):
        raise WoundError("the wound rim is not a set of simple loops (a vertex joins > 2 edges)")
    loops, seen = [], set()
    for start in neighbours:
        if start in seen:
            continue
        loop, prev, cur = [start], None, start
        seen.add(start)
        while True:
            a, b = neighbours[cur]
            nxt = b if a == prev else a
            if nxt == start:
                break
            loop.append(nxt)
            seen.add(nxt)
            prev, cur = cur, nxt
        loops.append(np.array(loop, dtype=np.int64))
    return sorted(loops, key=len, reverse=True)


def split_loop(
    loop: np.ndarray, positions: np.ndarray, plane: SuturePlane
) -> tuple[np.ndarray, np.ndarray]:
    """The two edges of a rim loop: vertex chains from the loop vertex with the smallest to the
    one with the largest coordinate along the closure line (sharing both ends); the first is
    on the +1 side of the plane."""
    n = len(loop)
    if n < 4:
        raise WoundError(f"the wound rim has only {n} vertices")
    a = plane.coordinates(positions[loop])[:, 0]
    i0, i1 = int(np.argmin(a)), int(np.argmax(a))
    forward = loop[(i0 + np.arange(((i1 - i0) % n) + 1)) % n]
    backward = loop[(i0 - np.arange(((i0 - i1) % n) + 1)) % n]
    if plane.coordinates(positions[forward[1:-1]])[:, 2].mean() < 0:
        forward, backward = backward, forward
    return forward, backward


def point_polyline_distance(points: np.ndarray, polyline: np.ndarray) -> np.ndarray:
    """(P,) distance of each point (P, 3) to the polyline (n, 3)."""
    a, b = polyline[:-1], polyline[1:]
    ab = b - a
    t = np.einsum("pkd,kd->pk", points[:, None, :] - a[None], ab) / np.maximum(
        np.einsum("kd,kd->k", ab, ab), 1e-300
    )
    t = np.clip(t, 0.0, 1.0)
    closest = a[None] + t[:, :, None] * ab[None]
    return np.linalg.norm(points[:, None, :] - closest, axis=2).min(axis=1)


def max_gap(positions: np.ndarray, edge_a: np.ndarray, edge_b: np.ndarray) -> float:
    """Largest distance from a vertex of one wound edge to the other edge (polyline), m."""
    pa, pb = positions[edge_a], positions[edge_b]
    return float(max(point_polyline_distance(pa, pb).max(), point_polyline_distance(pb, pa).max()))
