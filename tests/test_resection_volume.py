"""Resection volume: closed and outward, analytic volume on a flat face, closure line along
the long axis, parameter ranges, drags of the apex and the halfway vertices."""

import numpy as np
import pytest
import trimesh

from sim.resection import (
    PARAMETER_RANGES,
    InvalidVolumeError,
    ParameterRangeError,
    ResectionParams,
    SelectionMismatchError,
    delineate,
    dragged_apex,
    dragged_halfway,
    lateral_border_chain,
    resection_volume,
    surface_index,
)
from sim.tongue import preop_surface

TOP = 0.005


def grid_box(extents, levels):
    box = trimesh.creation.box(extents=extents)
    v, f = box.vertices, box.faces
    for _ in range(levels):
        v, f = trimesh.remesh.subdivide(v, f)
    return trimesh.Trimesh(v, f)


def rectangle(half_x, half_y):
    return np.array(
        [
            [-half_x, -half_y, TOP],
            [half_x, -half_y, TOP],
            [half_x, half_y, TOP],
            [-half_x, half_y, TOP],
        ]
    )


@pytest.fixture(scope="module")
def box():
    return grid_box((0.04, 0.04, 0.01), 5)  # 1.25 mm grid, top face at z = 5 mm


@pytest.fixture(scope="module")
def square(box):
    return delineate(box, rectangle(0.01, 0.01))


def frustum(height, a1, a2):
    """Volume of a square frustum of side lengths a1, a2."""
    return height / 3.0 * (a1**2 + a2**2 + a1 * a2)


@pytest.mark.parametrize("scale", [0.3, 0.6, 1.0, 1.3])
def test_volume_on_flat_face_is_the_analytic_frustum_plus_pyramid(box, square, scale):
    p = ResectionParams(apex_depth=0.008, halfway_scale=scale, halfway_depth=0.003, lift=0.0005)
    vol = resection_volume(box, square, p)
    mesh = vol.mesh()
    assert mesh.is_watertight and mesh.is_winding_consistent
    a = 0.02
    expected = frustum(p.lift + p.halfway_depth, a, scale * a) + (
        (p.apex_depth - p.halfway_depth) / 3.0 * (scale * a) ** 2
    )
    np.testing.assert_allclose(vol.volume, expected, rtol=1e-9)
    np.testing.assert_allclose(mesh.volume, expected, rtol=1e-9)
    np.testing.assert_allclose(vol.apex, [0, 0, TOP - p.apex_depth], atol=1e-12)
    np.testing.assert_allclose(vol.vertices[vol.apex_vertex], vol.apex)
    np.testing.assert_allclose(vol.halfway[:, 2], TOP - p.halfway_depth, atol=1e-12)
    np.testing.assert_allclose(vol.vertices[vol.ring_vertices], vol.border + [0, 0, p.lift])
    np.testing.assert_allclose(vol.border, square.border_points)


def test_default_halfway_vertices_split_the_edges_to_the_apex(box, square):
    vol = resection_volume(box, square)  # defaults: scale 1/2, halfway at half the apex depth
    np.testing.assert_allclose(vol.halfway, 0.5 * (vol.border + vol.apex), atol=1e-12)


def test_volume_grows_with_apex_depth(box, square):
    volumes = [
        resection_volume(box, square, ResectionParams(apex_depth=d, halfway_depth=0.002)).volume
        for d in (0.003, 0.005, 0.01, 0.02)
    ]
    assert np.all(np.diff(volumes) > 0)


def test_closure_line_follows_the_long_axis(box):
    sel = delineate(box, rectangle(0.0125, 0.00375))  # on grid lines
    vol = resection_volume(box, sel)
    line = vol.closure
    np.testing.assert_allclose(abs(line.direction[0]), 1.0, atol=1e-9)
    np.testing.assert_allclose(line.length, 0.025, rtol=1e-9)
    np.testing.assert_allclose(line.width, 0.0075, rtol=1e-9)
    np.testing.assert_allclose(abs(line.plane_normal[1]), 1.0, atol=1e-9)
    np.testing.assert_allclose(0.5 * (line.start + line.end), [0, 0, TOP], atol=1e-12)


@pytest.fixture(scope="module")
def tongue():
    surface = preop_surface()
    return surface, surface_index(surface)


def test_elongated_and_round_volumes_on_the_tongue(tongue):
    surface, index = tongue
    long = delineate(surface, lateral_border_chain(surface, length=0.024, width=0.008), index)
    round_ = delineate(surface, lateral_border_chain(surface, length=0.012, width=0.012), index)
    lv, rv = resection_volume(surface, long), resection_volume(surface, round_)
    assert lv.closure.length / lv.closure.width > 2.0
    assert 0.75 < rv.closure.length / rv.closure.width < 1.33
    for vol in (lv, rv):
        mesh = vol.mesh()
        assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0
        # the closure line lies across the area, in the plane orthogonal to the normal
        assert abs(vol.closure.direction @ vol.normal) < 1e-9
    # the long resection runs along the border (x, anterior-posterior)
    assert abs(lv.closure.direction[0]) > 0.9


def test_dragging_the_apex_moves_it_along_the_normal_only(box, square):
    vol = resection_volume(box, square)
    target = vol.apex + np.array([0.003, -0.002, -0.004])  # off the axis: only depth counts
    moved = resection_volume(box, square, dragged_apex(vol, target))
    np.testing.assert_allclose(moved.apex, vol.apex + [0, 0, -0.004], atol=1e-12)
    np.testing.assert_allclose(moved.halfway, vol.halfway, atol=1e-12)


def test_dragging_a_halfway_vertex_moves_only_that_vertex(box, square):
    vol = resection_volume(box, square)
    target = vol.halfway[5] + np.array([0.001, -0.002, 0.0015])
    moved = resection_volume(box, square, dragged_halfway(vol, 5, target))
    np.testing.assert_allclose(moved.halfway[5], target, atol=1e-12)
    others = np.arange(len(vol.halfway)) != 5
    np.testing.assert_allclose(moved.halfway[others], vol.halfway[others], atol=1e-12)
    again = resection_volume(box, square, dragged_halfway(moved, 5, vol.halfway[5]))
    np.testing.assert_allclose(again.halfway, vol.halfway, atol=1e-12)


@pytest.mark.parametrize(
    "params, words",
    [
        (dict(apex_depth=0.001), "apex depth"),
        (dict(apex_depth=0.05, halfway_depth=0.01), "apex depth"),
        (dict(apex_depth=float("nan")), "apex depth"),
        (dict(halfway_scale=0.0), "halfway scale"),
        (dict(halfway_scale=2.0), "halfway scale"),
        (dict(halfway_depth=0.0001), "halfway depth"),
        (dict(apex_depth=0.006, halfway_depth=0.006), "less than the apex depth"),
        (dict(lift=0.0), "lift"),
        (dict(lift=0.005), "lift"),
        (dict(halfway_offsets=np.zeros((3, 3))), "one per border vertex"),
        (dict(halfway_offsets=np.full((64, 3), 0.03)), "at most 20 mm"),
    ],
)
def test_parameters_out_of_range_are_refused(box, square, params, words):
    with pytest.raises(ParameterRangeError, match=words) as info:
        resection_volume(box, square, ResectionParams(**params))
    assert info.value.code == "parameter_out_of_range"


def test_ranges_contain_the_defaults():
    p = ResectionParams()
    for name in ("apex_depth", "halfway_scale", "halfway_depth", "lift"):
        lo, hi = PARAMETER_RANGES[name]
        assert lo <= getattr(p, name) <= hi


def test_folding_drag_is_an_invalid_volume(box, square):
    vol = resection_volume(box, square)
    up = vol.halfway[0] + 0.01 * vol.normal  # above the top of the volume
    with pytest.raises(InvalidVolumeError, match="folds onto itself") as info:
        resection_volume(box, square, dragged_halfway(vol, 0, up))
    assert info.value.code == "invalid_volume"


def test_selection_from_another_surface_is_refused(square):
    other = trimesh.creation.icosphere(subdivisions=2, radius=0.02)
    with pytest.raises(SelectionMismatchError):
        resection_volume(other, square)


def test_fold_check_broad_phase_finds_the_same_crossings(box, square, monkeypatch):
    import sim.resection.volume as volume_module

    vol = resection_volume(box, square)
    params = dragged_halfway(vol, 0, vol.halfway[0] + 0.01 * vol.normal)
    counts = []
    for limit in (10**12, 0):  # brute force everywhere, then the k-d tree broad phase
        monkeypatch.setattr(volume_module, "_BRUTE_FORCE_PAIRS", limit)
        with pytest.raises(InvalidVolumeError) as info:
            resection_volume(box, square, params)
        counts.append(int(str(info.value).split("(")[1].split()[0]))
    assert counts[0] == counts[1] > 0
    resection_volume(box, square)  # and the unfolded volume passes with the k-d tree


def test_depths_on_a_curved_area_are_measured_from_its_deepest_point():
    radius, polar = 0.02, np.radians(40)
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=radius)
    t = np.linspace(0.0, 2.0 * np.pi, 24, endpoint=False)
    circle = radius * np.stack(
        [np.sin(polar) * np.cos(t), np.sin(polar) * np.sin(t), np.full(24, np.cos(polar))], 1
    )
    sel = delineate(sphere, circle)
    p = ResectionParams(apex_depth=0.006, halfway_depth=0.001, halfway_scale=1.0)
    vol = resection_volume(sphere, sel, p)  # a shallow halfway plane: still a valid solid
    deepest = sphere.vertices[np.unique(sphere.faces[sel.faces])][:, 2].min()
    np.testing.assert_allclose(vol.base, [0, 0, deepest], atol=1e-12)
    np.testing.assert_allclose(vol.apex, [0, 0, deepest - p.apex_depth], atol=1e-12)
    np.testing.assert_allclose(vol.halfway[:, 2], deepest - p.halfway_depth, atol=1e-12)
    assert deepest < radius * np.cos(polar) + 1e-12  # the convex cap's deepest points: its rim
    mesh = vol.mesh()
    assert mesh.is_watertight and mesh.volume > 0
