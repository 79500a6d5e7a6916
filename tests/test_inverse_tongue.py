"""Inverse simulation of the voxel tongue (141 mm^3, the coarse mesh): sensitivities from the
factorised tangent, recovery of a forward solution, the closest configuration for an
unreachable target, and the ``glossplan inverse`` command."""

import json

import numpy as np
import pytest

from app.cli import main
from sim.inverse import InverseError
from sim.inverse.tongue import TongueTracking, control_matrix, forward_tracked, tongue_inverse

MM3 = 1e-9


@pytest.fixture(scope="module")
def tongue():
    from sim.muscles.model import simulate_static, voxel_model

    model = voxel_model(141 * MM3)
    passive = simulate_static(model, {}).x
    return model, passive


def test_sensitivities_match_finite_differences_of_forward_solves(tongue):
    model, passive = tongue
    tracking = TongueTracking(model, model.tip, ("GGP", "STY_L"), start=passive)
    a = np.array([0.15, 0.1])
    response = tracking.respond(a)
    eps = 1e-4
    fd = np.stack(
        [
            (
                tracking.respond(a + eps * e, response.state).positions[0]
                - tracking.respond(a - eps * e, response.state).positions[0]
            )
            / (2 * eps)
            for e in np.eye(2)
        ],
        axis=1,
    )
    np.testing.assert_allclose(response.sensitivities[0], fd, rtol=2e-3, atol=1e-6)
    # STY_L alone pulls the tip to the left (y < 0) and back (+x)
    assert fd[1, 1] < 0 and fd[0, 1] > 0


def test_recovers_the_excitations_of_a_forward_solution(tongue):
    model, passive = tongue
    truth = {"GGP": 0.25, "STY": 0.1}
    target = forward_tracked(model, truth, start=passive)
    rest_tip = model.tip_position(passive)
    assert np.linalg.norm(target[0] - rest_tip) > 3e-3
    result = tongue_inverse(model, target, muscles=("GGP", "STY"), start=passive)
    assert result.reachable and result.residual <= 0.5e-3
    a = np.array(list(result.excitations.values()))
    assert np.all((a >= 0) & (a <= 1))
    np.testing.assert_allclose(a, [truth["GGP"], truth["STY"]], atol=0.02)
    np.testing.assert_allclose(model.tip_position(result.state.x), result.positions[0], atol=1e-12)


def test_unreachable_target_is_flagged_with_the_closest_configuration(tongue):
    model, passive = tongue
    reached = forward_tracked(model, {"SL": 0.15}, start=passive)
    target = reached + np.array([0.0, 0.015, 0.0])  # 15 mm to the side: SL is symmetric
    result = tongue_inverse(model, target, muscles=("SL",), start=passive)
    assert not result.reachable and result.status == "unreachable"
    assert result.iterations < 10
    assert result.excitations["SL"] == pytest.approx(0.15, abs=0.02)
    assert result.residual == pytest.approx(0.015, abs=0.5e-3)


def test_newton_options_reach_the_forward_solves(tongue):
    from sim.fem.static import NewtonOptions
    from sim.inverse import ForwardSolveError

    model, passive = tongue
    target = forward_tracked(model, {"GGP": 0.25}, start=passive)
    common = dict(muscles=("GGP",), start=passive, initial={"GGP": 0.25})
    # one Newton iteration and no load ramp cannot reach a 0.25 excitation from rest
    with pytest.raises(ForwardSolveError):
        tongue_inverse(
            model, target, newton=NewtonOptions(max_iterations=1, min_load_step=1.0), **common
        )
    result = tongue_inverse(model, target, newton=NewtonOptions(min_load_step=1 / 32), **common)
    assert result.reachable and result.excitations["GGP"] == pytest.approx(0.25, abs=0.01)


def test_controls_may_not_overlap():
    names = ("GGP_L", "GGP_R", "SL")
    np.testing.assert_array_equal(control_matrix(names, ("GGP", "SL")), [[1, 0], [1, 0], [0, 1]])
    with pytest.raises(InverseError, match="two of the controls"):
        control_matrix(names, ("GGP", "GGP_L"))
    with pytest.raises(InverseError, match="unknown muscle"):
        control_matrix(names, ("XYZ",))


def test_inverse_command_json(tongue, capsys):
    model, passive = tongue
    target_mm = forward_tracked(model, {"GGP": 0.2}, start=passive)[0] * 1e3
    argv = [
        "inverse",
        "--target-mm",
        ",".join(f"{v:.4f}" for v in target_mm),
        "--muscles",
        "GGP",
        "--element-volume",
        "141",
        "--json",
    ]
    assert main(argv) == 0
    out = json.loads(capsys.readouterr().out)
    for key in (
        "excitations",
        "tip_position_mm",
        "residual_mm",
        "reachable",
        "iterations",
        "seconds",
    ):
        assert key in out
    assert out["reachable"] and out["residual_mm"] < 0.5
    np.testing.assert_allclose(out["tip_position_mm"], target_mm, atol=0.5)
    assert out["excitations"]["GGP"] == pytest.approx(0.2, abs=0.02)


def test_inverse_command_exits_3_for_an_unreachable_target(tongue, capsys):
    """A target 15 mm to the side of what SL reaches: the closest configuration is printed
    (JSON and text), and the exit status tells a script that the target was missed."""
    model, passive = tongue
    target_mm = (forward_tracked(model, {"SL": 0.15}, start=passive)[0] + [0, 0.015, 0]) * 1e3
    argv = ["inverse", "--target-mm", ",".join(f"{v:.4f}" for v in target_mm)]
    argv += ["--muscles", "SL", "--element-volume", "141"]
    assert main([*argv, "--json"]) == 3
    out = json.loads(capsys.readouterr().out)
    assert not out["reachable"] and out["status"] == "unreachable"
    assert out["residual_mm"] == pytest.approx(15, abs=0.5)
    assert main(argv) == 3
    out = capsys.readouterr().out
    assert "NOT reachable: closest configuration" in out and "in mm" not in out  # 15 mm off
    far = ["inverse", "--target-mm", "0.0575,0,0.099", "--element-volume", "141"]
    assert main([*far, "--muscles", "SL"]) == 3  # metres given as mm: ~97 mm off
    assert "beyond the tip's reach: coordinates are in mm" in capsys.readouterr().out


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--target-mm", "1,2"], "three"),
        (["--target-mm", "1,2,x"], "three"),
        (["--target-mm", "60,0,100", "--muscles", "NOPE"], "unknown muscle"),
        (["--target-mm", "60,0,100", "--element-volume", "0"], "element-volume"),
    ],
)
def test_inverse_command_rejects_bad_input(argv, message, capsys):
    assert main(["inverse", *argv, "--json"]) == 2
    err = capsys.readouterr().err
    assert "error:" in err and message in err
