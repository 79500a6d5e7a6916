"""``glossplan simulate``: deform the built-in tongue (static equilibrium or dynamics).

The command is three steps, each a function that later drive options (muscles, excitation
files) extend: :func:`build_setup` turns the arguments into a model, loads and a tip point;
:func:`simulate_setup` runs the solver; :func:`summarize` / :func:`format_text` report.
Lengths in the output are millimetres (``_mm``).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

MM3 = 1e-9  # m^3 per mm^3


def add_parser(sub) -> None:
    p = sub.add_parser("simulate", help="simulate the built-in tongue under gravity")
    p.add_argument(
        "--gravity-only",
        action="store_true",
        help="gravity is the only load (no muscle activation)",
    )
    p.add_argument(
        "--model",
        choices=("voxel", "reference"),
        default="voxel",
        help="voxel: hex mesh generated from the tongue surface; reference: the Buchaillard "
        "hex mesh itself (default voxel)",
    )
    p.add_argument(
        "--element-volume",
        type=float,
        default=16.0,
        metavar="MM3",
        help="voxel element volume in mm^3 (default 16; voxel model only)",
    )
    p.add_argument(
        "--bulk-modulus",
        type=float,
        default=None,
        metavar="PA",
        help="bulk modulus kappa in Pa (default 100 x C10 = 103700)",
    )
    p.add_argument(
        "--dynamic",
        type=float,
        default=None,
        metavar="SECONDS",
        help="simulate this many seconds of implicit-Euler dynamics from rest instead of "
        "solving for static equilibrium",
    )
    p.add_argument("--device", default=None, help="Warp device (cpu, cuda); default cpu")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(run=run)


@dataclass(frozen=True)
class SimulationSetup:
    """What to simulate: an FE model, its loads, and how to find the tongue tip (a function
    of nodal positions (N, 3) m returning (3,) m)."""

    label: str
    model: object  # sim.fem.model.FEModel
    loads: object  # sim.fem.loads.Loads
    tip: Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True)
class SimulationOutcome:
    x: np.ndarray
    converged: bool
    newton_iterations: int
    seconds: float
    steps: int


def check_arguments(args) -> None:
    """Reject bad arguments before any work is done (raises ValueError)."""
    if not args.gravity_only:
        raise ValueError("say what drives the simulation: --gravity-only")
    if args.model == "voxel" and not args.element_volume > 0:
        raise ValueError(f"--element-volume must be positive, got {args.element_volume} mm^3")
    if args.bulk_modulus is not None and not (
        np.isfinite(args.bulk_modulus) and args.bulk_modulus > 0
    ):
        raise ValueError(f"--bulk-modulus must be positive, got {args.bulk_modulus} Pa")
    if args.dynamic is not None and not (np.isfinite(args.dynamic) and args.dynamic > 0):
        raise ValueError(f"--dynamic must be a positive number of seconds, got {args.dynamic}")


def build_setup(args) -> SimulationSetup:
    """The model, loads and tip point the arguments describe."""
    from sim.fem.loads import Loads
    from sim.fem.material import MooneyRivlin
    from sim.fem.model import FEModel

    material = MooneyRivlin(bulk_modulus=args.bulk_modulus)
    if args.model == "reference":
        from sim.reference import load_reference
        from sim.tongue import reference_hexmesh

        ref = load_reference()
        mesh = reference_hexmesh(ref)
        tip_node = ref.named_nodes["tip"]
        label = "reference hex mesh (Buchaillard 2009)"

        def tip(x: np.ndarray) -> np.ndarray:
            return x[tip_node]

    else:
        from sim.tongue import preop_voxel_mesh

        vm = preop_voxel_mesh(args.element_volume * MM3)
        mesh = vm.mesh
        label = f"voxel mesh, {args.element_volume:g} mm^3 elements"

        def tip(x: np.ndarray) -> np.ndarray:
            return vm.tip.positions(mesh.hexes, x)[0]

    model = FEModel.from_mesh(mesh, material=material)
    return SimulationSetup(label=label, model=model, loads=Loads(), tip=tip)


def simulate_setup(setup: SimulationSetup, args) -> SimulationOutcome:
    """Static equilibrium, or ``args.dynamic`` seconds of dynamics from rest."""
    start = time.perf_counter()
    if args.dynamic is None:
        from sim.fem.static import solve_static

        res = solve_static(setup.model, setup.loads, device=args.device)
        return SimulationOutcome(
            x=res.x,
            converged=res.converged,
            newton_iterations=res.iterations,
            seconds=time.perf_counter() - start,
            steps=len(res.load_factors),
        )
    from sim.fem.dynamics import simulate

    x, iterations, steps = setup.model.mesh.nodes, 0, 0
    for state in simulate(setup.model, setup.loads, duration=args.dynamic, device=args.device):
        x, iterations, steps = state.x, iterations + state.iterations, steps + 1
    return SimulationOutcome(
        x=x,
        converged=True,
        newton_iterations=iterations,
        seconds=time.perf_counter() - start,
        steps=steps,
    )


def summarize(setup: SimulationSetup, outcome: SimulationOutcome, args) -> dict:
    """The JSON-ready result (lengths in mm)."""
    mesh = setup.model.mesh
    rest, x = mesh.nodes, outcome.x
    tip0, tip1 = setup.tip(rest), setup.tip(x)
    volume0 = float(mesh.element_volumes().sum())
    volume1 = float(mesh.element_volumes(x).sum())
    return {
        "model": args.model,
        "label": setup.label,
        "mode": "static" if args.dynamic is None else "dynamic",
        "simulated_seconds": args.dynamic,
        "element_count": mesh.element_count,
        "node_count": mesh.node_count,
        "bulk_modulus_pa": setup.model.material.kappa,
        "tip_position_mm": (tip1 * 1e3).tolist(),
        "tip_displacement_mm": ((tip1 - tip0) * 1e3).tolist(),
        "max_displacement_mm": float(np.linalg.norm(x - rest, axis=1).max() * 1e3),
        "volume_change_percent": (volume1 / volume0 - 1.0) * 100.0,
        "converged": bool(outcome.converged),
        "newton_iterations": int(outcome.newton_iterations),
        "steps": int(outcome.steps),
        "seconds": outcome.seconds,
    }


def format_text(summary: dict) -> str:
    d = summary["tip_displacement_mm"]
    p = summary["tip_position_mm"]
    mode = (
        "static equilibrium"
        if summary["mode"] == "static"
        else f"{summary['simulated_seconds']:g} s of dynamics"
    )
    return (
        f"Tongue under gravity, {mode}: {summary['label']}\n"
        f"  elements:          {summary['element_count']:,} ({summary['node_count']:,} nodes)\n"
        f"  tip position:      ({p[0]:.2f}, {p[1]:.2f}, {p[2]:.2f}) mm\n"
        f"  tip displacement:  ({d[0]:.3f}, {d[1]:.3f}, {d[2]:.3f}) mm "
        f"(|d| = {float(np.linalg.norm(d)):.3f} mm)\n"
        f"  max displacement:  {summary['max_displacement_mm']:.3f} mm\n"
        f"  volume change:     {summary['volume_change_percent']:+.3f} %\n"
        f"  converged:         {'yes' if summary['converged'] else 'NO'} "
        f"({summary['newton_iterations']} Newton iterations, {summary['steps']} steps)\n"
        f"  solved in:         {summary['seconds']:.2f} s"
    )


def run(args) -> int:
    from app.cli import CliError
    from sim.fem.dynamics import DynamicSolveError
    from sim.fem.static import StaticSolveError

    check_arguments(args)
    setup = build_setup(args)
    try:
        outcome = simulate_setup(setup, args)
    except (StaticSolveError, DynamicSolveError) as exc:
        raise CliError(str(exc)) from exc
    summary = summarize(setup, outcome, args)
    print(json.dumps(summary, indent=2) if args.json else format_text(summary))
    return 0 if summary["converged"] else 1
