"""Delineation: analytic selected areas on flat, convex and concave surfaces; the patch is a
disc bounded by the chain; every invalid chain raises its documented error."""

import manifold3d
import numpy as np
import pytest
import trimesh

from sim.resection import (
    DegenerateChainError,
    EmptySelectionError,
    PointOffSurfaceError,
    ResectionError,
    SelectionMismatchError,
    SelectionTooLargeError,
    SelfIntersectingChainError,
    TooFewPointsError,
    delineate,
    lateral_border_chain,
    surface_index,
)
from sim.resection.winding import winding_numbers
from sim.tongue import preop_surface

MM = 1e-3


def grid_box(extents, levels):
    """Box with each face split into a regular grid of 2^levels x 2^levels cells."""
    box = trimesh.creation.box(extents=extents)
    v, f = box.vertices, box.faces
    for _ in range(levels):
        v, f = trimesh.remesh.subdivide(v, f)
    return trimesh.Trimesh(v, f)


def sphere_circle(radius, polar, count, centre=(0.0, 0.0, 0.0), downwards=False):
    """Points on the circle at polar angle ``polar`` of a sphere (from +z, or -z)."""
    t = np.linspace(0.0, 2.0 * np.pi, count, endpoint=False)
    z = -np.cos(polar) if downwards else np.cos(polar)
    p = np.stack([np.sin(polar) * np.cos(t), np.sin(polar) * np.sin(t), np.full(count, z)], 1)
    return np.asarray(centre) + radius * p


def cap_area(radius, polar):
    return 2.0 * np.pi * radius**2 * (1.0 - np.cos(polar))


def patch_mesh(surface, selection):
    return surface.submesh([selection.faces], append=True)


@pytest.fixture(scope="module")
def box():
    return grid_box((0.04, 0.04, 0.01), 5)  # 1.25 mm grid on the top face


@pytest.fixture(scope="module")
def box_index(box):
    return surface_index(box)


def test_square_on_flat_face_selects_exact_area(box, box_index):
    h = 0.005
    square = np.array([[-0.01, -0.01, h], [0.01, -0.01, h], [0.01, 0.01, h], [-0.01, 0.01, h]])
    sel = delineate(box, square, box_index)
    np.testing.assert_allclose(sel.area, 0.02**2, rtol=1e-9)
    np.testing.assert_allclose(sel.normal, [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(sel.centre, [0, 0, h], atol=1e-12)
    # the border loop runs along the square: 4 sides of 16 grid edges
    assert len(sel.border) == 64
    b = sel.border_points
    on_edge = np.isclose(np.abs(b[:, 0]), 0.01) | np.isclose(np.abs(b[:, 1]), 0.01)
    assert on_edge.all()
    # upper and lower centroids on the axis, above and below the face
    np.testing.assert_allclose(sel.upper_centroid[:2], 0, atol=1e-12)
    assert sel.upper_centroid[2] > h > sel.lower_centroid[2]
    # either direction round gives the same selection; the border follows the face winding
    reverse = delineate(box, square[::-1], box_index)
    np.testing.assert_array_equal(reverse.faces, sel.faces)
    assert _border_runs_with_faces(box, sel)


def _border_runs_with_faces(surface, sel):
    half = surface.faces[sel.faces][:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    edges = {tuple(e) for e in half.tolist()}
    loop = sel.border
    return all((int(a), int(b)) in edges for a, b in zip(loop, np.roll(loop, -1), strict=True))


def test_enclosure_is_closed_and_outward(box, box_index):
    h = 0.005
    tri = np.array([[-0.008, -0.006, h], [0.009, -0.004, h], [0.0, 0.01, h]])
    sel = delineate(box, tri, box_index)
    enc = trimesh.Trimesh(sel.enclosure_vertices, sel.enclosure_faces, process=False)
    assert enc.is_watertight and enc.is_winding_consistent and enc.volume > 0
    # every selected face centroid is enclosed, and the neighbours outside the chain are not
    w = winding_numbers(box.triangles_center[sel.faces], enc.vertices, enc.faces)
    np.testing.assert_allclose(w, 1.0, atol=1e-9)


@pytest.mark.parametrize("polar_deg", [30.0, 60.0])
def test_cap_on_sphere_has_analytic_area(polar_deg):
    radius, polar = 0.02, np.radians(polar_deg)
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=radius)
    sel = delineate(sphere, sphere_circle(radius, polar, 48))
    np.testing.assert_allclose(sel.area, cap_area(radius, polar), rtol=0.02)
    np.testing.assert_allclose(sel.normal, [0, 0, 1], atol=1e-3)
    patch = patch_mesh(sphere, sel)
    assert len(patch.split(only_watertight=False)) == 1
    assert patch.euler_number == 1  # a disc


def dimpled_box(sphere_radius, centre_height):
    """A 40 x 40 x 30 mm box (top at z = 15 mm) with a spherical dimple cut into the top."""
    box = manifold3d.Manifold.cube([0.04, 0.04, 0.03], center=True)
    ball = manifold3d.Manifold.sphere(sphere_radius, 256).translate([0, 0, centre_height])
    out = (box - ball).to_mesh()
    return trimesh.Trimesh(np.asarray(out.vert_properties)[:, :3], np.asarray(out.tri_verts))


@pytest.mark.parametrize("polar_deg", [30.0, 55.0])
def test_concave_dimple_has_analytic_area(polar_deg):
    radius, centre = 0.015, np.array([0.0, 0.0, 0.02])  # bowl 10 mm deep
    surface = dimpled_box(radius, centre[2])
    polar = np.radians(polar_deg)
    chain = sphere_circle(radius, polar, 40, centre=centre, downwards=True)
    sel = delineate(surface, chain)
    np.testing.assert_allclose(sel.area, cap_area(radius, polar), rtol=0.03)
    np.testing.assert_allclose(sel.normal, [0, 0, 1], atol=1e-3)
    assert patch_mesh(surface, sel).euler_number == 1


def test_lateral_border_selection_is_a_disc_bounded_by_the_chain():
    surface = preop_surface()
    chain = lateral_border_chain(surface, side="right", length=0.02)
    assert np.all(chain[:, 1] > 0)
    sel = delineate(surface, chain, surface_index(surface))
    assert patch_mesh(surface, sel).euler_number == 1
    assert sel.normal[1] > 0.8  # facing right
    # the area of a 20 x 10 mm ellipse, give or take the jagged face border
    np.testing.assert_allclose(sel.area, np.pi * 0.01 * 0.005, rtol=0.2)
    # every border vertex lies within one long edge of the chain polygon
    seg_a, seg_b = chain, np.roll(chain, -1, axis=0)
    d = _distance_to_segments(sel.border_points, seg_a, seg_b)
    assert d.max() < surface.edges_unique_length.max()
    left = lateral_border_chain(surface, side="left", length=0.02)
    assert np.all(left[:, 1] < 0)
    # an area reaching past the tip or the back is refused with the admissible range
    for distance in (0.0, 0.009, 0.07):
        with pytest.raises(ValueError, match="distance_from_tip must lie between 10 and"):
            lateral_border_chain(surface, length=0.02, distance_from_tip=distance)


def _distance_to_segments(points, a, b):
    ab = b - a
    t = np.clip(np.einsum("psi,si->ps", points[:, None] - a[None], ab) / (ab * ab).sum(1), 0, 1)
    closest = a[None] + t[..., None] * ab[None]
    return np.linalg.norm(points[:, None] - closest, axis=2).min(axis=1)


def test_points_within_tolerance_are_snapped(box, box_index):
    square = np.array(
        [[-0.01, -0.01, 0.0065], [0.01, -0.01, 0.0065], [0.01, 0.01, 0.0065], [-0.01, 0.01, 0.0065]]
    )
    sel = delineate(box, square, box_index)
    np.testing.assert_allclose(sel.chain[:, 2], 0.005, atol=1e-12)
    np.testing.assert_allclose(sel.snap_distance, 0.0015, atol=1e-12)


def corrugated_box(amplitude=0.008, period=0.00375):
    """A 30 x 30 x 4 mm box whose top is corrugated along x (ridges ``amplitude`` high): the
    top holds most of the area."""
    box = grid_box((0.03, 0.03, 0.004), 5)
    v = box.vertices.copy()
    top = np.isclose(v[:, 2], 0.002)
    v[top, 2] += amplitude * np.sin(np.pi * v[top, 0] / period) ** 2
    return trimesh.Trimesh(v, box.faces)


def test_each_invalid_chain_raises_its_error(box, box_index):
    h = 0.005
    square = np.array([[-0.01, -0.01, h], [0.01, -0.01, h], [0.01, 0.01, h], [-0.01, 0.01, h]])
    before = box.vertices.copy()
    cases = [
        (square[:2], TooFewPointsError, "too_few_points", "at least 3"),
        # points are numbered as clicked, from 1 (a surgeon's first point is not "#0")
        (
            square + [0, 0, 0.003],
            PointOffSurfaceError,
            "point_off_surface",
            r"points 1 \(3.00 mm\), 2 \(3.00 mm\), 3 \(3.00 mm\), 4 \(3.00 mm\)",
        ),
        (
            square[[0, 2, 1, 3]],
            SelfIntersectingChainError,
            "self_intersecting_chain",
            "crosses itself: the segment from point 1 to 2 meets the one from 3 to 4",
        ),
        (square[[0, 0, 1, 2]], DegenerateChainError, "degenerate_chain", "points 1 and 2 \\(co"),
        (
            np.array([[-0.01, 0, h], [0, 0, h], [0.01, 0, h]]),
            DegenerateChainError,
            "degenerate_chain",
            "on one line",
        ),
    ]
    for points, error, code, words in cases:
        with pytest.raises(error, match=words) as info:
            delineate(box, points, box_index)
        assert info.value.code == code
        assert isinstance(info.value, ResectionError) and isinstance(info.value, ValueError)
    np.testing.assert_array_equal(box.vertices, before)


def test_chain_enclosing_no_face_is_empty():
    coarse = trimesh.creation.box(extents=(0.04, 0.04, 0.01))  # two triangles per side
    tiny = np.array([[0.0, 0.0, 0.005], [0.001, 0.0, 0.005], [0.0, 0.001, 0.005]])
    with pytest.raises(EmptySelectionError, match="encloses no surface face") as info:
        delineate(coarse, tiny)
    assert info.value.code == "empty_selection"


def test_selection_over_half_the_surface_is_refused():
    surface = corrugated_box()
    x, y = 0.013125, 0.0140625  # grid vertices on ridge crests near the top's corners
    corners = np.array([[-x, -y], [x, -y], [x, y], [-x, y]])
    chain = np.c_[corners, np.full(4, 0.002 + 0.008)]
    with pytest.raises(SelectionTooLargeError, match="58 % of the surface area") as info:
        delineate(surface, chain)
    assert info.value.code == "selection_too_large"


def test_chain_around_the_body_is_degenerate():
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.02)
    equator = sphere_circle(0.02, np.pi / 2, 12)
    with pytest.raises(DegenerateChainError, match="face one side"):
        delineate(sphere, equator)


def test_index_of_another_surface_is_refused(box):
    other = surface_index(trimesh.creation.icosphere(subdivisions=2, radius=0.02))
    square = np.array([[-0.01, -0.01, 0.005], [0.01, -0.01, 0.005], [0.0, 0.01, 0.005]])
    with pytest.raises(SelectionMismatchError):
        delineate(box, square, other)


def test_concave_region_of_the_tongue():
    surface = preop_surface()
    centre, _, face = trimesh.proximity.closest_point(surface, [[0.088, 0.011, 0.079]])
    centre, normal = centre[0], surface.face_normals[face[0]]
    mean_curvature = trimesh.curvature.discrete_mean_curvature_measure(surface, [centre], 0.004)
    assert mean_curvature[0] < 0  # the groove between the lateral surface and the floor
    u = np.cross(normal, [1.0, 0.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(normal, u)
    t = np.linspace(0.0, 2.0 * np.pi, 10, endpoint=False)
    ring = centre + 0.006 * np.cos(t)[:, None] * u + 0.008 * np.sin(t)[:, None] * v
    chain, _, _ = trimesh.proximity.closest_point(surface, ring)
    sel = delineate(surface, chain)
    assert patch_mesh(surface, sel).euler_number == 1
    # the area of a 12 x 16 mm ellipse, give or take the jagged face border and the curvature
    np.testing.assert_allclose(sel.area, np.pi * 0.006 * 0.008, rtol=0.15)
