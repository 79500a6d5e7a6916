"""Benchmark: inverse simulation of the tongue tip with every bundle on the voxel model
(goal at 16 mm^3: <= 10 s on 2 cores).

The target is made by a forward run (a mix of excitations), so it is reachable; the inverse
starts from zero excitation at the passive (gravity-only) equilibrium, which a session
computes once per model and which is timed separately. Prints JSON: median and all timings,
iterations, residual, forward solves, and the one-off model build and passive times."""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np

TRUTH = {"GGP": 0.3, "GGM": 0.1, "SL": 0.2, "TRANS": 0.15, "STY": 0.1}
"""Excitations of the forward run that makes the target (groups: both sides)."""


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--element-volume", type=float, default=16.0, metavar="MM3")
    args = parser.parse_args()
    from sim.inverse.tongue import forward_tracked, tongue_inverse
    from sim.muscles.model import simulate_static, voxel_model

    t = time.perf_counter()
    model = voxel_model(args.element_volume * 1e-9)
    build_seconds = time.perf_counter() - t
    t = time.perf_counter()
    passive = simulate_static(model, {}).x
    passive_seconds = time.perf_counter() - t
    t = time.perf_counter()
    target = forward_tracked(model, TRUTH, start=passive)
    forward_seconds = time.perf_counter() - t
    times, runs = [], []
    for _ in range(args.repeats):
        t = time.perf_counter()
        result = tongue_inverse(model, target, start=passive)
        times.append(time.perf_counter() - t)
        runs.append(result)
    rest = model.tip_position(passive)
    print(
        json.dumps(
            {
                "element_volume_mm3": args.element_volume,
                "elements": model.mesh.element_count,
                "controls": len(runs[-1].excitations),
                "model_build_seconds": build_seconds,
                "passive_equilibrium_seconds": passive_seconds,
                "forward_seconds": forward_seconds,
                "target_from_passive_mm": float(np.linalg.norm(target[0] - rest) * 1e3),
                "median_seconds": statistics.median(times),
                "seconds": times,
                "iterations": [r.iterations for r in runs],
                "residual_mm": [r.residual * 1e3 for r in runs],
                "reachable": [r.reachable for r in runs],
                "goal_seconds": 10.0 if args.element_volume == 16.0 else None,
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
