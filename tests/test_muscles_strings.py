"""String muscles: ArtiSynth's force distribution, forces, tangents, embedding."""

import numpy as np
import pytest

from sim.muscles.calibration import calibrated_sigma_max, field_bundle_volumes
from sim.muscles.field import DEFAULT_SPACING
from sim.muscles.model import builtin_field, reference_model, voxel_model
from sim.muscles.strings import (
    bind_strings,
    reference_string_muscles,
    segment_volumes,
)
from sim.reference import hex_volumes, load_reference

MM3 = 1e-9


@pytest.fixture(scope="module")
def strings():
    return reference_string_muscles(load_reference())


def test_fascicle_maxima_add_up_to_the_bundle_force(strings):
    ref = load_reference()
    np.testing.assert_allclose(
        strings.fascicle_force_sum(), [m.max_force for m in ref.muscles], rtol=1e-12
    )
    # paired groups split the group force equally
    np.testing.assert_allclose(ref.muscle("GGP_L").max_force, 37.0 / 2)


def test_segment_force_is_proportional_to_bordering_volume(strings):
    ref = load_reference()
    vol = hex_volumes(ref.nodes, ref.hexes)
    for b, m in enumerate(ref.muscles):
        v = segment_volumes(ref, m)
        f = strings.max_force[strings.bundle == b]
        np.testing.assert_allclose(f / v, (f / v)[0], rtol=1e-12)
        assert v.min() > 0 and v.max() <= vol[m.elements].sum()
    # by hand for the first segment of GGP_L: bundle elements holding both end nodes
    m = ref.muscle("GGP_L")
    a, c = m.segments[0]
    both = [e for e in m.elements if a in ref.hexes[e] and c in ref.hexes[e]]
    np.testing.assert_allclose(segment_volumes(ref, m)[0], vol[both].sum())


def test_string_forces_are_internal_except_at_fixed_points(strings):
    ref = reference_model()
    x = ref.mesh.nodes
    for b in range(len(strings.bundle_names)):
        u = np.zeros(len(strings.bundle_names))
        u[b] = 0.7
        f, _ = ref.strings.with_excitation(u).forces(x)
        name = strings.bundle_names[b]
        if name.startswith("STY"):
            # the net force on the tongue is the pull of the last segments towards the styloid
            sty = load_reference().styloid_nodes["left" if name.endswith("_L") else "right"]
            on = (strings.bundle == b) & (strings.segments[:, 1] == sty)
            seg = strings.segments[on]
            d = strings.points[seg[:, 1]] - strings.points[seg[:, 0]]
            pull = 0.7 * strings.max_force[on, None] * d / np.linalg.norm(d, axis=1)[:, None]
            np.testing.assert_allclose(f.sum(axis=0), pull.sum(axis=0), atol=1e-12)
        else:
            np.testing.assert_allclose(f.sum(axis=0), 0.0, atol=1e-12)
            # and no net moment either
            np.testing.assert_allclose(np.cross(x, f).sum(axis=0), 0.0, atol=1e-13)


def test_segment_force_is_length_independent(strings):
    ref = reference_model()
    u = np.zeros(len(strings.bundle_names))
    u[strings.bundle_names.index("HG_L")] = 1.0
    forces = ref.strings.with_excitation(u)
    f0, _ = forces.forces(ref.mesh.nodes)
    f1, _ = forces.forces(1.3 * ref.mesh.nodes)  # every segment 30 % longer, same directions
    np.testing.assert_allclose(f1, f0, atol=1e-12)


@pytest.mark.parametrize("kind", ["reference", "voxel"])
def test_string_force_derivative_matches_finite_differences(kind):
    model = reference_model() if kind == "reference" else voxel_model(141 * MM3)
    u = np.full(len(model.bundle_names), 0.6)
    forces = model.strings.with_excitation(u)
    rng = np.random.default_rng(3)
    x = model.mesh.nodes + rng.normal(scale=2e-4, size=model.mesh.nodes.shape)
    f, dfdx = forces.forces(x)
    dx = rng.normal(scale=1e-7, size=x.shape)
    fp, _ = forces.forces(x + dx)
    fm, _ = forces.forces(x - dx)
    tol = 1e-6 * np.abs(fp - fm).max()
    np.testing.assert_allclose(dfdx @ dx.ravel(), (fp - fm).ravel() / 2, atol=tol)
    np.testing.assert_allclose((dfdx - dfdx.T).toarray(), 0.0, atol=1e-9)  # conservative
    # the force alone, as residual evaluations take it, is the same force
    np.testing.assert_allclose(forces.force(x), f, rtol=1e-12, atol=1e-15 * np.abs(f).max())


def test_voxel_styloglossus_points_follow_the_voxel_mesh():
    model = voxel_model(141 * MM3)
    bs = model.strings
    sty = [model.bundle_names.index(n) for n in ("STY_L", "STY_R")]
    assert set(np.unique(bs.strings.bundle)) == set(sty)
    # at rest the embedded points sit at the reference fibre nodes (affine embedding); a node
    # outside the voxel mesh is attached to the nearest point of its nearest element
    rest = bs.positions(model.mesh.nodes)
    assert bs.weights.min() >= 0.0
    moved_in = np.linalg.norm(rest - bs.strings.points, axis=1)
    inside = moved_in < 1e-12
    assert inside.sum() > 0.6 * len(inside)
    assert moved_in.max() < model.voxel.spacing * np.sqrt(3)
    # the moved points lie on an element (re-embedding needs no extrapolation)
    assert model.voxel.embed(rest[~bs.strings.fixed]).weights.min() > -1e-9
    # a rigid translation moves the tissue points and leaves the styloid points
    moved = bs.positions(model.mesh.nodes + [0.001, 0, 0])
    fixed = bs.strings.fixed
    shift = moved[~fixed] - rest[~fixed]
    np.testing.assert_allclose(shift, np.broadcast_to([0.001, 0, 0], shift.shape), atol=1e-12)
    np.testing.assert_allclose(moved[fixed], bs.strings.points[fixed], atol=0)
    np.testing.assert_allclose(rest[fixed], bs.strings.points[fixed], atol=0)
    with pytest.raises(ValueError, match="embedding has"):
        bind_strings(
            bs.strings,
            embedding=model.voxel.embed(np.zeros((2, 3))),
            hexes=model.mesh.hexes,
            node_count=model.mesh.node_count,
        )


def test_calibrated_stress_does_equal_work(strings):
    field = builtin_field()
    vol = field_bundle_volumes(field, DEFAULT_SPACING)
    sig = calibrated_sigma_max(strings, vol)
    np.testing.assert_allclose(sig * vol, strings.work_capacity(), rtol=1e-12)
    ref = load_reference()
    # the field volume of each bundle is close to its reference element volume
    rv = np.array([hex_volumes(ref.nodes, ref.hexes)[m.elements].sum() for m in ref.muscles])
    assert np.all(vol > 0.8 * rv) and np.all(vol < 1.8 * rv)
    # stresses of the order of Blemker's 1e5..3e5 Pa
    keep = [i for i, n in enumerate(strings.bundle_names) if not n.startswith("STY")]
    assert 1e4 < sig[keep].min() and sig[keep].max() < 1e6
    with pytest.raises(ValueError, match="bundle_volumes"):
        calibrated_sigma_max(strings, vol[:3])
