"""kill -9 in the middle of a computation, then restart on the same data dir: every saved step
is still there (and its meshes are recomputed identically), the half-finished step is reported
interrupted, never done, and the session carries on."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time

from test_api_client import Client, load_case

CASE = load_case("example_lateral_border.json")


def start_server(data_dir) -> tuple[subprocess.Popen, str]:
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "app",
            "serve",
            "--api-port",
            "0",
            "--port",
            "0",
            "--data-dir",
            str(data_dir),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    deadline = time.monotonic() + 60
    lines = []
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        lines.append(line)
        m = re.search(r"API: (http://127\.0\.0\.1:\d+)/api", line)
        if m:
            return proc, m.group(1)
    proc.kill()
    raise AssertionError("server did not start:\n" + "".join(lines))


def test_kill_9_mid_job_then_restart(tmp_path):
    proc, url = start_server(tmp_path)
    try:
        session_id, c = Client(url).new_session()
        for step in CASE["steps"][:3]:
            assert c.run_step(session_id, step["step"], step["inputs"])["status"] == "done"
        before = c.get(f"/api/sessions/{session_id}").json()
        stl = c.get(f"/api/sessions/{session_id}/exports/resection_volume/volume.stl").body
        # the resection builds the muscle field first in a fresh process: seconds of work
        r = c.post(f"/api/sessions/{session_id}/steps/resection", {})
        assert r.status == 202, r.body
        job_id = r.json()["job"]["job_id"]
        deadline = time.monotonic() + 60
        while c.get(f"/api/sessions/{session_id}/jobs/{job_id}").json()["status"] != "running":
            assert time.monotonic() < deadline
            time.sleep(0.01)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
    finally:
        proc.kill()
        proc.wait(10)
        proc.stdout.close()

    proc, url = start_server(tmp_path)
    try:
        c = Client(url, c.token)
        state = c.get(f"/api/sessions/{session_id}").json()
        assert state["steps"] == before["steps"]
        assert state["step_reached"] == "resection_volume"
        assert state["next_step"] == "resection" and not state["busy"]
        assert state["last_job"]["job_id"] == job_id
        assert state["last_job"]["status"] == "interrupted"
        job = c.get(f"/api/sessions/{session_id}/jobs/{job_id}").json()
        assert job["status"] == "interrupted" and job["step"] == "resection"
        plan = c.get(f"/api/sessions/{session_id}/plan").json()
        assert [s["step"] for s in plan["steps"]] == ["preop", "delineation", "resection_volume"]
        # values are recomputed from the recorded inputs: the same mesh file
        again = c.get(f"/api/sessions/{session_id}/exports/resection_volume/volume.stl").body
        assert again == stl
        # and the plan carries on from the last saved step
        r = c.post(f"/api/sessions/{session_id}/undo")
        assert r.status == 200 and r.json()["step_reached"] == "delineation"
        job = c.run_step(session_id, "resection_volume", {"apex_depth_mm": 8})
        assert job["status"] == "done"
    finally:
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(20) == 0
        proc.stdout.close()
