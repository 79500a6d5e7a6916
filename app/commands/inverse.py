"""``glossplan inverse``: muscle excitations that bring the tongue tip of the voxel model to a
target position (quasi-static inverse simulation, :mod:`sim.inverse`)."""

from __future__ import annotations

import json

from app.commands.values import element_volume_mm3

MM = 1e-3  # m per mm
MM3 = 1e-9  # m^3 per mm^3

UNREACHABLE = 3
"""Exit status when the target is out of reach (the closest configuration is still printed,
so a script can tell it from a reached target without parsing the output)."""


def add_parser(sub) -> None:
    p = sub.add_parser(
        "inverse",
        help="find muscle excitations that bring the tongue tip to a target (inverse simulation)",
        description="Find muscle excitations that bring the tongue tip to a target. Exit "
        f"status 0: the target was reached; {UNREACHABLE}: it was not, and the closest "
        "configuration found is printed; 2: bad input; 1: the simulation failed.",
    )
    p.add_argument(
        "--target-mm",
        required=True,
        metavar="X,Y,Z",
        help="target tip position in mm, model frame (+x posterior, +z up, y<0 left)",
    )
    p.add_argument(
        "--muscles",
        metavar="NAMES",
        help="comma-separated groups (GGP: both sides, one excitation) or bundles (GGP_L) to "
        "control; default: every bundle",
    )
    p.add_argument(
        "--element-volume",
        type=float,
        default=16.0,
        metavar="MM3",
        help="volume of each cubic element of the voxel model in mm^3 (default 16)",
    )
    p.add_argument("--no-gravity", action="store_true", help="switch gravity off")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(run=run)


FAR_MM = 30.0
"""mm: a closest configuration this far from the target gets a word on units (a target in
metres, 0.06,0,0.1, missed by 97 mm without one)."""

MAX_TARGET_MM = 500.0
"""mm: the largest target coordinate taken (far beyond any reach: the tongue spans about
0-120 mm in its frame; a target 1e200 mm away overflowed the objective to inf)."""


def parse_target_mm(text: str):
    """(3,) target in m from ``"X,Y,Z"`` in mm."""
    import numpy as np

    parts = [s.strip() for s in text.split(",")]
    try:
        values = [float(s) for s in parts]
    except ValueError:
        raise ValueError(f"--target-mm must be three numbers X,Y,Z in mm, got {text!r}") from None
    if len(values) != 3 or not all(np.isfinite(values)):
        raise ValueError(f"--target-mm must be three finite numbers X,Y,Z in mm, got {text!r}")
    if max(abs(v) for v in values) > MAX_TARGET_MM:
        raise ValueError(
            f"--target-mm {text!r} lies outside the head: each coordinate must be within "
            f"±{MAX_TARGET_MM:g} mm of the model's origin (the tongue spans about 0-120 mm; "
            "the target is in mm)"
        )
    return np.array(values) * MM


def parse_muscles(text: str | None) -> tuple[str, ...] | None:
    if text is None:
        return None
    names = tuple(s.strip() for s in text.split(",") if s.strip())
    if not names:
        raise ValueError("--muscles must name at least one muscle")
    if len(set(names)) != len(names):
        raise ValueError(f"--muscles names a muscle twice: {text!r}")
    return names


def run(args) -> int:
    from sim.inverse.tongue import tongue_inverse
    from sim.muscles.model import voxel_model

    target = parse_target_mm(args.target_mm)
    muscles = parse_muscles(args.muscles)
    element_volume_mm3(args.element_volume)
    model = voxel_model(args.element_volume * MM3)
    result = tongue_inverse(model, target[None], muscles=muscles, gravity=not args.no_gravity)
    summary = {
        "excitations": result.excitations,
        "tip_position_mm": (result.positions[0] / MM).tolist(),
        "target_mm": (result.target[0] / MM).tolist(),
        "residual_mm": result.residual / MM,
        "reachable": result.reachable,
        "status": result.status,
        "iterations": result.iterations,
        "seconds": result.seconds,
    }
    if args.json:
        print(json.dumps(summary, indent=2))
        return 0 if result.reachable else UNREACHABLE
    active = {k: v for k, v in result.excitations.items() if v > 5e-3}
    print(
        f"Inverse simulation, voxel model {args.element_volume:g} mm^3: target "
        f"{', '.join(f'{v:.2f}' for v in summary['target_mm'])} mm\n"
        f"  tip reached:  {', '.join(f'{v:.2f}' for v in summary['tip_position_mm'])} mm "
        f"(residual {summary['residual_mm']:.3f} mm, "
        f"{'reachable' if result.reachable else 'NOT reachable: closest configuration'})\n"
        f"  excitations:  "
        + (", ".join(f"{k} {v:.3f}" for k, v in active.items()) or "none above 0.005")
        + f"\n  {result.iterations} iterations, {result.seconds:.2f} s"
    )
    if summary["residual_mm"] > FAR_MM:
        print(
            f"  the target is {summary['residual_mm']:.0f} mm beyond the tip's reach: "
            "coordinates are in mm in the model frame (the tongue spans about 0-120 mm)"
        )
    return 0 if result.reachable else UNREACHABLE
