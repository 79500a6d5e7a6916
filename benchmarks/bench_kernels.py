"""Benchmark the Warp FE kernels (internal forces and tangent assembly) on each device; JSON.

For voxel meshes of the built-in tongue at several element volumes, evaluates the internal
forces and the scattered CSR tangent values at a deformed configuration (a smooth
displacement field plus gravity-like sag, with the muscle fibres of no bundle) on every device
asked for, reports the median time of ``--repeats`` evaluations (kernels compiled first) and
checks that the devices agree (max relative difference against the first device).

    python benchmarks/bench_kernels.py --devices cpu,cuda --element-volumes 16,4,1

``--save-meshes DIR`` writes the voxel meshes it builds (``voxel_<mm3>.npz``) and
``--meshes DIR`` reads them instead of building them, for a GPU machine without the mesh
pipeline's dependencies (trimesh, manifold3d): only Warp, NumPy and SciPy are needed there.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time

import numpy as np


def _deformed(nodes: np.ndarray) -> np.ndarray:
    c = nodes.mean(axis=0)
    d = nodes - c
    return nodes + 0.03 * np.stack(
        [np.sin(40 * d[:, 2]) * 0.01, 0.02 * d[:, 0], -0.05 * d[:, 0] ** 2 * 30], axis=1
    )


def _time(fn, repeats: int) -> float:
    fn()  # compile / warm up
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        runs.append(time.perf_counter() - t0)
    return statistics.median(runs)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--devices", default="cpu")
    parser.add_argument("--element-volumes", default="16")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--meshes", help="read voxel_<mm3>.npz meshes from this folder")
    parser.add_argument("--save-meshes", help="write the voxel meshes built to this folder")
    args = parser.parse_args()

    import warp as wp

    from sim.fem.assembly import Evaluator
    from sim.fem.model import FEModel
    from sim.hexmesh import HexMesh

    wp.init()
    devices = args.devices.split(",")
    out = {
        "host": platform.node(),
        "warp": wp.__version__,
        "devices": {d: str(wp.get_device(d)) for d in devices},
        "cases": [],
    }
    for ev in (float(v) for v in args.element_volumes.split(",")):
        name = f"voxel_{ev:g}.npz"
        if args.meshes:
            with np.load(os.path.join(args.meshes, name)) as z:
                mesh = HexMesh(z["nodes"], z["hexes"], z["fixed"])
        else:
            from sim.tongue import preop_voxel_mesh

            mesh = preop_voxel_mesh(ev * 1e-9).mesh
        if args.save_meshes:
            os.makedirs(args.save_meshes, exist_ok=True)
            np.savez(
                os.path.join(args.save_meshes, name),
                nodes=mesh.nodes,
                hexes=mesh.hexes,
                fixed=mesh.fixed,
            )
        model = FEModel.from_mesh(mesh)
        x = _deformed(np.asarray(mesh.nodes))
        case = {
            "element_volume_mm3": ev,
            "elements": mesh.element_count,
            "dofs": 3 * mesh.node_count,
        }
        ref_f = ref_k = None
        for dev in devices:
            ev_ = Evaluator(model, dev)
            f = ev_.forces(x)[0]
            k = ev_.tangent_values(x)
            if dev == "cuda":
                wp.synchronize_device(dev)
            t_f = _time(lambda ev_=ev_, x=x: ev_.forces(x), args.repeats)
            t_k = _time(lambda ev_=ev_, x=x: ev_.tangent_values(x), args.repeats)
            entry = {"forces_s": t_f, "tangent_s": t_k}
            if ref_f is None:
                ref_f, ref_k = f, k
            else:
                entry["max_rel_diff_forces"] = float(
                    np.abs(f - ref_f).max() / max(np.abs(ref_f).max(), 1e-300)
                )
                entry["max_rel_diff_tangent"] = float(
                    np.abs(k - ref_k).max() / max(np.abs(ref_k).max(), 1e-300)
                )
            case[dev] = entry
        out["cases"].append(case)
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
