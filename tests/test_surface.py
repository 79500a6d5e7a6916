"""The smooth tongue surface is closed, oriented, non-self-intersecting and keeps the volume."""

import numpy as np
import pytest
import trimesh

from sim.intersections import count_self_intersections
from sim.surface import SurfaceError, check_closed_surface, split_quads
from sim.tongue import mirror_symmetric, preop_surface


def test_surface_watertight_volume_and_size():
    s = preop_surface()
    assert s.is_watertight and s.is_winding_consistent
    assert 5_000 <= len(s.faces) <= 20_000
    np.testing.assert_allclose(s.volume, 102.3e-6, rtol=0.02)
    # outward orientation: positive signed volume
    assert s.volume > 0


def test_surface_has_no_self_intersections():
    s = preop_surface()
    assert count_self_intersections(s.vertices, s.faces) == 0


def test_surface_is_smooth():
    """Subdivision smooths the hex boundary: dihedral angles between neighbouring faces stay
    far below the 90 degree creases of the hex boundary almost everywhere."""
    s = preop_surface()
    angles = np.degrees(s.face_adjacency_angles)
    assert np.percentile(angles, 99) < 45


def test_self_intersection_detector_finds_a_crossing():
    sphere = trimesh.creation.icosphere(subdivisions=2)
    assert count_self_intersections(sphere.vertices, sphere.faces) == 0
    v = sphere.vertices.copy()
    v[v[:, 0] > 0.3, 0] *= -2.0  # push a cap through the opposite side
    assert count_self_intersections(v, sphere.faces) > 0


def test_open_surface_rejected():
    box = trimesh.creation.box()
    open_box = trimesh.Trimesh(box.vertices, box.faces[:-2], process=False)
    with pytest.raises(SurfaceError, match="not watertight"):
        check_closed_surface(open_box)


MIRROR = np.array([1.0, -1.0, 1.0])


def test_surface_is_mirror_symmetric():
    """The built-in tongue's surface is its own mirror image about y = 0: every vertex's
    mirror image is a vertex, to round-off (it missed by up to 3.2 mm with quads all cut
    along the same corners)."""
    from scipy.spatial import cKDTree

    s = preop_surface()
    d, _ = cKDTree(s.vertices).query(s.vertices * MIRROR)
    assert d.max() < 1e-12
    np.testing.assert_allclose(s.center_mass[1], 0.0, atol=1e-12)


def test_quads_are_cut_along_the_shorter_diagonal_alike_in_the_mirror():
    # a kite: diagonal 0-2 is 3 long, 1-3 is 2 long; its mirror image has reversed corners
    nodes = np.array([[0.0, 0.5, 0.0], [1.0, 1.5, 0.0], [3.0, 0.5, 0.0], [1.0, -0.5, 0.0]])
    quad = np.array([[0, 1, 2, 3]])
    tri = split_quads(nodes, quad)
    assert {frozenset(t) for t in tri.tolist()} == {frozenset({0, 1, 3}), frozenset({1, 2, 3})}
    # each triangle keeps the quad's orientation (the normal of the diagonals' cross product)
    normals = np.cross(nodes[tri[:, 1]] - nodes[tri[:, 0]], nodes[tri[:, 2]] - nodes[tri[:, 0]])
    quad_normal = np.cross(nodes[2] - nodes[0], nodes[3] - nodes[1])
    assert (normals @ quad_normal > 0).all()
    mirrored = nodes * MIRROR
    tri_m = split_quads(mirrored, quad[:, ::-1])
    assert {frozenset(t) for t in tri_m.tolist()} == {frozenset(t) for t in tri.tolist()}
    # the other diagonal when it is the shorter one
    stretched = nodes * [1.0, 3.0, 1.0]
    cut = {frozenset(t) for t in split_quads(stretched, quad).tolist()}
    assert cut == {frozenset({0, 1, 2}), frozenset({0, 2, 3})}


def test_mirror_symmetric_pairs_points_exactly_and_refuses_asymmetric_ones():
    rng = np.random.default_rng(0)
    left = rng.uniform(0.01, 0.05, size=(20, 3)) * [1.0, -1.0, 1.0]
    mid = rng.uniform(0.01, 0.05, size=(5, 3)) * [1.0, 0.0, 1.0]
    x = np.concatenate([left, mid, left * MIRROR])
    noisy = x + rng.normal(scale=1e-6, size=x.shape)
    out = mirror_symmetric(noisy)
    np.testing.assert_allclose(out, x, atol=3e-6)
    n = len(left)
    np.testing.assert_array_equal(out[:n] * MIRROR, out[-n:])  # exact mirror images
    np.testing.assert_array_equal(out[n:-n, 1], 0.0)
    bad = noisy.copy()
    bad[0, 0] += 1e-3
    with pytest.raises(ValueError, match=r"not mirror images about y = 0: point .* 1 mm"):
        mirror_symmetric(bad)
