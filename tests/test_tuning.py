"""The comparison protocol: one search, one criterion, for every controller."""

import argparse
import functools
from pathlib import Path

import numpy as np
import pytest

from services.tools import tune as tune_tool
from services.tools.tune import load_tuned_overrides
from shared.controllers import gains as gains_files
from shared.controllers import make_controller
from shared.sim.metrics import TrialMetrics
from shared.sim.tuning import GAIN_RANGE, PAPER_RMSE, TUNING_SPACES, candidates, tuning_cost
from shared.tactile_model import TactileModel


def metrics(**changes: object) -> TrialMetrics:
    base = dict(
        completed=True,
        completion=1.0,
        contact_lost=False,
        settling_time_s=1.0,
        mean_forward_speed=0.005,
        rmse=dict(PAPER_RMSE),
        max_abs_error=dict(PAPER_RMSE),
        delta_range_m=(0.0195, 0.0205),
        path_error_rms_m=3e-4,
        solve_time_ms={"median": 1.0, "p99": 2.0},
        duration_s=30.0,
    )
    return TrialMetrics(**{**base, **changes})


def test_candidates_are_the_same_search_for_every_controller() -> None:
    for space in TUNING_SPACES.values():
        a = candidates(space, 8, seed=3)
        np.testing.assert_array_equal(a, candidates(space, 8, seed=3))
        np.testing.assert_array_equal(a[0], np.ones(len(space.names)))  # the nominal gains first
        assert np.all((a >= GAIN_RANGE[0]) & (a <= GAIN_RANGE[1]))
    with pytest.raises(ValueError):
        candidates(TUNING_SPACES["ibvs"], 0, seed=0)


def test_every_candidate_builds_its_controller() -> None:
    model = TactileModel()
    for name, space in TUNING_SPACES.items():
        for gains in candidates(space, 3, seed=0):
            make_controller(name, model, vmax=0.01, **space.to_overrides(gains))


def test_cost_ranks_losing_the_contour_worst() -> None:
    good = tuning_cost(metrics(), 0.005, 40.0)
    slow = tuning_cost(metrics(settling_time_s=3.0), 0.005, 40.0)
    noisy = tuning_cost(metrics(rmse={k: 2 * v for k, v in PAPER_RMSE.items()}), 0.005, 40.0)
    lost = tuning_cost(metrics(completed=False, completion=0.4, contact_lost=True), 0.005, 40.0)
    assert good < slow and good < noisy and max(slow, noisy) < lost
    assert good == pytest.approx(1.0 + 1.0)  # RMSE at the paper's, settled in 1 s, full speed


def test_tuned_settings_round_trip(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # The shipped file: {} when a controller was never tuned.
    monkeypatch.setattr(gains_files, "TUNED_DIR", tmp_path)
    assert load_tuned_overrides("ibvs") == {}
    (tmp_path / "ibvs.toml").write_text("[gains]\ngain = 2.0\n\n[overrides]\ngain = 4.0\n")
    assert load_tuned_overrides("ibvs") == {"gain": 4.0}
    # A given file: it must exist, parse and hold an [overrides] table.
    given = tmp_path / "elsewhere.toml"
    given.write_text('controller = "decoupled"\n[overrides]\nk_r = 3.0\nQ = [1.0, 2.0]\n')
    assert load_tuned_overrides("decoupled", given) == {"k_r": 3.0, "Q": (1.0, 2.0)}
    with pytest.raises(ValueError, match=r"missing\.toml: no such"):
        load_tuned_overrides("ibvs", tmp_path / "missing.toml")
    (tmp_path / "decoupled.toml").write_text("not = [toml")
    with pytest.raises(ValueError, match=r"decoupled\.toml: not valid TOML"):
        load_tuned_overrides("decoupled")
    (tmp_path / "bare.toml").write_text("[gains]\ngain = 1.0\n")
    with pytest.raises(ValueError, match=r"bare\.toml: needs an \[overrides\] table"):
        load_tuned_overrides("ibvs", tmp_path / "bare.toml")


def test_shipped_gains_exist_and_load() -> None:
    for name in TUNING_SPACES:
        assert tune_tool.shipped_gains_path(name).is_file()
        make_controller(name, TactileModel(), vmax=0.01, **load_tuned_overrides(name))


# One short trial (a 4 cm edge, under 3 s simulated) instead of the protocol's four long ones.
SHORT_SCENARIO = """
name = "short-edge"
vmax_mps = 0.01
max_duration_s = 3.0
[object]
kind = "straight"
length_m = 0.04
"""


def vbt_tune(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="vbt")
    tune_tool.add_commands(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["tune", *argv])
    return args.func(args)


def test_tune_writes_its_own_file_not_the_shipped_one(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    scenario = tmp_path / "short-edge.toml"
    scenario.write_text(SHORT_SCENARIO)
    short = functools.partial(tune_tool.tune, trials=[(str(scenario), (1,))], progress=False)
    monkeypatch.setattr(tune_tool, "tune", short)
    shipped = tune_tool.shipped_gains_path("ibvs")
    before = shipped.read_bytes(), shipped.stat().st_mtime_ns

    out = tmp_path / "tuned"
    assert vbt_tune(["ibvs", "--samples", "1", "--workers", "1", "--out", str(out)]) == 0
    assert (shipped.read_bytes(), shipped.stat().st_mtime_ns) == before
    assert load_tuned_overrides("ibvs", out / "ibvs.toml") == {"gain": 2.0}  # the nominal candidate
    printed = capsys.readouterr().out
    assert str(out / "ibvs.toml") in printed and "unchanged" in printed and "--install" in printed

    # Writing into the shipped folder needs --install, and is refused before any search.
    assert vbt_tune(["ibvs", "--samples", "1", "--out", str(tune_tool.shipped_dir())]) == 2
    assert "--install" in capsys.readouterr().err
    assert (shipped.read_bytes(), shipped.stat().st_mtime_ns) == before

    # --install replaces the shipped file (a stand-in folder here), and keeps the run's own copy.
    stand_in = tmp_path / "shipped"
    stand_in.mkdir()
    (stand_in / "ibvs.toml").write_text("[overrides]\ngain = 9.0\n")
    monkeypatch.setattr(gains_files, "TUNED_DIR", stand_in)
    assert vbt_tune(["ibvs", "--samples", "1", "--workers", "1", "--out", str(out), "--install"]) == 0
    assert load_tuned_overrides("ibvs") == {"gain": 2.0}
    assert (out / "ibvs.toml").read_text() == (stand_in / "ibvs.toml").read_text()


def test_tune_rejects_bad_arguments(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    for argv in (["ibvs", "--samples", "0"], ["ibvs", "--workers", "x"], ["nope"]):
        with pytest.raises(SystemExit) as exit_info:
            vbt_tune(argv)
        assert exit_info.value.code == 2
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    assert vbt_tune(["ibvs", "--out", str(blocker / "sub")]) == 2
    assert "cannot create the output folder" in capsys.readouterr().err
    with pytest.raises(ValueError, match="no tuning space"):
        tune_tool.tune("nope", 1, 0, out_dir=tmp_path)
    with pytest.raises(ValueError, match="no such"):
        tune_tool.tune("ibvs", 1, 0, out_dir=tmp_path, trials=[(str(tmp_path / "none.toml"), (1,))])


def test_a_gains_file_of_another_controller_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "gains.toml"
    path.write_text('controller = "ibvs"\n[overrides]\ngain = 3.0\n')
    assert gains_files.load_tuned_overrides("ibvs", path) == {"gain": 3.0}
    with pytest.raises(ValueError, match="not of 'vbt-mpc'"):
        gains_files.load_tuned_overrides("vbt-mpc", path)
    with pytest.raises(ValueError, match="no such gains file"):
        gains_files.load_tuned_overrides("ibvs", tmp_path / "missing.toml")
