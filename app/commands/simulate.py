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
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from app.commands.outputs import output_file
from app.commands.values import element_volume_mm3

MIN_BULK_MODULUS = 4.0 / 3.0 * 1037.0
"""Smallest ``--bulk-modulus``, Pa: 2/3 of the tongue's small-strain shear modulus 2 C10,
Poisson's ratio 0 (below it the tissue would be auxetic: 1e-300 Pa "converged" with the
tongue 36 % smaller)."""
MAX_BULK_MODULUS = 1e10
"""Largest ``--bulk-modulus``, Pa: 10^7 times the tongue's shear coefficient C10 = 1037 Pa
(the solver is verified to 10^5 times; far beyond, the tangent is singular in floating
point or the volume constraint swamps every other force)."""
MAX_DYNAMIC_S = 60.0
"""Longest ``--dynamic`` run, s of simulated time (a tongue movement takes about one)."""
DYNAMIC_STEP_S = 0.01
"""The dynamics' time step, s (:class:`sim.fem.dynamics.DynamicsOptions`): ``--dynamic`` is a
whole number of them."""

MM3 = 1e-9  # m^3 per mm^3
DEFAULT_ELEMENT_VOLUME_MM3 = 16.0
"""The voxel model's element volume without ``--element-volume`` (the paper's finest)."""


def add_parser(sub) -> None:
    p = sub.add_parser(
        "simulate",
        help="deform the built-in tongue: static equilibrium under gravity or muscle "
        "excitations, or dynamics (also from an excitation file)",
    )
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
        default=None,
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
        f"solving for static equilibrium (whole {DYNAMIC_STEP_S * 1e3:g} ms time steps)",
    )
    p.add_argument(
        "--muscle",
        action="append",
        default=[],
        metavar="NAME=VAL",
        help="excite a muscle group (GGP: both sides) or bundle (GGP_L) with VAL in [0, 1]; "
        "repeatable. Groups: GGP GGM GGA STY GH MH HG VERT TRANS IL SL, each with _L and _R "
        "bundles except SL (one midline bundle). A group's value adds to its bundles' own, "
        "capped at 1 (as ArtiSynth adds exciters)",
    )
    p.add_argument(
        "--excitations",
        default=None,
        metavar="FILE.csv",
        help="time-varying excitations for --dynamic: a 'time' column (s) and one column per "
        "group or bundle, linearly interpolated",
    )
    p.add_argument(
        "--trajectory",
        default=None,
        metavar="FILE",
        help="with --excitations: write the tip trajectory to FILE (.csv or .json, mm)",
    )
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace the --trajectory file if it exists (otherwise it is refused)",
    )
    p.add_argument("--no-gravity", action="store_true", help="switch gravity off (muscle runs)")
    p.add_argument("--device", default=None, help="Warp device (cpu, cuda); default cpu")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(run=run)


@dataclass(frozen=True)
class SimulationSetup:
    """What to simulate: an FE model, its loads, and how to find the tongue tip (a function
    of nodal positions (N, 3) m returning (3,) m); ``bundle_excitations``: each excited
    bundle's excitation as the model takes it (a group's value plus a bundle's own, capped
    at 1), for a --muscle run."""

    label: str
    model: object  # sim.fem.model.FEModel
    loads: object  # sim.fem.loads.Loads
    tip: Callable[[np.ndarray], np.ndarray]
    bundle_excitations: dict = field(default_factory=dict)


@dataclass(frozen=True)
class SimulationOutcome:
    x: np.ndarray
    converged: bool
    newton_iterations: int
    seconds: float
    steps: int


def check_arguments(args) -> None:
    """Reject bad arguments before any work is done (raises ValueError)."""
    driven = bool(args.muscle) or args.excitations is not None
    if not args.gravity_only and not driven:
        raise ValueError(
            "say what drives the simulation: --gravity-only, --muscle NAME=VAL or --excitations"
        )
    if args.gravity_only and (driven or args.no_gravity):
        raise ValueError(
            "--gravity-only cannot be combined with --muscle, --excitations or --no-gravity"
        )
    if args.muscle and args.excitations is not None:
        raise ValueError("give either --muscle or --excitations, not both")
    if args.excitations is not None and args.dynamic is None:
        raise ValueError("--excitations needs --dynamic SECONDS")
    if args.trajectory is not None and args.excitations is None:
        raise ValueError("--trajectory needs --excitations")
    if args.trajectory is not None and not args.trajectory.endswith((".csv", ".json")):
        raise ValueError(f"--trajectory must end in .csv or .json, got {args.trajectory!r}")
    parse_muscles(args.muscle)
    if args.model == "reference" and args.element_volume is not None:
        raise ValueError(
            "--element-volume applies to the voxel model only: the reference model is the "
            "Buchaillard hex mesh itself"
        )
    if args.model == "voxel":
        args.element_volume = element_volume_mm3(
            DEFAULT_ELEMENT_VOLUME_MM3 if args.element_volume is None else args.element_volume
        )
    if args.bulk_modulus is not None and not (
        MIN_BULK_MODULUS <= args.bulk_modulus <= MAX_BULK_MODULUS
    ):
        raise ValueError(
            f"--bulk-modulus must be in [{MIN_BULK_MODULUS:g}, {MAX_BULK_MODULUS:g}] Pa "
            f"(from Poisson's ratio 0 to nearly incompressible), got {args.bulk_modulus} Pa"
        )
    if args.dynamic is not None and not (0 < args.dynamic <= MAX_DYNAMIC_S):
        raise ValueError(
            f"--dynamic must be a number of seconds in (0, {MAX_DYNAMIC_S:g}], got {args.dynamic}"
        )
    if args.dynamic is not None:
        steps = round(args.dynamic / DYNAMIC_STEP_S)
        if abs(steps * DYNAMIC_STEP_S - args.dynamic) > 1e-9 * max(1.0, args.dynamic):
            nearest = max(steps, 1) * DYNAMIC_STEP_S
            raise ValueError(
                f"--dynamic {args.dynamic:g} s is not a whole number of "
                f"{DYNAMIC_STEP_S * 1e3:g} ms time steps; give, e.g., {nearest:g}"
            )
    if args.overwrite and args.trajectory is None:
        raise ValueError("--overwrite applies to the --trajectory file: name one")
    if args.trajectory is not None:
        output_file(args.trajectory, "--trajectory")
        if Path(args.trajectory).resolve() == Path(args.excitations).resolve():
            raise ValueError(
                f"--trajectory {args.trajectory!r} is the --excitations file: it would be "
                "overwritten; name another file"
            )
        if Path(args.trajectory).exists() and not args.overwrite:
            raise ValueError(
                f"--trajectory {args.trajectory!r} already exists; name another file, or pass "
                "--overwrite to replace it"
            )
    if args.excitations is not None:
        check_schedule_times(args.excitations)


def check_schedule_times(path: str) -> None:
    """Refuse a schedule whose times go beyond the longest run, :data:`MAX_DYNAMIC_S`: they
    are in another unit (times in ms, 0 and 100000, were taken as seconds without a word,
    and the run saw the first values only)."""
    from sim.muscles.schedule import read_schedule

    last = float(read_schedule(path).times[-1])
    if last > MAX_DYNAMIC_S:
        raise ValueError(
            f"{path}: its times reach {last:g} s, beyond the longest run ({MAX_DYNAMIC_S:g} s): "
            "the time column is in seconds (are its times in ms?)"
        )


def build_setup(args) -> SimulationSetup:
    """The model, loads and tip point the arguments describe."""
    from sim.fem.loads import Loads
    from sim.fem.material import MooneyRivlin
    from sim.fem.model import FEModel

    material = MooneyRivlin(bulk_modulus=args.bulk_modulus)
    if args.muscle or args.excitations is not None:
        return muscle_setup(args, material)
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
        from sim.fem.static import NewtonOptions, solve_static

        # muscles far from their equilibrium: the first tangent is indefinite, so start
        # shifted, as sim.muscles.model.simulate_static does
        options = NewtonOptions(shift_first=True) if setup.bundle_excitations else None
        res = solve_static(setup.model, setup.loads, options=options, device=args.device)
        return SimulationOutcome(
            x=res.x,
            converged=res.converged,
            newton_iterations=res.iterations,
            seconds=time.perf_counter() - start,
            steps=len(res.load_factors),
        )
    if args.excitations is not None:
        return simulate_excitation_file(setup, args, start)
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
        "gravity": not args.no_gravity,
        "excitations": None if args.excitations else dict(parse_muscles(args.muscle)),
        "bundle_excitations": setup.bundle_excitations,
        "excitation_file": args.excitations,
        "trajectory_file": args.trajectory,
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
        f"Tongue under {_drive(summary)}, {mode}: {summary['label']}\n"
        f"  elements:          {summary['element_count']:,} ({summary['node_count']:,} nodes)\n"
        f"  tip position:      ({p[0]:.2f}, {p[1]:.2f}, {p[2]:.2f}) mm\n"
        f"  tip displacement:  ({d[0]:.3f}, {d[1]:.3f}, {d[2]:.3f}) mm "
        f"(|d| = {float(np.linalg.norm(d)):.3f} mm)\n"
        f"{_bundles(summary)}"
        f"  max displacement:  {summary['max_displacement_mm']:.3f} mm\n"
        f"  volume change:     {summary['volume_change_percent']:+.3f} %\n"
        f"  converged:         {'yes' if summary['converged'] else 'NO'} "
        f"({summary['newton_iterations']} Newton iterations, {_steps(summary)})\n"
        f"  solved in:         {summary['seconds']:.2f} s"
    )


def failure_message(setup: SimulationSetup, args, exc: Exception) -> str:
    """What failed, under which load, and what to try (the solver's own message names
    neither the muscles nor the model)."""
    if args.excitations is not None:
        drive = f"the excitations of {args.excitations}"
    elif setup.bundle_excitations:
        drive = ", ".join(f"{k} {v:.0%}" for k, v in parse_muscles(args.muscle))
    else:
        drive = "gravity"
    hint = (
        "; the tongue may be unstable at these excitations: try lower ones (the element-size "
        "study runs STY at 40 %, where it converges)"
        if setup.bundle_excitations or args.excitations is not None
        else ""
    )
    if args.dynamic is None:
        return f"no equilibrium under {drive} on the {setup.label}: {exc}{hint}"
    return f"the dynamics under {drive} on the {setup.label} failed: {exc}{hint}"


def parse_muscles(items) -> list[tuple[str, float]]:
    """``["GGP=0.5", ...]`` -> [("GGP", 0.5), ...]; names and ranges are checked against the
    model by :func:`sim.muscles.model.excitation_vector`."""
    out = []
    for item in items or ():
        name, sep, value = item.partition("=")
        try:
            v = float(value)
        except ValueError:
            v = None
        if not sep or not name.strip() or v is None:
            raise ValueError(f"--muscle expects NAME=VALUE (e.g. GGP=0.5), got {item!r}")
        out.append((name.strip(), v))
    names = [n for n, _ in out]
    if len(set(names)) != len(names):
        raise ValueError(f"--muscle names a muscle twice: {names}")
    return out


def _steps(summary: dict) -> str:
    n = summary["steps"]
    kind = "load" if summary["mode"] == "static" else "time"
    return f"{n} {kind} step{'' if n == 1 else 's'}"


def _bundles(summary: dict) -> str:
    """The bundles' excitations as the model takes them (a group's value adds to its
    bundles'), as a line of the text output; empty where no muscle is excited."""
    bundles = summary.get("bundle_excitations") or {}
    if not bundles:
        return ""
    return "  bundles excited:   " + ", ".join(f"{k} {v:.0%}" for k, v in bundles.items()) + "\n"


def _drive(summary: dict) -> str:
    gravity = "gravity" if summary.get("gravity", True) else "no gravity"
    if summary.get("excitation_file"):
        return f"excitations from {summary['excitation_file']} ({gravity})"
    exc = summary.get("excitations") or {}
    if exc:
        return ", ".join(f"{k} {v:.0%}" for k, v in exc.items()) + f" ({gravity})"
    return gravity


def _tongue(args):
    from sim.muscles.model import tongue_model

    return tongue_model(args.model, args.element_volume * MM3 if args.model == "voxel" else None)


def muscle_setup(args, material) -> SimulationSetup:
    """Static muscle run: the tongue model's FE model at the --muscle excitations, its string
    muscles as extra forces (for --excitations, the loads are rebuilt per step)."""
    from sim.fem.loads import Loads
    from sim.muscles.model import ExcitationError, excitation_vector, fe_model, string_terms

    tm = _tongue(args)
    u = excitation_vector(tm.bundle_names, dict(parse_muscles(args.muscle)))
    if args.excitations is not None:
        from sim.muscles.schedule import read_schedule

        schedule = read_schedule(args.excitations)  # (its own errors name the file)
        try:
            schedule.validate(tm.bundle_names)
        except ExcitationError as exc:
            raise ExcitationError(f"{args.excitations}: {exc}") from None
    model = fe_model(tm, u, not args.no_gravity, material)
    label = (
        "reference hex mesh (Buchaillard 2009), string muscles"
        if tm.kind == "reference"
        else f"voxel mesh, {args.element_volume:g} mm^3 elements, element muscles"
    )
    return SimulationSetup(
        label=label,
        model=model,
        loads=Loads(forces=string_terms(tm, u)),
        tip=tm.tip_position,
        bundle_excitations={b: float(v) for b, v in zip(tm.bundle_names, u, strict=True) if v},
    )


def simulate_excitation_file(setup: SimulationSetup, args, start: float) -> SimulationOutcome:
    """Dynamics under the --excitations schedule; writes the tip trajectory if asked."""
    from sim.muscles.schedule import read_schedule, simulate_schedule

    tm = _tongue(args)
    schedule = read_schedule(args.excitations)
    x, iterations, steps = setup.model.mesh.nodes, 0, 0
    rows = [(0.0, *(tm.tip_position(x) * 1e3))]
    for state in simulate_schedule(
        tm,
        schedule,
        args.dynamic,
        gravity=not args.no_gravity,
        device=args.device,
        material=setup.model.material,
    ):
        x, iterations, steps = state.x, iterations + state.iterations, steps + 1
        rows.append((round(state.t, 9), *(state.tip * 1e3)))  # (no float noise of t + dt)
    if args.trajectory is not None:
        write_trajectory(args.trajectory, rows)
    return SimulationOutcome(
        x=x,
        converged=True,
        newton_iterations=iterations,
        seconds=time.perf_counter() - start,
        steps=steps,
    )


def write_trajectory(path: str, rows) -> None:
    """Tip trajectory rows (t s, x, y, z mm) as CSV or JSON."""
    import csv

    keys = ("time_s", "tip_x_mm", "tip_y_mm", "tip_z_mm")
    if path.endswith(".json"):
        with open(path, "w") as fh:
            json.dump([dict(zip(keys, map(float, r), strict=True)) for r in rows], fh, indent=1)
        return
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(keys)
        w.writerows(rows)


def run(args) -> int:
    from app.cli import SimulationFailed
    from sim.fem.dynamics import DynamicSolveError
    from sim.fem.static import StaticSolveError
    from sim.muscles.model import MuscleSolveError

    check_arguments(args)
    setup = build_setup(args)
    try:
        outcome = simulate_setup(setup, args)
    except (StaticSolveError, DynamicSolveError, MuscleSolveError) as exc:
        raise SimulationFailed(failure_message(setup, args, exc)) from exc
    summary = summarize(setup, outcome, args)
    print(json.dumps(summary, indent=2) if args.json else format_text(summary))
    return 0 if summary["converged"] else 1
