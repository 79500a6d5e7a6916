"""The element-muscle stress calibration: the stored file, its validation, and what it does to
the voxel model's response compared with the reference model's."""

import json

import numpy as np
import pytest

from sim.muscles.calibration import (
    CALIBRATION_PATH,
    CalibrationError,
    MuscleCalibration,
    load_calibration,
    scaled_sigma_max,
    write_calibration,
)
from sim.muscles.model import (
    STRING_BUNDLES_VOXEL,
    builtin_field,
    builtin_sigma_max,
    bundle_group,
    equal_work_sigma_max,
    reference_model,
    simulate_static,
    voxel_model,
)
from sim.reference import GROUPS

MM3 = 1e-9


@pytest.fixture(scope="module")
def stored():
    return load_calibration(CALIBRATION_PATH)


def test_stored_calibration_loads_and_fits_the_builtin_tongue(stored):
    names = builtin_field().bundle_names
    assert set(stored.bundle_names) == set(names)
    # it is the current equal-work law times one factor per group, and the models use it
    np.testing.assert_allclose(stored.for_bundles(names), builtin_sigma_max(), rtol=1e-12)
    ew = dict(zip(stored.bundle_names, stored.equal_work, strict=True))
    np.testing.assert_allclose([ew[b] for b in names], equal_work_sigma_max(), rtol=1e-9)
    # provenance: found at 16 mm^3, every fitted group recorded with the reference level used
    # and the match reached (groups without a factor keep their equal-work stress)
    assert stored.element_volume == pytest.approx(16 * MM3)
    assert set(stored.groups) == set(stored.factors) and set(stored.factors) <= set(GROUPS)
    assert "reference" in stored.method
    for g, info in stored.groups.items():
        assert info["factor"] == pytest.approx(stored.factors[g])
        assert info["status"] == "matched"
        assert abs(info["along_ratio"] - 1.0) <= 0.03
        assert 0 < info["reference_excitation"] <= 0.5


def test_left_and_right_get_the_same_factor(stored):
    for g in GROUPS:
        left, right = f"{g}_L", f"{g}_R"
        if left not in stored.bundle_names:
            continue
        i, j = stored.bundle_names.index(left), stored.bundle_names.index(right)
        if stored.equal_work[i] == 0:
            continue
        k_left = stored.sigma_max[i] / stored.equal_work[i]
        k_right = stored.sigma_max[j] / stored.equal_work[j]
        assert k_left == pytest.approx(k_right, rel=1e-9)
        # the mirror-symmetric muscle field makes the two sides' stresses nearly equal
        assert stored.sigma_max[i] == pytest.approx(stored.sigma_max[j], rel=0.05)


def test_string_muscles_keep_their_equal_work_value(stored):
    for b in STRING_BUNDLES_VOXEL:
        assert stored.factors.get(bundle_group(b), 1.0) == 1.0


def test_round_trip_and_bad_files_raise_named_errors(stored, tmp_path):
    path = write_calibration(stored, tmp_path / "c.json")
    again = load_calibration(path)
    np.testing.assert_array_equal(again.sigma_max, stored.sigma_max)
    assert again.factors == stored.factors and again.groups == stored.groups

    data = json.loads(path.read_text())
    bad = {
        "format": dict(data, format="other"),
        "negative": json.loads(json.dumps(data)),
        "inconsistent": json.loads(json.dumps(data)),
        "unknown group": dict(data, factors={**data["factors"], "TONGUE": 2.0}),
        "missing key": {k: v for k, v in data.items() if k != "factors"},
    }
    first = next(iter(data["bundles"]))
    bad["negative"]["bundles"][first]["sigma_max_pa"] = -1.0
    bad["inconsistent"]["bundles"][first]["sigma_max_pa"] *= 1.5
    for why, content in bad.items():
        p = tmp_path / f"{why.replace(' ', '_')}.json"
        p.write_text(json.dumps(content))
        with pytest.raises(CalibrationError, match=str(p.name)):
            load_calibration(p)
    with pytest.raises(CalibrationError, match="cannot read"):
        load_calibration(tmp_path / "absent.json")
    binary = tmp_path / "bin.json"
    binary.write_bytes(b"\x89PNG\r\n\x1a\n\xff")  # it gave a bare codec error, no file
    with pytest.raises(CalibrationError, match="bin.json: it is not a JSON text file"):
        load_calibration(binary)
    with pytest.raises(CalibrationError, match="bundles"):
        stored.for_bundles(stored.bundle_names[:-1])


def test_factors_scale_the_equal_work_stress_per_group():
    names = ("GGP_L", "GGP_R", "SL")
    sig = scaled_sigma_max(np.array([1.0, 2.0, 3.0]), names, {"GGP": 2.0})
    np.testing.assert_allclose(sig, [2.0, 4.0, 3.0])
    with pytest.raises(CalibrationError, match="positive"):
        scaled_sigma_max(np.ones(3), names, {"SL": 0.0})
    with pytest.raises(CalibrationError, match="unknown groups"):
        MuscleCalibration(names, np.ones(3), np.ones(3), {"XX": 1.0}, 16 * MM3, "m")


def _displacement(model, group, level=0.5):
    x0 = simulate_static(model, {}).x
    x = simulate_static(model, {group: level}, start=x0).x
    return model.tip_position(x) - model.tip_position(x0)


@pytest.mark.parametrize("group", ["GGA", "IL"])
def test_calibrated_coarse_model_moves_the_tip_like_the_reference(group):
    """At 141 mm^3 the calibrated stress (found at 16 mm^3) moves the tip in the reference's
    direction (within 30 degrees) and at least as far along it as the equal-work stress."""
    ref = _displacement(reference_model(), group)
    vox = voxel_model(141 * MM3)
    calibrated = _displacement(vox, group)
    equal_work = _displacement(vox.with_sigma_max(equal_work_sigma_max()), group)
    unit = ref / np.linalg.norm(ref)
    cos = calibrated @ unit / np.linalg.norm(calibrated)
    assert cos > np.cos(np.radians(30)), (calibrated, ref)
    assert calibrated @ unit >= equal_work @ unit - 1e-4


@pytest.mark.slow
def test_calibrating_one_group_matches_the_reference_displacement():
    """The secant search on log(factor) ends with the voxel displacement's component along
    the reference displacement within the tolerance (GGA at 141 mm^3, from equal work)."""
    from sim.studies.reference_comparison import (
        CALIBRATION_TOLERANCE,
        calibrate_group,
        reference_response,
    )

    reference = reference_model()
    response = reference_response(
        "GGA", reference, reference_start=simulate_static(reference, {}).x
    )
    equal_work = equal_work_sigma_max()
    vox = voxel_model(141 * MM3).with_sigma_max(equal_work)
    passive = simulate_static(vox, {}).x
    cal = calibrate_group(response, vox, equal_work, {}, voxel_passive=passive)
    assert cal.status == "matched", cal.status
    assert abs(cal.ratio - 1.0) <= CALIBRATION_TOLERANCE
    # the factor reproduces the recorded displacement of the reference tip's material point
    model = vox.with_sigma_max(scaled_sigma_max(equal_work, vox.bundle_names, {"GGA": cal.factor}))
    x = simulate_static(model, {"GGA": response.excitation}, start=passive).x
    tip = vox.voxel.embed(response.rest)
    d = tip.positions(vox.mesh.hexes, x) - tip.positions(vox.mesh.hexes, passive)
    np.testing.assert_allclose(d, cal.voxel_displacement, atol=1e-6)
