"""The executors' one core (shared/pipeline/core.py): the same handler exception has the same
outcome in simulated time and over Zenoh (counted, kept, and on the control path the stop that
``on_fault`` emits is published); the timer grid and the core's input checks."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, ClassVar

import pytest
import zenoh

from shared.bus import RawSample, query_health, subscribe_robot
from shared.messages import Header, JointState, Message, SafetyStatus, ServiceState, decode
from shared.pipeline.config import BusConfig
from shared.pipeline.core import NodeRunner, TimerGrid
from shared.pipeline.node import NS, Emit, Emits, Input, Node, Output
from shared.pipeline.sim_executor import SimExecutor, sim_sender
from shared.safety import SafetyMode, StopReason
from tests.helpers import running, wait_until

FAULT_TEXT = "on_input('count') raised RuntimeError: injected bug"


class Pulse(Node):
    """A joint state per tick, its value the tick's number."""

    service = "pulse"
    outputs: ClassVar[Mapping[str, Output]] = {"count": Output(JointState)}

    def __init__(self) -> None:
        super().__init__(rate_hz=20.0)
        self.n = 0

    def on_timer(self, now_ns: int) -> Emits:
        self.n += 1
        return [Emit("count", JointState(header=self.header(now_ns), q=[float(self.n)], q_dot=[0.0]))]


class Guard(Node):
    """A control-path node with a bug: the third input it takes raises (once); ``on_fault``
    latches a stop, as the controller does."""

    service = "guard"
    control_path = True
    inputs: ClassVar[Mapping[str, Input]] = {"count": Input(JointState, "pulse/count")}
    outputs: ClassVar[Mapping[str, Output]] = {"safety": Output(SafetyStatus)}

    def __init__(self) -> None:
        super().__init__()
        self.taken = 0
        self.fault: str | None = None

    def on_input(self, port: str, message: Any, now_ns: int) -> Emits:
        self.taken += 1
        if self.taken == 3:
            raise RuntimeError("injected bug")
        return []

    def on_fault(self, reason: str, now_ns: int) -> Emits:
        self.fault = reason
        stop = SafetyStatus(
            header=self.header(now_ns),
            mode=SafetyMode.STOPPED,
            reason=StopReason.FAULT,
            since_ns=now_ns,
            detail=reason,
        )
        return [Emit("safety", stop)]

    def health_details(self) -> dict[str, float | int | str | bool | None]:
        return {"taken": self.taken}


Outcome = tuple[int, int, str | None, list[tuple[SafetyMode, StopReason | None, str]], bool]


def outcome(handler_errors: Any, emit_errors: Any, guard: Guard, stops: list[SafetyStatus]) -> Outcome:
    return (
        int(handler_errors),
        int(emit_errors),
        guard.fault,
        [(s.mode, s.reason, s.detail) for s in stops],
        any(FAULT_TEXT in e for e in guard.errors),
    )


def in_simulation() -> tuple[Outcome, ServiceState]:
    guard = Guard()
    ex = SimExecutor([Pulse(), guard], wire=True)
    stops: list[SafetyStatus] = []
    ex.tap(lambda stream, m, t: stops.append(m) if stream == "guard/safety" else None)
    ex.run(1.0)
    health = ex.health("guard")
    assert ex.faults == [f"guard: {FAULT_TEXT}"]
    assert health.details["taken"] == guard.taken > 3  # the run went on after the fault
    details = health.details
    return outcome(
        details["executor.handler_errors"], details["executor.emit_errors"], guard, stops
    ), health.state


def over_zenoh(bus: BusConfig, tool: zenoh.Session, robot: str) -> Outcome:
    guard = Guard()
    stops: list[SafetyStatus] = []

    def on_stop(sample: RawSample) -> None:
        stops.append(decode(SafetyStatus, sample.payload))

    listener = subscribe_robot(tool, robot, on_stop, pattern="guard/safety")
    with running([Pulse(), guard], robot, bus, ["pulse", "guard"], tool=tool):
        assert wait_until(lambda: guard.taken > 3 and bool(stops), 20.0)
        health = query_health(tool, robot, "guard", timeout_s=5.0)
    listener.close()
    assert health is not None
    details = health.details
    return outcome(details["executor.handler_errors"], details["executor.emit_errors"], guard, stops)


def test_a_handler_exception_has_the_same_outcome_in_both_executors(
    bus: BusConfig, tool: zenoh.Session, robot: str
) -> None:
    simulated, simulated_state = in_simulation()
    assert simulated == (1, 0, FAULT_TEXT, [(SafetyMode.STOPPED, StopReason.FAULT, FAULT_TEXT)], True)
    assert simulated_state is ServiceState.DEGRADED  # a fault in the last 10 s
    assert over_zenoh(bus, tool, robot) == simulated


class Clock:
    def __init__(self) -> None:
        self.t_ns = 0

    def now_ns(self) -> int:
        return self.t_ns


class Sent:
    """A transport that keeps what it is given."""

    def __init__(self) -> None:
        self.items: list[tuple[str, Message, float]] = []

    def publish(self, stream: str, message: Message, delay_s: float) -> None:
        self.items.append((stream, message, delay_s))


def joint_state(stamp_ns: int, seq: int, sender: str = "sim-pulse", epoch: int = 1) -> JointState:
    header = Header(stamp_ns=stamp_ns, seq=seq, sender=sender, epoch=epoch)
    return JointState(header=header, q=[1.0], q_dot=[0.0])


def test_the_core_refuses_untrusted_inputs_by_reason() -> None:
    clock, guard = Clock(), Guard()
    runner = NodeRunner(guard, clock, Sent(), lambda s: {sim_sender(s): 1} if s == "pulse" else {})
    runner.start()
    runner.graph_ready()
    runner.take("count", joint_state(0, 5))
    runner.take("count", joint_state(0, 5))  # a replay
    runner.take("count", joint_state(0, 6, sender="rogue"))
    runner.take("count", joint_state(0, 7, epoch=2))
    runner.take("count", joint_state(NS, 8))  # a second ahead of this clock
    runner.take("count", joint_state(0, 9))
    assert guard.taken == 2
    assert dict(runner.rejections) == {
        "count.sequence": 1,
        "count.sender": 1,
        "count.epoch": 1,
        "count.future_stamp": 1,
    }
    assert runner.rejected["count"] == 4 and runner.counts["handler_errors"] == 0


def test_the_core_counts_bad_emits_or_raises_them_when_strict() -> None:
    sent = Sent()
    runner = NodeRunner(Pulse(), Clock(), sent, lambda s: {})
    runner.publish([Emit("nope", joint_state(0, 0))], "on_timer")
    runner.publish([Emit("count", joint_state(0, 0), delay_s=float("nan"))], "on_timer")
    runner.publish(None, "on_timer")
    runner.publish([Emit("count", joint_state(0, 0), delay_s=0.01)], "on_timer")
    assert runner.counts["emit_errors"] == 3 and [(s, d) for s, _, d in sent.items] == [("count", 0.01)]
    strict = NodeRunner(Pulse(), Clock(), sent, lambda s: {}, strict_emits=True)
    with pytest.raises(ValueError, match="not one of its outputs"):
        strict.publish([Emit("nope", joint_state(0, 0))], "on_timer")


def test_the_timer_grid_counts_skipped_ticks_as_overruns() -> None:
    grid = TimerGrid(10.0, anchor_ns=1_000)
    assert grid.next_ns == 1_000
    grid.advance(1_000)
    assert grid.next_ns == 1_000 + NS // 10 and grid.overruns == 0
    grid.advance(1_000 + NS // 10 + round(0.35 * NS))  # 350 ms late: three points passed
    assert grid.overruns == 3 and grid.next_ns == 1_000 + 5 * NS // 10
