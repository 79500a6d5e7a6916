"""The patient case and its evaluation (paper, "Patient case", Figure 10): the case file
validates; the maneuver pipeline's parts behave physically (a translation carries over
between meshes exactly, scar tissue only slows the tip, the fibrotic region grows with its
extent); and the whole case runs end to end at 141 mm^3 through ``glossplan evaluate``: every
travelled distance is positive, no fibrosis moves at least as far as 14 mm x 24 in every
maneuver but the one recorded as a known disagreement, the suture closes, the post-op volume
is the pre-op volume minus the resection, and the report files are complete."""

from __future__ import annotations

import copy
import csv
import io
import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

from app.evaluate import evaluate_case, load_case, with_element_volume
from app.session import load_case_schema, validate_case
from app.steps import registry
from sim.maneuvers import (
    FibrosisVariant,
    Maneuver,
    ManeuverError,
    asymmetry,
    equilibrium,
    tip_travel,
    transferred_positions,
    with_fibrosis,
)

CASES = Path(__file__).resolve().parents[1] / "cases"
CASE_PATH = CASES / "patient_t1_right.json"
COARSE_MM3 = 141.0
PAPER_VARIANTS = ["postop"] + [f"{e}mm_x{f}" for e in (7, 14) for f in (6, 12, 24)]


def test_case_file_validates_and_is_the_papers_patient():
    case = load_case(CASE_PATH)
    planned = validate_case(case, registry(), load_case_schema())
    steps = {spec.name: inputs for spec, inputs in planned}
    assert list(steps) == [s.name for s in registry()]
    # a T1 lesion on the right lateral border: the delineation lies at y > 0 and spans ~2 cm
    points = np.asarray(steps["delineation"]["points_mm"])
    assert (points[:, 1] > 0).all()
    assert 15.0 <= np.ptp(points[:, 0]) <= 25.0
    man = steps["maneuvers"]
    names = [m["name"] for m in man["maneuvers"]]
    assert {"forward", "up", "down", "left", "right"} <= set(names)
    variants = [
        FibrosisVariant(v["extent_mm"] * 1e-3, v["factor"]).name for v in man["fibrosis_variants"]
    ]
    assert ["postop"] + variants == PAPER_VARIANTS


def test_element_volume_override_and_bad_cases():
    case = load_case(CASE_PATH)
    before = copy.deepcopy(case)
    coarse = with_element_volume(case, COARSE_MM3)
    assert case == before
    by_step = {s["step"]: s.get("inputs", {}) for s in coarse["steps"]}
    assert by_step["preop"]["element_volume_mm3"] == COARSE_MM3
    assert by_step["postop"]["element_volume_mm3"] == COARSE_MM3
    with pytest.raises(ValueError, match="element volume must be positive"):
        with_element_volume(case, -1.0)
    with pytest.raises(ValueError, match="maneuvers"):
        evaluate_case(load_case(CASES / "example_lateral_border.json"))
    broken = copy.deepcopy(case)
    broken["steps"][-1]["inputs"]["fibrosis_variants"][0]["factor"] = 0.5
    with pytest.raises(ValueError, match="fibrosis_variants"):
        evaluate_case(broken)
    with pytest.raises(ValueError, match="must be a JSON object"):
        with_element_volume([1, 2], COARSE_MM3)


def _refused_before_any_step(case, match):
    """evaluate_case rejects the case while validating it: no step runs."""
    ran = []
    with pytest.raises(ValueError, match=match):
        evaluate_case(case, progress=lambda f, m="", frame=None: ran.append(m))
    assert ran == [], ran


def test_bad_maneuver_inputs_are_refused_before_the_surgery_runs():
    case = load_case(CASE_PATH)
    man = case["steps"][-1]["inputs"]
    for edit, match in (
        (lambda m: m["maneuvers"][1].update(name="forward"), "maneuver names repeat: forward$"),
        (lambda m: m["maneuvers"][0].update(tip_displacement_mm=[0, 0, 0]), "not be zero"),
        (  # only the repeated name is listed (every variant was)
            lambda m: m["fibrosis_variants"].append(
                {**m["fibrosis_variants"][0], "extent_mm": 7.0000001}
            ),
            r"repeat a name: 7mm_x6 \(a variant is named",
        ),
        (lambda m: m["fibrosis_variants"][0].update(extent_mm=float("nan")), "extent_mm: nan"),
        (lambda m: m.update(inverse_tolerance_mm=float("inf")), "inverse_tolerance_mm: inf"),
    ):
        bad = copy.deepcopy(case)
        edit(bad["steps"][-1]["inputs"])
        _refused_before_any_step(bad, match)
    assert case["steps"][-1]["inputs"] == man  # the edits were on copies
    nan_point = copy.deepcopy(case)
    nan_point["steps"][1]["inputs"]["points_mm"][3][1] = float("nan")
    _refused_before_any_step(nan_point, "points_mm/3/1: nan is not a finite number")


def test_evaluate_command_refuses_bad_output_folders_and_case_files(tmp_path, capsys):
    from app.cli import main

    a_file = tmp_path / "a_file"
    a_file.write_text("")
    assert main(["evaluate", str(CASE_PATH), "--out", str(a_file), "--quiet"]) != 0
    assert "is a file, not a folder" in capsys.readouterr().err
    not_object = tmp_path / "list.json"
    not_object.write_text("[1, 2]")
    args = ["evaluate", str(not_object), "--out", str(tmp_path / "o"), "--element-volume", "141"]
    assert main(args) != 0
    assert "must be a JSON object" in capsys.readouterr().err
    args = ["evaluate", str(CASE_PATH), "--out", str(tmp_path / "o"), "--element-volume", "inf"]
    assert main(args) != 0
    assert "--element-volume must be between 1 and 1000 mm^3" in capsys.readouterr().err


def test_warnings_name_an_open_wound_a_self_intersecting_suture_and_a_missed_target():
    from types import SimpleNamespace

    from app.steps import maneuvers as maneuvers_step
    from app.steps import suture as suture_step
    from sim.maneuvers import ActivationPattern
    from sim.suture.stream import PULL_STALLED, SETTLE_STALLED, UNLOAD_FAILED

    pull = f"{PULL_STALLED}: time step to t=0.01 s: Newton made no progress"
    good = SimpleNamespace(max_gap_m=0.3e-3, self_intersections=0, stalls=(pull,))
    assert suture_step.warnings_of(good) == []  # the knots close what the pull left open
    # a settling that stopped early (the patient case on a surface scaled 0.14 % smaller
    # stopped at t = 0.19 s of 1 s, with the knots at 37 % of their force) is not silent
    settle = f"{SETTLE_STALLED}: time step to t=0.1875 s: Newton made no progress"
    unsettled = SimpleNamespace(max_gap_m=0.15e-3, self_intersections=0, stalls=(pull, settle))
    (warning,) = suture_step.warnings_of(unsettled)
    assert "did not settle" in warning and "t=0.1875 s" in warning
    bad = SimpleNamespace(
        max_gap_m=2.5e-3, self_intersections=7, stalls=(f"{UNLOAD_FAILED}: no equilibrium",)
    )
    gap, unloaded, crossing = suture_step.warnings_of(bad)
    assert "2.5 mm apart" in gap and "7 triangle pairs" in crossing
    assert "counts gravity twice" in unloaded

    def pattern(name, status, residual):
        z = np.zeros(3)
        return ActivationPattern(name, {}, z, z, z, residual, status, 3, 0.0)

    result = SimpleNamespace(
        patterns=(pattern("up", "reached", 0.05e-3), pattern("down", "unreachable", 4.2e-3))
    )
    (missed,) = maneuvers_step.warnings_of(result)
    assert "'down'" in missed and "unreachable" in missed and "4.2 mm short" in missed


def test_maneuver_and_variant_values():
    assert FibrosisVariant(0.0, 1.0).name == "postop"
    assert FibrosisVariant(7e-3, 6.0).name == "7mm_x6"
    assert FibrosisVariant(14e-3, 24.0).name == "14mm_x24"
    with pytest.raises(ManeuverError, match="extent"):
        FibrosisVariant(-1e-3, 6.0)
    with pytest.raises(ManeuverError, match="factor"):
        FibrosisVariant(7e-3, 0.5)
    with pytest.raises(ManeuverError, match="zero"):
        Maneuver("up", (0.0, 0.0, 0.0))
    with pytest.raises(ManeuverError, match="3 finite"):
        Maneuver("up", (0.0, float("nan"), 1.0))
    d = {"left": {"preop": 8.0, "postop": 7.0}, "right": {"preop": 8.0, "postop": 7.5}}
    a = asymmetry(d)
    np.testing.assert_allclose(a["postop"]["left_minus_right_mm"], -0.5)
    np.testing.assert_allclose(a["preop"]["left_minus_right_mm"], 0.0)
    assert asymmetry({"up": {"preop": 1.0}}) == {}


@pytest.fixture(scope="module")
def coarse_models():
    from sim.muscles.model import voxel_model

    return voxel_model(COARSE_MM3 * 1e-9), voxel_model(100e-9)


def test_translation_carries_over_between_meshes_exactly(coarse_models):
    a, b = coarse_models
    shift = np.array([1.0e-3, -2.0e-3, 0.5e-3])
    x_a = a.mesh.nodes + shift
    x_b = transferred_positions(a, x_a, b)
    free = np.setdiff1d(np.arange(b.mesh.node_count), b.mesh.fixed)
    np.testing.assert_allclose(
        x_b[free] - b.mesh.nodes[free], np.tile(shift, (len(free), 1)), atol=1e-12
    )
    np.testing.assert_allclose(x_b[b.mesh.fixed], b.mesh.nodes[b.mesh.fixed], atol=0)
    # on its own mesh the transfer is the identity
    own = np.setdiff1d(np.arange(a.mesh.node_count), a.mesh.fixed)
    np.testing.assert_allclose(transferred_positions(a, x_a, a)[own], x_a[own], atol=1e-12)


SCAR_POINTS = np.array([[79.1, 16.1, 100.5], [85.0, 17.0, 102.0], [73.0, 14.0, 99.0]]) * 1e-3
"""Points of a made-up wound on the right lateral border (m), to measure fibrosis from."""


def _postop_of(model, scar_points=SCAR_POINTS):
    from sim.postop import PostopModel, scar_distances

    d = scar_distances(model.mesh.centroids(), scar_points)
    return PostopModel(model, np.zeros(len(d), dtype=bool), 0.0, 1.0, d)


def test_fibrosis_grows_with_extent_and_only_slows_the_tip(coarse_models):
    from sim.maneuvers import ActivationPattern, rest_tip

    model, _ = coarse_models
    postop = _postop_of(model)
    counts = [
        with_fibrosis(postop, FibrosisVariant(e, 6.0)).fibrosis_count
        for e in (0, 7e-3, 14e-3, 21e-3)
    ]
    assert counts[0] == 0 and all(b > a for a, b in zip(counts, counts[1:], strict=False))
    forward = np.array([-8e-3, 0.0, 0.0])  # the protrusion's direction: -x
    z = np.zeros(3)
    pattern = ActivationPattern("forward", {"GGP": 0.3}, z, forward, z, 0.0, "reached", 0, 0.0)
    travels = []
    for factor in (1.0, 6.0, 24.0):
        fib = with_fibrosis(postop, FibrosisVariant(14e-3, factor))
        scale = fib.fibrosis_scale()
        travel, x = tip_travel(model, pattern, "v", scale, rest_tip(model, scale))
        travels.append(travel)
        assert travel.distance > 1e-3
    # the stiffer the scar, the shorter the tip's displacement. (Its part along a fixed
    # direction need not shrink: the scar also turns the tip, here towards -x, whose travel
    # rises 5.24 -> 5.57 mm while the straight line falls.)
    a, b, c = (t.straight_line for t in travels)
    assert a > b > c, (a, b, c)
    # factor 1 is the same model as no fibrosis at all
    plain, _ = tip_travel(model, pattern, "postop")
    np.testing.assert_allclose(travels[0].distance, plain.distance, rtol=1e-6)
    # a warm start from another solution reaches the same equilibrium
    u = model.excitation_vector(pattern.excitations)
    again = equilibrium(model, u, fib.fibrosis_scale(), start=x)
    np.testing.assert_allclose(model.tip_position(again.x), model.tip_position(x), atol=1e-7)


def test_without_gravity_the_rest_is_the_mesh_and_travel_starts_there(coarse_models):
    """gravity=False (the fibrosis study's control): with no load and no excitation the
    equilibrium is the stress-free mesh itself, found at once, for any fibrosis (a tongue
    pushed out of shape springs back to it); gravity lowers the tip; and a maneuver's travel
    is measured from the mesh's own shape."""
    from sim.maneuvers import ActivationPattern, rest_tip

    model, _ = coarse_models
    scale = with_fibrosis(_postop_of(model), FibrosisVariant(14e-3, 24.0)).fibrosis_scale()
    nodes = model.mesh.nodes
    tip_mesh = model.tip_position(nodes)
    rng = np.random.default_rng(3)
    push = 2e-4 * rng.normal(size=nodes.shape)
    push[model.mesh.fixed] = 0.0
    pushed = nodes + push
    zero = np.zeros(len(model.bundle_names))
    for s in (None, scale):
        back = equilibrium(model, zero, s, start=pushed, gravity=False)
        np.testing.assert_allclose(back.x, nodes, atol=1e-6)  # 0.2 mm push, rtol 1e-6
        # from rest the residual is round-off (1.7e-12 N with fibrosis, over atol): the solve
        # takes it for converged instead of chasing it for 225 iterations
        assert equilibrium(model, zero, s, gravity=False).iterations == 0
        tip, x = rest_tip(model, s, gravity=False)
        np.testing.assert_array_equal(x, nodes)
        np.testing.assert_array_equal(tip, tip_mesh)
    sagged, _ = rest_tip(model)
    assert sagged[2] < tip_mesh[2] - 1e-3  # gravity acts along -z: the tip sags by over 1 mm
    z = np.zeros(3)
    pattern = ActivationPattern(
        "forward", {"GGP": 0.3}, z, np.array([-8e-3, 0, 0]), z, 0.0, "reached", 0, 0.0
    )
    travel, x = tip_travel(model, pattern, "v", gravity=False)
    np.testing.assert_allclose(
        travel.straight_line, np.linalg.norm(model.tip_position(x) - tip_mesh)
    )
    np.testing.assert_allclose(travel.distance, tip_mesh[0] - model.tip_position(x)[0])
    assert travel.distance > 1e-3


def test_maneuvers_side_by_side_equal_one_at_a_time(coarse_models):
    """run_maneuvers with its solves side by side (two workers, one thread each) gives the
    one-at-a-time results, and reports every solve once with rising progress. Left and right
    mirror each other (right starts from left's mirrored excitations, so it waits for it);
    the 14 mm variants form a chain of warm starts."""
    from sim.maneuvers import run_maneuvers

    model, _ = coarse_models
    postop = _postop_of(model)
    maneuvers = [Maneuver("left", (0.0, -4e-3, 0.0)), Maneuver("right", (0.0, 4e-3, 0.0))]
    variants = [FibrosisVariant(0.0, 1.0)] + [FibrosisVariant(14e-3, f) for f in (6.0, 24.0)]
    runs = {}
    for workers in (1, 2):
        reports = []

        def progress(f, m="", frame=None, reports=reports):
            reports.append((f, m))

        res = run_maneuvers(model, postop, maneuvers, variants, progress, workers=workers)
        fractions = [f for f, _ in reports]
        assert fractions == sorted(fractions) and fractions[-1] == 1.0, reports
        inverse = [m for _, m in reports if m.startswith("inverse simulation:")]
        assert inverse == ["inverse simulation: left done", "inverse simulation: right done"]
        forward = [m for _, m in reports if m.startswith("forward simulation:")]
        assert len(set(forward)) == len(forward) == len(variants) * (1 + len(maneuvers)), forward
        runs[workers] = res
    one, two = runs[1].distances_mm(), runs[2].distances_mm()
    assert list(one) == ["left", "right"] and list(one["left"]) == list(two["left"])
    for m in one:
        np.testing.assert_allclose(list(two[m].values()), list(one[m].values()), atol=1e-6)
        assert all(d > 2.0 for d in one[m].values()), one
    for p1, p2 in zip(runs[1].patterns, runs[2].patterns, strict=True):
        assert p1.excitations.keys() == p2.excitations.keys()
        np.testing.assert_allclose(
            list(p2.excitations.values()), list(p1.excitations.values()), atol=1e-6
        )


def test_a_cancel_during_the_forward_solves_stops_them(coarse_models):
    """The session cancels a job by raising from its progress callback: raised at the first
    finished forward solve (the post-op rest state, which every other forward solve waits
    for), no further solve starts, and the exception reaches the caller."""
    from sim.maneuvers import run_maneuvers

    model, _ = coarse_models
    maneuvers = [Maneuver("up", (0.0, 0.0, 4e-3)), Maneuver("down", (0.0, 0.0, -4e-3))]
    variants = [FibrosisVariant(0.0, 1.0)] + [FibrosisVariant(14e-3, f) for f in (6.0, 24.0)]
    forward = []

    class Cancelled(Exception):
        pass

    def progress(f, m="", frame=None):
        if m.startswith("forward simulation:"):
            forward.append(m)
            raise Cancelled

    with pytest.raises(Cancelled):
        run_maneuvers(model, _postop_of(model), maneuvers, variants, progress, workers=2)
    assert forward == ["forward simulation: postop, at rest done"]


def test_travelled_distance_is_along_the_direction_and_the_deviation_is_off_it():
    """The travelled distance is the tip's displacement projected on the maneuver's direction
    (the paper measured Figure 10 "in the pre-determined directions"); the deviation is the
    rest of the displacement (Pythagoras)."""
    from sim.maneuvers import ActivationPattern, TipTravel

    rest = np.array([0.05, 0.0, 0.09])
    pattern = ActivationPattern(
        "forward", {}, rest, rest + [-8e-3, 0, 0], rest + [-8e-3, 0, 0], 0.0, "reached", 0, 0.0
    )
    straight = TipTravel.of(pattern, "v", rest, rest + [-5e-3, 0, 0], 1)
    np.testing.assert_allclose(
        [straight.distance, straight.straight_line, straight.off], [5e-3, 5e-3, 0.0], atol=1e-15
    )
    sideways = TipTravel.of(pattern, "v", rest, rest + [0, 3e-3, -4e-3], 1)
    np.testing.assert_allclose(
        [sideways.distance, sideways.straight_line, sideways.off], [0, 5e-3, 5e-3], atol=1e-15
    )
    back = TipTravel.of(pattern, "v", rest, rest + [2e-3, 1e-3, 0], 1)  # the other way
    np.testing.assert_allclose([back.distance, back.off], [-2e-3, 1e-3], atol=1e-15)
    # measured from the variant's own rest tip, not the pre-op one
    moved = TipTravel.of(pattern, "v", rest + [1e-3, 2e-3, 0], rest + [-2e-3, 6e-3, 0], 1)
    np.testing.assert_allclose([moved.distance, moved.off], [3e-3, 4e-3], atol=1e-15)
    got = moved.to_json()
    np.testing.assert_allclose(
        [got[k] for k in ("travelled_distance_mm", "straight_line_mm", "off_direction_mm")],
        [3.0, 5.0, 4.0],
        atol=1e-12,
    )
    # a crooked tip is displaced further than it travels in the direction
    assert moved.straight_line > moved.distance
    # a pattern whose target is its rest tip has no direction to travel in
    still = ActivationPattern("still", {}, rest, rest, rest, 0.0, "reached", 0, 0.0)
    with pytest.raises(ManeuverError, match="'still' has no direction"):
        TipTravel.of(still, "v", rest, rest + [1e-3, 0, 0], 1)


@pytest.fixture(scope="module")
def evaluated(tmp_path_factory):
    from app.cli import main

    out = tmp_path_factory.mktemp("evaluate")
    rc = main(
        [
            "evaluate",
            str(CASE_PATH),
            "--out",
            str(out),
            "--element-volume",
            str(COARSE_MM3),
            "--quiet",
        ]
    )
    assert rc == 0
    return out, json.loads((out / "results.json").read_text())


def test_evaluate_travelled_distances(evaluated):
    _, results = evaluated
    man = results["maneuvers"]
    assert set(man) == {"forward", "up", "down", "left", "right", "retraction"}
    for name, row in man.items():
        assert list(row) == ["preop"] + PAPER_VARIANTS, name
        assert all(v > 0 for v in row.values()), (name, row)
        # the test: fibrosis does not let the tip travel further in any maneuver
        assert row["postop"] >= row["14mm_x24"], (name, row)
        # the pre-op model reaches the target: 8 mm from rest
        np.testing.assert_allclose(row["preop"], 8.0, atol=0.2)
    for name, inv in results["inverse"].items():
        assert inv["status"] == "reached", (name, inv)
    assert set(results["asymmetry"]) == {"preop", *PAPER_VARIANTS}
    # the pre-op tongue is mirror-symmetric: left and right mirror each other to the inverse's
    # tolerance (3e-5 mm here; 0.2 mm was allowed while the surface was not symmetric)
    np.testing.assert_allclose(results["asymmetry"]["preop"]["left_minus_right_mm"], 0.0, atol=0.01)
    assert "along the maneuver's direction" in results["measures"]["travelled_distance_mm"]
    assert set(results["measures"]) == set(next(iter(results["travel"]["up"].values()))) - {
        "rest_tip_mm",
        "tip_mm",
        "iterations",
    }
    for name, row in results["travel"].items():
        for variant, t in row.items():
            assert t["travelled_distance_mm"] == man[name][variant]
            # the travel along the direction and the deviation off it make up the displacement
            np.testing.assert_allclose(
                np.hypot(t["travelled_distance_mm"], t["off_direction_mm"]),
                t["straight_line_mm"],
                rtol=1e-9,
            )
            np.testing.assert_allclose(
                t["straight_line_mm"],
                np.linalg.norm(np.subtract(t["tip_mm"], t["rest_tip_mm"])),
                rtol=1e-9,
            )
        # the pre-op tip goes where the inverse sent it: no deviation beyond its residual
        inv = results["inverse"][name]
        assert row["preop"]["off_direction_mm"] <= inv["residual_mm"] + 1e-6, (name, row)


def test_evaluate_surgery_checks(evaluated):
    _, r = evaluated
    assert r["warnings"] == []  # the wound closes, no crossing, every target reached
    assert r["resected_side"] == "right"
    for stage in ("preop", "resection", "suture", "postop", "maneuvers"):
        assert r["stages"][stage] > 0
    assert r["resection"]["surface_watertight"]
    assert 0.2 < r["resection"]["removed_volume_cm3"] < 2.0
    assert r["suture"]["max_gap_mm"] < 0.5
    assert r["suture"]["self_intersections"] == 0
    assert r["postop"]["watertight"]
    np.testing.assert_allclose(
        r["postop"]["volume_cm3"], r["postop"]["expected_volume_cm3"], rtol=0.05
    )
    assert (
        r["fibrosis"]["14mm_x24"]["element_count"] > r["fibrosis"]["7mm_x24"]["element_count"] > 0
    )


def test_evaluate_writes_report_csv_and_meshes(evaluated):
    out, r = evaluated
    page = (out / "report.html").read_text()
    assert page.count("data:image/png;base64,") == 2 and "<script" not in page
    assert r["software_version"] in page and "14mm_x24" in page
    rows = list(csv.DictReader(io.StringIO((out / "results.csv").read_text())))
    assert len(rows) == 6 * 8
    got = {(row["maneuver"], row["variant"]): row for row in rows}
    left = got[("left", "14mm_x24")]
    np.testing.assert_allclose(
        float(left["travelled_distance_mm"]), r["maneuvers"]["left"]["14mm_x24"], atol=1e-4
    )
    detail = r["travel"]["left"]["14mm_x24"]
    np.testing.assert_allclose(
        [float(left[k]) for k in ("straight_line_mm", "off_direction_mm")],
        [detail["straight_line_mm"], detail["off_direction_mm"]],
        atol=1e-4,
    )
    np.testing.assert_allclose(
        [float(left[f"tip_{a}_mm"]) for a in "xyz"], detail["tip_mm"], atol=1e-4
    )
    assert "Straight-line displacement of the tip" in page and "Deviation off the maneuver" in page
    post = trimesh.load(out / "meshes" / "postop_surface.stl", force="mesh")
    assert post.is_watertight
    # files are in millimetres
    np.testing.assert_allclose(abs(post.volume) / 1e3, r["postop"]["volume_cm3"], rtol=0.02)
    for name in (
        "preop_surface",
        "resected_surface",
        "removed",
        "sutured_surface",
        "fibrosis_7mm",
        "fibrosis_14mm",
    ):
        assert (out / "meshes" / f"{name}.stl").stat().st_size > 0, name


def test_paper_comparison_on_known_numbers():
    from app.evaluate import paper_comparison

    d = {
        "left": {"preop": 10.0, "postop": 9.5, "7mm_x6": 7.0, "7mm_x12": 6.0, "14mm_x6": 6.5},
        "right": {"preop": 10.0, "postop": 9.0, "7mm_x6": 8.0, "7mm_x12": 8.5, "14mm_x6": 7.5},
        "down": {"preop": 10.0, "postop": 10.0, "7mm_x6": 7.0, "7mm_x12": 6.5, "14mm_x6": 6.0},
        "up": {"preop": 10.0, "postop": 10.0, "7mm_x6": 9.9, "7mm_x12": 9.8, "14mm_x6": 9.0},
    }
    c = paper_comparison(d)
    np.testing.assert_allclose(c["loss_percent"]["left"]["7mm_x6"], 30.0)
    np.testing.assert_allclose(c["loss_percent"]["right"]["7mm_x12"], 15.0)
    by_text = {f["finding"]: f for f in c["findings"]}
    assert len(by_text) == 6
    stiffness = by_text["motion declines as the fibrosis stiffness grows"]
    assert not stiffness["reproduced"] and "3 of 4 pairs" in stiffness["numbers"]
    assert "right: 7mm_x6 8.00 < 7mm_x12 8.50" in stiffness["numbers"]
    assert by_text["motion declines as the fibrosis extent grows"]["reproduced"]
    most = [f for f in c["findings"] if "most affected" in f["finding"]][0]
    assert most["reproduced"] and most["numbers"].index("left") < most["numbers"].index("right")
    assert all(f["reproduced"] for f in c["findings"] if "asymmetry" in f["finding"])
    patient = [f for f in c["findings"] if "patient" in f["finding"]][0]
    assert (
        patient["reproduced"] and "closest variant 7mm_x6: left 30%, down 30%" in patient["numbers"]
    )
    # the same tongue mirrored, resected on the left: every verdict is the same
    mirrored = {{"left": "right", "right": "left"}.get(m, m): row for m, row in d.items()}
    m = paper_comparison(mirrored, side="left")
    assert [f["reproduced"] for f in m["findings"]] == [f["reproduced"] for f in c["findings"]]
    assert "resected (left) side than to the right" in m["findings"][3]["finding"]
    assert "closest variant 7mm_x6: right 30%, down 30%" in m["findings"][5]["numbers"]
    with pytest.raises(ValueError, match="side"):
        paper_comparison(d, side="top")
    # without the asymmetry there is none to reverse: the post-op tongue already moves less
    # far to the left here, so fibrosis that keeps the left the shorter reverses nothing
    flat = {m: dict(row) for m, row in d.items()}
    flat["left"]["postop"] = 8.9
    f = {x["finding"]: x for x in paper_comparison(flat)["findings"]}
    asym = [x for t, x in f.items() if t.startswith("without fibrosis")][0]
    rev = [x for t, x in f.items() if t.startswith("fibrosis reverses")][0]
    assert not asym["reproduced"] and not rev["reproduced"]
    assert "3 of 3 fibrosis variants" in rev["numbers"]
    assert "already -0.10 mm: no asymmetry to reverse" in rev["numbers"]
    # a midline resection has no contralateral side: only the fibrosis findings remain
    mid = paper_comparison(d, side="midline")
    assert [f["finding"] for f in mid["findings"]] == [f["finding"] for f in c["findings"][:2]]


def test_the_resected_side_is_the_delineation_side():
    from app.evaluate import resected_side

    steps = {s["step"]: s.get("inputs", {}) for s in load_case(CASE_PATH)["steps"]}
    points = np.asarray(steps["delineation"]["points_mm"])
    assert resected_side(points) == "right"
    assert resected_side(points * [1, -1, 1]) == "left"
    assert resected_side(points * [1, 0.1, 1]) == "midline"  # mean y within 3 mm
