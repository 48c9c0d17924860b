"""benchmarks/speed_sweep.py in small: its last line is the JSON the issue names, with the
90-degree square followed (the corner handling, docs/design.md, "Curves and corners")."""

from __future__ import annotations

import json

import pytest

from tests.helpers import load_benchmark


def test_the_sweep_reports_the_fastest_speeds_as_one_line_of_json(capsys: pytest.CaptureFixture[str]) -> None:
    sweep = load_benchmark("speed_sweep")
    args = ["--scenarios", "straight-edge", "square", "--controllers", "vbt-mpc", "--speeds", "0.005"]
    assert sweep.main([*args, "--trials", "1", "--workers", "2"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    result = json.loads(lines[-1])
    assert set(result) == {"fastest_at_paper_rmse_m_per_s", "fastest_completing_m_per_s"}
    completing = result["fastest_completing_m_per_s"]["vbt-mpc"]
    assert completing["straight-edge"] == pytest.approx(0.005)
    assert completing["square"] == pytest.approx(0.005)  # turning in place at each corner
    # The turns in place sweep the true chord's beta far off (docs/design.md, "Curves and corners").
    assert result["fastest_at_paper_rmse_m_per_s"]["vbt-mpc"]["square"] is None
    assert len(lines) == 3  # a row per run, then the JSON


def test_the_sharpest_corner_is_the_last_of_an_unbroken_run_of_completed_ones() -> None:
    sweep = load_benchmark("speed_sweep")

    def summary(controller: str, angle: float, completed: bool) -> dict:
        return {
            "controller": controller,
            "scenario": f"corner-{angle:g}",
            "trials": [{"completed": completed}],
        }

    runs = [summary("ibvs", 90, True), summary("ibvs", 120, True), summary("ibvs", 150, False)]
    runs += [summary("decoupled", 90, False), summary("decoupled", 120, True)]
    assert sweep.sharpest_corner(runs, [90, 120, 150]) == {"ibvs": 120, "decoupled": None}


def test_bad_arguments_are_clear_errors(capsys: pytest.CaptureFixture[str]) -> None:
    sweep = load_benchmark("speed_sweep")
    with pytest.raises(SystemExit) as exit_info:
        sweep.main(["--speeds", "0"])
    assert exit_info.value.code == 2 and "positive" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        sweep.main(["--scenarios", "banana"])
    assert "no speed grid" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        sweep.main(["--corner-angles", "200"])
    assert "between 0 and 180" in capsys.readouterr().err
