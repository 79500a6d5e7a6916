"""Every case in cases/ replayed through the HTTP API alone: the plan comes back as recorded,
the results are physically consistent, the exports load in mm, and step-by-step POSTs give the
same results as the replay; undo walks the plan back step by step."""

from __future__ import annotations

import csv
import io
import json
import tempfile
from pathlib import Path

import jsonschema
import meshio
import numpy as np
import pytest
import trimesh
from test_api_client import CASES, Client, server  # noqa: F401 -- fixture

from app.session import load_case_schema
from app.steps import registry

CASE_FILES = sorted(p.name for p in CASES.glob("*.json") if p.name != "schema.json")
COARSE_MM3 = 141.0
SLOW_STEPS = ("maneuvers",)  # replayed whole by tests/test_evaluate.py (same session code)


def replayable(case: dict) -> dict:
    """The case as this suite replays it through the API: at the coarse element volume, up to
    (not including) the maneuvers step, which ``glossplan evaluate``'s test runs in full."""
    steps = []
    for step in case["steps"]:
        if step["step"] in SLOW_STEPS:
            break
        inputs = dict(step.get("inputs", {}))
        if "element_volume_mm3" in inputs:
            inputs["element_volume_mm3"] = max(inputs["element_volume_mm3"], COARSE_MM3)
        steps.append({**step, "inputs": inputs})
    return {**case, "steps": steps}


def normalized(case: dict) -> list[dict]:
    specs = {s.name: s for s in registry()}
    return [
        {"step": s["step"], "inputs": specs[s["step"]].normalize(s.get("inputs", {}))}
        for s in case["steps"]
    ]


@pytest.fixture(scope="module")
def replayed(server):  # noqa: F811
    url, _ = server
    out = {}
    for name in CASE_FILES:
        case = replayable(json.loads((CASES / name).read_text()))
        session_id, c = Client(url).new_session()
        r = c.put(f"/api/sessions/{session_id}/plan", case)
        assert r.status == 202, r.body
        job = c.wait_job(session_id, r.json()["job"]["job_id"])
        assert job["status"] == "done", job
        out[name] = (case, session_id, c)
    return out


def test_there_is_a_case():
    assert "example_lateral_border.json" in CASE_FILES


@pytest.mark.parametrize("name", CASE_FILES)
def test_case_files_validate_against_schema(name):
    case = json.loads((CASES / name).read_text())
    jsonschema.validate(case, load_case_schema())
    normalized(case)


@pytest.mark.parametrize("name", CASE_FILES)
def test_replayed_plan_equals_case(replayed, name):
    case, session_id, c = replayed[name]
    plan = c.get(f"/api/sessions/{session_id}/plan").json()
    assert plan["steps"] == normalized(case)
    state = c.get(f"/api/sessions/{session_id}").json()
    assert state["step_reached"] == case["steps"][-1]["step"]
    assert [s["step"] for s in state["steps"]] == [s["step"] for s in case["steps"]]
    assert state["busy"] is False and state["last_job"]["status"] == "done"
    jsonschema.validate(plan, load_case_schema())


def test_example_case_results_are_consistent(replayed):
    _, session_id, c = replayed["example_lateral_border.json"]
    steps = {s["step"]: s["summary"] for s in c.get(f"/api/sessions/{session_id}").json()["steps"]}
    pre, sel, vol, res = (
        steps[k] for k in ("preop", "delineation", "resection_volume", "resection")
    )
    assert pre["element_count"] > 500
    assert 0 < sel["area_fraction"] < 0.5
    assert sel["centre_mm"][1] > 0  # right lateral border: y > 0
    assert sel["max_snap_distance_mm"] < 2.0
    # the removed piece is part of the volume; the rest balances (manifold3d, within 1 %)
    assert 0 < res["removed_volume_mm3"] <= vol["volume_mm3"] * 1.001
    np.testing.assert_allclose(
        res["remaining_volume_mm3"],
        res["original_volume_mm3"] - res["removed_volume_mm3"],
        rtol=0.01,
    )
    np.testing.assert_allclose(res["original_volume_mm3"], pre["surface_volume_mm3"], rtol=1e-6)
    assert res["element_count"] <= pre["element_count"]


def test_example_case_exports_in_mm(replayed):
    _, session_id, c = replayed["example_lateral_border.json"]
    summaries = {
        s["step"]: s["summary"] for s in c.get(f"/api/sessions/{session_id}").json()["steps"]
    }
    listing = c.get(f"/api/sessions/{session_id}/exports").json()["exports"]
    assert {(e["step"], e["artifact"]) for e in listing} >= {
        ("preop", "surface"),
        ("preop", "fe_mesh"),
        ("resection", "surface"),
        ("resection", "fe_mesh"),
        ("resection_volume", "volume"),
    }
    for e in listing:
        for fmt, path in e["urls"].items():
            r = c.get(path)
            assert r.status == 200, (path, r.body)
            if fmt == "vtu":
                with tempfile.TemporaryDirectory() as tmp:
                    p = Path(tmp) / "m.vtu"
                    p.write_bytes(r.body)
                    mesh = meshio.read(p)
                count = summaries[e["step"]]["element_count"]
                assert len(mesh.cells_dict["hexahedron"]) == count
                np.testing.assert_allclose(
                    len(mesh.cells_dict["hexahedron"])
                    * summaries[e["step"]]["element_edge_mm"] ** 3,
                    summaries[e["step"]]["fe_volume_mm3"],
                    rtol=1e-9,
                )
            else:
                mesh = trimesh.load(io.BytesIO(r.body), file_type=fmt, process=True)
                if e["artifact"] == "surface":
                    key = "surface_volume_mm3" if e["step"] == "preop" else "remaining_volume_mm3"
                    np.testing.assert_allclose(mesh.volume, summaries[e["step"]][key], rtol=1e-4)
                if e["artifact"] == "volume":
                    np.testing.assert_allclose(
                        mesh.volume, summaries["resection_volume"]["volume_mm3"], rtol=1e-4
                    )


def test_example_case_results_json_and_csv(replayed):
    _, session_id, c = replayed["example_lateral_border.json"]
    results = c.get(f"/api/sessions/{session_id}/results.json").json()
    assert [s["step"] for s in results["steps"]] == [
        "preop",
        "delineation",
        "resection_volume",
        "resection",
    ]
    r = c.get(f"/api/sessions/{session_id}/results.csv")
    assert r.headers["Content-Type"].startswith("text/csv")
    rows = list(csv.DictReader(io.StringIO(r.body.decode())))
    removed = [
        row
        for row in rows
        if row["step"] == "resection" and row["quantity"] == "summary.removed_volume_mm3"
    ]
    np.testing.assert_allclose(
        float(removed[0]["value"]), results["steps"][3]["summary"]["removed_volume_mm3"]
    )


def test_step_by_step_equals_replay_then_undo_walks_back(server, replayed):  # noqa: F811
    url, _ = server
    case, replay_id, rc = replayed["example_lateral_border.json"]
    expected = rc.get(f"/api/sessions/{replay_id}").json()["steps"]
    session_id, c = Client(url).new_session()
    for step in case["steps"]:
        job = c.run_step(session_id, step["step"], step["inputs"])
        assert job["status"] == "done", job
    got = c.get(f"/api/sessions/{session_id}").json()["steps"]
    assert got == expected  # deterministic: same inputs, same results
    for k in range(len(case["steps"]) - 1, -1, -1):
        r = c.post(f"/api/sessions/{session_id}/undo")
        assert r.status == 200, r.body
        state = r.json()
        assert [s["step"] for s in state["steps"]] == [s["step"] for s in case["steps"][:k]]
        assert state["next_step"] == case["steps"][k]["step"]
    r = c.post(f"/api/sessions/{session_id}/undo")
    assert r.status == 409 and r.error_code == "nothing_to_undo"
    # redo after undo: the same first step again gives the same result
    c.run_step(session_id, "preop", case["steps"][0]["inputs"])
    assert c.get(f"/api/sessions/{session_id}").json()["steps"] == expected[:1]


def test_readme_documents_every_step_and_input():
    readme = (CASES / "README.md").read_text()
    for spec in registry():
        assert f"### `{spec.name}`" in readme, spec.name
        for key in spec.input_schema.get("properties", {}):
            assert f"`{key}`" in readme, (spec.name, key)
