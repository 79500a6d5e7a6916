"""Run every goal benchmark one after another and print one JSON record of all of them.

The issues' timing goals are measured by separate scripts (``bench_mesh.py``,
``bench_resection.py``, ``bench_solver.py``, ``bench_muscles.py``, ``bench_inverse.py``,
``bench_suture.py``, ``bench_evaluate.py``), each printing its own JSON. This runs them in
turn (never two at once: the machine has two cores), each in its own process, and gathers
their outputs with the machine's state over the whole sitting (``machine.Watch``) and a
``goals`` list: every measured median that has a goal beside it, with whether it is met.
``--markdown`` prints that list as a table instead (for the README).

    python benchmarks/run_all.py [--only suture,muscles] [--out FILE] [--markdown]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

from machine import Watch  # benchmarks/machine.py (run as a script: its folder is on the path)

HERE = Path(__file__).resolve().parent

BENCHMARKS = {
    "mesh": ["bench_mesh.py"],
    "resection": ["bench_resection.py"],
    "solver": ["bench_solver.py"],
    "muscles": ["bench_muscles.py", "--repeats", "5"],
    "inverse": ["bench_inverse.py"],
    "suture": ["bench_suture.py"],
    "evaluate": ["bench_evaluate.py"],
}
"""Name → script and arguments, in the order they run."""

UNITS = {"_s": "s", "_seconds": "s", "_ms": "ms"}


def goals(record: dict, path: str = "") -> list[dict]:
    """Every (median, goal) pair in a benchmark's JSON: a dict holding ``median<unit>`` and
    ``goal<unit>`` (unit ``_s``, ``_seconds`` or ``_ms``) with a goal that is not None."""
    rows = []
    for suffix, unit in UNITS.items():
        median, goal = record.get("median" + suffix), record.get("goal" + suffix)
        if isinstance(median, int | float) and isinstance(goal, int | float):
            rows.append(
                {
                    "what": path.rstrip("."),
                    "median": median,
                    "goal": goal,
                    "unit": unit,
                    "met": median <= goal,
                }
            )
    for key, value in record.items():
        if isinstance(value, dict):
            rows.extend(goals(value, f"{path}{key}."))
    return rows


def run(name: str, command: list[str]) -> dict:
    """One benchmark's JSON output (its stderr passes through); raises on failure."""
    t = time.perf_counter()
    done = subprocess.run(
        [sys.executable, str(HERE / command[0]), *command[1:]],
        stdout=subprocess.PIPE,
        text=True,
        check=False,
    )
    if done.returncode != 0:
        raise SystemExit(f"benchmark {name} failed with status {done.returncode}")
    try:
        out = json.loads(done.stdout)
    except json.JSONDecodeError as exc:
        raise SystemExit(f"benchmark {name} printed no JSON: {exc}") from exc
    out["wall_seconds"] = time.perf_counter() - t
    return out


def markdown(rows: list[dict]) -> str:
    lines = ["| benchmark | median | goal | met |", "| --- | --- | --- | --- |"]
    for r in rows:
        lines.append(
            f"| {r['what']} | {r['median']:.3g} {r['unit']} | {r['goal']:g} {r['unit']} | "
            f"{'yes' if r['met'] else 'no'} |"
        )
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--only", help="comma-separated names: " + ",".join(BENCHMARKS))
    p.add_argument("--out", help="also write the JSON to this file")
    p.add_argument("--markdown", action="store_true", help="print the goals as a table")
    args = p.parse_args()
    names = args.only.split(",") if args.only else list(BENCHMARKS)
    unknown = [n for n in names if n not in BENCHMARKS]
    if unknown:
        p.error(f"unknown benchmark {', '.join(unknown)}; choose from {', '.join(BENCHMARKS)}")
    results, rows = {}, []
    started = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    with Watch() as watch:
        for name in names:
            print(f"running {name} ...", file=sys.stderr, flush=True)
            results[name] = run(name, BENCHMARKS[name])
            rows.extend(goals(results[name], f"{name}."))
    record = {
        "benchmark": "run_all",
        "commit": subprocess.run(
            ["git", "-C", str(HERE), "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            check=False,
        ).stdout.strip()
        or None,
        "started_utc": started,
        "goals": rows,
        "results": results,
        "machine_state": watch.record(),
    }
    text = json.dumps(record, indent=1)
    if args.out:
        Path(args.out).write_text(text + "\n")
    print(markdown(rows) if args.markdown else text)


if __name__ == "__main__":
    main()
