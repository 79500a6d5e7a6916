"""Benchmark: virtual resection on the built-in tongue (about 11.7k triangles).

Goals (2 cores): selection update after a click <= 50 ms, volume update after a parameter
change <= 30 ms, resection (boolean, re-voxelisation at 16 mm^3, muscle-field filtering)
<= 1 s. Prints JSON: medians and all timings in milliseconds."""

from __future__ import annotations

import argparse
import json
import statistics
import time


def _timed(fn, *args, **kwargs):
    t = time.perf_counter()
    out = fn(*args, **kwargs)
    return out, 1e3 * (time.perf_counter() - t)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--no-field", action="store_true", help="resect without a muscle field")
    args = parser.parse_args()
    from sim.resection import (
        EmptySelectionError,
        ResectionParams,
        delineate,
        lateral_border_chain,
        resect,
        resection_volume,
        surface_index,
    )
    from sim.tongue import preop_surface, reference_attachments

    surface = preop_surface()
    attachments = reference_attachments()
    index, index_ms = _timed(surface_index, surface)
    chain = lateral_border_chain(surface, side="right", length=0.02, points=12)

    # a click adds a point: re-delineate the growing chain (3..12 points). The first
    # points lie nearly on a line along the border, and a chain that encloses no face is
    # refused (EmptySelectionError, as the UI shows it): that click is timed all the same.
    clicks, refused = [], 0
    for _ in range(args.repeats):
        for n in range(3, len(chain) + 1):
            t = time.perf_counter()
            try:
                delineate(surface, chain[:n], index)
            except EmptySelectionError:
                refused += 1
            clicks.append(1e3 * (time.perf_counter() - t))
    unindexed = [_timed(delineate, surface, chain)[1] for _ in range(args.repeats)]
    selection = delineate(surface, chain, index)

    depths = [0.006 + 0.001 * i for i in range(10)]
    changes = []
    for _ in range(args.repeats):
        for d in depths:
            params = ResectionParams(apex_depth=d, halfway_depth=0.4 * d)
            volume, ms = _timed(resection_volume, surface, selection, params)
            changes.append(ms)
    volume = resection_volume(surface, selection)

    field = None
    if not args.no_field:
        from sim.muscles.model import builtin_field

        field = builtin_field()
    cuts = []
    for _ in range(args.repeats):
        result, ms = _timed(resect, surface, volume, 16e-9, attachments, field)
        cuts.append(ms)

    out = {
        "surface_triangles": int(len(surface.faces)),
        "surface_index_ms": index_ms,
        "selection": {
            "median_ms": statistics.median(clicks),
            "goal_ms": 50.0,
            "ms": clicks,
            "refused_clicks": refused,
            "without_index_median_ms": statistics.median(unindexed),
            "selected_faces": int(len(selection.faces)),
            "border_vertices": int(len(selection.border)),
            "area_mm2": selection.area * 1e6,
        },
        "volume": {
            "median_ms": statistics.median(changes),
            "goal_ms": 30.0,
            "ms": changes,
            "volume_mm3": volume.volume * 1e9,
        },
        "resection": {
            "median_ms": statistics.median(cuts),
            "goal_ms": 1000.0,
            "ms": cuts,
            "element_volume_mm3": 16.0,
            "elements": int(result.voxel_mesh.mesh.element_count),
            "removed_volume_mm3": result.removed_volume * 1e9,
            "field_samples": None if field is None else len(field),
            "field_samples_removed": result.field_removed,
        },
    }
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
