"""Null surgery: how much of the post-op model's lost mobility comes from re-meshing alone; JSON.

The post-op model is a new FE model of the sutured surface, taken as stress-free, which then
sags under gravity. The suture settles under gravity (paper, issue 7), so unless it is
relieved of gravity first (``SutureParams.unload_gravity``, on by default; off is the paper's
method) that surface already carries one sag, and the post-op model counts gravity twice.
This study removes no tissue: it re-meshes the pre-op tongue's own
surface through the post-op model's path (:func:`sim.postop.build_postop`, the muscle field
carried along), once at rest (``remesh_rest_shape``: must reproduce the pre-op model) and once
in its equilibrium under gravity (``remesh_settled_shape``: what the paper's method does to
the untouched tissue), and drives each with the paper's six maneuvers' excitations (inverse
simulation on the pre-op model). Prints the tip's travelled distance (along the maneuver's
direction) and its straight-line displacement per maneuver and model (mm), and the travelled
distance's change against the pre-op model (%).

    python benchmarks/null_surgery.py [--element-volume 16]
"""

from __future__ import annotations

import argparse
import json
import time
from types import SimpleNamespace

import numpy as np


def main() -> None:
    from app.evaluate import maneuvers_of
    from app.steps.maneuvers import PAPER_MANEUVERS
    from sim.maneuvers import activation_patterns, rest_tip, tip_travel
    from sim.muscles.model import builtin_field, builtin_sigma_max, voxel_model_from
    from sim.postop import build_postop
    from sim.suture.embedded import embedded_points
    from sim.suture.field import deformed_field
    from sim.tongue import preop_surface, preop_voxel_mesh

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--element-volume", type=float, default=16.0, help="mm^3 (default 16)")
    args = p.parse_args()
    start = time.perf_counter()
    volume = args.element_volume * 1e-9
    surface = preop_surface()
    vm = preop_voxel_mesh(volume)
    field = builtin_field()
    preop = voxel_model_from(vm, field, builtin_sigma_max())
    rest = rest_tip(preop)
    shape = embedded_points(vm.surface_embedding, vm.mesh.hexes)
    faces = np.asarray(surface.faces)
    nowhere = np.zeros((1, 3))  # no fibrosis: the scar points do not matter
    models = {"preop": preop}
    for name, x in (("remesh_rest_shape", vm.mesh.nodes), ("remesh_settled_shape", rest[1])):
        plan = SimpleNamespace(
            vertices=shape.values(x),
            faces=faces,
            field=deformed_field(field, vm, x),
            scar_points=nowhere,
        )
        models[name] = build_postop(plan, volume, 0.0, 1.0).tongue
    maneuvers, _ = maneuvers_of({"maneuvers": list(PAPER_MANEUVERS), "fibrosis_variants": []})
    patterns = activation_patterns(preop, maneuvers, rest=rest)
    rests = {name: rest_tip(model) for name, model in models.items()}
    moves = {
        (pattern.maneuver, name): tip_travel(model, pattern, name, None, rests[name])[0]
        for pattern in patterns
        for name, model in models.items()
    }
    travel, displacement = (
        {
            p.maneuver: {n: float(getattr(moves[p.maneuver, n], q) / 1e-3) for n in models}
            for p in patterns
        }
        for q in ("distance", "straight_line")
    )
    change = {
        m: {name: 100.0 * (d / row["preop"] - 1.0) for name, d in row.items() if name != "preop"}
        for m, row in travel.items()
    }
    print(
        json.dumps(
            {
                "study": "null_surgery",
                "element_volume_mm3": args.element_volume,
                "elements": {name: int(m.mesh.element_count) for name, m in models.items()},
                "travelled_distance_mm": travel,
                "straight_line_mm": displacement,
                "change_percent": change,
                "seconds": time.perf_counter() - start,
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
