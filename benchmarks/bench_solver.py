"""Benchmark the FE solver on the built-in tongue under gravity; prints JSON.

Cases (goals from issue 3, on the 2-core development machine):
  reference_static  the Buchaillard hex mesh (740 elements), static       goal <= 0.3 s
  voxel16_static    16 mm^3 voxel mesh (~6,400 elements), static          goal <= 2 s
  voxel16_dynamic   1 s of implicit-Euler dynamics at 16 mm^3 (100 steps) goal <= 10 s

Each case runs in its own subprocess (so peak memory is per case): the mesh and model are
built first (``setup_s``), then the solve is timed ``--repeats`` times (median reported;
kernels already compiled). ``--cold-compile`` also times compiling the Warp kernels into an
empty cache. ``--quick`` runs small versions (141 mm^3, 0.1 s) for CI.

    python benchmarks/bench_solver.py [--device cpu|cuda] [--repeats 3] [--quick]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import platform
import resource
import statistics
import tempfile
import time


def _build(case: str, element_volume_mm3: float):
    from sim.fem.model import FEModel
    from sim.tongue import preop_voxel_mesh, reference_hexmesh

    if case.startswith("reference"):
        mesh = reference_hexmesh()
    else:
        mesh = preop_voxel_mesh(element_volume_mm3 * 1e-9).mesh
    return FEModel.from_mesh(mesh)


def _run_case(
    case: str, element_volume_mm3: float, seconds: float, device: str, repeats: int, queue
):
    from sim.fem.dynamics import simulate
    from sim.fem.kernels import ensure_device
    from sim.fem.static import solve_static

    ensure_device(device)
    t0 = time.perf_counter()
    model = _build(case, element_volume_mm3)
    setup = time.perf_counter() - t0
    runs, iterations, extra = [], None, {}
    for _ in range(repeats):
        t0 = time.perf_counter()
        if case.endswith("static"):
            res = solve_static(model, device=device)
            iterations = res.iterations
            extra = {"factorizations": res.factorizations, "assemblies": res.assemblies}
        else:
            iterations, steps = 0, 0
            for state in simulate(model, duration=seconds, device=device):
                iterations += state.iterations
                steps += 1
            extra = {"steps": steps, "simulated_seconds": seconds}
        runs.append(time.perf_counter() - t0)
    queue.put(
        {
            "elements": model.mesh.element_count,
            "dofs": 3 * model.mesh.node_count,
            "setup_s": setup,
            "median_s": statistics.median(runs),
            "runs_s": runs,
            "newton_iterations": iterations,
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
            **extra,
        }
    )


def _cold_compile(device: str, queue) -> None:
    import warp as wp

    with tempfile.TemporaryDirectory() as cache:
        wp.config.kernel_cache_dir = cache
        wp.config.log_level = wp.LOG_WARNING
        wp.init()
        import sim.fem.kernels  # noqa: F401

        t0 = time.perf_counter()
        wp.load_module("sim.fem.kernels", device=device)
        queue.put({"seconds": time.perf_counter() - t0})


def _in_subprocess(target, *args) -> dict:
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    proc = ctx.Process(target=target, args=(*args, queue))
    proc.start()
    result = queue.get()
    proc.join()
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--quick", action="store_true", help="small sizes for CI")
    parser.add_argument("--cold-compile", action="store_true")
    parser.add_argument("--case", action="append", help="run only this case (repeatable)")
    args = parser.parse_args()
    ev, seconds = (141.0, 0.1) if args.quick else (16.0, 1.0)
    tag = f"voxel{ev:g}"
    cases = {
        "reference_static": (0.3, 0.0),
        f"{tag}_static": (2.0, 0.0),
        f"{tag}_dynamic": (10.0, seconds),
    }
    out = {
        "device": args.device,
        "machine": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "load_average_1min": os.getloadavg()[0],
        "repeats": args.repeats,
        "cases": {},
    }
    if args.cold_compile:
        out["cold_compile_s"] = _in_subprocess(_cold_compile, args.device)["seconds"]
    for name, (goal, sim_seconds) in cases.items():
        if args.case and name not in args.case:
            continue
        result = _in_subprocess(_run_case, name, ev, sim_seconds, args.device, args.repeats)
        result["goal_s"] = goal if not args.quick or name.startswith("reference") else None
        out["cases"][name] = result
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
