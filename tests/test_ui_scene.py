"""Pure parts of the UI's scene drawing: muscle glyphs, unit conversion, geometry helpers."""

import numpy as np
import pytest
import trimesh
import viser.transforms as vtf

from app.ui import scene
from app.ui.muscle_glyphs import MuscleGlyphs, reference_glyphs, z_to_direction_wxyz
from sim.reference import load_reference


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
def glyphs() -> MuscleGlyphs:
    return reference_glyphs(load_reference())


def test_one_glyph_per_bundle_element_at_its_centroid(glyphs):
    ref = load_reference()
    assert len(glyphs.centres) == sum(len(m.elements) for m in ref.muscles)
    for m in ref.muscles:
        centres, directions = glyphs.of_bundle(m.name)
        np.testing.assert_allclose(centres, ref.nodes[ref.hexes[m.elements]].mean(axis=1))
        np.testing.assert_allclose(np.linalg.norm(directions, axis=1), 1.0)
    with pytest.raises(KeyError, match="no muscle bundle 'XX'"):
        glyphs.of_bundle("XX")


def test_glyph_directions_are_fibre_segment_directions(glyphs):
    ref = load_reference()
    for m in ref.muscles:
        seg = ref.nodes[m.segments[:, 1]] - ref.nodes[m.segments[:, 0]]
        seg /= np.linalg.norm(seg, axis=1, keepdims=True)
        _, directions = glyphs.of_bundle(m.name)
        # each glyph is parallel to some segment of its own bundle
        best = np.max(np.abs(directions @ seg.T), axis=1)
        np.testing.assert_allclose(best, 1.0, atol=1e-12)


def test_glyphs_mirror_between_left_and_right(glyphs):
    """The reference model is nearly symmetric about y = 0: the _L glyph field mirrored onto
    _R lies within a millimetre of it, with mirrored directions."""
    mirror = np.array([1.0, -1.0, 1.0])
    for name in ("GGP", "STY", "HG", "TRANS"):
        cl, dl = glyphs.of_bundle(f"{name}_L")
        cr, dr = glyphs.of_bundle(f"{name}_R")
        assert np.all(cl[:, 1] < 0.5e-3) and np.all(cr[:, 1] > -0.5e-3)
        dist = np.linalg.norm((cl * mirror)[:, None] - cr[None], axis=2)
        np.testing.assert_allclose(dist.min(axis=1), 0.0, atol=1e-3)
        pair = dist.argmin(axis=1)
        np.testing.assert_allclose(np.abs(np.sum(dl * mirror * dr[pair], axis=1)), 1.0, atol=0.1)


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


def test_view_looks_at_the_box_centre_from_outside():
    bounds = np.array([[0.05, -0.03, 0.05], [0.13, 0.03, 0.11]])
    position, look_at = scene.view_of(bounds)
    np.testing.assert_allclose(look_at, [90.0, 0.0, 80.0], rtol=1e-6)
    assert np.linalg.norm(position - look_at) > 0.5 * np.linalg.norm((bounds[1] - bounds[0]) * 1e3)
    assert position[0] < look_at[0] and position[1] < 0  # in front (tip side), on the left
