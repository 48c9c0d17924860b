"""The comparison protocol: one search, one criterion, for every controller."""

from pathlib import Path

import numpy as np
import pytest

from services.tools.tune import load_tuned_overrides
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


def test_tuned_settings_round_trip(tmp_path: Path) -> None:
    assert load_tuned_overrides("ibvs", tmp_path) == {}
    (tmp_path / "ibvs.toml").write_text("[gains]\ngain = 2.0\n\n[overrides]\ngain = 4.0\n")
    assert load_tuned_overrides("ibvs", tmp_path) == {"gain": 4.0}
    (tmp_path / "decoupled.toml").write_text("not = [toml")
    with pytest.raises(ValueError, match=r"decoupled\.toml"):
        load_tuned_overrides("decoupled", tmp_path)
