"""glossplan simulate --muscle / --excitations and glossplan study element-size."""

import csv
import json
import re

import numpy as np
import pytest

from app.cli import main
from sim.muscles.model import ExcitationError, reference_model
from sim.muscles.schedule import ExcitationSchedule, read_schedule, simulate_schedule


def run_json(capsys, argv):
    assert main(argv) == 0
    return json.loads(capsys.readouterr().out)


def test_simulate_muscle_static_json(capsys):
    out = run_json(capsys, ["simulate", "--model", "reference", "--muscle", "GGP=0.3", "--json"])
    assert out["converged"] and out["excitations"] == {"GGP": 0.3} and out["gravity"]
    assert out["tip_displacement_mm"][0] < -1.0  # protrusion
    free = run_json(
        capsys,
        ["simulate", "--model", "reference", "--muscle", "GGP=0.3", "--no-gravity", "--json"],
    )
    assert free["gravity"] is False
    assert free["tip_displacement_mm"][2] > out["tip_displacement_mm"][2]  # no sag


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--muscle", "GGQ=0.2"], "unknown muscle 'GGQ'"),
        (["--muscle", "GGP=1.2"], "must lie in"),
        (["--muscle", "GGP"], "NAME=VALUE"),
        (["--muscle", "GGP=0.1", "--muscle", "GGP=0.2"], "twice"),
        (["--muscle", "GGP=0.1", "--gravity-only"], "cannot be combined"),
        (["--excitations", "x.csv"], "needs --dynamic"),
        ([], "say what drives"),
        (["--muscle", "GGP=0.1", "--element-volume", "39"], "voxel model only"),  # was ignored
    ],
)
def test_simulate_rejects_bad_muscle_arguments(capsys, argv, message):
    assert main(["simulate", "--model", "reference", *argv]) == 2
    assert message in capsys.readouterr().err


def test_excitation_file_dynamics_and_trajectory(tmp_path, capsys):
    f = tmp_path / "exc.csv"
    f.write_text("time,GGP,STY_L\n0,0,0\n0.02,0.4,0.1\n")
    traj = tmp_path / "tip.csv"
    out = run_json(
        capsys,
        [
            "simulate",
            "--model",
            "reference",
            "--excitations",
            str(f),
            "--dynamic",
            "0.03",
            "--trajectory",
            str(traj),
            "--json",
        ],
    )
    assert out["mode"] == "dynamic" and out["steps"] == 3
    rows = list(csv.DictReader(traj.open()))
    assert [float(r["time_s"]) for r in rows] == pytest.approx([0, 0.01, 0.02, 0.03])
    np.testing.assert_allclose(float(rows[-1]["tip_x_mm"]), out["tip_position_mm"][0])


def test_schedule_interpolates_and_validates(tmp_path):
    s = ExcitationSchedule(np.array([0.0, 1.0]), ("GGP", "HG_L"), np.array([[0, 1], [1, 0.5]]))
    assert s.at(0.25) == pytest.approx({"GGP": 0.25, "HG_L": 0.875})
    assert s.at(5.0) == pytest.approx({"GGP": 1.0, "HG_L": 0.5})  # held after the end
    names = reference_model().bundle_names
    s.validate(names)
    with pytest.raises(ExcitationError, match="at time 1 s.*must lie in"):
        ExcitationSchedule(np.array([0.0, 1.0]), ("GGP",), np.array([[0], [3]])).validate(names)
    with pytest.raises(ExcitationError, match="strictly increasing"):
        ExcitationSchedule(np.array([0.0, 0.0]), ("GGP",), np.zeros((2, 1)))
    bad = tmp_path / "bad.csv"
    bad.write_text("t,GGP\n0,0\n")
    with pytest.raises(ExcitationError, match="no 'time' column"):
        read_schedule(bad)
    bad.write_text("time,GGP\n0,zero\n")
    with pytest.raises(ExcitationError, match="not a number"):
        read_schedule(bad)
    with pytest.raises(ExcitationError, match="unknown muscle 'XX'"):
        list(
            simulate_schedule(
                reference_model(),
                ExcitationSchedule(np.array([0.0]), ("XX",), np.zeros((1, 1))),
                0.01,
            )
        )


def test_constant_schedule_settles_at_the_static_solution():
    from sim.muscles.model import simulate_static

    model = reference_model()
    s = ExcitationSchedule(np.array([0.0]), ("GGP",), np.array([[0.2]]))
    static = simulate_static(model, {"GGP": 0.2}, gravity=False)
    from sim.fem.dynamics import DynamicsOptions

    states = list(simulate_schedule(model, s, 1.5, gravity=False, options=DynamicsOptions(dt=0.05)))
    last = states[-1]
    # Rayleigh damping alpha = 40/s: after 1.5 s the transient has decayed to well under 1 %
    d = np.linalg.norm(static.tip - model.tip_position(model.mesh.nodes))
    np.testing.assert_allclose(last.tip, static.tip, atol=0.02 * d)


def test_study_element_size_writes_csv_and_png(tmp_path, capsys):
    out = tmp_path / "study"
    assert (
        main(
            [
                "study",
                "element-size",
                "--out",
                str(out),
                "--element-volumes",
                "141",
                "--groups",
                "GGP,TRANS",
                "--json",
            ]
        )
        == 0
    )
    summary = json.loads(capsys.readouterr().out)
    rows = list(csv.DictReader((out / "element_size.csv").open()))
    assert [r["group"] for r in rows] == ["GGP", "TRANS"]
    assert float(rows[0]["tip_dx_mm"]) < 0 and float(rows[0]["excitation"]) == 0.5
    assert (out / "element_size.png").stat().st_size > 10_000
    assert summary["rows"][0]["group"] == "GGP"
    assert main(["study", "element-size", "--out", str(out), "--groups", "XYZ"]) == 2


def test_a_schedule_in_milliseconds_is_refused(tmp_path, capsys):
    """Times 0 and 100000 (ms) were taken as seconds: a 1 s run saw the first values only."""
    f = tmp_path / "ms.csv"
    f.write_text("time,GGP\n0,0\n100000,0.4\n")
    argv = ["simulate", "--excitations", str(f), "--dynamic", "1", "--element-volume", "141"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "times reach 100000 s, beyond the longest run (60 s)" in err and "ms" in err


def test_text_output_shows_the_bundles_as_the_model_takes_them(capsys):
    """A group's value adds to its bundles' (capped at 1): GGP 50 % with GGP_L 70 % runs
    GGP_L at 100 %; the text output said only what was given."""
    argv = ["simulate", "--model", "reference", "--muscle", "GGP=0.5", "--muscle", "GGP_L=0.7"]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "bundles excited:   GGP_L 100%, GGP_R 50%" in out
    steps = re.search(r"Newton iterations, (\d+) load steps?\)", out)
    assert steps is not None, out
    n = int(steps.group(1))
    assert steps.group(0).endswith("step)" if n == 1 else "steps)")
    assert main([*argv, "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["bundle_excitations"] == {"GGP_L": 1.0, "GGP_R": 0.5}
    assert d["excitations"] == {"GGP": 0.5, "GGP_L": 0.7}
