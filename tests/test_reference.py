"""The built-in Buchaillard model loads with the documented facts and rejects bad data."""

import copy
import json

import numpy as np
import pytest

from sim.reference import GROUPS, ReferenceModelError, data_path, load_reference, parse_reference


@pytest.fixture(scope="module")
def raw():
    with data_path("tongue.json").open() as fh:
        return json.load(fh)


def test_counts_and_volume():
    ref = load_reference()
    assert ref.nodes.shape == (948, 3)
    assert ref.tissue_node_count == 946
    assert ref.hexes.shape == (740, 8)
    assert len(ref.jaw_nodes) == 59 and len(ref.hyoid_nodes) == 56
    assert set(ref.styloid_nodes.values()) == {946, 947}
    from sim.tongue import reference_hexmesh

    np.testing.assert_allclose(reference_hexmesh(ref).element_volumes().sum(), 102.3e-6, rtol=1e-3)


def test_bundles():
    ref = load_reference()
    names = [m.name for m in ref.muscles]
    expected = [f"{g}_{s}" for g in GROUPS if g != "SL" for s in "LR"] + ["SL"]
    assert sorted(names) == sorted(expected)
    assert len(names) == 21
    for m in ref.muscles:
        y = ref.nodes[np.unique(ref.hexes[m.elements])][:, 1].mean()
        if m.side == "left":
            assert y < 0
        elif m.side == "right":
            assert y > 0
    # paired groups split the group force equally
    gg = ref.bundles_of("GGP")
    assert len(gg) == 2
    np.testing.assert_allclose(sum(b.max_force for b in gg), 37.0)


def test_arrays_are_immutable():
    ref = load_reference()
    with pytest.raises(ValueError):
        ref.nodes[0, 0] = 1.0


def test_unknown_muscle_message():
    with pytest.raises(KeyError, match="unknown muscle"):
        load_reference().bundles_of("XYZ")


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda d: d["hexes"][3].__setitem__(0, 5000), "index out of range"),
        (lambda d: d["jaw_attachment_nodes"].append(-1), "index out of range"),
        (lambda d: d["hexes"].__setitem__(0, d["hexes"][0][4:] + d["hexes"][0][:4]), "volume"),
        (lambda d: d.pop("nodes"), "malformed"),
    ],
)
def test_validation_rejects_bad_data(raw, mutate, message):
    bad = copy.deepcopy(raw)
    mutate(bad)
    with pytest.raises(ReferenceModelError, match=message):
        parse_reference(bad)


def test_licence_and_citation_ship_with_data():
    assert "Redistributions" in data_path("LICENSE").read_text()
    assert "Buchaillard" in data_path("CITATION.md").read_text()
