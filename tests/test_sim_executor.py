"""The in-process executor: timers, deliveries, latencies, drops and the order at one instant."""

from collections.abc import Mapping
from typing import Any, ClassVar

import numpy as np
import pytest

from shared.messages import AppliedReason, AppliedTwist, Header, JointState, TwistCommand
from shared.pipeline.node import NS, Emit, Emits, Input, Node, Output
from shared.pipeline.sim_executor import Link, SimExecutor


def joint_state(now_ns: int, value: float) -> JointState:
    return JointState(header=Header(stamp_ns=now_ns), q=[value], q_dot=[0.0])


class Clock(Node):
    """Publishes a joint state on each tick (value = tick number)."""

    service = "clock"
    outputs: ClassVar[Mapping[str, Output]] = {"tick": Output(JointState)}

    def __init__(self, rate_hz: float, delay_s: float = 0.0) -> None:
        super().__init__(rate_hz)
        self.n = 0
        self.delay_s = delay_s

    def on_timer(self, now_ns: int) -> Emits:
        self.n += 1
        return [Emit("tick", joint_state(now_ns, self.n % 90), self.delay_s)]


class Listener(Node):
    """Records what arrives and, on its own timer, the newest value it had then."""

    service = "listener"
    inputs: ClassVar[Mapping[str, Input]] = {"tick": Input(JointState, "clock/tick")}
    outputs: ClassVar[Mapping[str, Output]] = {"echo": Output(TwistCommand)}
    requests = ("ping",)

    def __init__(self, rate_hz: float | None = None) -> None:
        super().__init__(rate_hz)
        self.arrivals: list[tuple[int, int, float]] = []  # (time, stamp, value)
        self.seen_at_timer: list[tuple[int, float]] = []

    def on_input(self, port: str, message: Any, now_ns: int) -> Emits:
        self.arrivals.append((now_ns, message.header.stamp_ns, float(message.q[0])))
        return []

    def on_timer(self, now_ns: int) -> Emits:
        self.seen_at_timer.append((now_ns, self.arrivals[-1][2] if self.arrivals else np.nan))
        return []

    def on_request(self, name: str, now_ns: int) -> dict[str, Any]:
        return {"pong": now_ns}


def test_timers_tick_on_their_grid() -> None:
    clock, listener = Clock(15.0), Listener()
    ex = SimExecutor([clock, listener])
    ex.run(1.0)
    times = [t for t, _, _ in listener.arrivals]
    assert times == [round(k * NS / 15.0) for k in range(16)]


def test_zero_latency_messages_arrive_before_timers_at_the_same_instant() -> None:
    clock, listener = Clock(50.0), Listener(rate_hz=50.0)
    SimExecutor([clock, listener]).run(0.1)
    # Each of the listener's ticks already saw the clock's tick of the same instant.
    assert [v for _, v in listener.seen_at_timer] == [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]
    # Timers at one instant fire in graph order: a listener placed first sees the previous tick.
    clock, listener = Clock(50.0), Listener(rate_hz=50.0)
    SimExecutor([listener, clock]).run(0.1)
    np.testing.assert_array_equal([v for _, v in listener.seen_at_timer], [np.nan, 1, 2, 3, 4, 5])


def test_delays_and_link_latency_add_up_and_are_seeded() -> None:
    def run(seed: int) -> list[tuple[int, int, float]]:
        clock, listener = Clock(10.0, delay_s=0.01), Listener()
        ex = SimExecutor([clock, listener], {"clock/tick": Link((0.02, 0.05), 0.3)}, seed=seed)
        ex.run(10.0)
        assert ex.stats.published["clock/tick"] == 101
        assert ex.stats.delivered["listener.tick"] == len(listener.arrivals)
        in_flight = 101 - ex.stats.dropped["clock/tick"] - len(listener.arrivals)
        assert in_flight in (0, 1)  # the last tick's message may still be on its way
        return listener.arrivals

    a, b, c = run(1), run(1), run(2)
    assert a == b and a != c
    lags = np.array([t - stamp for t, stamp, _ in a]) / NS
    assert lags.min() >= 0.03 - 1e-9 and lags.max() <= 0.06 + 1e-9
    assert 0.5 < len(a) / 101 < 0.9  # about 30 % dropped


def test_wire_mode_sends_messages_through_the_codec() -> None:
    clock, listener = Clock(10.0), Listener()
    seen: list[JointState] = []
    ex = SimExecutor([clock, listener], wire=True)
    ex.tap(lambda stream, m, t: seen.append(m))
    ex.run(0.5)
    assert len(seen) == 6 and [m.header.seq for m in seen] == list(range(6))
    assert not seen[0].q.flags.writeable


class BadEmitter(Node):
    service = "bad"
    outputs: ClassVar[Mapping[str, Output]] = {"applied": Output(AppliedTwist)}

    def __init__(self, stream: str, message: Any) -> None:
        super().__init__(10.0)
        self.stream, self.message = stream, message

    def on_timer(self, now_ns: int) -> Emits:
        return [Emit(self.stream, self.message)]


def test_emits_on_unknown_streams_or_of_the_wrong_type_are_errors() -> None:
    applied = AppliedTwist(header=Header(stamp_ns=0), twist=np.zeros(6), reason=AppliedReason.COMMAND)
    with pytest.raises(ValueError, match="not one of its outputs"):
        SimExecutor([BadEmitter("nope", applied)]).run(0.1)
    with pytest.raises(TypeError):
        SimExecutor([BadEmitter("applied", joint_state(0, 1.0))]).run(0.1)


class Recorder(Node):
    service = "recorder"
    records_all: ClassVar[bool] = True

    def __init__(self) -> None:
        super().__init__()
        self.records: list[tuple[str, int, int]] = []

    def on_record(
        self, stream: str, payload: bytes, log_time_ns: int, publish_time_ns: int, seq: int
    ) -> None:
        self.records.append((stream, len(payload), seq))


def test_a_recorder_sees_every_message_as_bytes() -> None:
    clock, recorder = Clock(10.0), Recorder()
    SimExecutor([clock, recorder]).run(0.45)
    assert [(s, q) for s, _, q in recorder.records] == [("clock/tick", k) for k in range(5)]
    assert all(n > 50 for _, n, _ in recorder.records)


def test_requests_and_graph_checks() -> None:
    listener = Listener()
    ex = SimExecutor([Clock(10.0), listener])
    ex.run(0.25)
    assert ex.request("listener", "ping") == {"pong": ex.now_ns}
    with pytest.raises(ValueError, match="no node"):
        SimExecutor([Clock(10.0)], {"missing/stream": Link()})
    with pytest.raises(ValueError, match="two nodes"):
        SimExecutor([Clock(10.0), Clock(5.0)])
    with pytest.raises(ValueError):
        Link((0.05, 0.01))
    with pytest.raises(ValueError, match="no input port"):
        Node.__init__(Listener.__new__(Listener), None, {"nope": "clock/tick"})
    with pytest.raises(ValueError, match="service/stream"):
        Node.__init__(Listener.__new__(Listener), None, {"tick": "clock.tick"})
