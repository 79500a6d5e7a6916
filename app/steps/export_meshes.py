"""Mesh files of step values: what an :class:`app.steps.spec.Artifact` builds, written in
millimetres."""

from __future__ import annotations

import tempfile
from pathlib import Path

import meshio
import numpy as np

from app.steps.spec import MM
from app.store import SCRATCH_PREFIX
from sim.voxel import VoxelMesh

MEDIA_TYPES = {
    "stl": "model/stl",
    "ply": "application/ply",
    "obj": "model/obj",
    "vtu": "application/xml",
}


def voxel_fe_mesh(vm: VoxelMesh) -> meshio.Mesh:
    """A voxel FE mesh as hexahedra (m) with point data ``attachment`` (0 free, 1 jaw,
    2 hyoid)."""
    attachment = np.zeros(vm.mesh.node_count, dtype=np.int32)
    attachment[vm.jaw_nodes] = 1
    attachment[vm.hyoid_nodes] = 2
    return meshio.Mesh(
        vm.mesh.nodes, [("hexahedron", vm.mesh.hexes)], point_data={"attachment": attachment}
    )


def mesh_file(mesh, fmt: str, scratch_dir: Path) -> bytes:
    """Bytes of a mesh file with coordinates in millimetres: a ``trimesh.Trimesh`` as STL, PLY
    or OBJ (trimesh), a ``meshio.Mesh`` as VTU (meshio can only write VTU to a named file: a
    temporary one in ``scratch_dir``)."""
    if fmt == "vtu":
        scaled = meshio.Mesh(
            np.asarray(mesh.points) / MM,
            mesh.cells,
            point_data=mesh.point_data,
            cell_data=mesh.cell_data,
        )
        with tempfile.TemporaryDirectory(prefix=SCRATCH_PREFIX, dir=scratch_dir) as tmp:
            path = Path(tmp) / "mesh.vtu"
            meshio.write(path, scaled, file_format="vtu")
            return path.read_bytes()
    if fmt == "obj" and len(mesh.faces) == 0:  # trimesh writes "v" and "f" lines without data
        return b"# an empty mesh: no vertices, no faces\n"
    scaled = mesh.copy()
    scaled.apply_scale(1.0 / MM)
    data = scaled.export(file_type=fmt)
    return data.encode() if isinstance(data, str) else data
