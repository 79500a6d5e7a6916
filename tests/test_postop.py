"""The built-in tongue after a ~2 cm right lateral-border resection, sutured and remodelled
(coarse 141 mm^3 elements to stay fast): walls closed, surface valid, volume balance, no
muscle where tissue was removed, fibrosis growing with its extent (paper, Figures 6 and 9)."""

import numpy as np
import pytest
import trimesh

from sim.muscles.model import builtin_field
from sim.postop import build_postop
from sim.resection import delineate, lateral_border_chain, resect, resection_volume
from sim.resection.winding import inside
from sim.suture import SutureParams, SutureResult, suture
from sim.tongue import preop_surface, reference_attachments

MM = 1e-3
MM3 = 1e-9


@pytest.fixture(scope="module")
def case():
    surface = preop_surface()
    volume = resection_volume(surface, delineate(surface, lateral_border_chain(surface)))
    resection = resect(surface, volume, 141 * MM3, reference_attachments(), builtin_field())
    result = None
    for item in suture(resection, SutureParams(pull_steps=5)):
        if isinstance(item, SutureResult):
            result = item
    return resection, result


def test_sutured_tongue_is_closed_and_valid(case):
    resection, result = case
    assert result.max_gap_m < 0.5 * MM
    assert result.self_intersections == 0
    mesh = trimesh.Trimesh(result.vertices, result.faces, process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent
    expected = resection.original_volume - resection.removed_volume
    np.testing.assert_allclose(result.volume, expected, rtol=0.05)


def test_no_muscle_from_the_resected_region(case):
    resection, result = case
    volume = resection.volume
    # the field that was sutured has no sample inside the resection volume, and the suture
    # only moves samples (it neither adds nor drops any)
    assert not inside(resection.field.points, volume.vertices, volume.faces).any()
    assert len(result.field) == len(resection.field)
    np.testing.assert_array_equal(result.field.bundle, resection.field.bundle)


def test_postop_model_and_fibrosis(case):
    resection, result = case
    models = [build_postop(result, 141 * MM3, e * MM, 6.0) for e in (0.0, 7.0, 14.0)]
    counts = [m.fibrosis_count for m in models]
    assert counts[0] == 0 < counts[1] < counts[2]
    m = models[1]
    np.testing.assert_allclose(m.voxel.volume, result.volume, rtol=0.05)
    assert len(m.tongue.fibres) > 0 and len(m.voxel.jaw_nodes) > 0
    assert np.all(m.scar_distance[m.fibrosis] <= 7 * MM)
    np.testing.assert_allclose(m.fibrosis_scale()[m.fibrosis], 6.0)
    # stiffness x 1 is no scar: nothing flagged (the UI painted 13 elements grey "fibrotic")
    unscarred = build_postop(result, 141 * MM3, 14 * MM, 1.0)
    assert unscarred.fibrosis_count == 0
    np.testing.assert_array_equal(unscarred.fibrosis_scale(), 1.0)


def test_a_post_op_model_of_the_untouched_rest_shape_is_the_pre_op_model():
    """The post-op path (re-voxelize a surface, carry the muscle field) applied to the pre-op
    tongue's own rest shape, nothing removed, gives the pre-op model: same mesh, same
    muscles, the same tip travel under one excitation (the null surgery of
    benchmarks/null_surgery.py; its settled-shape variant is what counts gravity twice)."""
    from types import SimpleNamespace

    from sim.maneuvers import ActivationPattern, rest_tip, tip_travel
    from sim.muscles.model import builtin_sigma_max, voxel_model_from
    from sim.suture.embedded import embedded_points
    from sim.tongue import preop_voxel_mesh

    volume = 141e-9
    vm = preop_voxel_mesh(volume)
    preop = voxel_model_from(vm, builtin_field(), builtin_sigma_max())
    shape = embedded_points(vm.surface_embedding, vm.mesh.hexes).values(vm.mesh.nodes)
    plan = SimpleNamespace(
        vertices=shape,
        faces=np.asarray(preop_surface().faces),
        field=builtin_field(),
        scar_points=np.zeros((1, 3)),
    )
    again = build_postop(plan, volume, 0.0, 1.0).tongue
    np.testing.assert_array_equal(again.mesh.hexes, preop.mesh.hexes)
    np.testing.assert_allclose(again.mesh.nodes, preop.mesh.nodes, atol=1e-12)
    np.testing.assert_array_equal(again.mesh.fixed, preop.mesh.fixed)
    z, up = np.zeros(3), np.array([0.0, 0.0, 8e-3])
    pattern = ActivationPattern("up", {"GGA": 0.2, "TRANS": 0.2}, z, up, z, 0.0, "reached", 0, 0.0)
    a, _ = tip_travel(preop, pattern, "preop", None, rest_tip(preop))
    b, _ = tip_travel(again, pattern, "again", None, rest_tip(again))
    assert a.straight_line > 1e-3
    np.testing.assert_allclose(
        [b.distance, b.straight_line], [a.distance, a.straight_line], rtol=1e-9, atol=1e-12
    )
