"""benchmarks/corner_bound.py, the gentle-corner bound the README quotes (docs/design.md, "Curves
and corners"): at a constant 1 cm/s some beta error is unavoidable at a 60-degree corner, and
slowing through it removes that error."""

from __future__ import annotations

import json
import math

import casadi as ca
import pytest

from shared.controllers.corner import TrackedCorner, chord_features
from tests.helpers import load_benchmark


def test_a_constant_speed_leaves_beta_error_that_slowing_removes(capsys: pytest.CaptureFixture[str]) -> None:
    bound = load_benchmark("corner_bound")
    assert bound.main(["--slack", "1.1"]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    constant, slowed = result["passes"]["constant"], result["passes"]["free_vx_1.1x_time"]
    assert constant["min_forward_speed_m_per_s"] == pytest.approx(0.01)
    # A large share of the hexagon's beta budget, with |w_z| at its bound through the corner.
    assert 0.5 < constant["budget_share"] < 1.0 and 0.08 < constant["peak_beta_rad"] < 0.2
    assert slowed["budget_share"] < 0.05 * constant["budget_share"]
    assert slowed["min_forward_speed_m_per_s"] < 0.008  # it does slow down


def test_bad_arguments_are_clear_errors(capsys: pytest.CaptureFixture[str]) -> None:
    bound = load_benchmark("corner_bound")
    for argv, message in (
        (["--corner-deg", "120"], "turned at, not passed"),
        (["--slack", "0.5"], "each --slack >= 1"),
        (["--scenario", "no-such-scenario"], "unknown scenario"),
    ):
        with pytest.raises(SystemExit) as exit_info:
            bound.main(argv)
        assert exit_info.value.code == 2 and message in capsys.readouterr().err


def test_the_bounds_chord_is_the_controllers_corner_model() -> None:
    bound = load_benchmark("corner_bound")
    half, corner = 0.0046, math.radians(60.0)
    x, y, psi = ca.MX.sym("x"), ca.MX.sym("y"), ca.MX.sym("psi")
    chord = ca.Function("chord", [x, y, psi], list(bound.chord_features(x, y, psi, half, corner)))
    for px, py, heading in ((-0.003, 0.0002, 0.05), (0.001, 0.0005, 0.3), (-0.001, -0.0003, -0.1)):
        beta, r = (float(v) for v in chord(px, py, heading))
        # The vertex (the world's origin) in the sensor's frame, and the outgoing edge's heading.
        c, s = math.cos(heading), math.sin(heading)
        tracked = TrackedCorner(-c * px - s * py, s * px - c * py, 0.02, corner, corner - heading)
        _, _, r_model, beta_model = chord_features(tracked, (-half, half))
        assert beta == pytest.approx(beta_model, abs=1e-9) and r == pytest.approx(r_model, abs=1e-10)
