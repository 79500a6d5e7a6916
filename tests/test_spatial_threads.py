"""Closest-point and ray queries on one surface from many threads at once (sim.spatial) give
exactly the answers of the same queries run alone. trimesh's r-tree (libspatialindex) corrupts
the heap under concurrent queries, so the threads run in a child process: a crash there is a
failure here, not the end of the test run."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import numpy as np
import trimesh

from sim.spatial import closest_point, ray_locations

SCRIPT = textwrap.dedent(
    """
    import sys
    from concurrent.futures import ThreadPoolExecutor

    import numpy as np
    import trimesh

    from sim import spatial

    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.03)
    rng = np.random.default_rng(1)
    points = rng.uniform(-0.04, 0.04, (20, 3))
    origins = rng.uniform(-0.05, 0.05, (20, 3))
    directions = -origins / np.linalg.norm(origins, axis=1, keepdims=True)

    def query(_):
        c, d, f = spatial.closest_point(sphere, points)
        loc, ray, face = spatial.ray_locations(sphere, origins, directions)
        return c.tobytes() + d.tobytes() + f.tobytes() + loc.tobytes() + face.tobytes()

    alone = query(0)
    with ThreadPoolExecutor(16) as pool:
        answers = list(pool.map(query, range(128)))
    sys.exit(sum(a != alone for a in answers))
    """
)


def test_concurrent_queries_on_one_surface_match_the_serial_answers():
    child = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, timeout=600)
    assert child.returncode == 0, (
        f"exit {child.returncode} (a positive code counts differing answers; negative: "
        f"killed by a signal): {child.stderr.decode()[-2000:]}"
    )


def test_queries_agree_with_the_sphere():
    radius = 0.03
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=radius)
    points = np.array([[0.05, 0.0, 0.0], [0.0, 0.01, 0.0], [0.0, 0.0, -0.02]])
    closest, distance, face = closest_point(sphere, points)
    # the facetted sphere lies within its chord sag of the true one
    sag = radius * (1 - np.cos(np.max(sphere.edges_unique_length) / radius))
    np.testing.assert_allclose(distance, np.abs(np.linalg.norm(points, axis=1) - radius), atol=sag)
    np.testing.assert_allclose(np.linalg.norm(closest, axis=1), radius, atol=sag)
    assert face.dtype == np.int64 and len(face) == 3
    locations, ray, _ = ray_locations(sphere, np.array([[-0.1, 0.0, 0.0]]), np.array([[1.0, 0, 0]]))
    np.testing.assert_array_equal(ray, [0, 0])  # in and out
    np.testing.assert_allclose(np.sort(locations[:, 0]), [-radius, radius], atol=sag)
