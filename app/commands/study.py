"""``glossplan study <name>``: the paper's evaluation studies, one subcommand each.

Each study is a pair of functions registered in :data:`STUDIES`: ``add_arguments(parser)``
and ``run(args) -> int``. To add a study, write the pair and add one entry.
"""

from __future__ import annotations

import json
from pathlib import Path

from app.commands.outputs import add_overwrite, output_folder
from app.commands.values import element_volume_mm3, repeated


def _add_out(p) -> None:
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    add_overwrite(p)


def _add_muscle_options(p) -> None:
    """``--groups``, ``--no-gravity`` and ``--json``, shared by the studies."""
    p.add_argument(
        "--groups", metavar="NAMES", help="comma-separated muscle groups (default: all 11)"
    )
    p.add_argument("--no-gravity", action="store_true", help="switch gravity off")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")


def _groups(arg: str | None) -> tuple[str, ...]:
    """The muscle groups of ``--groups`` (all without it); ValueError naming unknown ones."""
    from sim.reference import GROUPS

    if arg is None:
        return GROUPS
    groups = tuple(s.strip() for s in arg.split(",") if s.strip())
    unknown = [g for g in groups if g not in GROUPS]
    if unknown or not groups:
        raise ValueError(f"--groups: unknown group(s) {unknown or arg!r}; use {', '.join(GROUPS)}")
    repeated("--groups", groups)
    return groups


ELEMENT_SIZE_WRITES = ("element_size.csv", "element_size.png", "element_size.json")


def _add_element_size(p) -> None:
    _add_out(p)
    p.add_argument(
        "--element-volumes",
        type=float,
        nargs="+",
        default=[16.0, 39.0, 141.0],
        metavar="MM3",
        help="element volumes in mm^3 (default: 16 39 141)",
    )
    _add_muscle_options(p)


def _run_element_size(args) -> int:
    from sim.studies.element_size import element_size_study, write_csv, write_png

    volumes = [element_volume_mm3(v, "--element-volumes") for v in args.element_volumes]
    if not volumes:
        raise ValueError("--element-volumes is empty: name at least one element volume (mm^3)")
    repeated("--element-volumes", volumes, lambda v: f"{v:g}")
    groups = _groups(args.groups)
    out = output_folder(args.out, ELEMENT_SIZE_WRITES, args.overwrite)
    log = None if args.json else (lambda msg: print(f"  solving {msg}", flush=True))
    study = element_size_study(
        groups=groups, element_volumes_mm3=volumes, gravity=not args.no_gravity, progress=log
    )
    write_csv(study, out / "element_size.csv")
    write_png(study, out / "element_size.png")
    summary = study.to_json()
    (out / "element_size.json").write_text(json.dumps(summary, indent=2))
    if args.json:
        print(json.dumps(summary, indent=2))
        return 0
    print(f"Element-size study ({', '.join(f'{v:g}' for v in volumes)} mm^3) -> {out}")
    print(
        "  tip displacement from rest in mm, x (negative: forward) / z (up), at each element volume"
    )
    print(f"  {'group':6s} {'exc':>5s} " + " ".join(f"{f'x/z {v:g} mm^3':>16s}" for v in volumes))
    for g in groups:
        if g in study.failed:
            print(f"  {g:6s} no equilibrium at any excitation level")
            continue
        rows = [study.row(g, v) for v in volumes]
        cells = " ".join(
            f"{r.tip_displacement[0] * 1e3:7.2f}/{r.tip_displacement[2] * 1e3:<7.2f}" for r in rows
        )
        print(f"  {g:6s} {rows[0].excitation:5.0%} {cells}")
    for key, a, b in (("max_difference_16_39_mm", 16, 39), ("max_difference_16_141_mm", 16, 141)):
        if key in summary:
            print(
                f"  largest difference of a component between {a} and {b} mm^3: "
                f"{summary[key]:.2f} mm"
            )
    return 0


def _add_element_volume(p) -> None:
    p.add_argument(
        "--element-volume",
        type=float,
        default=16.0,
        metavar="MM3",
        help="element volume of the voxel model in mm^3 (default 16)",
    )


def _element_volume(args) -> float:
    """``--element-volume`` in m^3, checked."""
    return element_volume_mm3(args.element_volume) * 1e-9


def _add_reference_comparison(p) -> None:
    _add_out(p)
    _add_element_volume(p)
    _add_muscle_options(p)


def _run_reference_comparison(args) -> int:
    from sim.studies.reference_comparison import reference_comparison, write_outputs

    volume = _element_volume(args)
    groups = _groups(args.groups)
    out = output_folder(
        args.out,
        ("reference_comparison.csv", "reference_comparison.json")
        + tuple(f"contours_{g}.png" for g in groups),
        args.overwrite,
    )
    log = None if args.json else (lambda g: print(f"  comparing {g}", flush=True))
    study = reference_comparison(groups, volume, gravity=not args.no_gravity, progress=log)
    write_outputs(study, out)
    summary = study.to_json()
    if args.json:
        print(json.dumps(summary, indent=2))
        return 0
    print(f"Reference comparison ({args.element_volume:g} mm^3 voxel model) -> {out}")
    for g in summary["groups"]:
        print(
            f"  {g['group']:6s} ref {g['reference_excitation']:4.0%} "
            f"moves {g['reference_displacement_mm']:6.2f} mm; voxel residual "
            f"{g['residual_mm']:6.2f} mm ({g['status']})"
        )
    for g, why in summary["failed"].items():
        print(f"  {g:6s} not compared: {why}")
    return 0


def _add_calibrate_muscles(p) -> None:
    _add_out(p)
    _add_element_volume(p)
    p.add_argument("--sweeps", type=int, default=2, help="Gauss-Seidel sweeps (default 2)")
    p.add_argument(
        "--initial",
        type=Path,
        metavar="FILE",
        help="a calibration file whose factors start the search (default: equal work)",
    )
    p.add_argument("--json", action="store_true", help="print the calibration as JSON")


def _run_calibrate_muscles(args) -> int:
    from sim.muscles.calibration import CALIBRATION_PATH, load_calibration, write_calibration
    from sim.studies.reference_comparison import calibrate_muscles

    volume = _element_volume(args)
    if args.sweeps < 1:
        raise ValueError(f"--sweeps must be at least 1, got {args.sweeps}")
    initial = load_calibration(args.initial).factors if args.initial else None
    out = output_folder(args.out, (CALIBRATION_PATH.name,), args.overwrite)
    log = None if args.json else (lambda msg: print(f"  {msg}", flush=True))
    calibration, _ = calibrate_muscles(
        volume, sweeps=args.sweeps, initial_factors=initial, progress=log
    )
    path = write_calibration(calibration, out / CALIBRATION_PATH.name)
    if args.json:
        print(json.dumps(calibration.to_json(), indent=2))
        return 0
    print(f"Muscle calibration ({args.element_volume:g} mm^3 voxel model) -> {path}")
    for g, info in calibration.groups.items():
        fit = ""
        if info["along_ratio"] is not None:
            fit = (
                f"along-ratio {info['along_ratio']:6.3f}  "
                f"mismatch {info['displacement_mismatch_mm']:6.2f} mm  "
            )
        print(f"  {g:6s} factor {info['factor']:7.3f}  {fit}({info['status']})")
    print(f"  to use it: copy {path} to {CALIBRATION_PATH}")
    return 0


STUDIES = {
    "element-size": (
        "tip displacement of each muscle group at 16, 39 and 141 mm^3 (paper Figure 8)",
        _add_element_size,
        _run_element_size,
    ),
    "reference-comparison": (
        "each muscle of the voxel model against the reference string-muscle model by inverse "
        "simulation (paper Figure 7)",
        _add_reference_comparison,
        _run_reference_comparison,
    ),
    "calibrate-muscles": (
        "per-group element maximum stress matched to the reference model's response",
        _add_calibrate_muscles,
        _run_calibrate_muscles,
    ),
}
"""name -> (help, add_arguments, run)."""


def add_parser(sub) -> None:
    p = sub.add_parser("study", help="run one of the paper's evaluation studies")
    studies = p.add_subparsers(dest="study", required=True, metavar="STUDY")
    for name, (help_text, add_arguments, run_study) in STUDIES.items():
        sp = studies.add_parser(name, help=help_text)
        add_arguments(sp)
        sp.set_defaults(run=run_study)
