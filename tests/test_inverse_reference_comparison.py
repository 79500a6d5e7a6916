"""The Figure-7 comparison: tracked points, contours, and one group end to end on the coarse
(141 mm^3) voxel mesh."""

import csv

import numpy as np
import pytest

from sim.reference import load_reference
from sim.studies.reference_comparison import (
    ReferenceComparison,
    compare_group,
    lateral_nodes,
    node_points,
    reference_surface,
    section_segments,
    write_outputs,
)


def test_lateral_nodes_are_a_mirror_pair_at_the_widest_change():
    ref = load_reference()
    rest = ref.nodes[: ref.tissue_node_count]
    squeeze = rest * np.array([1.0, 0.9, 1.0])  # narrowing moves the widest nodes most
    i, j = lateral_nodes(ref, "TRANS", squeeze)
    assert rest[i, 1] < 0 < rest[j, 1]
    np.testing.assert_allclose(rest[j] * [1, -1, 1], rest[i], atol=1e-5)


def test_node_points_reproduce_the_nodes():
    ref = load_reference()
    x = ref.nodes[: ref.tissue_node_count] + 1e-3 * np.sin(ref.nodes[: ref.tissue_node_count])
    nodes = [ref.named_nodes["tip"], 45, 458]
    np.testing.assert_allclose(node_points(ref.hexes, nodes).positions(ref.hexes, x), x[nodes])


def test_sagittal_section_of_the_rest_surface_passes_through_the_tip():
    ref = load_reference()
    v, f = reference_surface(ref.nodes[: ref.tissue_node_count], ref.hexes)
    segs = section_segments(v, f, np.zeros(3), np.array([0.0, 1.0, 0.0]))
    assert len(segs) > 20
    np.testing.assert_allclose(segs[:, :, 1], 0.0, atol=1e-12)
    gap = np.min(np.linalg.norm(segs.reshape(-1, 3) - ref.tip, axis=1))
    assert gap < 1e-6


@pytest.mark.slow
def test_one_group_end_to_end(tmp_path):
    from sim.muscles.model import reference_model, simulate_static, voxel_model

    reference, voxel = reference_model(), voxel_model(141e-9)
    r = compare_group(
        "GGA",
        reference,
        voxel,
        reference_start=simulate_static(reference, {}).x,
        voxel_start=simulate_static(voxel, {}).x,
    )
    assert r.plane == "sagittal" and r.reference_excitation in (0.5, 0.4, 0.3, 0.2, 0.1)
    assert set(r.inverse.excitations) == {"GGA"}  # one control for both sides
    assert 0.0 <= r.inverse.excitations["GGA"] <= 1.0
    np.testing.assert_allclose(r.inverse.positions[0, 1], 0.0, atol=1e-4)  # stays mid-sagittal
    assert r.residual == pytest.approx(np.linalg.norm(r.inverse.positions - r.reference_points))
    assert len(r.reference_contour) > 20 and len(r.voxel_contour) > 20
    study = ReferenceComparison((r,), {}, 141e-9, True, 1e-4)
    paths = write_outputs(study, tmp_path)
    rows = list(csv.DictReader(open(paths[0], encoding="utf-8")))
    assert rows[0]["group"] == "GGA"
    assert float(rows[0]["residual_mm"]) == pytest.approx(r.residual * 1e3, abs=1e-3)
    assert (tmp_path / "contours_GGA.png").stat().st_size > 10_000
