"""Inside tests against closed triangle surfaces by the generalised winding number.

w(p) = (1/4 pi) sum over triangles of the solid angle the triangle subtends at p (Van Oosterom
and Strackee 1983): 1 inside a closed, outward-oriented surface, 0 outside, and well defined
(as a signed count) even where the surface overlaps itself.
"""

from __future__ import annotations

import numpy as np

_CHUNK = 200_000  # point-triangle pairs evaluated at once


def winding_numbers(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(P,) float winding number of the closed surface (``vertices`` (V, 3), ``faces`` (F, 3))
    at ``points`` (P, 3)."""
    points = np.atleast_2d(np.asarray(points, dtype=float))
    tri = np.asarray(vertices, dtype=float)[np.asarray(faces, dtype=np.int64)]  # (F, 3, 3)
    corner = [tri[:, k, :].T for k in range(3)]  # three (3, F) coordinate arrays
    out = np.empty(len(points))
    step = max(1, _CHUNK // max(1, len(tri)))
    for s in range(0, len(points), step):
        p = points[s : s + step]
        ax, ay, az = (corner[0][i][None, :] - p[:, i, None] for i in range(3))
        bx, by, bz = (corner[1][i][None, :] - p[:, i, None] for i in range(3))
        cx, cy, cz = (corner[2][i][None, :] - p[:, i, None] for i in range(3))
        la = np.sqrt(ax * ax + ay * ay + az * az)
        lb = np.sqrt(bx * bx + by * by + bz * bz)
        lc = np.sqrt(cx * cx + cy * cy + cz * cz)
        det = ax * (by * cz - bz * cy) + ay * (bz * cx - bx * cz) + az * (bx * cy - by * cx)
        den = (
            la * lb * lc
            + (ax * bx + ay * by + az * bz) * lc
            + (bx * cx + by * cy + bz * cz) * la
            + (cx * ax + cy * ay + cz * az) * lb
        )
        out[s : s + step] = np.arctan2(det, den).sum(axis=1) / (2.0 * np.pi)
    return out


def inside(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(P,) bool: which ``points`` lie inside the closed surface. Points outside the surface's
    bounding box are rejected without evaluating the winding number."""
    points = np.atleast_2d(np.asarray(points, dtype=float))
    vertices = np.asarray(vertices, dtype=float)
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    box = np.all((points >= lo) & (points <= hi), axis=1)
    result = np.zeros(len(points), dtype=bool)
    if box.any():
        result[box] = winding_numbers(points[box], vertices, faces) > 0.5
    return result
