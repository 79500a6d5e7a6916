"""Muscle field from the reference fibres, and element muscles resampled from it."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from sim.hexmesh import HexMesh
from sim.muscle_field import MuscleField
from sim.muscles.elements import element_muscles
from sim.muscles.field import DEFAULT_SPACING, idw_directions, locate_in_hexes
from sim.muscles.model import builtin_field
from sim.reference import load_reference
from sim.tongue import preop_voxel_mesh, reference_hexmesh

MM3 = 1e-9


@pytest.fixture(scope="module")
def field():
    return builtin_field()


def test_locate_in_hexes_matches_a_sheared_brick():
    # two sheared unit cubes side by side: the map is affine, containment is analytic
    A = np.array([[1.0, 0.3, 0.0], [0.0, 1.0, 0.2], [0.1, 0.0, 1.0]])
    cube = np.array(
        [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]],
        float,
    )
    nodes = np.concatenate([cube, cube + [1, 0, 0]]) @ A.T
    hexes = np.array([np.arange(8), np.arange(8, 16)])
    rng = np.random.default_rng(1)
    local = rng.uniform(-0.2, 2.2, size=(400, 3)) * [1, 0.5, 0.5]
    pts = local @ A.T
    p, e = locate_in_hexes(pts, nodes, hexes)
    inside = np.all((local >= 0) & (local <= [2, 1, 1]), axis=1)
    assert set(p.tolist()) == set(np.flatnonzero(inside).tolist())
    np.testing.assert_array_equal(e, (local[p, 0] > 1).astype(int))


def test_idw_of_one_straight_fibre_is_its_direction():
    a = np.array([[0.0, 0, 0], [1, 1, 0], [2, 2, 0]])
    b = np.array([[1.0, 1, 0], [2, 2, 0], [3, 3, 0]])
    pts = np.random.default_rng(2).normal(size=(50, 3))
    d = idw_directions(pts, a, b)
    np.testing.assert_allclose(np.abs(d @ np.array([1, 1, 0]) / np.sqrt(2)), 1.0, atol=1e-12)


def test_idw_is_sign_invariant_and_exact_on_a_segment():
    a = np.array([[0.0, 0, 0], [0, 0, 1]])
    b = np.array([[1.0, 0, 0], [0, 0, 2]])  # x-fibre near z = 0, z-fibre above
    on_x = idw_directions(np.array([[0.5, 0, 0]]), a, b)
    np.testing.assert_allclose(np.abs(on_x[0]), [1, 0, 0], atol=1e-6)
    d1 = idw_directions(np.array([[0.3, 0.0, 0.0]]), a, b)
    d2 = idw_directions(np.array([[0.3, 0.0, 0.0]]), b, a)  # reversed segments
    np.testing.assert_allclose(np.abs(d1 @ d2.T), 1.0, atol=1e-12)


def test_field_covers_every_bundle_and_is_mirror_symmetric(field):
    ref = load_reference()
    names = field.bundle_names
    assert names == tuple(m.name for m in ref.muscles)
    np.testing.assert_allclose(np.linalg.norm(field.directions, axis=1), 1.0, atol=1e-12)
    for left in (n for n in names if n.endswith("_L")):
        i, j = names.index(left), names.index(left[:-2] + "_R")
        P, Q = field.points[field.bundle == i], field.points[field.bundle == j]
        assert (P[:, 1] < 0.5 * DEFAULT_SPACING).mean() > 0.9
        assert abs(len(P) - len(Q)) <= 0.05 * len(P)  # the reference is nearly symmetric
        d, k = cKDTree(Q * [1, -1, 1]).query(P)
        assert np.median(d) < 1e-9  # the lattice is mirror symmetric
        dots = np.abs(
            np.einsum(
                "pd,pd->p",
                field.directions[field.bundle == i],
                field.directions[field.bundle == j][k] * [1, -1, 1],
            )
        )
        assert np.median(dots[d < 1e-9]) > 0.9999


def test_field_samples_lie_in_or_next_to_their_bundle_elements(field):
    ref = load_reference()
    nodes = ref.nodes[: ref.tissue_node_count]
    for b, m in enumerate(ref.muscles):
        pts = field.points[field.bundle == b]
        p, _ = locate_in_hexes(pts, nodes, ref.hexes[m.elements])
        # most samples are inside the bundle's own elements, the rest in the surface skin
        assert len(np.unique(p)) / len(pts) > 0.6, m.name


def test_field_direction_follows_the_fibres(field):
    ref = load_reference()
    for b, m in enumerate(ref.muscles):
        seg = m.segments
        a, c = ref.nodes[seg[:, 0]], ref.nodes[seg[:, 1]]
        mid = 0.5 * (a + c)
        e = (c - a) / np.linalg.norm(c - a, axis=1, keepdims=True)
        pts, dirs = field.points[field.bundle == b], field.directions[field.bundle == b]
        d, k = cKDTree(pts).query(mid)
        close = d < DEFAULT_SPACING
        cos = np.abs(np.einsum("sd,sd->s", dirs[k[close]], e[close]))
        assert np.median(cos) > 0.95, m.name


def test_element_muscles_take_the_nearest_sample(field):
    vm = preop_voxel_mesh(141 * MM3)
    em = element_muscles(vm, field)
    assert len(np.unique(em.element)) > 0.9 * vm.mesh.element_count
    c = vm.mesh.centroids()[em.element]
    tree = cKDTree(field.points)
    d, k = tree.query(c)
    assert np.all(d <= vm.spacing)
    # every entry's bundle has a sample at the nearest sample position
    for i in range(0, len(em), 37):
        near = tree.query_ball_point(field.points[k[i]], r=1e-9)
        hits = [s for s in near if field.bundle[s] == em.bundle[i]]
        assert hits
        np.testing.assert_allclose(em.direction[i], field.directions[hits[0]])
    # one entry per (element, bundle)
    key = em.element * 100 + em.bundle
    assert len(np.unique(key)) == len(key)


def test_no_muscle_where_the_field_has_no_samples(field):
    vm = preop_voxel_mesh(141 * MM3)
    centre = np.median(field.points, axis=0)
    keep = np.linalg.norm(field.points - centre, axis=1) > 0.012
    em = element_muscles(vm, field.select(keep))
    c = vm.mesh.centroids()
    hollow = np.flatnonzero(np.linalg.norm(c - centre, axis=1) < 0.012 - vm.spacing)
    assert hollow.size > 5
    assert not np.isin(hollow, em.element).any()
    full = element_muscles(vm, field)
    assert np.isin(hollow, full.element).all()


def test_element_muscles_on_a_general_hex_mesh(field):
    mesh = reference_hexmesh()
    em = element_muscles(mesh, field)
    assert isinstance(mesh, HexMesh) and len(em) > mesh.element_count // 2
    with pytest.raises(TypeError, match="VoxelMesh or HexMesh"):
        element_muscles(np.zeros((3, 3)), field)
    with pytest.raises(ValueError, match="cutoff"):
        element_muscles(mesh, field, cutoff=-1.0)
    empty = MuscleField(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, int), field.bundle_names)
    assert len(element_muscles(mesh, empty)) == 0
