"""The graph in one process on simulated time, with faults: every one stops the arm in time.

Each test follows the straight edge at feature level for 2 s, then breaks one thing (the object
vanishes, the measurements stop, the estimator falls silent, the solver fails, the estimate
turns to NaN, the controller stops commanding) and checks that a zero twist and the safety
state with the right reason come within one control period of the moment the rule is broken
(20 ms), and that the bridge applies zeros.
"""

from dataclasses import dataclass, field

import numpy as np
import pytest

from services.graph import FEATURE_GRAPH, GraphConfig, load_graph
from services.resume import request_resume
from services.tools.run import SimTrial
from shared.controllers.base import ControllerError
from shared.messages import AppliedReason, Message
from shared.safety import SafetyMode, StopReason
from shared.sim.touch_world import TouchObject, TouchWorld

PERIOD = 0.02  # the control period [s]
FAULT_AT = 2.0  # [s]
EPS = 1e-6


def graph(**changes: object) -> GraphConfig:
    return load_graph(FEATURE_GRAPH).with_changes(scenario="straight-edge", **changes)


@dataclass
class Tape:
    """Every message published, with the time it was delivered: (t [s], message)."""

    streams: dict[str, list[tuple[float, Message]]] = field(default_factory=dict)

    def __call__(self, stream: str, message: Message, t_ns: int) -> None:
        self.streams.setdefault(stream, []).append((t_ns / 1e9, message))

    def after(self, stream: str, t: float) -> list[tuple[float, Message]]:
        return [(s, m) for s, m in self.streams.get(stream, []) if s >= t - EPS]


def start(g: GraphConfig | None = None) -> tuple[SimTrial, Tape]:
    trial = SimTrial(g or graph())
    tape = Tape()
    trial.executor.tap(tape)
    trial.run(until_s=FAULT_AT)
    safety = tape.streams["controller/safety"][-1][1]
    assert safety.mode is SafetyMode.RUNNING, "the trial must be under way before the fault"
    return trial, tape


def first_stop(tape: Tape, after: float) -> tuple[float, StopReason]:
    for t, status in tape.after("controller/safety", after):
        if status.mode is SafetyMode.STOPPED:
            return t, status.reason
    raise AssertionError("no safety stop")


def assert_zero_twists_from(tape: Tape, t_stop: float, until: float) -> None:
    twists = [m for t, m in tape.after("controller/twist", t_stop) if t <= until]
    assert twists and all(np.all(m.twist == 0.0) for m in twists)
    applied = [m for t, m in tape.after("bridge/applied_twist", t_stop) if t <= until]
    assert applied and all(np.all(m.twist == 0.0) for m in applied)


def removed(world: TouchWorld) -> TouchWorld:
    """The same object, taken 1 m away."""
    obj = world.obj
    gone = TouchObject(
        obj.name, obj.contour.placed(origin=(1.0, 1.0, 1.0)), obj.ridge_height, obj.ridge_width
    )
    return TouchWorld(gone, world.model)


def test_contact_lost_stops_within_a_period_and_resumes_when_it_is_back() -> None:
    trial, tape = start()
    features = trial.nodes["features"]
    world = features.world
    features.world = removed(world)
    features.reading = None
    trial.run(until_s=FAULT_AT + 1.0)
    misses = [t for t, m in tape.after("features/measurement", FAULT_AT) if not m.contact]
    assert len(misses) >= 3
    t_stop, reason = first_stop(tape, FAULT_AT)
    assert reason is StopReason.NO_CONTACT
    # The third frame without a contour reached the estimator at misses[2]: one tick later at most.
    assert misses[2] - EPS <= t_stop <= misses[2] + PERIOD + EPS
    assert_zero_twists_from(tape, t_stop, FAULT_AT + 1.0)
    # The object is back: the controller resumes by itself (simulation) and finishes the edge.
    features.world = world
    trial.run()
    result = trial.result()
    assert result.metrics.completed, result.end_reason
    modes = [m.mode for _, m in tape.after("controller/safety", t_stop)]
    assert SafetyMode.RUNNING in modes


def test_stale_measurements_stop_within_a_period() -> None:
    trial, tape = start()
    features = trial.nodes["features"]
    features.on_timer = lambda now_ns: []  # the segmenter's output stops
    trial.run(until_s=FAULT_AT + 1.0)
    last_contact = max(m.header.stamp_ns for _, m in tape.streams["features/measurement"] if m.contact) / 1e9
    limit = trial.graph.controller.safety.max_measurement_age_s
    t_stop, reason = first_stop(tape, FAULT_AT)
    assert reason is StopReason.STALE_MEASUREMENT
    assert last_contact + limit - EPS <= t_stop <= last_contact + limit + PERIOD + EPS
    assert_zero_twists_from(tape, t_stop, FAULT_AT + 1.0)


def test_a_silent_estimator_stops_within_a_period() -> None:
    trial, tape = start()
    trial.nodes["estimator"].on_timer = lambda now_ns: []
    trial.run(until_s=FAULT_AT + 0.5)
    last_estimate = tape.streams["estimator/estimate"][-1][0]
    t_stop, reason = first_stop(tape, FAULT_AT)
    assert reason is StopReason.NO_ESTIMATE
    periods = trial.graph.controller.safety.max_estimate_periods
    assert last_estimate + periods * PERIOD - EPS <= t_stop <= last_estimate + (periods + 1) * PERIOD + EPS
    assert_zero_twists_from(tape, t_stop, FAULT_AT + 0.5)


def test_a_solver_failure_stops_at_once() -> None:
    trial, tape = start()

    def fail(*args: object) -> None:
        raise ControllerError("injected")

    trial.nodes["controller"].controller._control = fail
    trial.run(until_s=FAULT_AT + 0.3)
    t_stop, reason = first_stop(tape, FAULT_AT)
    assert reason is StopReason.SOLVER_FAILURE
    assert t_stop <= FAULT_AT + PERIOD + EPS
    failed = [m for t, m in tape.after("controller/twist", t_stop)]
    assert failed[0].status.value == "solver_failure" and np.all(failed[0].twist == 0)
    assert_zero_twists_from(tape, t_stop, FAULT_AT + 0.3)


def test_a_nan_estimate_stops_at_once() -> None:
    trial, tape = start()
    estimator = trial.nodes["estimator"]
    honest = estimator._estimate

    def poisoned(now_ns: int):
        m = honest(now_ns)
        x = np.array(m.x)
        x[7] = np.nan
        return m.model_copy(update={"x": x})

    estimator._estimate = poisoned
    trial.run(until_s=FAULT_AT + 0.3)
    t_stop, reason = first_stop(tape, FAULT_AT)
    assert reason is StopReason.INVALID_ESTIMATE
    assert t_stop <= FAULT_AT + PERIOD + EPS
    assert_zero_twists_from(tape, t_stop, FAULT_AT + 0.3)


def test_the_bridge_stops_the_arm_when_commands_stop() -> None:
    trial, tape = start()
    controller = trial.nodes["controller"]
    controller.on_input = lambda port, message, now_ns: []
    controller.on_timer = lambda now_ns: []
    trial.run(until_s=FAULT_AT + 0.5)
    last_command = tape.streams["controller/twist"][-1][0]
    deadman = [
        (t, m)
        for t, m in tape.after("bridge/applied_twist", last_command)
        if m.reason is AppliedReason.DEADMAN
    ]
    assert deadman, "the bridge never stopped the arm"
    bridge = trial.graph.bridge
    assert deadman[0][0] <= last_command + bridge.deadman_s + 1.0 / bridge.rate_hz + EPS
    assert np.all(deadman[0][1].twist == 0)
    # The arm really stopped: its joints hold still.
    states = [m for _, m in tape.after("bridge/joint_state", deadman[0][0] + 0.01)]
    assert states and max(np.abs(m.q_dot).max() for m in states) < 1e-9


@pytest.mark.parametrize("ask", [False, True])
def test_resume_on_request_waits_for_the_request(ask: bool) -> None:
    g = graph()
    data = g.model_dump(mode="json")
    data["controller"]["safety"]["resume"] = "on_request"
    trial, tape = start(GraphConfig.model_validate(data))
    features = trial.nodes["features"]
    world = features.world
    features.world, features.reading = removed(world), None
    trial.run(until_s=FAULT_AT + 0.6)
    features.world = world
    trial.run(until_s=FAULT_AT + 1.5)
    assert tape.streams["controller/safety"][-1][1].mode is SafetyMode.STOPPED
    if ask:
        reply = request_resume(trial.executor.request)
        assert reply["resumes"] is True, reply
    trial.run(until_s=FAULT_AT + 2.0)
    mode = tape.streams["controller/safety"][-1][1].mode
    assert mode is (SafetyMode.RUNNING if ask else SafetyMode.STOPPED)
