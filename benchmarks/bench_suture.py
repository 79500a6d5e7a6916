"""Benchmark: suturing a ~2 cm right lateral-border resection of the built-in tongue at
16 mm^3 (stages 1-2 and closing the hole; goal <= 20 s on 2 cores), and the post-op model
(new FE mesh, element muscles, 7 mm fibrosis; goal <= 2 s).

Prints JSON: medians and all timings, with the suture's quality numbers (mm)."""

from __future__ import annotations

import argparse
import json
import statistics
import time

MM = 1e-3
MM3 = 1e-9


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--element-volume-mm3", type=float, default=16.0)
    args = parser.parse_args()
    from sim.muscles.model import builtin_field, builtin_sigma_max
    from sim.postop import build_postop
    from sim.resection import delineate, lateral_border_chain, resect, resection_volume
    from sim.suture import SutureResult, suture
    from sim.tongue import preop_surface, reference_attachments

    ev = args.element_volume_mm3 * MM3
    surface = preop_surface()
    field = builtin_field()
    builtin_sigma_max()
    selection = delineate(surface, lateral_border_chain(surface, length=0.02))
    resection = resect(
        surface, resection_volume(surface, selection), ev, reference_attachments(), field
    )
    suture_times, postop_times, result, frames = [], [], None, 0
    for _ in range(args.repeats):
        t = time.perf_counter()
        frames = 0
        for item in suture(resection):
            if isinstance(item, SutureResult):
                result = item
            else:
                frames += 1
        suture_times.append(time.perf_counter() - t)
    for _ in range(args.repeats):
        t = time.perf_counter()
        postop = build_postop(result, ev, 7 * MM, 6.0)
        postop_times.append(time.perf_counter() - t)
    print(
        json.dumps(
            {
                "element_volume_mm3": args.element_volume_mm3,
                "elements": int(resection.voxel_mesh.mesh.element_count),
                "resected_volume_mm3": resection.removed_volume / MM3,
                "suture": {
                    "median_seconds": statistics.median(suture_times),
                    "seconds": suture_times,
                    "goal_seconds": 20.0,
                    "frames": frames,
                    "pull_steps": result.pull_steps,
                    "settle_steps": result.settle_steps,
                    "max_gap_mm": result.max_gap_m / MM,
                    "self_intersections": result.self_intersections,
                    "stalls": len(result.stalls),
                    "volume_error_percent": 100
                    * (result.volume / (resection.original_volume - resection.removed_volume) - 1),
                },
                "postop": {
                    "median_seconds": statistics.median(postop_times),
                    "seconds": postop_times,
                    "goal_seconds": 2.0,
                    "elements": int(postop.voxel.mesh.element_count),
                    "fibrosis_elements_7mm": postop.fibrosis_count,
                    "muscle_entries": len(postop.tongue.fibres),
                },
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
