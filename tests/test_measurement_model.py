"""The measured measurement model of the feature-level simulation, and the EKF's defences against
its outliers (docs/design.md, "The simulator" and "The estimator")."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from shared.estimator import REASON_DISCORDANT, REASON_REACQUIRED, EKFConfig, FeatureEKF
from shared.sim.measurement_sim import (
    ErrorProcess,
    FeatureSensorSim,
    load_error_model,
    load_measured_statistics,
    statistics_of,
)
from shared.sim.scenarios import MeasurementConfig
from shared.sim.touch_world import TouchReading
from shared.tactile_model import TactileModel
from tests.helpers import load_benchmark

# The measurement noise the EKF assumes (EKFConfig: the paper's Table I, and its depth noise).
FILTER_NOISE = {"offset_px": 10.4, "orientation_rad": 0.034, "depth_m": 5e-5}
N_SAMPLES = 20_000  # sampled frames per situation (the AR(1) processes need many for their tails)


@pytest.fixture(scope="module")
def model() -> TactileModel:
    return TactileModel()


def _sample(n: int, near: bool, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """About n frames of the shipped model as statistics_of reads them: away from corners, or
    passing left-turning corners, each corner angle's distance bins visited in order and as often
    as the measured frames were (the trajectories slowed and dwelt near some corners)."""
    error_model = load_error_model()
    process = ErrorProcess(error_model, rng)
    situations: list[tuple[int, float, float]] = []  # (run, distance [m], turn [rad])
    if near:
        corner = load_measured_statistics()["corner"]
        edges = corner["bin_edges_m"]
        total = sum(map(sum, corner["frames_per_bin"]))
        for run, (turn, counts) in enumerate(zip(corner["turn_rad"], corner["frames_per_bin"], strict=True)):
            for lo, hi, count in zip(edges[:-1], edges[1:], counts, strict=True):
                k = round(n * count / total)
                situations += [(run, lo + (hi - lo) * (i + 0.5) / k, turn) for i in range(k)]
    else:
        situations = [(0, math.inf, 0.0)] * n
    rows = []
    for i, (run, d, turn) in enumerate(situations):
        missed, offset, orientation, dz1, dz2 = process.step(d, turn)
        rows.append((run, i, missed, d, turn, offset, orientation, dz1, dz2))
    r = np.array(rows, dtype=float)
    m = len(r)
    missed = r[:, 2] > 0
    nan = np.where(missed, np.nan, 1.0)
    return {
        "sequence": np.column_stack([np.zeros(m, int), r[:, 0].astype(int)]),
        "k": r[:, 1].astype(int),
        "contact": np.ones(m, bool),
        "detected": ~missed,
        "near_corner": np.full(m, near),
        "corner_m": r[:, 3],
        "turn": r[:, 4],
        "offset_px": r[:, 5] * nan,
        "orientation_rad": r[:, 6] * nan,
        "depth_m": r[:, 7:9] * nan[:, None],
        "xi": np.full((m, 4), np.nan),
    }


@pytest.mark.parametrize("situation", ["clear", "corner"])
def test_fitted_model_reproduces_the_measured_statistics(situation: str) -> None:
    measured = load_measured_statistics()[situation]
    sampled = statistics_of(_sample(N_SAMPLES, situation == "corner", np.random.default_rng(11)))[situation]
    for name in ("offset_px", "orientation_rad", "depth_m"):
        m, s = measured[name], sampled[name]
        spread = m["p95"] - m["p5"]
        # Each statistic within a share of the measured 90 % range, or within a fifth of the noise
        # the EKF assumes (R: 10.4 px, 0.034 rad, 50 um), whichever is larger: errors below that
        # the filter cannot tell apart, and there the model only brackets them. (NNaLF's errors
        # away from corners are that small: on arcs its offset follows the curvature, +-2 px,
        # which the model has no term for; near corners the segmenter reads the corner's edges,
        # depth errors of a few um, some negative, which the log-normal only brackets.)
        floor = FILTER_NOISE[name] / 5
        # Bias and the middle within 10 % of the range, the 5 % and 95 % points within 20 %. The
        # depth error's mean is left out: a log-normal tail's mean rests on a few frames.
        if name != "depth_m":
            assert abs(s["mean"] - m["mean"]) <= max(0.1 * spread + 0.25 * abs(m["mean"]), floor), (
                name,
                "mean",
                s,
                m,
            )
        assert abs(s["p50"] - m["p50"]) <= max(0.1 * spread, floor), (name, "p50", s, m)
        for p in ("p5", "p95"):
            assert abs(s[p] - m[p]) <= max(0.2 * spread, floor), (name, p, s, m)
        # Frame-to-frame correlation (the fit is on the residuals, the measurement is raw), where
        # the errors are large enough to matter to the filter (a range of twice the floor).
        if spread >= 2 * floor:
            assert abs(s["lag1"] - m["lag1"]) <= 0.15, (name, "lag1", s, m)
    assert abs(sampled["outlier_rate"] - measured["outlier_rate"]) <= 0.02 + 0.3 * measured["outlier_rate"]
    assert abs(sampled["miss_rate"] - measured["miss_rate"]) <= 0.01 + 0.3 * measured["miss_rate"]


def test_the_segmenters_corner_step_keeps_corner_errors_small() -> None:
    # What the shipped data shows: with the corner's edges read where the depth map shows a
    # corner (not one line fitted across both edges, which was 10 to 50 px and up to 0.5 rad off),
    # the errors near corners are no larger than away from them.
    measured = load_measured_statistics()
    clear, corner = measured["clear"], measured["corner"]
    assert corner["offset_px"]["std"] < 2 * clear["offset_px"]["std"]
    assert corner["orientation_rad"]["std"] < 2 * clear["orientation_rad"]["std"]
    assert corner["outlier_rate"] <= clear["outlier_rate"] + 0.01


def _reading(model: TactileModel, xi: tuple[float, float, float, float]) -> TouchReading:
    s1, s2 = model.points_on_columns(np.array(xi))
    return TouchReading(True, np.asarray(s1, dtype=float), np.asarray(s2, dtype=float))


def test_a_seeded_run_is_reproducible_and_draws_the_same_whatever_the_situation(model: TactileModel) -> None:
    reading = _reading(model, (0.0005, 0.1, 0.02, 0.0195))
    situations = [
        (reading, (math.inf, 0.0)),
        (TouchReading(False), (0.002, 1.0)),
        (reading, (-0.003, -1.0)),
        (reading, (math.inf, 0.0)),
    ]
    runs = []
    for order in (situations, situations[::-1]):
        rng = np.random.default_rng(3)
        sim = FeatureSensorSim(MeasurementConfig(), model, rng)
        out = [sim.capture(0.1 * i, r, c) for i, (r, c) in enumerate(order * 10)]
        runs.append((out, rng.random()))
    # The same draws whatever happened (the next number agrees), and the same numbers for a seed.
    assert runs[0][1] == runs[1][1]
    again = FeatureSensorSim(MeasurementConfig(), model, np.random.default_rng(3))
    for i, (r, c) in enumerate(situations * 10):
        a, b = runs[0][0][i], again.capture(0.1 * i, r, c)
        assert (a is None) == (b is None)
        if a is not None and b is not None:
            np.testing.assert_array_equal(a.y, b.y)


def test_white_option_gives_the_papers_noise_as_before(model: TactileModel) -> None:
    # The white model's numbers before the measured model existed (seed 42, the same reading).
    reading = _reading(model, (0.0005, 0.1, 0.02, 0.0195))
    sim = FeatureSensorSim(MeasurementConfig(model="white"), model, np.random.default_rng(42))
    expected = [
        (
            0.05316635319256157,
            [126.20746253486708, 0.01931207119673398, 147.3640930980057, 0.019525268068490212],
        ),
        (
            0.16358192915830863,
            [123.11865839310121, 0.019453592854909812, 134.4147434949469, 0.019629266640604777],
        ),
        (
            0.26468284839812495,
            [128.19759773552596, 0.019428060495370797, 139.45952188607865, 0.019542432913791877],
        ),
    ]
    for i, (available, y) in enumerate(expected):
        m = sim.capture(0.1 * i, reading)
        assert m is not None
        assert m.available_time == pytest.approx(available, abs=1e-12)
        np.testing.assert_allclose(m.y[[1, 2, 4, 5]], y, rtol=0, atol=1e-9)
        np.testing.assert_array_equal(m.y[[0, 3]], [80.0, 240.0])


def test_the_measured_model_is_the_default() -> None:
    assert MeasurementConfig().model == "measured"
    error_model = load_error_model()
    offset_px, orientation_rad, depth_m = error_model.covariance_std()
    assert 0 < offset_px < 10.4 and 0 < orientation_rad and 0 < depth_m  # NNaLF on rendered frames


def test_a_broken_error_model_file_is_a_clear_error(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[model]\nclear = 1\n")
    with pytest.raises(ValueError, match=r"bad\.toml"):
        load_error_model(bad)
    with pytest.raises(ValueError, match="does not exist"):
        load_error_model(tmp_path / "missing.toml")


# --- the EKF against outliers ------------------------------------------------------------------------


def _tilted(y: np.ndarray, offset_px: float, turn_rad: float) -> np.ndarray:
    """The line through y's points moved by offset_px along v and turned about the columns' midpoint."""
    out = y.copy()
    u_mid = 0.5 * (y[0] + y[3])
    slope = (y[4] - y[1]) / (y[3] - y[0])
    change = math.tan(math.atan(slope) + turn_rad) - slope
    for i in (0, 3):
        out[i + 1] += offset_px + (y[i] - u_mid) * change
    return out


def _filter_on_a_straight_edge(model: TactileModel) -> tuple[FeatureEKF, np.ndarray, float]:
    reading = _reading(model, (0.0, 0.05, 0.0, 0.020))
    y = np.concatenate([reading.s1, reading.s2])
    ekf = FeatureEKF(model, EKFConfig())
    ekf.initialize(0.0, y)
    t = 0.0
    sim = FeatureSensorSim(MeasurementConfig(drop_probability=0.0), model, np.random.default_rng(5))
    for k in range(1, 31):  # two seconds of measured-model frames at 15 Hz, the sensor held still
        t = k / 15.0
        ekf.predict(t, np.zeros(6))
        m = sim.capture(t, reading)
        assert m is not None and m.contact
        ekf.update(t, m.y)
    return ekf, y, t


def test_gating_rejects_an_injected_distractor_and_the_estimate_does_not_jump(model: TactileModel) -> None:
    ekf, y, t = _filter_on_a_straight_edge(model)
    before = ekf.x.copy()
    # Distractors: other lines in the image (a seam, a bump's edge), each frame another one.
    for k, (offset, turn) in enumerate([(60.0, 0.3), (-50.0, -0.25), (70.0, -0.3), (-60.0, 0.35)]):
        t += 1 / 15.0
        ekf.predict(t, np.zeros(6))
        result = ekf.update(t, _tilted(y, offset, turn))
        assert not result.accepted, (k, result)
        assert result.nis > ekf.gate_threshold
    counts = ekf.counts
    assert counts[REASON_REACQUIRED] == 0  # they disagree with each other: no latching onto them
    assert counts[REASON_DISCORDANT] >= 1
    after = ekf.x
    assert abs(after[6] - before[6]) < 0.2e-3  # r [m]
    assert abs(after[7] - before[7]) < 0.02  # beta [rad]
    # The true contour again: taken at once.
    t += 1 / 15.0
    ekf.predict(t, np.zeros(6))
    assert ekf.update(t, y).accepted


def test_a_contour_that_really_moved_is_reacquired(model: TactileModel) -> None:
    ekf, y, t = _filter_on_a_straight_edge(model)
    moved = _tilted(y, 40.0, 0.3)  # a push: the contour is elsewhere, consistently
    reasons = []
    for _ in range(3):
        t += 1 / 15.0
        ekf.predict(t, np.zeros(6))
        reasons.append(ekf.update(t, moved).reason)
    assert REASON_REACQUIRED in reasons
    r_moved = model.contour_features(moved[:3], moved[3:])[0]
    assert ekf.x[6] == pytest.approx(r_moved, abs=0.2e-3)


def test_a_run_of_rejected_frames_is_no_fresh_contact_for_the_safety_monitor(model: TactileModel) -> None:
    from services.estimator import EstimatorConfig, EstimatorNode
    from shared.kinematics import Gen3Kinematics
    from shared.messages import ContourMeasurement, Header, JointState

    node = EstimatorNode(EstimatorConfig(), model, Gen3Kinematics())
    reading = _reading(model, (0.0, 0.05, 0.0, 0.020))
    y = np.concatenate([reading.s1, reading.s2])
    distractors = [(60.0, 0.3), (-50.0, -0.25), (70.0, -0.3), (-60.0, 0.35)]

    def frame(k: int, points: np.ndarray) -> ContourMeasurement:
        return ContourMeasurement(
            header=Header(stamp_ns=round(k / 15 * 1e9)),
            contact=True,
            s1=points[:3],
            s2=points[3:],
            xi=model.contour_features(points[:3], points[3:]),
            covariance=np.eye(6),
        )

    contact_stamps = []
    for k in range(1, 31):
        now = round(k / 15 * 1e9) + 1000
        node.on_input(
            "joint_state", JointState(header=Header(stamp_ns=now), q=np.zeros(7), q_dot=np.zeros(7)), now
        )
        points = y if k <= 15 else _tilted(y, *distractors[k % len(distractors)])
        node.on_input("measurement", frame(k, points), now)
        estimate = node.on_timer(now)[0].message
        contact_stamps.append(estimate.last_contact_stamp_ns)
    # Fresh while the filter took the frames; frozen at the last one it took once it rejected them all
    # (the safety monitor then stops the arm as stale after 0.35 s).
    assert contact_stamps[14] == round(15 / 15 * 1e9)
    assert contact_stamps[-1] == contact_stamps[14]
    assert node.ekf.counts[REASON_REACQUIRED] == 0


def test_the_measurement_benchmark_measures_and_fits_in_one_command(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import json

    benchmark = load_benchmark("perception_errors")
    out = tmp_path / "fit.toml"
    # A smoke run: the first 40 frames of the 60-degree corner scenario (rendered, NNaLF, fitted).
    assert benchmark.main(["--scenarios", "corner", "--max-frames", "40", "--out", str(out)]) == 0
    line = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert line["frames"] == 40 and line["per_scenario"] == {"corner": 40}
    fitted = load_error_model(out)
    assert fitted.clear.offset.std > 0.0
    assert (
        load_measured_statistics(out)["clear"]["frames"] + load_measured_statistics(out)["corner"]["frames"]
        == 40
    )
