"""An unexpected exception on the control path is a stop, not silence: one policy in both executors
(shared/pipeline/node.py, handle_fault). In simulated time, at feature level, on the straight edge."""

from __future__ import annotations

import numpy as np
import zenoh

from services.graph import FEATURE_GRAPH, GraphConfig, build_node, load_graph
from services.tools.run import SimTrial
from shared.bus import alive_key, query_health
from shared.messages import TwistCommand, encode
from shared.pipeline.config import BusConfig
from shared.safety import SafetyMode, StopReason
from tests.helpers import Impersonation, running, wait_until

FAULT_AT = 2.0  # [s]
PERIOD = 0.02


def started() -> tuple[SimTrial, list[tuple[float, str, object]]]:
    trial = SimTrial(load_graph(FEATURE_GRAPH).with_changes(scenario="straight-edge"))
    tape: list[tuple[float, str, object]] = []
    trial.executor.tap(lambda stream, m, t: tape.append((t / 1e9, stream, m)))
    trial.run(until_s=FAULT_AT)
    assert [m for _, s, m in tape if s == "controller/safety"][-1].mode is SafetyMode.RUNNING
    return trial, tape


def after(tape: list[tuple[float, str, object]], stream: str, t: float) -> list[tuple[float, object]]:
    return [(s, m) for s, k, m in tape if k == stream and s > t]


def boom(*args: object, **kwargs: object) -> None:
    raise RuntimeError("injected bug")


def test_a_controller_bug_stops_the_arm_with_its_reason() -> None:
    trial, tape = started()
    trial.nodes["controller"].controller.step = boom
    trial.run(until_s=FAULT_AT + 0.5)
    stops = [(t, m) for t, m in after(tape, "controller/safety", FAULT_AT) if m.mode is SafetyMode.STOPPED]
    assert stops and stops[0][1].reason is StopReason.FAULT
    assert stops[0][0] <= FAULT_AT + PERIOD + 1e-6
    assert all(not np.any(m.twist) for t, m in after(tape, "bridge/applied_twist", stops[0][0]))
    assert any(
        "controller: on_input('estimate') raised RuntimeError: injected bug" in f
        for f in trial.executor.faults
    )


def test_a_bridge_bug_latches_its_stop() -> None:
    trial, tape = started()
    bridge = trial.nodes["bridge"]
    bridge.arm.send_twist = boom
    trial.run(until_s=FAULT_AT + 0.5)
    assert bridge.latch.latched and bridge.latch.reason.value == "fault"
    assert not bridge.moving
    stopped_at = next(t for t, m in after(tape, "bridge/applied_twist", FAULT_AT) if not np.any(m.twist))
    assert stopped_at <= FAULT_AT + PERIOD + 1e-6
    assert all(not np.any(m.twist) for t, m in after(tape, "bridge/applied_twist", stopped_at))


def test_an_estimator_bug_silences_it_and_the_controller_stops() -> None:
    trial, tape = started()
    estimator = trial.nodes["estimator"]
    estimator.ekf.predict = boom
    trial.run(until_s=FAULT_AT + 0.5)
    assert estimator.fault is not None and "injected bug" in estimator.fault
    last_estimate = after(tape, "estimator/estimate", 0.0)[-1][0]
    assert last_estimate <= FAULT_AT + PERIOD
    stops = [m for _, m in after(tape, "controller/safety", FAULT_AT) if m.mode is SafetyMode.STOPPED]
    assert stops and stops[0].reason is StopReason.NO_ESTIMATE


def test_over_zenoh_a_bridge_bug_latches_the_same_stop(
    bus: BusConfig, tool: zenoh.Session, robot: str
) -> None:
    data = load_graph(FEATURE_GRAPH).with_changes(scenario="straight-edge").model_dump(mode="json")
    data["robot"] = robot
    bridge = build_node("bridge", GraphConfig.model_validate(data))
    bridge.arm.send_twist = boom
    controller = Impersonation(tool, robot, "controller")
    alive = tool.liveliness().declare_token(alive_key(robot, "controller"))  # so that it binds at ready
    with running([bridge], robot, bus, ["bridge", "controller"], tool=tool):

        def bound() -> bool:
            h = query_health(tool, robot, "bridge", timeout_s=2.0)
            return h is not None and h.details.get("bound") is not None

        assert wait_until(bound, 5.0)

        def latched() -> bool:
            # Fresh commands until one is taken (on a loaded machine one may come too late).
            command = TwistCommand(header=controller.header(), twist=np.array([0.001, 0, 0, 0, 0, 0.0]))
            tool.put(f"vbt/{robot}/controller/twist", encode(command))
            h = query_health(tool, robot, "bridge", timeout_s=2.0)
            return h is not None and h.details.get("latch_reason") == "fault"

        assert wait_until(latched, 10.0, 0.02)
        h = query_health(tool, robot, "bridge", timeout_s=2.0)
    controller.close()
    alive.undeclare()
    assert h is not None and h.details["executor.handler_errors"] == 1 and h.details["moving"] is False
