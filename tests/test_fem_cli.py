"""``glossplan simulate --gravity-only`` end to end on the reference mesh."""

import json

import numpy as np

from app.cli import main


def test_simulate_reference_under_gravity_json(capsys):
    assert main(["simulate", "--gravity-only", "--model", "reference", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    for key in (
        "tip_position_mm",
        "tip_displacement_mm",
        "max_displacement_mm",
        "volume_change_percent",
        "converged",
        "newton_iterations",
        "seconds",
    ):
        assert key in out
    assert out["converged"] is True
    d = np.array(out["tip_displacement_mm"])
    assert d[2] < -0.5  # the tip sags under gravity
    assert abs(d[1]) < 1e-2 * np.linalg.norm(d)  # left-right symmetric model
    assert out["max_displacement_mm"] >= np.linalg.norm(d) - 1e-9
    assert abs(out["volume_change_percent"]) < 1.0


def test_simulate_rejects_bad_arguments(capsys):
    assert main(["simulate", "--gravity-only", "--bulk-modulus", "-5"]) == 2
    assert "--bulk-modulus must be in [1382.67," in capsys.readouterr().err
    assert main(["simulate", "--gravity-only", "--bulk-modulus", "1e-300"]) == 2  # auxetic
    assert "Poisson's ratio 0" in capsys.readouterr().err
    assert main(["simulate", "--model", "reference"]) == 2
    assert "--gravity-only" in capsys.readouterr().err
