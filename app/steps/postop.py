"""Plan step ``postop``: the post-operative model (:func:`sim.postop.build_postop`): a new
voxel FE mesh of the sutured surface, element muscles from the deformed muscle field, and
fibrosis (elements within the extent of the sutured wound, stiffness times the factor; paper:
7 or 14 mm, 6, 12 or 24 times). Runs as a job (heavy)."""

from __future__ import annotations

import meshio
import numpy as np
import trimesh

from app.steps.export_meshes import voxel_fe_mesh
from app.steps.fe_mesh import element_volume_input, element_volume_of, fe_mesh_summary
from app.steps.spec import MM, MM3, Artifact, module_step

INPUT_SCHEMA = {
    "type": "object",
    "properties": {
        "element_volume_mm3": element_volume_input(
            "element volume of the post-op FE mesh, mm^3 (default: the pre-op model's)"
        ),
        "fibrosis_extent_mm": {
            "type": "number",
            "minimum": 0.0,
            "maximum": 50.0,
            "default": 7.0,
            "description": "elements within this distance of the sutured wound are scar "
            "tissue, mm (0: no fibrosis; paper: 7 or 14)",
        },
        "fibrosis_factor": {
            "type": "number",
            "minimum": 1.0,
            "maximum": 100.0,
            "default": 6.0,
            "description": "stiffness of scar tissue relative to healthy tissue (1: no "
            "fibrosis; paper: 6, 12 or 24)",
        },
    },
    "additionalProperties": False,
}


def compute(inputs: dict, previous: dict, progress):
    from sim.postop import build_postop

    element_volume = element_volume_of(inputs, previous)
    progress(0.0, "new FE mesh, muscles and fibrosis")
    return build_postop(
        previous["suture"],
        element_volume,
        inputs["fibrosis_extent_mm"] * MM,
        float(inputs["fibrosis_factor"]),
    )


def fibrosis_faces(postop) -> np.ndarray:
    """(F,) bool: surface faces of the post-op model whose centroid lies in a fibrotic
    element (grey in the paper's Figure 9)."""
    vm = postop.voxel
    faces = np.asarray(vm.surface_faces)
    centroids = np.asarray(vm.surface_vertices)[faces].mean(axis=1)
    return np.asarray(postop.fibrosis)[vm.embed(centroids).element]


def postop_surface(postop) -> trimesh.Trimesh:
    vm = postop.voxel
    return trimesh.Trimesh(vm.surface_vertices, vm.surface_faces, process=False)


def fibrosis_surface(postop) -> trimesh.Trimesh:
    """The boundary of the fibrotic elements as a triangle surface, m (empty without
    fibrosis)."""
    mesh = postop.voxel.mesh
    hexes = np.asarray(mesh.hexes)[np.asarray(postop.fibrosis)]
    if len(hexes) == 0:
        return trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64))
    from sim.hexmesh import HexMesh

    quads = HexMesh(mesh.nodes, hexes).boundary_quads()
    tris = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    return trimesh.Trimesh(mesh.nodes, tris, process=True)


def postop_fe_mesh(postop) -> meshio.Mesh:
    """The post-op FE mesh with cell data ``fibrosis`` (1 scar, 0 healthy) and
    ``scar_distance_mm``."""
    m = voxel_fe_mesh(postop.voxel)
    return meshio.Mesh(
        m.points,
        m.cells,
        point_data=m.point_data,
        cell_data={
            "fibrosis": [np.asarray(postop.fibrosis, dtype=np.int32)],
            "scar_distance_mm": [np.asarray(postop.scar_distance) / MM],
        },
    )


def summarize(postop) -> dict:
    vm = postop.voxel
    surface = postop_surface(postop)
    return {
        **fe_mesh_summary(vm),
        "surface_volume_mm3": float(surface.volume / MM3),
        "watertight": bool(surface.is_watertight),
        "fibrosis_extent_mm": float(postop.fibrosis_extent / MM),
        "fibrosis_factor": float(postop.fibrosis_factor),
        "fibrosis_element_count": int(postop.fibrosis_count),
        "fibrosis_volume_mm3": float(postop.fibrosis_count * vm.element_volume / MM3),
        "muscle_entry_count": int(len(postop.tongue.fibres)),
    }


STEP = module_step(
    __name__,
    "Post-operative model",
    heavy=True,
    artifacts=(
        Artifact(
            "surface", "surface", "the post-op tongue surface", lambda v, p: postop_surface(v)
        ),
        Artifact(
            "fibrosis",
            "surface",
            "the boundary of the fibrotic (scar) elements",
            lambda v, p: fibrosis_surface(v),
        ),
        Artifact(
            "fe_mesh",
            "volume",
            "post-op voxel FE mesh with attachment nodes and fibrosis flags",
            lambda v, p: postop_fe_mesh(v),
        ),
    ),
)
