"""Closest-point and ray queries on a triangle surface, safe to call from several threads.

trimesh answers both with the r-tree it caches on each mesh (``triangles_tree``, from rtree /
libspatialindex). That index is not safe to query from two threads at once: concurrent
queries on one index corrupt the heap (seen here: wrong distances, then a segmentation fault
or "corrupted size vs. prev_size"). The planner does query one surface from several threads:
sessions share the built-in tongue's cached surface, and a session's UI picks points on the
surface its worker delineates. Every such query therefore goes through this module, which
holds one process-wide lock while trimesh builds or reads the tree. The queries take
milliseconds, so the lock costs nothing that shows.
"""

from __future__ import annotations

import threading

import numpy as np
import trimesh

_RTREE_LOCK = threading.Lock()


def build_tree(surface: trimesh.Trimesh) -> None:
    """Build ``surface``'s cached r-tree now (the first query would otherwise)."""
    with _RTREE_LOCK:
        surface.triangles_tree  # noqa: B018 -- trimesh builds and caches it on first access


def closest_point(
    surface: trimesh.Trimesh, points: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``trimesh.proximity.closest_point``: closest surface points (n, 3), their distances
    (n,) and faces (n,) of ``points`` (n, 3)."""
    with _RTREE_LOCK:
        closest, distance, face = trimesh.proximity.closest_point(surface, points)
    return np.asarray(closest, float), np.asarray(distance, float), np.asarray(face, np.int64)


def ray_locations(
    surface: trimesh.Trimesh, origins: np.ndarray, directions: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every place the rays (origins, directions: (n, 3)) meet ``surface``: locations (k, 3),
    the ray (k,) and the face (k,) of each hit."""
    with _RTREE_LOCK:
        locations, ray, face = surface.ray.intersects_location(
            origins, directions, multiple_hits=True
        )
    return np.asarray(locations, float), np.asarray(ray, np.int64), np.asarray(face, np.int64)
