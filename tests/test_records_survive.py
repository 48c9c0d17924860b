"""What a forged or absurd message may not cost: the logger's raw record of it (a view that fails is
counted, the raw message kept), `vbt report`'s figures (implausible values skipped with a warning,
every figure still written), and memory (the estimator's waiting measurements are bounded while
its joint states are stale)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from services.cli import main
from services.estimator import MAX_PENDING_MEASUREMENTS, EstimatorNode
from services.graph import FEATURE_GRAPH, build_node, load_graph
from services.logger import LoggerNode
from services.tools.report_figures import FIGURES
from services.tools.report_sanity import Skipped, implausible, sane_messages
from shared.messages import (
    AppliedReason,
    AppliedTwist,
    ContourMeasurement,
    FeatureEstimate,
    Header,
    JointState,
    TwistCommand,
    encode,
)

PAST_2106_NS = 2**32 * 10**9 + 5  # Foxglove's Timestamp holds uint32 seconds
PERIOD_NS = 20_000_000


def _logger(out: Path, views: bool = True) -> LoggerNode:
    graph = load_graph(FEATURE_GRAPH)
    graph = graph.with_changes(scenario="straight-edge", out_dir=str(out), nodes=[*graph.nodes, "logger"])
    logger = build_node("logger", graph)
    assert isinstance(logger, LoggerNode)
    logger.start(0)
    return logger


def _raw_topics(path: Path) -> list[tuple[str, int]]:
    with path.open("rb") as f:
        return [
            (channel.topic, message.publish_time)
            for _, channel, message in make_reader(f).iter_messages()
            if channel.topic.startswith("vbt/")
        ]


def test_a_message_whose_view_fails_is_recorded_raw(tmp_path: Path) -> None:
    logger = _logger(tmp_path)
    state = JointState(header=Header(stamp_ns=PAST_2106_NS, seq=1), q=np.zeros(7), q_dot=np.zeros(7))
    twist = TwistCommand(header=Header(stamp_ns=PAST_2106_NS, seq=1), twist=np.zeros(6))
    logger.on_record("bridge/joint_state", encode(state), 10, PAST_2106_NS, 1)  # its /tf view overflows
    logger.on_record("controller/twist", encode(twist), 11, PAST_2106_NS, 1)
    assert logger.messages == 2 and logger.view_failures == 1
    logger.close()
    (path,) = tmp_path.glob("*.mcap")
    assert _raw_topics(path) == [
        ("vbt/sim/bridge/joint_state", PAST_2106_NS),
        ("vbt/sim/controller/twist", PAST_2106_NS),
    ]


def _estimate(stamp_ns: int, seq: int, x: float, p: float) -> FeatureEstimate:
    xs = np.array([160.0, 120.0, 0.02, 170.0, 120.0, 0.02, 0.0, 0.0, 0.0, 0.02])
    xs[6:] = xs[6:] if x == 0.0 else x
    return FeatureEstimate(
        header=Header(stamp_ns=stamp_ns, seq=seq), initialized=True, x=xs, P=np.eye(10) * p
    )


def test_implausible_values_are_named_and_nan_before_contact_is_not() -> None:
    assert implausible(_estimate(0, 0, 0.0, 1e-6)) is None
    assert "absurd: x" in str(implausible(_estimate(0, 0, 1e300, 1e-6)))
    assert "absurd: P" in str(implausible(_estimate(0, 0, 0.0, 1e300)))
    nan = FeatureEstimate(
        header=Header(stamp_ns=0, seq=0), initialized=True, x=np.full(10, np.nan), P=np.eye(10)
    )
    assert "non-finite" in str(implausible(nan))
    before = FeatureEstimate(
        header=Header(stamp_ns=0, seq=0),
        initialized=False,
        x=np.full(10, np.nan),
        P=np.full((10, 10), np.nan),
    )
    assert implausible(before) is None
    skipped = Skipped()
    kept = sane_messages([_estimate(i * PERIOD_NS, i, 0.0, 1e-6) for i in range(5)], skipped)
    far = _estimate(2**62, 9, 0.0, 1e-6)  # a stamp a century away from the rest
    assert len(kept) == 5 and sane_messages([*kept, far], skipped) == kept
    assert skipped.count == 1 and skipped.first_reason.startswith("absurd stamp")


def test_the_report_skips_absurd_estimates_and_writes_every_figure(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    logger = _logger(tmp_path / "rec")
    genuine = 0
    for i in range(100):
        t = i * PERIOD_NS
        forged = i % 4 == 1
        estimate = _estimate(t, i, 1e300 if forged else 0.0, 1e300 if i % 4 == 3 else 1e-6)
        genuine += implausible(estimate) is None
        logger.on_record("estimator/estimate", encode(estimate), t, t, i)
        twist = TwistCommand(header=Header(stamp_ns=t, seq=i), twist=np.array([0.004, 0, 0, 0, 0, 0.01]))
        logger.on_record("controller/twist", encode(twist), t, t, i)
        applied = AppliedTwist(
            header=Header(stamp_ns=t, seq=i), twist=twist.twist, reason=AppliedReason.COMMAND
        )
        logger.on_record("bridge/applied_twist", encode(applied), t, t, i)
        q = np.radians([0.0, 20.0, 180.0, -100.0, 0.0, -60.0, 90.0])
        stamp = t + 2**62 if forged else t  # a century ahead
        state = JointState(header=Header(stamp_ns=stamp, seq=i), q=q, q_dot=np.zeros(7))
        logger.on_record("bridge/joint_state", encode(state), t, stamp, i)
    logger.close()
    out = tmp_path / "report"
    assert main(["report", str(tmp_path / "rec"), "--out", str(out)]) == 0
    for name in FIGURES:
        assert (out / f"{name}.png").stat().st_size > 1000, name
    summary = json.loads((out / "summary.json").read_text())
    (run,) = summary["runs"]
    assert run["skipped"]["estimator/estimate"]["messages"] == 100 - genuine == 50
    assert run["skipped"]["bridge/joint_state"]["messages"] == 25
    assert all(np.isfinite(v) for v in summary["trials"][0]["rmse"].values())
    err = capsys.readouterr().err
    assert "warning" in err and "estimator/estimate: 50 message(s) skipped" in err


def _measurement(stamp_ns: int, seq: int) -> ContourMeasurement:
    return ContourMeasurement(
        header=Header(stamp_ns=stamp_ns, seq=seq),
        contact=True,
        s1=np.array([160.0, 10.0, 0.02]),
        s2=np.array([160.0, 230.0, 0.02]),
        xi=np.array([0.0, 0.0, 0.0, 0.02]),
        covariance=np.eye(6),
    )


def test_the_estimators_waiting_measurements_are_bounded_while_joint_states_are_stale() -> None:
    graph = load_graph(FEATURE_GRAPH).with_changes(scenario="straight-edge")
    estimator = build_node("estimator", graph)
    assert isinstance(estimator, EstimatorNode)
    estimator.start(0)
    n = 10 * MAX_PENDING_MEASUREMENTS
    for i in range(n):
        now = i * 66_000_000
        estimator.on_input("measurement", _measurement(now, i), now)
        assert estimator.on_timer(now) == []  # no joint state: no estimate
    assert len(estimator.pending) == MAX_PENDING_MEASUREMENTS
    assert estimator.dropped_pending == n - MAX_PENDING_MEASUREMENTS
    assert estimator.pending[-1].header.seq == n - 1  # the newest are the ones kept
    details = estimator.health_details()
    assert (
        details["pending"] == MAX_PENDING_MEASUREMENTS
        and details["dropped_pending"] == n - MAX_PENDING_MEASUREMENTS
    )
