"""Benchmark: voxel mesh with embedding and fixed nodes (goal at 16 mm^3: <= 1 s on 2 cores).

Prints JSON: median and all timings of several runs per element volume."""

from __future__ import annotations

import argparse
import json
import statistics
import time


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args()
    from sim.tongue import preop_surface, reference_attachments
    from sim.voxel import voxelize

    t = time.perf_counter()
    surface = preop_surface()
    surface_seconds = time.perf_counter() - t
    att = reference_attachments()
    results = {"surface_seconds": surface_seconds, "voxel": {}}
    for ev in (16, 39, 141):
        times = []
        for _ in range(args.repeats):
            t = time.perf_counter()
            vm = voxelize(surface.vertices, surface.faces, ev * 1e-9, att)
            times.append(time.perf_counter() - t)
        results["voxel"][f"{ev}mm3"] = {
            "median_seconds": statistics.median(times),
            "seconds": times,
            "elements": vm.mesh.element_count,
            "goal_seconds": 1.0 if ev == 16 else None,
        }
    print(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
