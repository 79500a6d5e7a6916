"""``glossplan mesh``: build the voxel FE mesh of the built-in tongue and summarise it."""

from __future__ import annotations

import json
import math
import time

from app.commands.values import element_volume_mm3

MM3 = 1e-9  # m^3 per mm^3


def add_parser(sub) -> None:
    p = sub.add_parser("mesh", help="build the voxel hex FE mesh of the built-in tongue")
    p.add_argument(
        "--element-volume",
        type=float,
        default=16.0,
        metavar="MM3",
        help="volume of each cubic element in mm^3 (paper: 16, 39, 141; default 16)",
    )
    p.add_argument(
        "--surface",
        metavar="FILE",
        help="mesh this watertight surface (STL/PLY/OBJ, millimetres) instead of the built-in "
        "tongue; jaw and hyoid attachments are transferred from the built-in model",
    )
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(run=run)


SMALLEST_SURFACE_MM = 1.0
"""mm: a surface whose largest extent is below this is refused (one in metres read as mm
was 0.06 mm across, and the error spoke of the element size)."""


def load_surface_mm(path: str):
    """A closed surface from a mesh file in millimetres, returned in metres."""
    from pathlib import Path

    import numpy as np
    import trimesh

    from sim.intersections import count_self_intersections
    from sim.surface import check_closed_surface

    if not Path(path).is_file():  # trimesh said "string is not a file: `x.stl`"
        what = "is a folder, not a surface file" if Path(path).is_dir() else "does not exist"
        raise ValueError(f"surface {path!r} {what}")
    try:
        mesh = trimesh.load(path, force="mesh")
    except (OSError, ValueError) as exc:
        raise ValueError(f"cannot read surface {path!r}: {exc}") from exc
    except NotImplementedError:  # trimesh: an unknown file type
        raise ValueError(
            f"cannot read surface {path!r}: not a mesh file type trimesh reads (use STL, PLY "
            "or OBJ)"
        ) from None
    mesh = trimesh.Trimesh(mesh.vertices * 1e-3, mesh.faces, process=True)
    extent_mm = mesh.extents * 1e3 if len(mesh.vertices) else np.zeros(3)
    if extent_mm.max() < SMALLEST_SURFACE_MM:  # a tongue is some 50-100 mm across
        raise ValueError(
            f"surface {path!r} spans only {' x '.join(f'{e:.3g}' for e in extent_mm)} mm: is it "
            "in metres? Surfaces are read in millimetres (scale it by 1000)"
        )
    check_closed_surface(mesh)
    crossings = count_self_intersections(mesh.vertices, mesh.faces)
    if crossings:
        raise ValueError(
            f"surface {path!r} intersects itself ({crossings} crossing triangle pairs): the "
            "inside of such a surface is not defined; repair or union it first"
        )
    return mesh


def run(args) -> int:
    from sim.tongue import preop_surface, reference_attachments
    from sim.voxel import voxelize

    if args.surface is None:
        element_volume_mm3(args.element_volume)
    elif not (math.isfinite(args.element_volume) and args.element_volume > 0):
        raise ValueError(
            f"--element-volume must be a positive number, got {args.element_volume:g} mm^3"
        )
    start = time.perf_counter()
    surface = preop_surface() if args.surface is None else load_surface_mm(args.surface)
    vm = voxelize(
        surface.vertices, surface.faces, args.element_volume * MM3, reference_attachments()
    )
    seconds = time.perf_counter() - start
    summary = {
        "element_volume_mm3": args.element_volume,
        "element_edge_mm": vm.spacing * 1e3,
        "element_count": vm.mesh.element_count,
        "node_count": vm.mesh.node_count,
        "fixed_node_count": int(len(vm.mesh.fixed)),
        "jaw_node_count": int(len(vm.jaw_nodes)),
        "hyoid_node_count": int(len(vm.hyoid_nodes)),
        "volume_cm3": vm.volume * 1e6,
        "surface_volume_cm3": float(surface.volume) * 1e6,
        "surface_triangle_count": int(len(surface.faces)),
        "tip_position_mm": (vm.tip.positions(vm.mesh.hexes, vm.mesh.nodes)[0] * 1e3).tolist(),
        "seconds": seconds,
    }
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        source = "the built-in tongue" if args.surface is None else args.surface
        print(
            f"Voxel FE mesh of {source} ({args.element_volume:g} mm^3 elements, "
            f"edge {summary['element_edge_mm']:.2f} mm)\n"
            f"  elements:      {summary['element_count']:,}\n"
            f"  nodes:         {summary['node_count']:,} "
            f"({summary['fixed_node_count']} fixed: {summary['jaw_node_count']} jaw, "
            f"{summary['hyoid_node_count']} hyoid)\n"
            f"  volume:        {summary['volume_cm3']:.1f} cm^3 "
            f"(surface {summary['surface_volume_cm3']:.1f} cm^3, "
            f"{summary['surface_triangle_count']:,} triangles)\n"
            f"  built in:      {seconds:.2f} s"
        )
    return 0
