"""Benchmark forward muscle simulation; prints JSON.

Cases (goal from issue 4):
  voxel16_<muscle>      16 mm^3 voxel model, one muscle group at 50 %, static, gravity on
                        goal <= 2 s
  reference_<muscle>    the Buchaillard model (740 hexes, string muscles), same excitation

The model (mesh, muscle field, element muscles) is built first (``setup_s``, cached field
included), then the static solve from rest is timed ``--repeats`` times (median reported;
Warp kernels already compiled by the passive solve), and the same solve started from the
passive equilibrium (``from_passive_*``: how the planner runs it, the rest shape being known).

    python benchmarks/bench_muscles.py [--muscle GGP] [--device cpu|cuda] [--repeats 3] [--quick]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time

from machine import Watch  # benchmarks/machine.py (run as a script: its folder is on the path)


def run_case(kind: str, element_volume_mm3: float, muscle: str, device: str, repeats: int):
    from sim.fem.kernels import ensure_device
    from sim.muscles.model import simulate_static, tongue_model

    ensure_device(device)
    t0 = time.perf_counter()
    model = tongue_model(kind, element_volume_mm3 * 1e-9 if kind == "voxel" else None)
    _ = model.discretization
    setup = time.perf_counter() - t0
    passive = simulate_static(model, {}, device=device)  # also compiles or loads the kernels
    runs, res = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        res = simulate_static(model, {muscle: 0.5}, device=device)
        runs.append(time.perf_counter() - t0)
    warm, warm_res = [], None  # as the planner runs it: from the passive equilibrium it shows
    for _ in range(repeats):
        t0 = time.perf_counter()
        warm_res = simulate_static(model, {muscle: 0.5}, start=passive.x, device=device)
        warm.append(time.perf_counter() - t0)
    tip0 = model.tip_position(model.mesh.nodes)
    return {
        "from_passive_median_s": statistics.median(warm),
        "from_passive_runs_s": warm,
        "from_passive_newton_iterations": warm_res.iterations,
        "elements": model.mesh.element_count,
        "fibre_entries": len(model.fibres),
        "string_segments": len(model.strings.strings.segments),
        "setup_s": setup,
        "median_s": statistics.median(runs),
        "runs_s": runs,
        "newton_iterations": res.iterations,
        "factorizations": res.static.factorizations,
        "load_steps": len(res.static.load_factors),
        "tip_displacement_mm": ((res.tip - tip0) * 1e3).tolist(),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--muscle", default="GGP", help="group or bundle at 50 %% (default GGP)")
    p.add_argument("--device", default=os.environ.get("GLOSSPLAN_DEVICE", "cpu"))
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--quick", action="store_true", help="141 mm^3 instead of 16 (for CI)")
    args = p.parse_args()
    volume = 141.0 if args.quick else 16.0
    with Watch() as watch:
        cases = {
            f"reference_{args.muscle}": run_case(
                "reference", 0.0, args.muscle, args.device, args.repeats
            ),
            f"voxel{volume:g}_{args.muscle}": run_case(
                "voxel", volume, args.muscle, args.device, args.repeats
            ),
        }
        cases[f"voxel{volume:g}_{args.muscle}"]["goal_s"] = 2.0 if volume == 16.0 else None
    out = {
        "benchmark": "muscles",
        "device": args.device,
        "machine": platform.machine(),
        "cpus": os.cpu_count(),
        "muscle": args.muscle,
        "excitation": 0.5,
        "cases": cases,
        "machine_state": watch.record(),
    }
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
