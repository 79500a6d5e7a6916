"""The smooth tongue surface: the outer boundary of a hex mesh, Loop-subdivided and offset so
that it encloses the hex mesh's volume.

The paper smooths the Buchaillard boundary with a least-squares subdivision surface (Boyé et al.
2010) in MeshLab; here two Loop subdivision steps (trimesh) on a partly fitted control net and
a volume-restoring scaling give a smooth, watertight surface of about 12k triangles.
"""

from __future__ import annotations

import numpy as np
import trimesh

from sim.hexmesh import HexMesh


class SurfaceError(ValueError):
    """A surface is unusable (not watertight, inconsistently oriented, self-intersecting)."""


def split_quads(nodes: np.ndarray, quads: np.ndarray) -> np.ndarray:
    """Triangles (2Q, 3) of quads (Q, 4) (corner order kept), each quad cut along its shorter
    diagonal. The choice depends only on the quad's shape, so mirror-image quads are cut
    alike and a mirror-symmetric mesh gives a mirror-symmetric triangulation (a fixed corner
    rule, always 0-2, is not mirror-invariant: it made the built-in tongue's left and right
    surfaces differ by up to 3.2 mm, and its left side lost a node to a folded pair of quads
    that the right side kept)."""
    q = np.asarray(quads)
    x = np.asarray(nodes, dtype=float)
    d02 = np.linalg.norm(x[q[:, 0]] - x[q[:, 2]], axis=1)
    d13 = np.linalg.norm(x[q[:, 1]] - x[q[:, 3]], axis=1)
    cut13 = d13 < d02
    first = np.where(cut13[:, None], q[:, [0, 1, 3]], q[:, [0, 1, 2]])
    second = np.where(cut13[:, None], q[:, [1, 2, 3]], q[:, [0, 2, 3]])
    return np.concatenate([first, second])


def boundary_shell(mesh: HexMesh) -> trimesh.Trimesh:
    """The largest closed shell of a hex mesh's boundary quads, split into triangles
    (:func:`split_quads`).

    Duplicate vertices are merged first; stray degenerate fragments are dropped.
    """
    tri = split_quads(mesh.nodes, mesh.boundary_quads())
    used = np.unique(tri)
    shell = trimesh.Trimesh(mesh.nodes[used], np.searchsorted(used, tri), process=True)
    pieces = [p for p in shell.split(only_watertight=True) if abs(p.volume) > 0]
    if not pieces:
        raise SurfaceError("the hex mesh boundary has no closed shell")
    best = max(pieces, key=lambda p: abs(p.volume))
    if best.volume < 0:
        best.invert()
    return best


def volume_preserving_loop(
    control: trimesh.Trimesh,
    iterations: int = 2,
    fit: float = 0.3,
    target_volume: float | None = None,
) -> trimesh.Trimesh:
    """Loop-subdivide ``control`` ``iterations`` times with a partly fitted control net, then
    scale about the centroid so the enclosed volume equals ``target_volume`` (default: the
    control mesh's).

    Loop subdivision is approximating and shrinks a coarse net (about 4 % for the tongue).
    One least-squares-like correction step moves each control point by ``fit`` times its
    residual (original node minus subdivided node), which pulls the surface back towards the
    hex nodes; a full correction (``fit`` = 1) overshoots at the hex mesh's sharp creases and
    makes the surface cross itself, and so does a uniform normal offset. The last bit of
    volume (under 2 %) is restored by a similarity transform, which cannot create
    self-intersections.
    """
    target = float(control.volume if target_volume is None else target_volume)
    nodes = np.asarray(control.vertices, dtype=float)
    faces = np.asarray(control.faces)
    v, _ = trimesh.remesh.subdivide_loop(nodes, faces, iterations=iterations)
    points = nodes + fit * (nodes - v[: len(nodes)])
    v, f = trimesh.remesh.subdivide_loop(points, faces, iterations=iterations)
    surface = trimesh.Trimesh(v, f, process=True)
    centre = surface.center_mass
    scale = (target / surface.volume) ** (1.0 / 3.0)
    return trimesh.Trimesh(centre + scale * (surface.vertices - centre), surface.faces)


def check_closed_surface(surface: trimesh.Trimesh) -> None:
    """Raise :class:`SurfaceError` unless ``surface`` is watertight, consistently wound and
    encloses a positive volume."""
    if len(surface.faces) == 0:
        raise SurfaceError("the surface has no faces")
    if not surface.is_watertight:
        raise SurfaceError(
            "the surface is not watertight (it has open edges or edges shared by more than "
            "two faces); close its holes first"
        )
    if not surface.is_winding_consistent:
        raise SurfaceError("the surface's faces are not consistently oriented")
    if surface.volume <= 0:
        raise SurfaceError("the surface encloses no positive volume (is it inside out?)")


def tongue_surface(mesh: HexMesh, iterations: int = 2) -> trimesh.Trimesh:
    """The smooth, watertight, outward-oriented tongue surface of a hex mesh (about 12k
    triangles for the Buchaillard mesh with the default two subdivision levels), enclosing
    the volume of the mesh's triangulated boundary (:func:`boundary_shell`; 102.72 cm^3 for
    the Buchaillard mesh, 0.42 % more than its hexes' 102.29 cm^3). Scaled to the hexes'
    volume instead, the built-in patient case's suture stalled at its first pull step and in
    its settling (128 s instead of 30 s; README, honest comparison)."""
    surface = volume_preserving_loop(boundary_shell(mesh), iterations=iterations)
    check_closed_surface(surface)
    return surface
