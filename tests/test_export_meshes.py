"""Mesh files of step values: millimetres, and well-formed also when a mesh is empty (a post-op
model without fibrosis has an empty fibrosis surface)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from app.steps.export_meshes import mesh_file


@pytest.mark.parametrize("fmt", ["stl", "ply", "obj"])
def test_a_surface_is_written_in_millimetres(tmp_path, fmt):
    box = trimesh.creation.box(extents=(0.01, 0.02, 0.03))  # m
    data = mesh_file(box, fmt, tmp_path)
    back = trimesh.load(trimesh.util.wrap_as_stream(data), file_type=fmt, force="mesh")
    np.testing.assert_allclose(np.ptp(back.vertices, axis=0), [10.0, 20.0, 30.0], rtol=1e-6)
    assert len(back.faces) == len(box.faces)


@pytest.mark.parametrize("fmt", ["stl", "ply", "obj"])
def test_an_empty_surface_gives_a_well_formed_empty_file(tmp_path, fmt):
    empty = trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64))
    data = mesh_file(empty, fmt, tmp_path)
    if fmt == "obj":  # no "v" or "f" line without numbers
        lines = [ln for ln in data.decode().splitlines() if ln and not ln.startswith("#")]
        assert lines == []
    back = trimesh.load(trimesh.util.wrap_as_stream(data), file_type=fmt)
    assert len(getattr(back, "faces", [])) == 0 and len(getattr(back, "vertices", [])) == 0
