"""Survey of the static Newton solver's work over many muscle solves; prints JSON.

The Newton shift's heuristics (:class:`sim.fem.static.NewtonShift`) act chaotically: a
change of one constant moves single solves by a factor of two either way (GGP at 50 % from
rest took 17, 9, 14 and 12 factorisations with the first shift at 0.6, 1, 2 and 3). A
change is judged on this survey's totals, never on one solve: each element-muscle group
(and, with ``--strings``, STY) at each excitation level, from rest and from the passive
equilibrium, at 16 mm^3 unless ``--element-volume`` says otherwise. Prints per solve the
factorisations (failed Cholesky tests included), Newton iterations, conjugate-gradient
steps of inexact Newton directions and seconds, and the totals; a solve without equilibrium
counts as failed.

    python benchmarks/newton_survey.py [--element-volume 16] [--levels 0.4,0.5,0.6] [--strings]
"""

from __future__ import annotations

import argparse
import json
import time

GROUPS = ("GGP", "GGM", "GGA", "GH", "MH", "HG", "VERT", "TRANS", "IL", "SL")


def main() -> None:
    from sim.muscles.model import MuscleSolveError, simulate_static, tongue_model

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--element-volume", type=float, default=16.0, help="mm^3 (default 16)")
    p.add_argument("--levels", default="0.4,0.5,0.6", help="excitations (default 0.4,0.5,0.6)")
    p.add_argument("--strings", action="store_true", help="also the styloglossus (slow)")
    args = p.parse_args()
    levels = [float(v) for v in args.levels.split(",")]
    groups = GROUPS + (("STY",) if args.strings else ())
    model = tongue_model("voxel", args.element_volume * 1e-9)
    passive = simulate_static(model, {})  # also compiles or loads the kernels
    solves = []
    for start_name, start in (("rest", None), ("passive", passive.x)):
        for level in levels:
            for g in groups:
                t0 = time.perf_counter()
                try:
                    res = simulate_static(model, {g: level}, start=start)
                    row = {
                        "factorizations": res.static.factorizations,
                        "iterations": res.iterations,
                        "krylov_iterations": res.static.krylov_iterations,
                    }
                except MuscleSolveError as exc:
                    row = {"failed": str(exc)[:200]}
                row.update(start=start_name, group=g, level=level, seconds=time.perf_counter() - t0)
                solves.append(row)
    done = [s for s in solves if "failed" not in s]
    print(
        json.dumps(
            {
                "benchmark": "newton_survey",
                "element_volume_mm3": args.element_volume,
                "solves": len(solves),
                "failed": len(solves) - len(done),
                "total_factorizations": sum(s["factorizations"] for s in done),
                "total_iterations": sum(s["iterations"] for s in done),
                "total_krylov_iterations": sum(s["krylov_iterations"] for s in done),
                "total_seconds": sum(s["seconds"] for s in solves),
                "by_start": {
                    name: sum(s["factorizations"] for s in done if s["start"] == name)
                    for name in ("rest", "passive")
                },
                "per_solve": solves,
            },
            indent=1,
        )
    )


if __name__ == "__main__":
    main()
