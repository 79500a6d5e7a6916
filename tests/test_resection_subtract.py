"""Resection: the boolean result is watertight with the right volume (analytic on a box,
independently sampled on the tongue), the wound is identified, the new voxel mesh and the
muscle field exclude the resected volume, and bad volumes are refused."""

from dataclasses import replace

import numpy as np
import pytest
import trimesh

from sim.muscle_field import MuscleField
from sim.resection import (
    ResectionParams,
    RevoxelizationError,
    SurfaceSplitError,
    VolumeMissesSurfaceError,
    delineate,
    lateral_border_chain,
    resect,
    resection_volume,
    surface_index,
)
from sim.resection.winding import inside
from sim.tongue import preop_surface, reference_attachments
from sim.voxel import Attachments, inside_cell_centres

MM3 = 1e-9
TOP = 0.005


def grid_box(extents, levels):
    box = trimesh.creation.box(extents=extents)
    v, f = box.vertices, box.faces
    for _ in range(levels):
        v, f = trimesh.remesh.subdivide(v, f)
    return trimesh.Trimesh(v, f)


def box_attachments():
    return Attachments(
        jaw=np.array([[-0.02, -0.02, -0.005]]),
        hyoid=np.array([[0.02, 0.02, -0.005]]),
        tip=np.array([-0.02, 0.0, 0.0]),
    )


def sampled_overlap(a: trimesh.Trimesh, b: trimesh.Trimesh, h: float) -> float:
    """Volume of a intersected with b by counting grid cell centres inside both."""
    lo, hi = b.bounds
    shape = tuple(int(n) for n in np.ceil((hi - lo) / h))
    in_a = inside_cell_centres(a.vertices, a.faces, lo, h, shape)
    in_b = inside_cell_centres(b.vertices, b.faces, lo, h, shape)
    return float((in_a & in_b).sum()) * h**3


def test_box_resection_removes_the_analytic_volume_and_finds_the_wound():
    box = grid_box((0.04, 0.04, 0.01), 4)
    sel = delineate(
        box,
        np.array([[-0.01, -0.01, TOP], [0.01, -0.01, TOP], [0.01, 0.01, TOP], [-0.01, 0.01, TOP]]),
    )
    p = ResectionParams(apex_depth=0.007, halfway_scale=0.6, halfway_depth=0.003, lift=0.0005)
    vol = resection_volume(box, sel, p)
    res = resect(box, vol, 8 * MM3, box_attachments())
    a, s = 0.02, p.halfway_scale
    rim_side = a - (a - s * a) * p.lift / (p.lift + p.halfway_depth)  # walls meet the face here
    expected = p.halfway_depth / 3 * (rim_side**2 + (s * a) ** 2 + rim_side * s * a) + (
        (p.apex_depth - p.halfway_depth) / 3 * (s * a) ** 2
    )
    np.testing.assert_allclose(res.removed_volume, expected, rtol=1e-9)
    np.testing.assert_allclose(res.surface.volume, box.volume - expected, rtol=1e-9)
    assert res.surface.is_watertight and res.surface.is_winding_consistent
    # the rim is the square where the walls meet the top face; the wound lies below it
    rim = res.surface.vertices[res.wound_rim]
    np.testing.assert_allclose(rim[:, 2], TOP, atol=1e-9)
    np.testing.assert_allclose(np.abs(rim[:, :2]).max(axis=1), rim_side / 2, rtol=1e-9)
    wall = res.surface.vertices[res.wound_wall_vertices]
    assert np.all(wall[:, 2] <= TOP + 1e-12)
    assert set(res.wound_rim.tolist()) <= set(res.wound_wall_vertices.tolist())
    # consecutive rim vertices share an edge of the new surface
    edges = {tuple(sorted(e)) for e in res.surface.edges_unique.tolist()}
    loop = res.wound_rim
    assert all(
        tuple(sorted((int(i), int(j)))) in edges
        for i, j in zip(loop, np.roll(loop, -1), strict=True)
    )
    assert res.voxel_mesh.volume < box.volume
    # Pv(i) map to rim vertices, Phw(i) and Pc (inside the box) are wound vertices
    assert len(res.border_rim) == len(sel.border)
    assert set(res.border_rim.tolist()) <= set(res.wound_rim.tolist())
    np.testing.assert_allclose(
        res.surface.vertices[res.halfway_surface_vertices], vol.halfway, atol=1e-12
    )
    np.testing.assert_allclose(res.surface.vertices[res.apex_surface_vertex], vol.apex, atol=1e-12)


@pytest.fixture(scope="module")
def tongue():
    surface = preop_surface()
    index = surface_index(surface)
    sel = delineate(surface, lateral_border_chain(surface, side="right", length=0.02), index)
    return surface, sel


def test_tongue_resection_is_watertight_with_the_right_volume(tongue):
    surface, sel = tongue
    vol = resection_volume(surface, sel)
    before = surface.vertices.copy()
    rng = np.random.default_rng(3)
    lo, hi = vol.mesh().bounds
    points = rng.uniform(lo - 0.003, hi + 0.003, size=(4000, 3))
    directions = rng.normal(size=(4000, 3))
    field = MuscleField(
        points,
        directions / np.linalg.norm(directions, axis=1, keepdims=True),
        rng.integers(0, 2, 4000),
        ("GGA_R", "HG_R"),
    )
    res = resect(surface, vol, 141 * MM3, reference_attachments(), field)
    np.testing.assert_array_equal(surface.vertices, before)  # the input is untouched
    new = res.surface
    assert new.is_watertight and new.is_winding_consistent
    assert len(new.split(only_watertight=False)) == 1
    np.testing.assert_allclose(new.volume, surface.volume - res.removed_volume, rtol=1e-9)
    np.testing.assert_allclose(res.removed.volume, res.removed_volume, rtol=1e-9)
    # independent estimate of the removed volume on a 0.25 mm grid
    estimate = sampled_overlap(surface, vol.mesh(), 0.00025)
    np.testing.assert_allclose(res.removed_volume, estimate, rtol=0.01)
    assert 200 * MM3 < res.removed_volume < vol.volume
    # the wound rim lies on the original surface and on the volume's walls
    rim = new.vertices[res.wound_rim]
    _, d_surface, _ = trimesh.proximity.closest_point(surface, rim)
    _, d_volume, _ = trimesh.proximity.closest_point(vol.mesh(), rim)
    assert d_surface.max() < 1e-7 and d_volume.max() < 1e-7
    assert len(res.wound_rim) >= len(sel.border) / 2
    # muscle samples: those left are outside the volume (trimesh's ray test), the rest inside
    kept, gone = res.field, res.field_removed
    assert gone > 0 and len(kept) + gone == len(field)
    assert not vol.mesh().contains(kept.points).any()
    assert kept.bundle_names == field.bundle_names
    # no element centroid of the new FE mesh lies in the removed piece
    vm = res.voxel_mesh
    centres = vm.origin + (vm.cells + 0.5) * vm.spacing
    assert not inside(centres, res.removed.vertices, res.removed.faces).any()


def test_removed_volume_grows_with_apex_depth(tongue):
    surface, sel = tongue
    removed = []
    for depth in (0.004, 0.008, 0.012, 0.02):
        vol = resection_volume(
            surface, sel, ResectionParams(apex_depth=depth, halfway_depth=depth / 2)
        )
        removed.append(resect(surface, vol, 141 * MM3, reference_attachments()).removed_volume)
    assert np.all(np.diff(removed) > 0)


def test_volume_that_misses_the_tongue_is_refused(tongue):
    surface, sel = tongue
    vol = resection_volume(surface, sel)
    away = replace(vol, vertices=vol.vertices + np.array([0.0, 0.1, 0.0]))
    with pytest.raises(VolumeMissesSurfaceError, match="misses the tongue") as info:
        resect(surface, away, 141 * MM3, reference_attachments())
    assert info.value.code == "volume_misses_surface"


def test_volume_that_cuts_the_tongue_in_two_is_refused(tongue):
    surface, sel = tongue
    vol = resection_volume(surface, sel)
    slab = trimesh.creation.box(extents=(0.004, 0.2, 0.2))
    slab.apply_translation([0.08, 0.0, 0.08])
    cutter = replace(vol, vertices=slab.vertices, faces=slab.faces)
    with pytest.raises(SurfaceSplitError, match="into 2 pieces") as info:
        resect(surface, cutter, 141 * MM3, reference_attachments())
    assert info.value.code == "surface_split"


def test_bad_element_volume_is_a_revoxelization_error(tongue):
    surface, sel = tongue
    with pytest.raises(RevoxelizationError, match="element volume") as info:
        resect(surface, resection_volume(surface, sel), -1.0, reference_attachments())
    assert info.value.code == "revoxelization_failed"


def test_a_volume_that_leaves_the_tongue_again_or_crosses_the_midline_is_counted():
    """A blind cut opens the surface once; one whose apex passes through the far face opens
    it twice (an audit's volume tunnelled out of the tongue's other side unremarked); the
    reach past y = 0 is measured from the side of most of the removed volume."""
    from sim.resection import midline_crossing, wound_openings

    box = grid_box((0.04, 0.04, 0.01), 4)

    def cut(y0, y1, apex):
        square = [[-0.01, y0, TOP], [0.01, y0, TOP], [0.01, y1, TOP], [-0.01, y1, TOP]]
        sel = delineate(box, np.array(square))
        p = ResectionParams(apex_depth=apex, halfway_scale=0.6, halfway_depth=0.4 * apex)
        return resect(box, resection_volume(box, sel, p), 8 * MM3, box_attachments())

    blind = cut(0.004, 0.016, 0.007)
    assert wound_openings(blind) == 1 and midline_crossing(blind) == 0.0
    through = cut(0.004, 0.016, 0.016)  # the apex 6 mm below the bottom face
    assert wound_openings(through) == 2 and midline_crossing(through) == 0.0
    across = cut(-0.004, 0.016, 0.007)
    np.testing.assert_allclose(midline_crossing(across), 0.004, atol=1e-3)
    mirrored = cut(-0.016, 0.004, 0.007)  # the same cut on the left: the same reach
    np.testing.assert_allclose(midline_crossing(mirrored), midline_crossing(across), atol=1e-9)
    centred = cut(-0.008, 0.008, 0.007)  # drawn across the midline: no other half to reach
    assert wound_openings(centred) == 1 and midline_crossing(centred) == 0.0
