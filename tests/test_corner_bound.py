"""benchmarks/corner_bound.py, the gentle-corner bound the README quotes (docs/design.md, "Curves
and corners"): at a constant 1 cm/s some beta error is unavoidable at a 60-degree corner, and
slowing through it removes that error."""

from __future__ import annotations

import json

import pytest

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
