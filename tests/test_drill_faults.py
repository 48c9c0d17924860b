"""Drill (b), short: SIGKILL and SIGSTOP of each service of the feature-level pipeline under `vbt up`,
once each, while the arm moves. No applied twist outside the bridge's bounds, none built on a stale
measurement, and (``resume = "auto"``) motion again after every restart; with ``resume =
"on_request"`` never before the operator's resume. How soon motion comes back is the benchmark's
figure (``python benchmarks/drill_faults.py``), not asserted: a loaded machine lags."""

from __future__ import annotations

import numpy as np

from shared.bus import RawSample
from shared.controllers.base import TwistBounds
from shared.messages import AppliedReason, AppliedTwist, Header, TwistCommand, encode
from shared.pipeline.node import NS
from tests.helpers import load_benchmark


def test_kills_and_stops_of_every_service_never_move_the_arm_out_of_bounds_or_on_stale_features() -> None:
    drill = load_benchmark("drill_faults")
    result = drill.run(False, level="feature", resume="auto")
    assert result["why"] is None, result
    assert result["faults"] == 2 * len(result["services"]) and "controller" in result["services"], result
    assert result["out_of_bounds"] == 0, result["out_of_bounds_first"]
    assert result["stale_motion"] == 0, result["stale_motion_first"]
    assert result["watch_errors"] == 0
    assert all(f["resume_s"] is not None for f in result["per_fault"]), result["per_fault"]


def test_with_resume_on_request_a_restarted_controller_never_moves_the_arm_by_itself() -> None:
    drill = load_benchmark("drill_faults")
    result = drill.run(False, level="feature", resume="on_request", services=("controller", "estimator"))
    assert result["why"] is None, result
    assert result["moved_before_resume"] == [], result["per_fault"]
    assert result["out_of_bounds"] == 0 and result["stale_motion"] == 0, result
    # And the operator's resume does move it again.
    assert all(f["moved_after_resume_s"] is not None for f in result["per_fault"]), result["per_fault"]


def test_the_watch_matches_motion_to_its_own_controllers_command_of_that_number() -> None:
    """A restarted controller counts from 0 again: motion answering number 5 is judged by the
    command 5 stamped just before it, not by another controller's (here one built on a stale
    measurement, a stop's zero twist); a command that never came counts as stale."""
    drill = load_benchmark("drill_faults")
    bounds = TwistBounds(lower=np.full(6, -1.0), upper=np.full(6, 1.0))
    watch = drill.Watch(bounds, max_age_ns=NS // 4)
    t = 1_000 * NS

    def command(seq: int, stamp_ns: int, age_s: float) -> RawSample:
        twist = TwistCommand(
            header=Header(stamp_ns=stamp_ns, seq=seq),
            twist=np.zeros(6),
            measurement_stamp_ns=stamp_ns - round(age_s * NS),
        )
        return RawSample("vbt/r/controller/twist", encode(twist), stamp_ns)

    def applied(seq: int, stamp_ns: int) -> RawSample:
        message = AppliedTwist(
            header=Header(stamp_ns=stamp_ns),
            twist=np.array([0.001, 0, 0, 0, 0, 0]),
            reason=AppliedReason.COMMAND,
            command_seq=seq,
        )
        return RawSample("vbt/r/bridge/applied_twist", encode(message), stamp_ns)

    # Before the watch saw any command, an answer to one it could not see (its subscription to
    # the commands not yet live): not judged.
    watch.on_sample(applied(3, t - NS // 2))
    watch.on_sample(command(5, t, 1.6))  # the first controller's, built while stopped
    watch.on_sample(command(5, t + 30 * NS, 0.05))  # the restarted one's
    watch.on_sample(applied(5, t + 30 * NS + NS // 50))
    watch.on_sample(applied(6, t + 31 * NS))  # its command comes after the answer
    watch.on_sample(command(6, t + 31 * NS - NS // 50, 0.05))
    for k in range(1, 6):  # later controllers' number 6, built while stopped: more than are kept
        watch.on_sample(command(6, t + (31 + 50 * k) * NS, 1.6))
    watch.on_sample(command(8, t + 31 * NS + NS // 100, 0.05))  # the controller's clock 10 ms ahead
    watch.on_sample(applied(8, t + 31 * NS))
    watch.on_sample(applied(7, t + 32 * NS))  # no command 7 ever
    watch.finish()
    assert watch.errors == 0 and watch.applied == 5 and watch.unchecked_at_start == 1
    assert len(watch.stale_motion) == 1 and watch.stale_motion[0].startswith("seq 7: no such command seen")
