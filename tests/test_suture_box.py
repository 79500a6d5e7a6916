"""Suturing a cone-shaped wound cut from the top of a box (synthetic, coarse): the walls
close, the surface stays watertight without self-intersection, tissue volume is kept, the
muscle field moves with the tissue, the stream reports progress and can be cancelled; then
the post-op model of the sutured box."""

import threading

import numpy as np
import pytest
import trimesh
from suture_box import MM, box_wound

from sim.muscle_field import MuscleField
from sim.postop import PostopError, build_postop
from sim.resection.winding import inside
from sim.suture import SutureFrame, SutureParams, SutureResult, Wound, suture
from sim.voxel import Attachments, voxelize

MM3 = 1e-9


def _box_case(element_volume=39 * MM3):
    w = box_wound()
    g = np.stack(np.meshgrid(np.linspace(0, 40, 9), np.linspace(-15, 15, 7), indexing="ij"), -1)
    jaw = np.column_stack([g.reshape(-1, 2) * MM, np.zeros(63)])
    attachments = Attachments(jaw=jaw, hyoid=jaw[:1], tip=np.array([0, 0, 10 * MM]))
    vm = voxelize(w.vertices, w.faces, element_volume, attachments)
    # a muscle field on a 1.5 mm lattice of the box, fibres along x, minus the cut samples
    ijk = np.indices((26, 20, 13)).reshape(3, -1).T
    pts = (ijk + 0.5) * 1.5 * MM + np.array([0, -15 * MM, 0])
    keep = inside(pts, w.vertices, w.faces)
    pts = pts[keep]
    field = MuscleField(
        pts, np.tile([1.0, 0, 0], (len(pts), 1)), np.zeros(len(pts), int), ("A", "STY_L", "STY_R")
    )
    volume = trimesh.Trimesh(w.vertices, w.faces, process=False).volume
    wound = Wound(vm, w.wound_faces, w.border, w.halfway, w.closure, w.normal, field, volume)
    return w, wound, attachments


@pytest.fixture(scope="module")
def sutured():
    w, wound, attachments = _box_case()
    frames = list(suture(wound, SutureParams()))
    return w, wound, attachments, frames


def test_stream_of_frames_ends_in_result(sutured):
    _, wound, _, frames = sutured
    *steps, result = frames
    assert isinstance(result, SutureResult)
    assert all(isinstance(f, SutureFrame) for f in steps)
    progress = [f.progress for f in steps]
    assert np.all(np.diff(progress) > 0) and progress[0] == 0
    np.testing.assert_allclose(progress[-1], 1.0)  # settled to the end, however short stage 1 was
    assert {f.stage for f in steps} == {"pull", "settle"}
    first = steps[0]
    assert first.surface_vertices.shape == wound.voxel.surface_vertices.shape
    assert first.force_vectors.shape == first.targets.shape == (2 * len(wound.border), 3)
    # stage 1 brings the points nearer their targets until the tissue balances the forces
    pulls = np.array([f.max_target_distance for f in steps if f.stage == "pull"])
    assert pulls[-1] < 0.8 * pulls[0]
    assert np.all(np.diff(pulls) < 0.01 * pulls[0])


def test_walls_closed_surface_valid_volume_kept(sutured):
    w, _, _, frames = sutured
    result = frames[-1]
    assert result.max_gap_m < 0.5 * MM
    mesh = trimesh.Trimesh(result.vertices, result.faces, process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert result.self_intersections == 0
    # post-op volume = pre-op volume - resected volume, within 5 %
    np.testing.assert_allclose(result.volume, w.box_volume - w.cut_volume, rtol=0.05)


def test_field_moves_with_the_tissue(sutured):
    _, wound, _, frames = sutured
    result = frames[-1]
    assert len(result.field) == len(wound.field)
    inner = inside(result.field.points, result.vertices, result.faces)
    assert inner.mean() > 0.97
    np.testing.assert_allclose(np.linalg.norm(result.field.directions, axis=1), 1.0)


def test_a_tongue_relieved_of_gravity_returns_to_its_rest_shape():
    """Hyperelastic, so reversible: a block standing on its base, settled under gravity and
    then unloaded (no knots or other force), is back in its reference configuration."""
    from sim.fem.box import box_mesh, nodes_on_plane
    from sim.fem.model import FEModel
    from sim.fem.static import solve_static
    from sim.suture.stream import unloaded

    mesh = box_mesh((3, 3, 3), (0.03, 0.03, 0.03))
    mesh = mesh.with_fixed(nodes_on_plane(mesh, 2, 0.0))
    model = FEModel.from_mesh(mesh)
    sagged = solve_static(model).x
    assert np.abs(sagged - mesh.nodes).max() > 0.1 * MM  # it did sag
    back = unloaded(model, (), sagged)
    np.testing.assert_allclose(back, mesh.nodes, atol=1e-4 * MM)


def test_unloading_the_sutured_box_lifts_it_and_keeps_it_closed():
    w, wound, _ = _box_case(141 * MM3)
    settled = list(suture(wound, SutureParams(unload_gravity=False)))[-1]
    lifted = list(suture(wound, SutureParams(unload_gravity=True)))[-1]
    assert lifted.knot_count == settled.knot_count
    # relieved of its weight the tissue stands higher, and the wound stays shut
    rise = lifted.vertices[:, 2].mean() - settled.vertices[:, 2].mean()
    assert rise > 0.05 * MM, rise
    assert lifted.max_gap_m < 0.5 * MM and lifted.self_intersections == 0
    np.testing.assert_allclose(lifted.volume, settled.volume, rtol=0.02)


def test_cancel_ends_without_result():
    _, wound, _ = _box_case(141 * MM3)
    stop = threading.Event()
    seen = []
    for item in suture(wound, SutureParams(), stop_event=stop):
        seen.append(item)
        stop.set()
    assert len(seen) == 1 and isinstance(seen[0], SutureFrame)


def test_postop_fibrosis_grows_with_extent(sutured):
    _, _, attachments, frames = sutured
    result = frames[-1]
    sigma = np.full(3, 1e5)
    models = [
        build_postop(result, 39 * MM3, extent, 6.0, attachments=attachments, sigma_max=sigma)
        for extent in (0.0, 3 * MM, 7 * MM)
    ]
    counts = [m.fibrosis_count for m in models]
    assert counts[0] == 0 and counts[0] < counts[1] < counts[2]
    m = models[2]
    assert np.all(m.scar_distance[m.fibrosis] <= 7 * MM)
    assert np.all(m.scar_distance[~m.fibrosis] > 7 * MM)
    scale = m.stiffness_scale(np.zeros(3))
    np.testing.assert_allclose(scale[m.fibrosis], 6.0)
    np.testing.assert_allclose(scale[~m.fibrosis], 1.0)
    # the new mesh fills the sutured surface
    np.testing.assert_allclose(m.voxel.volume, result.volume, rtol=0.1)
    assert len(m.tongue.fibres) > 0
    with pytest.raises(PostopError, match="factor"):
        build_postop(result, 39 * MM3, 7 * MM, 0.5, attachments=attachments, sigma_max=sigma)


def test_frames_carry_the_point_forces_and_their_targets(sutured):
    """Each pull frame carries where the point forces act, their vectors (N) and targets, one
    per ring point; the forces follow the decaying law F (1 - exp(-d / l)) towards the
    target, so they shrink as the points near their targets. Settle frames carry knots, no
    forces. The session's frame events carry the same values in mm and N."""
    from app.steps.suture import frame_event

    _, wound, _, frames = sutured
    params = SutureParams()
    steps = frames[:-1]
    pulls = [f for f in steps if f.stage == "pull"]
    n = 2 * len(wound.border)
    for f in pulls:
        assert f.force_points.shape == f.force_vectors.shape == f.targets.shape == (n, 3)
        assert f.knots.shape == (0, 2, 3)
        r = f.targets - f.force_points
        d = np.linalg.norm(r, axis=1)
        magnitude = params.force_magnitude * -np.expm1(-d / params.decay_length)
        np.testing.assert_allclose(np.linalg.norm(f.force_vectors, axis=1), magnitude, rtol=1e-9)
        unit = np.divide(r, d[:, None], out=np.zeros_like(r), where=d[:, None] > 0)
        np.testing.assert_allclose(f.force_vectors, magnitude[:, None] * unit, atol=1e-15)
        np.testing.assert_allclose(d.max(), f.max_target_distance, rtol=1e-12)
    np.testing.assert_allclose(pulls[0].targets, pulls[-1].targets)  # the targets stay put
    # nearer the target, smaller the force: for every point between the first and last pull
    first, last = pulls[0], pulls[-1]
    d0 = np.linalg.norm(first.targets - first.force_points, axis=1)
    d1 = np.linalg.norm(last.targets - last.force_points, axis=1)
    f0 = np.linalg.norm(first.force_vectors, axis=1)
    f1 = np.linalg.norm(last.force_vectors, axis=1)
    assert np.all((d1 < d0) == (f1 < f0))
    assert f1.sum() < f0.sum()
    for f in steps[len(pulls) :]:
        assert f.stage == "settle"
        assert f.force_points.shape == f.force_vectors.shape == f.targets.shape == (0, 3)
        assert f.knots.ndim == 3 and f.knots.shape[1:] == (2, 3) and len(f.knots) > 0

    event = frame_event(first, wound.voxel.surface_faces)
    np.testing.assert_allclose(event["force_points_mm"], first.force_points / MM, atol=6e-4)
    np.testing.assert_allclose(event["targets_mm"], first.targets / MM, atol=6e-4)
    np.testing.assert_allclose(event["forces_n"], first.force_vectors, atol=6e-7)
    assert np.shape(event["surface_vertices_mm"]) == first.surface_vertices.shape
    assert np.shape(event["surface_faces"]) == np.shape(wound.voxel.surface_faces)
    settle = frame_event(steps[-1], None)
    assert "surface_faces" not in settle
    assert settle["forces_n"] == settle["force_points_mm"] == settle["targets_mm"] == []
    np.testing.assert_allclose(settle["knots_mm"], steps[-1].knots / MM, atol=6e-4)
