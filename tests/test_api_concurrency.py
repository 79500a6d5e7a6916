"""20 sessions plan a resection at once over loopback (one thread each): no errors, and each
session gets exactly the result of the same plan run alone (sessions do not interfere)."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np
from test_api_client import Client, load_case, server  # noqa: F401 -- fixture

from sim.resection import lateral_border_chain
from sim.tongue import preop_surface

CASE = load_case("example_lateral_border.json")
SESSIONS = 20


def plan_for(side: str) -> list[dict]:
    steps = [dict(s) for s in CASE["steps"]]
    if side == "left":
        chain = lateral_border_chain(preop_surface(), "left") * 1e3
        steps[1] = {"step": "delineation", "inputs": {"points_mm": chain.tolist()}}
    return steps


def run_plan(url: str, steps: list[dict]) -> list[dict]:
    session_id, c = Client(url, timeout=120).new_session()
    for step in steps:
        job = c.run_step(session_id, step["step"], step["inputs"])
        assert job["status"] == "done", job
    state = c.get(f"/api/sessions/{session_id}").json()
    assert state["step_reached"] == "resection" and not state["busy"]
    return state["steps"]


def test_twenty_sessions_at_once(server):  # noqa: F811
    url, _ = server
    plans = {side: plan_for(side) for side in ("right", "left")}
    alone = {side: run_plan(url, plans[side]) for side in plans}
    sides = ["right" if i % 2 == 0 else "left" for i in range(SESSIONS)]
    with ThreadPoolExecutor(max_workers=SESSIONS) as pool:
        futures = [pool.submit(run_plan, url, plans[side]) for side in sides]
        results = [f.result(timeout=300) for f in futures]
    for side, steps in zip(sides, results, strict=True):
        assert steps == alone[side]
    right = alone["right"][-1]["summary"]
    left = alone["left"][-1]["summary"]
    assert right["removed_volume_mm3"] > 0 and left["removed_volume_mm3"] > 0
    np.testing.assert_allclose(
        right["remaining_volume_mm3"],
        right["original_volume_mm3"] - right["removed_volume_mm3"],
        rtol=0.01,
    )
