"""The smooth tongue surface is closed, oriented, non-self-intersecting and keeps the volume."""

import numpy as np
import pytest
import trimesh

from sim.intersections import count_self_intersections
from sim.surface import SurfaceError, check_closed_surface
from sim.tongue import preop_surface


def test_surface_watertight_volume_and_size():
    s = preop_surface()
    assert s.is_watertight and s.is_winding_consistent
    assert 5_000 <= len(s.faces) <= 20_000
    np.testing.assert_allclose(s.volume, 102.3e-6, rtol=0.02)
    # outward orientation: positive signed volume
    assert s.volume > 0


def test_surface_has_no_self_intersections():
    s = preop_surface()
    assert count_self_intersections(s.vertices, s.faces) == 0


def test_surface_is_smooth():
    """Subdivision smooths the hex boundary: dihedral angles between neighbouring faces stay
    far below the 90 degree creases of the hex boundary almost everywhere."""
    s = preop_surface()
    angles = np.degrees(s.face_adjacency_angles)
    assert np.percentile(angles, 99) < 45


def test_self_intersection_detector_finds_a_crossing():
    sphere = trimesh.creation.icosphere(subdivisions=2)
    assert count_self_intersections(sphere.vertices, sphere.faces) == 0
    v = sphere.vertices.copy()
    v[v[:, 0] > 0.3, 0] *= -2.0  # push a cap through the opposite side
    assert count_self_intersections(v, sphere.faces) > 0


def test_open_surface_rejected():
    box = trimesh.creation.box()
    open_box = trimesh.Trimesh(box.vertices, box.faces[:-2], process=False)
    with pytest.raises(SurfaceError, match="not watertight"):
        check_closed_surface(open_box)
