"""``glossplan mesh`` prints its summary and fails cleanly on bad input."""

import json
import subprocess
import sys

import pytest

from app.cli import main


def test_mesh_json(capsys):
    assert main(["mesh", "--element-volume", "39", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    for key in (
        "element_count",
        "node_count",
        "fixed_node_count",
        "volume_cm3",
        "surface_volume_cm3",
        "seconds",
    ):
        assert key in out
    assert out["element_count"] > 2000
    assert abs(out["surface_volume_cm3"] - 102.3) < 2.0


@pytest.mark.parametrize("value", ["0", "-5", "1e-7"])
def test_mesh_bad_element_volume_exits_nonzero_without_traceback(value):
    proc = subprocess.run(
        [sys.executable, "-m", "app", "mesh", "--element-volume", value, "--json"],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 2
    assert "error:" in proc.stderr and "Traceback" not in proc.stderr


def test_mesh_rejects_open_surface(tmp_path):
    import trimesh

    box = trimesh.creation.box(extents=(40, 30, 30))
    trimesh.Trimesh(box.vertices, box.faces[:-1]).export(tmp_path / "open.stl")
    proc = subprocess.run(
        [sys.executable, "-m", "app", "mesh", "--surface", str(tmp_path / "open.stl")],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 2
    assert "not watertight" in proc.stderr and "Traceback" not in proc.stderr


def test_mesh_of_a_user_surface(tmp_path, capsys):
    import trimesh

    trimesh.creation.icosphere(subdivisions=3, radius=25.0).export(tmp_path / "ball.stl")
    assert main(["mesh", "--surface", str(tmp_path / "ball.stl"), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert abs(out["volume_cm3"] - 4 / 3 * 3.14159 * 2.5**3) < 2.0


def test_mesh_asks_whether_a_tiny_surface_is_in_metres(tmp_path, capsys):
    """A 60 x 40 x 30 mm box saved in metres read as 0.06 mm across, and the error said to
    choose a smaller element volume."""
    import trimesh

    trimesh.creation.box(extents=(0.06, 0.04, 0.03)).export(tmp_path / "box_m.stl")
    assert main(["mesh", "--surface", str(tmp_path / "box_m.stl"), "--element-volume", "141"]) == 2
    err = capsys.readouterr().err
    assert "spans only 0.06 x 0.04 x 0.03 mm: is it in metres?" in err, err
    trimesh.creation.box(extents=(60, 40, 30)).export(tmp_path / "box_mm.stl")
    assert main(["mesh", "--surface", str(tmp_path / "box_mm.stl"), "--element-volume", "141"]) == 0


def test_mesh_of_a_missing_or_folder_surface_says_so(tmp_path, capsys):
    """trimesh's words were "string is not a file: `nonexist.stl`"."""
    assert main(["mesh", "--surface", str(tmp_path / "nonexist.stl")]) == 2
    assert "nonexist.stl' does not exist" in capsys.readouterr().err
    assert main(["mesh", "--surface", str(tmp_path)]) == 2
    assert "is a folder, not a surface file" in capsys.readouterr().err
