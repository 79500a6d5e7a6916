"""The quick benchmark scripts still run on the built-in tongue and print consistent JSON.

Timings are not asserted (they live in the benchmarks' JSON); these guard against a script
that no longer runs: ``bench_resection.py`` stopped at its first click from 19 December, when
the surface was made mirror-symmetric and a three-point chain along the border came to
enclose no face, and nothing noticed until the next full sitting."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

BENCHMARKS = Path(__file__).resolve().parent.parent / "benchmarks"


def _run(script: str, *args: str) -> dict:
    out = subprocess.run(
        [sys.executable, str(BENCHMARKS / script), *args],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout)


def test_bench_resection_runs_and_removes_what_the_volume_holds():
    d = _run("bench_resection.py", "--repeats", "1")
    sel, vol, cut = d["selection"], d["volume"], d["resection"]
    assert len(sel["ms"]) == 10  # one timing per click, 3..12 points, refused ones included
    assert 0 <= sel["refused_clicks"] < len(sel["ms"])
    assert sel["selected_faces"] > 0 and sel["area_mm2"] > 0
    # the removed tissue is the part of the resection volume inside the tongue: no more than
    # the volume, and most of it (the volume is built under the selected surface)
    assert 0.5 * vol["volume_mm3"] < cut["removed_volume_mm3"] <= vol["volume_mm3"] * 1.001
    # re-voxelised at 16 mm^3: the elements lost hold about the removed volume
    from sim.tongue import preop_surface, reference_attachments
    from sim.voxel import voxelize

    surface = preop_surface()
    before = voxelize(surface.vertices, surface.faces, 16e-9, reference_attachments())
    lost = (before.mesh.element_count - cut["elements"]) * cut["element_volume_mm3"]
    np.testing.assert_allclose(lost, cut["removed_volume_mm3"], rtol=0.25)
    assert 0 < cut["field_samples_removed"] < cut["field_samples"]


def test_bench_mesh_runs_and_finer_meshes_have_more_elements():
    d = _run("bench_mesh.py", "--repeats", "1")
    counts = [d["voxel"][k]["elements"] for k in ("141mm3", "39mm3", "16mm3")]
    assert counts == sorted(counts) and counts[0] > 0
    # a voxel mesh of the same tongue: element count times element volume is about the same
    volumes = [n * v for n, v in zip(counts, (141.0, 39.0, 16.0), strict=True)]
    np.testing.assert_allclose(volumes, volumes[-1], rtol=0.1)
