"""Benchmark: the whole patient-case evaluation (``glossplan evaluate``) at 16 mm^3: surgery
(resection, suture, post-op model), 6 inverse solves on the pre-op model and 42 forward solves
on the post-op variants, plus the report files (goal <= 3 minutes on 2 cores).

Prints JSON: the median and every run's total seconds, the seconds per stage of each run, and
the travelled distances of the last run (mm). ``$GLOSSPLAN_PARALLEL_SOLVES=1`` runs the
solves one at a time (``parallel_solves`` in the output: how many ran at once)."""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

from machine import Watch  # benchmarks/machine.py (run as a script: its folder is on the path)

CASE = Path(__file__).resolve().parents[1] / "cases" / "patient_t1_right.json"


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--element-volume", type=float, default=16.0, metavar="MM3")
    parser.add_argument("--case", default=str(CASE))
    args = parser.parse_args()
    from app.evaluate import evaluate_case, load_case, write_outputs
    from sim.tasks import solve_workers

    case = load_case(args.case)
    runs = []
    with Watch() as watch:
        for _ in range(args.repeats):
            with tempfile.TemporaryDirectory() as out:
                t = time.perf_counter()
                evaluation = evaluate_case(case, args.element_volume)
                paths = write_outputs(evaluation, out)
                total = time.perf_counter() - t
                results = json.loads(Path(paths["results.json"]).read_text())
            runs.append((total, results))
    totals = [t for t, _ in runs]
    last = runs[-1][1]
    print(
        json.dumps(
            {
                "element_volume_mm3": args.element_volume,
                "postop_elements": last["postop"]["element_count"],
                "maneuvers": len(last["maneuvers"]),
                "variants": len(last["variants"]),
                "forward_solves": len(last["maneuvers"]) * (len(last["variants"]) - 1),
                "median_seconds": statistics.median(totals),
                "seconds": totals,
                "stages_seconds": [r["stages"] for _, r in runs],
                "travelled_distance_mm": last["maneuvers"],  # along the direction
                "straight_line_mm": {
                    m: {v: t["straight_line_mm"] for v, t in row.items()}
                    for m, row in last["travel"].items()
                },
                "goal_seconds": 180.0 if args.element_volume == 16.0 else None,
                "parallel_solves": solve_workers(),
                "machine_state": watch.record(),
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
