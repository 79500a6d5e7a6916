"""Pure parts of the UI's scene drawing: muscle glyphs, unit conversion, geometry helpers."""

import numpy as np
import pytest
import trimesh
import viser.transforms as vtf

from app.ui import scene
from app.ui.muscle_glyphs import element_glyphs, group_of, z_to_direction_wxyz
from sim.muscle_field import MuscleField
from sim.muscles.elements import element_muscles
from sim.voxel import Attachments, voxelize


def test_quaternions_rotate_z_onto_each_direction():
    rng = np.random.default_rng(0)
    d = rng.normal(size=(200, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d[:3] = [[0, 0, 1], [0, 0, -1], [1, 0, 0]]
    q = z_to_direction_wxyz(d)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    rotated = np.stack([vtf.SO3(wxyz=qi).apply(np.array([0.0, 0.0, 1.0])) for qi in q])
    # fibre directions carry no sign: the glyph axis is +d or -d
    np.testing.assert_allclose(np.abs(np.sum(rotated * d, axis=1)), 1.0, atol=1e-12)


@pytest.fixture(scope="module")
def box_glyphs():
    """A 20 x 10 x 10 mm box in 8 mm^3 voxels with a two-bundle field: bundle A along x in the
    lower half (z < 0), bundle B along y above; samples at the element centroids."""
    box = trimesh.creation.box(extents=(0.02, 0.01, 0.01))
    attach = Attachments(jaw=np.zeros((0, 3)), hyoid=np.zeros((0, 3)), tip=np.zeros(3))
    voxel = voxelize(box.vertices, box.faces, 8e-9, attach)
    c = voxel.mesh.centroids()
    upper = c[:, 2] > 0
    directions = np.where(upper[:, None], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0])
    field = MuscleField(c, directions, upper.astype(int), ("A", "B"))
    return voxel, element_glyphs(voxel, element_muscles(voxel, field))


def test_one_glyph_per_element_muscle_at_its_centroid(box_glyphs):
    voxel, glyphs = box_glyphs
    c = voxel.mesh.centroids()
    assert len(glyphs.centres) == voxel.mesh.element_count
    np.testing.assert_allclose(glyphs.length, 0.8 * 2e-3, rtol=1e-9)
    centres, directions = glyphs.of_bundle("A")
    np.testing.assert_allclose(np.sort(centres[:, 0]), np.sort(c[c[:, 2] < 0, 0]))
    np.testing.assert_allclose(directions, np.tile([1.0, 0.0, 0.0], (len(directions), 1)))
    centres, directions = glyphs.of_bundle("B")
    assert np.all(centres[:, 2] > 0)
    np.testing.assert_allclose(directions, np.tile([0.0, 1.0, 0.0], (len(directions), 1)))
    with pytest.raises(KeyError, match="no muscle bundle 'XX'"):
        glyphs.of_bundle("XX")


def test_bundle_groups():
    assert [group_of(b) for b in ("GGP_L", "TRANS_R", "SL", "STY_L")] == [
        "GGP",
        "TRANS",
        "SL",
        "STY",
    ]


def test_units_round_trip():
    x = np.array([[0.0571, -0.0324, 0.0551]])
    np.testing.assert_allclose(scene.to_mm(x), [[57.1, -32.4, 55.1]], rtol=1e-6)
    np.testing.assert_allclose(scene.to_m(scene.to_mm(x)), x, rtol=1e-6)


def test_quad_edges_of_one_cube():
    from sim.hexmesh import HEX_CORNERS, HexMesh

    mesh = HexMesh(HEX_CORNERS.copy(), np.arange(8)[None])
    edges = scene.quad_edges(mesh.boundary_quads())
    assert len(edges) == 12
    lengths = np.linalg.norm(mesh.nodes[edges[:, 1]] - mesh.nodes[edges[:, 0]], axis=1)
    np.testing.assert_allclose(lengths, 1.0)


def test_closed_chain_segments_close_the_polygon():
    p = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0.0]])
    seg = scene.closed_chain_segments(p)
    assert seg.shape == (3, 2, 3)
    np.testing.assert_allclose(seg[-1], [[1, 1, 0], [0, 0, 0]])


def test_lifted_patch_moves_selected_faces_off_a_sphere():
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.02)
    mask = sphere.triangles_center[:, 2] > 0.015
    v, f = scene.lifted_patch(sphere.vertices, sphere.faces, mask, 0.5e-3)
    assert len(f) == mask.sum()
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), 0.0205, rtol=2e-3)


def test_ray_hit_finds_the_near_face_of_a_box():
    box = trimesh.creation.box(extents=(0.02, 0.02, 0.02))  # +-10 mm
    hit = scene.ray_hit(box, (-50.0, 1.0, 2.0), (1.0, 0.0, 0.0))
    assert hit is not None
    np.testing.assert_allclose(hit[0], [-0.01, 0.001, 0.002], atol=1e-12)
    assert abs(box.face_normals[hit[1]][0] + 1.0) < 1e-12
    assert scene.ray_hit(box, (-50.0, 30.0, 0.0), (1.0, 0.0, 0.0)) is None


def _check_view(position, look_at, centre, d=scene.VIEW_DIRECTION):
    """The camera looks along -d at a point beside ``centre``: moved right (horizontally,
    across the view) by PANEL_SHIFT of the camera distance."""
    right = np.cross(-d, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    distance = np.linalg.norm(position - look_at)
    np.testing.assert_allclose((position - look_at) / distance, d, atol=1e-12)
    np.testing.assert_allclose(look_at - centre, scene.PANEL_SHIFT * distance * right, atol=1e-9)


def test_side_by_side_copy_stands_to_the_right_and_clear():
    bounds = np.array([[0.05, -0.03, 0.05], [0.13, 0.03, 0.11]])
    offset = scene.beside_offset(bounds)
    assert abs(offset[2]) < 1e-9  # horizontal
    right = np.cross(-scene.VIEW_DIRECTION, [0.0, 0.0, 1.0])
    np.testing.assert_allclose(np.cross(offset, right), 0.0, atol=1e-9)  # across the view
    right /= np.linalg.norm(right)
    width = np.abs((bounds[1] - bounds[0]) * 1e3) @ np.abs(right)  # of the box across the view
    assert offset @ right > width
    position, look_at = scene.view_of(bounds, offset)
    _check_view(position, look_at, np.array([90.0, 0.0, 80.0]) + 0.5 * offset)


def test_view_frames_the_box_from_the_front_left():
    bounds = np.array([[0.05, -0.03, 0.05], [0.13, 0.03, 0.11]])
    position, look_at = scene.view_of(bounds)
    _check_view(position, look_at, np.array([90.0, 0.0, 80.0]))
    assert np.linalg.norm(position - look_at) > 0.5 * np.linalg.norm((bounds[1] - bounds[0]) * 1e3)
    assert position[0] < 90.0 and position[1] < 0  # in front (tip side), on the left


def test_every_offered_view_frames_the_box_with_the_copy_to_its_right():
    """The panel's Look from: the right side (a right lateral tumour) is seen from the
    front-right, the mirror image of the default view."""
    from app.ui.panel import LOOK_FROM

    assert tuple(scene.VIEWS) == LOOK_FROM
    bounds = np.array([[0.05, -0.03, 0.05], [0.13, 0.03, 0.11]])
    centre = np.array([90.0, 0.0, 80.0])
    for name, d in scene.VIEWS.items():
        np.testing.assert_allclose(np.linalg.norm(d), 1.0)
        _check_view(*scene.view_of(bounds, direction=d), centre, d)
        offset = scene.beside_offset(bounds, d)
        right = np.cross(-d, [0.0, 0.0, 1.0])
        assert abs(offset[2]) < 1e-9 and offset @ right > 0, name
        _check_view(*scene.view_of(bounds, offset, d), centre + 0.5 * offset, d)
    left, right_view = scene.VIEWS["front-left"], scene.VIEWS["front-right"]
    np.testing.assert_allclose(right_view, left * [1, -1, 1])
    assert scene.view_of(bounds, direction=right_view)[0][1] > 0  # on the right (y > 0)
