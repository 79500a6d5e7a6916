"""Bad command lines that a review found (20 December): each gets a one-line message and a
non-zero status before any long computation, no traceback, and no file of the user's is
overwritten or lost."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from app.cli import main

CASES = Path(__file__).resolve().parents[1] / "cases"
PATIENT = str(CASES / "patient_t1_right.json")


def refused(capsys, argv, words, status=2):
    assert main(argv) == status
    err = capsys.readouterr().err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert words.lower() in err.lower(), err
    return err


def test_evaluate_refuses_an_empty_out(capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    refused(capsys, ["evaluate", PATIENT, "--out", "", "--quiet"], "--out is empty")
    assert list(tmp_path.iterdir()) == []


def test_evaluate_keeps_an_earlier_report_unless_told(capsys, tmp_path):
    out = tmp_path / "report"
    (out / "meshes").mkdir(parents=True)
    (out / "report.html").write_text("the surgeon's earlier report")
    (out / "meshes" / "postop.stl").write_text("solid x")
    (out / "notes.txt").write_text("mine")
    refused(capsys, ["evaluate", PATIENT, "--out", str(out), "--quiet"], "--overwrite")
    assert (out / "report.html").read_text() == "the surgeon's earlier report"
    assert (out / "meshes" / "postop.stl").read_text() == "solid x"


def test_evaluate_checks_the_case_itself_before_an_element_volume_override(capsys, tmp_path):
    case = json.loads(Path(PATIENT).read_text())
    case["steps"][0]["inputs"]["element_volume_mm3"] = -1
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(case))
    argv = ["evaluate", str(path), "--out", str(tmp_path / "o"), "--element-volume", "141"]
    refused(capsys, argv + ["--quiet"], "minimum")
    assert not (tmp_path / "o").exists()  # a refused case makes no folder


@pytest.mark.parametrize("depth", [2_000, 200_000])
def test_evaluate_refuses_a_case_nested_too_deeply(capsys, tmp_path, depth):
    """200,000 nested '[' ended in a RecursionError traceback, exit 1."""
    path = tmp_path / "deep.json"
    path.write_text("[" * depth + "]" * depth)
    argv = ["evaluate", str(path), "--out", str(tmp_path / "o"), "--quiet"]
    refused(capsys, argv, "nests its arrays or objects too deeply")
    assert not (tmp_path / "o").exists()


def test_a_case_file_with_a_byte_order_mark_is_read(tmp_path):
    """Windows editors save UTF-8 with a BOM; such a case was refused as not JSON."""
    from app.evaluate import load_case

    path = tmp_path / "bom.json"
    path.write_bytes(b"\xef\xbb\xbf" + Path(PATIENT).read_bytes())
    assert load_case(path) == json.loads(Path(PATIENT).read_text())


def test_a_message_that_echoes_a_huge_input_is_cut(capsys, tmp_path):
    """A case whose element volume is an array nested 500 deep (under the parser's limit) was
    echoed whole: a line of 1,117 characters of brackets."""
    case = json.loads(Path(PATIENT).read_text())
    case["steps"][0]["inputs"]["element_volume_mm3"] = json.loads("[" * 500 + "]" * 500)
    path = tmp_path / "deep500.json"
    path.write_text(json.dumps(case))
    err = refused(capsys, ["evaluate", str(path), "--out", str(tmp_path / "o"), "--quiet"], "cut")
    assert len(err) < 700


def test_a_case_that_fails_while_computing_leaves_no_empty_folder(capsys, tmp_path):
    """Delineation points in metres pass the case's schema and fail in the delineation step;
    the --out folder made for the run stayed behind, empty. One that existed stays."""
    case = json.loads(Path(PATIENT).read_text())
    points = case["steps"][1]["inputs"]["points_mm"]
    case["steps"][1]["inputs"]["points_mm"] = [[c * 1e-3 for c in p] for p in points]
    path = tmp_path / "metres.json"
    path.write_text(json.dumps(case))
    argv = ["evaluate", str(path), "--element-volume", "141", "--quiet", "--out"]
    refused(capsys, [*argv, str(tmp_path / "new" / "o")], "from the surface")
    assert not (tmp_path / "new").exists()  # nor the folder made above it
    (tmp_path / "mine").mkdir()
    refused(capsys, [*argv, str(tmp_path / "mine")], "from the surface")
    assert (tmp_path / "mine").is_dir()


def test_evaluate_of_a_folder_is_refused(capsys, tmp_path):
    refused(capsys, ["evaluate", str(tmp_path), "--out", str(tmp_path / "o")], "case file")


def test_study_checks_its_out_before_it_computes(capsys, tmp_path):
    (tmp_path / "afile").write_text("x")
    argv = ["study", "element-size", "--groups", "SL", "--element-volumes", "141", "--out"]
    refused(capsys, argv + [str(tmp_path / "afile" / "sub")], "cannot write")
    (tmp_path / "done").mkdir()
    (tmp_path / "done" / "element_size.csv").write_text("earlier")
    refused(capsys, argv + [str(tmp_path / "done")], "element_size.csv")
    assert (tmp_path / "done" / "element_size.csv").read_text() == "earlier"


def test_trajectory_may_not_overwrite_the_excitations(capsys, tmp_path):
    schedule = tmp_path / "mine.csv"
    schedule.write_text("time,GGP\n0,0\n0.02,0.2\n")
    base = ["simulate", "--element-volume", "141", "--excitations", str(schedule)]
    base += ["--dynamic", "0.02", "--trajectory"]
    refused(capsys, base + [str(schedule)], "would be overwritten")
    assert schedule.read_text() == "time,GGP\n0,0\n0.02,0.2\n"
    (tmp_path / "dir.csv").mkdir()
    refused(capsys, base + [str(tmp_path / "dir.csv")], "is a folder")
    refused(capsys, base + [str(tmp_path / "no" / "t.csv")], "no folder")


def test_excitations_that_are_a_folder(capsys, tmp_path):
    argv = ["simulate", "--element-volume", "141", "--excitations", str(tmp_path)]
    refused(capsys, argv + ["--dynamic", "0.01"], str(tmp_path))


@pytest.mark.parametrize(
    "extra, words",
    [
        (["--bulk-modulus", "1e15"], "--bulk-modulus must be in"),
        (["--bulk-modulus", "nan"], "--bulk-modulus must be in"),
        (["--dynamic", "1e300"], "--dynamic must be"),
    ],
)
def test_simulate_bounds(capsys, extra, words):
    refused(capsys, ["simulate", "--gravity-only", "--element-volume", "141", *extra], words)


def test_surface_of_an_unknown_type(capsys, tmp_path):
    (tmp_path / "x.txt").write_text("not a mesh")
    refused(capsys, ["mesh", "--surface", str(tmp_path / "x.txt")], "STL, PLY or OBJ")


def test_a_self_intersecting_surface_is_refused(capsys, tmp_path):
    import trimesh

    a = trimesh.creation.box(extents=(40, 40, 40))
    b = trimesh.creation.box(extents=(40, 40, 40))
    b.apply_translation((20, 0, 0))
    path = tmp_path / "overlap.stl"
    trimesh.util.concatenate([a, b]).export(path)
    argv = ["mesh", "--surface", str(path), "--element-volume", "141"]
    refused(capsys, argv, "intersects itself")


def test_an_unavailable_device_is_a_message(capsys):
    import warp as wp

    wp.config.quiet = True
    wp.init()
    if wp.is_cuda_available():
        pytest.skip("this machine has CUDA")
    argv = ["simulate", "--gravity-only", "--element-volume", "141", "--device", "cuda"]
    refused(capsys, argv, "not available")


def test_serve_refuses_a_bad_database_and_an_empty_data_dir(capsys, tmp_path):
    (tmp_path / "glossplan.sqlite3").write_text("not a database")
    refused(capsys, ["serve", "--api-port", "0", "--data-dir", str(tmp_path)], "database")
    refused(capsys, ["serve", "--data-dir", " "], "--data-dir is empty")


def test_serve_refuses_a_busy_ui_port(tmp_path):
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        argv = ["serve", "--port", str(port), "--api-port", "0", "--data-dir", str(tmp_path)]
        done = subprocess.run(
            [sys.executable, "-m", "app", *argv], capture_output=True, text=True, timeout=120
        )
    assert done.returncode == 2, (done.stdout, done.stderr)
    assert f"UI port {port} is in use" in done.stderr and "Traceback" not in done.stderr


def test_excitation_file_messages_name_the_file_and_show_plain_numbers(tmp_path):
    from sim.muscles.model import ExcitationError, reference_model
    from sim.muscles.schedule import read_schedule

    bom = tmp_path / "bom.csv"
    bom.write_bytes("time,GGP\n0,0\n0.1,0.2\n".encode("utf-8-sig"))  # as spreadsheets save
    assert read_schedule(bom).names == ("GGP",)
    back = tmp_path / "back.csv"
    back.write_text("time,GGP\n0.1,0\n0,0.2\n")
    with pytest.raises(ExcitationError, match="back.csv: the time column"):
        read_schedule(back)
    binary = tmp_path / "binary.csv"
    binary.write_bytes(b"\xff\xfe\x00\x81")
    with pytest.raises(ExcitationError, match="binary.csv: not a text"):
        read_schedule(binary)
    high = tmp_path / "high.csv"
    high.write_text("time,GGP\n0,0\n0.1,1.5\n")
    model = reference_model()
    with pytest.raises(ExcitationError, match=r"must lie in \[0, 1\], got 1\.5$"):
        read_schedule(high).validate(model.bundle_names)


def test_a_group_and_its_bundle_show_what_the_model_takes(capsys):
    argv = ["simulate", "--model", "reference", "--muscle", "GGP=0.5", "--muscle", "GGP_L=0.7"]
    assert main([*argv, "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["excitations"] == {"GGP": 0.5, "GGP_L": 0.7}  # as given
    assert out["bundle_excitations"] == {"GGP_L": 1.0, "GGP_R": 0.5}  # summed, capped at 1


@pytest.mark.parametrize(
    "argv",
    [
        ["simulate", "--gravity-only"],
        ["inverse", "--target-mm", "60,0,100"],
        ["mesh"],
        ["study", "reference-comparison", "--out", "unused"],
        ["evaluate", PATIENT, "--out", "unused", "--quiet"],
    ],
)
@pytest.mark.parametrize("value", ["30000", "inf", "0.5", "nan"])
def test_element_volume_outside_the_planners_range_is_refused(capsys, tmp_path, argv, value):
    """The built-in tongue at 30,000 mm^3 was 4 elements that 'converged' with a 0.23 mm sag;
    inf was refused as 'not positive', in m^3. Every command takes the UI's 1-1000 mm^3."""
    flag = "--element-volume"
    args = [a.replace("unused", str(tmp_path / "out")) for a in argv] + [flag, value]
    refused(capsys, args, "must be between 1 and 1000 mm^3")
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    "argv, words",
    [
        (["element-size", "--element-volumes", "141", "141"], "--element-volumes names 141 twice"),
        (["element-size", "--groups", "GGP,GGP"], "--groups names GGP twice"),
        (["reference-comparison", "--groups", "SL,GGP,SL"], "--groups names SL twice"),
    ],
)
def test_studies_refuse_a_size_or_group_named_twice(capsys, tmp_path, argv, words):
    """A size twice gave a duplicate column; a group twice failed with "two tasks share the
    key 'GGP'" after the output folder was made."""
    refused(capsys, ["study", *argv, "--out", str(tmp_path / "o")], words)
    assert not (tmp_path / "o").exists()


def test_element_size_study_refuses_a_size_outside_the_range(capsys, tmp_path):
    argv = ["study", "element-size", "--element-volumes", "16", "5000", "--out", str(tmp_path)]
    refused(capsys, argv, "--element-volumes must be between 1 and 1000 mm^3")


def test_mesh_of_a_given_surface_takes_any_positive_element_volume(capsys, tmp_path):
    import trimesh

    box = trimesh.creation.box(extents=(400, 300, 300))  # mm: a large object, large elements
    box.export(tmp_path / "box.stl")
    argv = ["mesh", "--surface", str(tmp_path / "box.stl"), "--element-volume", "5000", "--json"]
    assert main(argv) == 0
    assert json.loads(capsys.readouterr().out)["element_count"] > 1000
    refused(capsys, [*argv[:3], "--element-volume", "inf"], "positive number")


def test_inverse_refuses_a_target_outside_the_head(capsys):
    """A target 1e200 mm away printed "residual_mm": Infinity, which is not JSON."""
    refused(capsys, ["inverse", "--target-mm", "1e200,0,0", "--json"], "outside the head")
    refused(capsys, ["inverse", "--target-mm", "60,0,-700", "--json"], "within ±500 mm")


def test_trajectory_keeps_an_existing_file_unless_told(capsys, tmp_path):
    """--trajectory replaced a file of the user's without a word (a review, 22 December)."""
    schedule = tmp_path / "mine.csv"
    schedule.write_text("time,GGP\n0,0\n0.02,0.2\n")
    keep = tmp_path / "keep.csv"
    keep.write_text("the surgeon's earlier trajectory")
    base = ["simulate", "--model", "reference", "--excitations", str(schedule)]
    base += ["--dynamic", "0.02", "--trajectory", str(keep)]
    refused(capsys, base, "--overwrite")
    assert keep.read_text() == "the surgeon's earlier trajectory"
    assert main([*base, "--overwrite", "--json"]) == 0
    rows = keep.read_text().splitlines()
    assert rows[0] == "time_s,tip_x_mm,tip_y_mm,tip_z_mm" and len(rows) == 4
    assert [r.split(",")[0] for r in rows[1:]] == ["0.0", "0.01", "0.02"]  # no float noise
    capsys.readouterr()
    refused(capsys, ["simulate", "--gravity-only", "--overwrite"], "--trajectory")


@pytest.mark.parametrize("seconds", ["0.005", "0.015", "1.2345"])
def test_dynamic_time_is_a_whole_number_of_steps(capsys, seconds):
    """0.005 s ran 0.01 s and said 0.005 (rounded up without a word)."""
    from app.commands.simulate import DYNAMIC_STEP_S
    from sim.fem.dynamics import DynamicsOptions

    assert DYNAMIC_STEP_S == DynamicsOptions().dt
    refused(capsys, ["simulate", "--gravity-only", "--dynamic", seconds], "whole number")


def test_no_equilibrium_names_the_muscles_and_exits_1(capsys, monkeypatch):
    """A muscle run without equilibrium said only "Newton's method did not converge", with the
    exit status of a bad command line (2); it names the excitations and the model, suggests
    lower ones, and exits 1 like any failed simulation."""
    import sim.fem.static as static

    def no_equilibrium(*args, **kwargs):
        raise static.StaticSolveError("Newton's method did not converge", 0.84, ())

    monkeypatch.setattr(static, "solve_static", no_equilibrium)
    argv = ["simulate", "--model", "reference", "--muscle", "STY=0.5", "--muscle", "HG_L=0.1"]
    err = refused(capsys, argv, "no equilibrium under STY 50%, HG_L 10% on the reference", 1)
    assert "did not converge" in err and "try lower ones" in err
    err = refused(capsys, ["simulate", "--model", "reference", "--gravity-only"], "gravity", 1)
    assert "no equilibrium under gravity on the reference hex mesh" in err
    assert "lower" not in err


def test_excitation_file_errors_name_the_file_and_an_unnamed_column(capsys, tmp_path):
    """A spreadsheet's trailing comma said "a field is not a number: ['0', '0', '']", and a
    value out of range or an unknown muscle did not name the file (a review, 22 December)."""
    base = ["simulate", "--model", "reference", "--dynamic", "0.02", "--excitations"]
    trailing = tmp_path / "trailing.csv"
    trailing.write_text("time,GGP,\n0,0,\n0.1,0.5,\n")
    err = refused(capsys, [*base, str(trailing)], "column 3 of the header has no name")
    assert str(trailing) in err
    for text, words in (
        ("time,GGP\n0,0\n0.2,1.5\n", "at time 0.2 s: excitation of 'GGP' must lie in [0, 1]"),
        ("time,GGQ\n0,0\n0.2,0.5\n", "unknown muscle 'GGQ'"),
    ):
        f = tmp_path / "mine.csv"
        f.write_text(text)
        err = refused(capsys, [*base, str(f)], words)
        assert err.count(str(f)) == 1, err
