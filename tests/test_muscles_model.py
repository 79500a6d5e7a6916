"""The two tongue models: excitation names and values, stiffening, muscle layout."""

import numpy as np
import pytest

from sim.muscles.model import (
    ExcitationError,
    excitation_vector,
    muscle_names,
    reference_model,
    tongue_model,
    voxel_model,
)
from sim.reference import GROUPS, load_reference

MM3 = 1e-9


@pytest.fixture(scope="module")
def names():
    return reference_model().bundle_names


def test_groups_set_both_sides_and_bundles_one(names):
    u = excitation_vector(names, {"GGP": 0.5, "TRANS_L": 0.2})
    assert u[names.index("GGP_L")] == 0.5 and u[names.index("GGP_R")] == 0.5
    assert u[names.index("TRANS_L")] == 0.2 and u[names.index("TRANS_R")] == 0.0
    assert u.sum() == pytest.approx(1.2)
    # group and bundle add, clipped at 1 (ArtiSynth sums exciter and bundle excitations)
    u = excitation_vector(names, {"HG": 0.7, "HG_L": 0.6})
    assert u[names.index("HG_L")] == 1.0 and u[names.index("HG_R")] == 0.7
    assert excitation_vector(names, {"SL": 0.3})[names.index("SL")] == 0.3
    assert set(GROUPS) <= set(muscle_names(names))


@pytest.mark.parametrize(
    "bad, message",
    [
        ({"GGX": 0.5}, "unknown muscle 'GGX'"),
        ({"GGP": 1.5}, "'GGP' must lie in \\[0, 1\\]"),
        ({"GGP_L": -0.1}, "must lie in"),
        ({"STY": float("nan")}, "must lie in"),
        ({"HG": "lots"}, "must be a number"),
    ],
)
def test_bad_excitations_are_named(names, bad, message):
    with pytest.raises(ExcitationError, match=message):
        excitation_vector(names, bad)


def test_activation_stiffening_follows_bundle_membership():
    model = reference_model()
    ref = load_reference()
    u = excitation_vector(model.bundle_names, {"GGP_L": 0.05, "TRANS_L": 0.2})
    s = model.stiffness_scale(u)
    ggp = np.zeros(model.mesh.element_count, bool)
    ggp[ref.muscle("GGP_L").elements] = True
    trans = np.zeros_like(ggp)
    trans[ref.muscle("TRANS_L").elements] = True
    np.testing.assert_allclose(s[ggp & ~trans], 1.45)
    np.testing.assert_allclose(s[ggp & trans], 1 + 9 * 0.25)
    np.testing.assert_allclose(s[~ggp & ~trans], 1.0)
    full = model.stiffness_scale(excitation_vector(model.bundle_names, {"GGP": 1, "TRANS": 1}))
    assert full.max() == 10.0  # a is clipped to 1
    np.testing.assert_allclose(model.with_stiffening(False).stiffness_scale(u), 1.0)


def test_models_carry_the_expected_muscles():
    ref = reference_model()
    assert ref.kind == "reference" and ref.mesh.element_count == 740 and len(ref.fibres) == 0
    np.testing.assert_allclose(ref.tip_position(ref.mesh.nodes), load_reference().tip)
    vox = voxel_model(141 * MM3)
    assert vox.kind == "voxel" and len(vox.fibres) > vox.mesh.element_count // 2
    sty = [vox.bundle_names.index(n) for n in ("STY_L", "STY_R")]
    assert not np.isin(vox.fibres.bundle, sty).any()  # STY stays a string muscle
    assert vox.members[:, sty].any()  # ... but stiffens the elements it runs through
    assert set(np.unique(vox.fibres.bundle)) == set(range(21)) - set(sty)
    with pytest.raises(ValueError, match="unknown model"):
        tongue_model("tetra")
    with pytest.raises(ValueError, match="positive element volume"):
        tongue_model("voxel", None)
