"""Closing the hole after suturing: the rim of a wound, its two edges, and the zipper that
closes a sutured (slit-shaped) wound into a watertight surface."""

import numpy as np
import pytest
import trimesh
from suture_box import MM, box_wound

from sim.suture.close import CloseError, close_wound, zipper
from sim.suture.rim import max_gap, point_polyline_distance, rim_loops, split_loop
from sim.suture.targets import suture_plane


@pytest.fixture(scope="module")
def slit():
    """A box with a 0.3 mm wide wedge cut: a wound whose walls are already together."""
    return box_wound(a=10 * MM, b=0.15 * MM, depth=6 * MM)


def test_rim_is_one_loop_split_into_two_edges(slit):
    loops = rim_loops(slit.faces, slit.wound_faces)
    assert len(loops) == 1
    plane = suture_plane(slit.closure, slit.normal)
    a, b = split_loop(loops[0], slit.vertices, plane)
    assert a[0] == b[0] and a[-1] == b[-1]
    assert len(a) + len(b) - 2 == len(loops[0])
    np.testing.assert_array_equal(plane.side(slit.vertices[a[1:-1]]), 1)
    np.testing.assert_array_equal(plane.side(slit.vertices[b[1:-1]]), -1)
    # the slit is at most 2 b * 0.92 wide at the top
    assert max_gap(slit.vertices, a, b) < 0.3 * MM


def test_zipper_fills_a_polygon_with_n_minus_2_triangles():
    t = np.linspace(0, np.pi, 7)
    upper = np.stack([np.cos(t), 0.1 * np.sin(t), 0 * t], 1)
    lower = np.stack([np.cos(t[::-1][1:-1]), -0.1 * np.sin(t[::-1][1:-1]), 0 * t[1:-1]], 1)
    pts = np.concatenate([upper, lower])  # 12-gon: a = 0..6, b = 0, 11..7, 6
    a = np.arange(7)
    b = np.concatenate([[0], np.arange(11, 6, -1), [6]])
    tris = zipper(a, b, pts)
    assert len(tris) == 12 - 2
    area = trimesh.Trimesh(pts, tris, process=False).area
    polygon = 0.5 * abs(
        np.sum(pts[:, 0] * np.roll(pts[:, 1], -1) - np.roll(pts[:, 0], -1) * pts[:, 1])
    )
    np.testing.assert_allclose(area, polygon, rtol=1e-12)
    with pytest.raises(CloseError, match="share"):
        zipper(a, b[::-1], pts)


def test_closing_a_slit_gives_a_watertight_surface_of_the_right_volume(slit):
    plane = suture_plane(slit.closure, slit.normal)
    loops = rim_loops(slit.faces, slit.wound_faces)
    a, b = split_loop(loops[0], slit.vertices, plane)
    closed = close_wound(slit.vertices, slit.faces, slit.wound_faces, a, b)
    mesh = closed.trimesh
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert closed.self_intersections == 0
    # the walls are gone, the slit's volume (< 10 mm^3) is tissue again
    np.testing.assert_allclose(mesh.volume, slit.box_volume, rtol=1e-3)
    assert len(closed.vertices) < len(slit.vertices)
    np.testing.assert_allclose(closed.vertices[closed.seam][:, 2], 20 * MM, atol=0.2 * MM)


def test_point_polyline_distance():
    line = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0.0]])
    pts = np.array([[0.5, 0.2, 0], [2, 0.5, 0], [-1, 0, 0.0]])
    np.testing.assert_allclose(point_polyline_distance(pts, line), [0.2, 1.0, 1.0])
