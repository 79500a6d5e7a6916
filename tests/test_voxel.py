"""Voxel hex meshes: element counts, embedding, fixed nodes and the inside test."""

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from sim.tongue import preop_surface, preop_voxel_mesh, reference_attachments
from sim.voxel import Attachments, VoxelMeshError, voxelize

MM3 = 1e-9


@pytest.fixture(scope="module")
def meshes():
    return {ev: preop_voxel_mesh(ev * MM3) for ev in (16, 39, 141)}


def test_element_count_scales_inversely_with_element_volume(meshes):
    v = preop_surface().volume
    for ev, vm in meshes.items():
        np.testing.assert_allclose(vm.mesh.element_count, v / (ev * MM3), rtol=0.03)
        np.testing.assert_allclose(vm.mesh.element_volumes().sum(), vm.volume, rtol=1e-12)
        np.testing.assert_allclose(vm.mesh.element_volumes(), ev * MM3, rtol=1e-9)
    assert 6000 < meshes[16].mesh.element_count < 6800


def test_nodes_shared_and_order_positive(meshes):
    m = meshes[39].mesh
    assert len(np.unique(m.hexes)) == m.node_count  # no orphan nodes
    # nodes are shared: interior nodes belong to 8 elements
    assert np.bincount(m.hexes.ravel()).max() == 8
    assert (m.element_volumes() > 0).all()


def test_embedding_weights_sum_to_one_and_reproduce_vertices(meshes):
    for vm in meshes.values():
        e = vm.surface_embedding
        np.testing.assert_allclose(e.weights.sum(axis=1), 1.0, atol=1e-12)
        np.testing.assert_allclose(
            e.positions(vm.mesh.hexes, vm.mesh.nodes), vm.surface_vertices, atol=1e-12
        )


def test_embedding_follows_an_affine_deformation(meshes):
    vm = meshes[141]
    A = np.array([[1.1, 0.05, 0.0], [0.0, 0.9, 0.1], [0.02, 0.0, 1.05]])
    b = np.array([0.001, -0.002, 0.003])
    x = vm.mesh.nodes @ A.T + b
    np.testing.assert_allclose(
        vm.surface_embedding.positions(vm.mesh.hexes, x),
        vm.surface_vertices @ A.T + b,
        atol=1e-12,
    )


def test_fixed_nodes_on_jaw_and_hyoid_and_mirror_symmetric(meshes):
    att = reference_attachments()
    for vm in meshes.values():
        nodes = vm.mesh.nodes
        assert len(vm.jaw_nodes) > 0 and len(vm.hyoid_nodes) > 0
        # every fixed node is near its attachment region, within the documented rule
        for fixed, targets in ((vm.jaw_nodes, att.jaw), (vm.hyoid_nodes, att.hyoid)):
            d, _ = cKDTree(targets).query(nodes[fixed])
            assert d.max() <= 1.8 * vm.spacing
        # the fixed nodes, the nodes and the elements are their own mirror images
        mirrored = nodes[vm.mesh.fixed] * [1, -1, 1]
        d, _ = cKDTree(nodes[vm.mesh.fixed]).query(mirrored)
        assert d.max() < 1e-12
        d, _ = cKDTree(nodes).query(nodes * [1, -1, 1])
        assert d.max() < 1e-12
        centroids = vm.mesh.centroids()
        d, _ = cKDTree(centroids).query(centroids * [1, -1, 1])
        assert d.max() < 1e-12


def test_tip_is_the_most_anterior_region(meshes):
    vm = meshes[16]
    tip = vm.tip.positions(vm.mesh.hexes, vm.mesh.nodes)[0]
    np.testing.assert_allclose(tip, reference_attachments().tip, atol=3e-3)
    assert tip[0] < vm.surface_vertices[:, 0].min() + 3e-3


def test_inside_test_on_a_sphere_converges():
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.02)
    att = Attachments(
        jaw=np.array([[0, 0, -0.02]]), hyoid=np.array([[0.02, 0, 0]]), tip=np.array([-0.02, 0, 0])
    )
    errors = []
    for ev in (64e-9, 8e-9, 1e-9):
        vm = voxelize(sphere.vertices, sphere.faces, ev, att)
        errors.append(abs(vm.volume - sphere.volume) / sphere.volume)
    assert errors[-1] < 0.01
    assert errors[-1] < errors[0]


@pytest.mark.parametrize(
    "ev, message", [(0.0, "positive"), (-1e-9, "positive"), (1e-15, "elements")]
)
def test_bad_element_volume(ev, message):
    s = preop_surface()
    with pytest.raises(VoxelMeshError, match=message):
        voxelize(s.vertices, s.faces, ev, reference_attachments())


def test_an_open_surface_is_refused():
    """A sphere with one triangle removed has no inside: the z-ray parity would fill the
    columns under the hole. It is refused instead of voxelised."""
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.02)
    att = Attachments(
        jaw=np.array([[0, 0, -0.02]]), hyoid=np.array([[0.02, 0, 0]]), tip=np.array([-0.02, 0, 0])
    )
    assert voxelize(sphere.vertices, sphere.faces, 8e-9, att).mesh.element_count > 0
    with pytest.raises(VoxelMeshError, match="not closed"):
        voxelize(sphere.vertices, sphere.faces[1:], 8e-9, att)


@pytest.mark.parametrize(
    "change, message",
    [
        (dict(nodes=np.zeros((8, 2))), "nodes must be"),
        (dict(nodes=np.full((8, 3), np.nan)), "nodes must be"),
        (dict(hexes=np.arange(6)[None]), "hexes must be"),
        (dict(hexes=np.arange(1, 9)[None]), "hexes refers to a node outside"),
        (dict(hexes=np.arange(8.0)[None]), "integer node indices"),
        (dict(fixed=np.array([-1])), "fixed refers to a node outside"),
        (dict(fixed=np.array([8])), "fixed refers to a node outside"),
    ],
)
def test_hex_mesh_refuses_bad_arrays(change, message):
    from sim.hexmesh import HEX_CORNERS, HexMesh

    cube = dict(nodes=np.asarray(HEX_CORNERS, float) * 0.01, hexes=np.arange(8)[None])
    np.testing.assert_allclose(HexMesh(**cube).element_volumes(), [1e-6])  # a 1 cm cube
    with pytest.raises(ValueError, match=message):
        HexMesh(**{**cube, **change})
