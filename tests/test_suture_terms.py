"""Suture force terms: targets on the virtual plane, point forces, wall contact and knots
(forces, exact tangents by finite differences, balance)."""

import numpy as np
import pytest

from sim.hexmesh import EmbeddedPoints, trilinear_weights
from sim.suture.collision import WallContact, face_samples, sample_combinations
from sim.suture.embedded import NodeCombination, differences, embedded_points
from sim.suture.forces import PointForces
from sim.suture.knots import Knots, closest_pairs
from sim.suture.targets import WoundError, ring_targets, suture_plane

MM = 1e-3


def _grid(n=3, h=2 * MM):
    """A small block of n^3 hexes: (nodes (N, 3), hexes (E, 8))."""
    ijk = np.indices((n + 1,) * 3).reshape(3, -1).T
    nodes = ijk * h
    index = lambda i, j, k: (i * (n + 1) + j) * (n + 1) + k  # noqa: E731
    corners = [
        (0, 0, 0),
        (1, 0, 0),
        (1, 1, 0),
        (0, 1, 0),
        (0, 0, 1),
        (1, 0, 1),
        (1, 1, 1),
        (0, 1, 1),
    ]
    hexes = [
        [index(i + a, j + b, k + c) for a, b, c in corners]
        for i in range(n)
        for j in range(n)
        for k in range(n)
    ]
    return nodes.astype(float), np.array(hexes)


def _embedded(rng, hexes, count):
    element = rng.integers(0, len(hexes), count)
    return EmbeddedPoints(element, trilinear_weights(rng.random((count, 3))))


def _fd_check(term, x, rng, step=1e-8):
    f, dfdx = term.forces(x)
    dx = rng.standard_normal(x.shape) * step
    fp, _ = term.forces(x + dx)
    fm, _ = term.forces(x - dx)
    df = (fp - fm) / 2
    np.testing.assert_allclose(
        dfdx @ dx.ravel(), df.ravel(), rtol=1e-5, atol=1e-6 * np.abs(df).max()
    )
    return f, dfdx


def test_point_forces_law_and_tangent():
    rng = np.random.default_rng(0)
    nodes, hexes = _grid()
    pts = embedded_points(_embedded(rng, hexes, 5), hexes)
    q = pts.values(nodes)
    d = np.array([1e-4, 0.1, 1.0, 3.0, 30.0]) * MM
    u = rng.standard_normal((5, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    term = PointForces(pts, q + d[:, None] * u, magnitude=0.2, decay=1 * MM, node_count=len(nodes))
    _, fvec = term.point_forces(nodes)
    np.testing.assert_allclose(np.linalg.norm(fvec, axis=1), 0.2 * (1 - np.exp(-d / MM)), rtol=1e-9)
    np.testing.assert_allclose(np.einsum("pd,pd->p", fvec, u), np.linalg.norm(fvec, axis=1))
    f, dfdx = _fd_check(term, nodes, rng)
    # nodal forces carry the total point force; the tangent is symmetric
    np.testing.assert_allclose(f.sum(axis=0), fvec.sum(axis=0), rtol=1e-12)
    np.testing.assert_allclose((dfdx - dfdx.T).toarray(), 0, atol=1e-12 * abs(dfdx).max())
    with pytest.raises(ValueError, match="decay"):
        PointForces(pts, q, magnitude=1.0, decay=0.0, node_count=len(nodes))


def test_knots_are_balanced_linear_springs():
    rng = np.random.default_rng(1)
    nodes, hexes = _grid()
    a = embedded_points(_embedded(rng, hexes, 4), hexes)
    b = embedded_points(_embedded(rng, hexes, 4), hexes)
    knots = Knots(a, b, stiffness=50.0, node_count=len(nodes))
    x = nodes + rng.standard_normal(nodes.shape) * 0.1 * MM
    f, dfdx = _fd_check(knots, x, rng)
    np.testing.assert_allclose(f.sum(axis=0), 0, atol=1e-14)
    energy = 0.5 * 50.0 * np.sum(knots.lengths(x) ** 2)
    np.testing.assert_allclose(-0.5 * x.ravel() @ (dfdx @ x.ravel()), energy, rtol=1e-9)
    pairs = closest_pairs(np.array([[0, 0, 0], [1, 0, 0.0]]), np.array([[0, 0.1, 0], [5, 0, 0.0]]))
    np.testing.assert_array_equal(pairs, [[0, 0], [1, 0], [1, 1]])


def _facing_plates(gap):
    """Two square plates of 5 x 5 vertices facing each other across z, every vertex its own
    node and its own contact sample; returns the contact term and the positions."""
    g = np.stack(np.meshgrid(np.arange(5), np.arange(5), indexing="ij"), -1).reshape(-1, 2) * MM
    lower = np.column_stack([g, np.zeros(25)])
    upper = np.column_stack([g, np.full(25, gap)])
    quads = np.array(
        [
            [i * 5 + j, (i + 1) * 5 + j, (i + 1) * 5 + j + 1, i * 5 + j + 1]
            for i in range(4)
            for j in range(4)
        ]
    )
    tri_lower = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])  # normal +z
    faces = np.concatenate([tri_lower, tri_lower[:, ::-1] + 25])  # upper normal -z
    x = np.concatenate([lower, upper])
    ident = NodeCombination(np.arange(50)[:, None], np.ones((50, 1)))
    face_of = np.array([np.flatnonzero((faces == v).any(axis=1))[0] for v in range(50)])
    bary = (faces[face_of] == np.arange(50)[:, None]).astype(float)
    samples = sample_combinations(ident, faces, face_of, bary)
    side = np.where(np.arange(50) < 25, -1, 1)
    term = WallContact(
        ident,
        faces,
        samples,
        face_of,
        side,
        stiffness=100.0,
        thickness=0.1 * MM,
        softness=1e-4 * MM,
        reach=3 * MM,
        node_count=50,
    )
    return term, x


def test_wall_contact_pushes_walls_apart_and_balances():
    term, x = _facing_plates(gap=1 * MM)
    f, _ = term.forces(x)
    np.testing.assert_allclose(f, 0)  # apart: no contact
    term, x = _facing_plates(gap=-0.2 * MM)  # interpenetrating by 0.2 mm
    _, phi, chi, _ = term.gaps(x)
    np.testing.assert_allclose(phi, -0.2 * MM, rtol=1e-12)
    f, dfdx = term.forces(x)
    np.testing.assert_allclose(f.sum(axis=0), 0, atol=1e-14)
    # each plate is pushed back to its own side: the lower down, the upper up, each sample by
    # k chi (t - phi) itself plus the same total as reaction from the other plate's samples
    push = 100.0 * chi * (0.1 * MM + 0.2 * MM)
    np.testing.assert_allclose(f[:25, 2].sum(), -push[:25].sum() - push[25:].sum(), rtol=1e-12)
    assert (f[:25, 2] < 0).all() and (f[25:, 2] > 0).all()
    np.testing.assert_allclose(f[:, :2], 0, atol=1e-15)
    # the tangent predicts the change under a rigid shift of one plate along the normal: exactly
    # for each plate's total, and per vertex up to the lagged redistribution of the reactions
    dx = np.zeros_like(x)
    dx[25:, 2] = 1e-6 * MM
    f2, _ = term.forces(x + dx)
    predicted = (dfdx @ dx.ravel()).reshape(-1, 3)
    np.testing.assert_allclose((f2 - f)[:25].sum(0), predicted[:25].sum(0), rtol=1e-6, atol=1e-15)
    np.testing.assert_allclose(f2 - f, predicted, rtol=5e-3, atol=1e-15)
    # symmetric tangent (the energy's Hessian with lagged weights)
    np.testing.assert_allclose((dfdx - dfdx.T).toarray(), 0, atol=1e-12)


def test_wall_contact_is_continuous_as_walls_slide():
    term, x = _facing_plates(gap=-0.2 * MM)
    totals = []
    for shift in np.linspace(0, 1 * MM, 41):
        y = x.copy()
        y[25:, 0] += shift
        f, _ = term.forces(y)
        totals.append(np.abs(f[:25, 2]).sum())
    jumps = np.abs(np.diff(totals))
    assert jumps.max() < 0.1 * max(totals)


def test_ring_targets_meet_on_the_plane():
    t = np.linspace(0, 2 * np.pi, 30, endpoint=False)
    # an asymmetric ring: side y > 0 bulges further than y < 0
    ring = np.stack([10 * np.cos(t), np.where(t < np.pi, 4, 2) * np.sin(t), 0.5 * np.cos(t)], 1)
    ring = ring * MM
    plane = suture_plane(np.array([[-10, 0, 0], [10, 0, 0]]) * MM, np.array([0, 0, 1.0]))
    rt = ring_targets(ring, plane)
    c = plane.coordinates(rt.targets)
    np.testing.assert_allclose(c[:, 2], 0, atol=1e-15)  # on the plane
    assert set(rt.side[rt.side != 0]) == {-1, 1} and (rt.side == 0).sum() == 2
    np.testing.assert_array_equal(rt.side[rt.side != 0], -np.sign(ring[rt.side != 0, 1]))
    # both sides share targets at the same arc fraction (interpolated), along-line coordinate is
    # the arc fraction mapped onto the closure segment
    a = rt.side == 1
    b = rt.side == -1
    np.testing.assert_allclose(c[:, 0], -10 * MM + 20 * MM * rt.s, rtol=1e-12, atol=1e-15)
    interp_b = np.interp(rt.s[a], np.sort(rt.s[b]), c[b, 1][np.argsort(rt.s[b])])
    np.testing.assert_allclose(c[a, 1], interp_b, atol=0.05 * MM)
    with pytest.raises(WoundError, match="zero length"):
        suture_plane(np.zeros((2, 3)), np.array([0, 0, 1.0]))


def test_differences_reproduce_point_differences():
    rng = np.random.default_rng(2)
    nodes, hexes = _grid()
    ea, eb = _embedded(rng, hexes, 3), _embedded(rng, hexes, 3)
    d = differences(embedded_points(ea, hexes), embedded_points(eb, hexes))
    np.testing.assert_allclose(
        d.values(nodes), ea.positions(hexes, nodes) - eb.positions(hexes, nodes)
    )


def test_face_samples_cover_faces_at_spacing():
    v = np.array([[0, 0, 0], [4, 0, 0], [0, 3, 0.0]]) * MM
    f = np.array([[0, 1, 2]])
    face, bary = face_samples(v, f, np.array([0]), spacing=1 * MM)
    np.testing.assert_allclose(bary.sum(axis=1), 1)
    pts = bary @ v
    # 3 vertices, 3 + 2 + 4 points on the 4, 3 and 5 mm edges, 6 inside (5 divisions)
    assert len(face) == 18
    assert len(np.unique(np.round(pts / MM, 9), axis=0)) == 18
    # every point of the triangle is within one spacing of a sample
    r = np.random.default_rng(3).random((200, 2))
    r = np.where(r.sum(1, keepdims=True) > 1, 1 - r, r)
    probe = v[0] + r[:, :1] * (v[1] - v[0]) + r[:, 1:] * (v[2] - v[0])
    d = np.linalg.norm(probe[:, None] - pts[None], axis=2).min(axis=1)
    assert d.max() < 1 * MM


def test_a_large_wound_is_sampled_no_finer_than_the_cap_allows(monkeypatch):
    import sim.suture.stream as stream

    v = np.array([[0, 0, 0], [40, 0, 0], [0, 30, 0.0]]) * MM
    f = np.array([[0, 1, 2]])
    ids = np.array([0])
    full = face_samples(v, f, ids, 1 * MM)
    # under the cap: exactly the samples at the given spacing
    spacing, face, bary = stream.contact_sampling(v, f, ids, 1 * MM)
    assert spacing == 1 * MM
    np.testing.assert_array_equal(face, full[0])
    np.testing.assert_allclose(bary, full[1])
    # over it: a wider spacing, no more samples than the cap, still covering the face
    monkeypatch.setattr(stream, "MAX_CONTACT_SAMPLES", 60)
    spacing, face, bary = stream.contact_sampling(v, f, ids, 1 * MM)
    assert spacing > 1 * MM and len(face) <= 60 < len(full[0])
    pts = bary @ v
    r = np.random.default_rng(4).random((300, 2))
    r = np.where(r.sum(1, keepdims=True) > 1, 1 - r, r)
    probe = v[0] + r[:, :1] * (v[1] - v[0]) + r[:, 1:] * (v[2] - v[0])
    assert np.linalg.norm(probe[:, None] - pts[None], axis=2).min(axis=1).max() < spacing
    # a wound of many small faces: their vertices are samples at any spacing, so the spacing
    # (and with it each sample's stiffness) is not widened in vain
    g = np.stack(np.meshgrid(np.arange(9.0), np.arange(9.0), indexing="ij"), -1).reshape(-1, 2)
    grid = np.column_stack([g, np.zeros(len(g))]) * MM
    i = (np.arange(8)[:, None] * 9 + np.arange(8)[None, :]).ravel()
    tris = np.concatenate([np.stack([i, i + 9, i + 1], 1), np.stack([i + 1, i + 9, i + 10], 1)])
    monkeypatch.setattr(stream, "MAX_CONTACT_SAMPLES", 40)
    spacing, face, _ = stream.contact_sampling(grid, tris, np.arange(len(tris)), 1.5 * MM)
    assert len(face) == 81 and spacing == 1.5 * MM


def test_force_alone_equals_the_force_of_forces():
    """``force(x)``, which residual evaluations use, is the first item of ``forces(x)``."""
    from sim.fem.loads import ScaledForce, term_force

    rng = np.random.default_rng(5)
    nodes, hexes = _grid()
    x = nodes + rng.standard_normal(nodes.shape) * 0.1 * MM
    pts = embedded_points(_embedded(rng, hexes, 6), hexes)
    pull = PointForces(pts, pts.values(nodes) + 1 * MM, 0.2, 1 * MM, len(nodes))
    a = embedded_points(_embedded(rng, hexes, 4), hexes)
    b = embedded_points(_embedded(rng, hexes, 4), hexes)
    knots = Knots(a, b, stiffness=50.0, node_count=len(nodes))
    contact, y = _facing_plates(gap=-0.2 * MM)
    y = y + rng.standard_normal(y.shape) * 0.02 * MM
    for term, at in ((pull, x), (knots, x), (ScaledForce(knots, 0.3), x), (contact, y)):
        f, _ = term.forces(at)
        assert np.abs(f).max() > 0
        np.testing.assert_allclose(term.force(at), f, rtol=1e-12, atol=1e-15 * np.abs(f).max())
        np.testing.assert_allclose(term_force(term, at), f, rtol=1e-12, atol=1e-15)
    far, z = _facing_plates(gap=1 * MM)  # no contact: zero force, no tangent needed
    np.testing.assert_array_equal(far.force(z), np.zeros((50, 3)))
