"""shared.bus, the Zenoh executor and `vbt router` over real Zenoh sessions on loopback.

Each test has its own free TCP port and robot name; every node runs in a thread (or a child
process) that the test stops and joins, so nothing is left running.
"""

from __future__ import annotations

import contextlib
import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any, ClassVar

import msgpack
import numpy as np
import pytest
import zenoh

from services import router
from shared.bus import (
    AliveWatcher,
    BusError,
    Publisher,
    RawSample,
    SampleQueue,
    Subscriber,
    alive_key,
    alive_services,
    check_service_name,
    check_stream_name,
    data_key,
    health_key,
    open_session,
    parse_data_key,
    query_all_health,
    query_health,
    request,
    request_key,
    subscribe_robot,
    zenoh_config,
)
from shared.messages import (
    MESSAGE_TYPES,
    AppliedReason,
    AppliedTwist,
    ContourMeasurement,
    FeatureEstimate,
    Header,
    Health,
    JointState,
    LogLevel,
    LogLine,
    Message,
    RefereeStatus,
    SafetyStatus,
    ServiceState,
    TactileFrame,
    TrialReport,
    TwistCommand,
    encode,
)
from shared.pipeline import zenoh_executor
from shared.pipeline.config import BusConfig
from shared.pipeline.node import Emit, Emits, Input, Node, Output, StreamKind
from shared.pipeline.zenoh_executor import run_node
from shared.safety import SafetyMode, StopReason
from tests.helpers import Impersonation, free_port, wait_until

ROOT = Path(__file__).resolve().parents[1]


@contextlib.contextmanager
def running(
    node: Node, robot: str, bus: BusConfig, graph: tuple[str, ...] = (), tool: zenoh.Session | None = None
) -> Iterator[threading.Thread]:
    """``node`` under run_node in a thread until the block ends; waits until it is ready (and,
    with ``tool``, until the tool sees its liveliness token, so its subscribers are routed)."""
    stop, ready = threading.Event(), threading.Event()
    failure: list[BaseException] = []

    def target() -> None:
        try:
            run_node(node, robot, bus, graph, stop=stop, install_signal_handlers=False, on_ready=ready.set)
        except BaseException as error:
            failure.append(error)
            ready.set()

    thread = threading.Thread(target=target, name=node.service, daemon=True)
    thread.start()
    try:
        assert ready.wait(10), f"{node.service} did not start"
        if failure:
            raise failure[0]
        if tool is not None:
            assert wait_until(lambda: node.service in alive_services(tool, robot))
        yield thread
    finally:
        stop.set()
        thread.join(5)
    assert not thread.is_alive(), f"{node.service} did not stop"
    if failure:
        raise failure[0]


def twist(vx: float = 0.0, stamp: int = 1) -> TwistCommand:
    return TwistCommand(header=Header(stamp_ns=stamp), twist=np.array([vx, 0, 0, 0, 0, 0.0]))


def joints(stamp: int = 1) -> JointState:
    return JointState(header=Header(stamp_ns=stamp), q=np.zeros(7), q_dot=np.zeros(7))


# --- keys and configs ------------------------------------------------------------------------------


def test_keys_follow_the_layout() -> None:
    assert data_key("sim", "controller", "twist") == "vbt/sim/controller/twist"
    assert alive_key("sim", "controller") == "vbt/sim/alive/controller"
    assert health_key("sim", "controller") == "vbt/sim/controller/health"
    assert request_key("sim", "controller", "resume") == "vbt/sim/controller/resume"
    assert parse_data_key("vbt/sim/controller/twist") == ("sim", "controller", "twist")
    assert parse_data_key("vbt/sim/alive/controller") is None
    for bad in ("a/b", "@x", "x*", "", "é"):
        with pytest.raises(ValueError):
            data_key("sim", bad, "twist")
    with pytest.raises(ValueError):
        check_service_name("alive")
    with pytest.raises(ValueError):
        check_stream_name("health")
    with pytest.raises(ValueError):
        data_key("Sim", "controller", "twist")  # robot names are lower case


class Json:
    """A Zenoh config read back key by key (``get_json`` answers JSON text)."""

    def __init__(self, config: zenoh.Config) -> None:
        self.config = config

    def get_json(self, key: str) -> Any:
        return json.loads(self.config.get_json(key))


def test_zenoh_config_per_role() -> None:
    bus = BusConfig(connect=["tcp/127.0.0.1:1"], listen=["tcp/127.0.0.1:2"], connect_timeout_s=2.5)
    client = Json(zenoh_config(bus, "service"))
    assert client.get_json("mode") == "client"
    assert client.get_json("connect/endpoints") == ["tcp/127.0.0.1:1"]
    assert client.get_json("connect/timeout_ms") == 2500
    assert client.get_json("connect/exit_on_failure") is True
    assert client.get_json("scouting/multicast/enabled") is False
    forever = Json(zenoh_config(bus.model_copy(update={"connect_timeout_s": -1.0}), "service"))
    assert forever.get_json("connect/timeout_ms") == -1
    peer = Json(zenoh_config(bus.model_copy(update={"mode": "peer"}), "service"))
    assert peer.get_json("mode") == "peer"
    assert peer.get_json("listen/endpoints") == ["tcp/127.0.0.1:2"]
    assert peer.get_json("connect/timeout_ms") == -1 and peer.get_json("connect/exit_on_failure") is False
    peer_tool = Json(zenoh_config(bus.model_copy(update={"mode": "peer"}), "tool"))
    assert peer_tool.get_json("listen/endpoints") == []
    assert peer_tool.get_json("connect/timeout_ms") == 2500
    routing = Json(zenoh_config(bus, "router"))
    assert routing.get_json("mode") == "router"
    assert routing.get_json("listen/endpoints") == bus.router_listen
    assert routing.get_json("scouting/multicast/enabled") is False


def test_a_client_without_router_fails_after_its_timeout() -> None:
    bus = BusConfig(connect=[f"tcp/127.0.0.1:{free_port()}"], connect_timeout_s=0.3)
    start = time.monotonic()
    with pytest.raises(BusError, match="cannot join the bus"), open_session(bus, "tool"):
        pass
    # Not before its timeout; after it, however busy the machine (a hang would never end).
    assert 0.25 < time.monotonic() - start < 30.0


def test_stop_ends_a_node_still_waiting_for_its_router(robot: str) -> None:
    bus = BusConfig(connect=[f"tcp/127.0.0.1:{free_port()}"], connect_timeout_s=-1.0)
    stop = threading.Event()
    thread = threading.Thread(
        target=run_node,
        args=(Ticker(), robot, bus, ()),
        kwargs={"stop": stop, "install_signal_handlers": False},
    )
    thread.start()
    time.sleep(0.3)
    stop.set()
    thread.join(2)
    assert not thread.is_alive()


def test_publisher_qos_follows_the_stream_kind(tool: zenoh.Session, robot: str) -> None:
    expected = {
        StreamKind.COMMAND: (zenoh.Priority.REAL_TIME, zenoh.CongestionControl.BLOCK),
        StreamKind.STATE: (zenoh.Priority.DATA_HIGH, zenoh.CongestionControl.BLOCK),
        StreamKind.FRAME: (zenoh.Priority.DATA, zenoh.CongestionControl.DROP),
    }
    for kind, (priority, congestion) in expected.items():
        publisher = Publisher(tool, data_key(robot, "x", kind.value), TwistCommand, kind)
        assert (publisher.priority, publisher.congestion_control) == (priority, congestion)
        with pytest.raises(TypeError):
            publisher.put(joints())  # type: ignore[arg-type]
        publisher.close()


# --- the wire --------------------------------------------------------------------------------------


def message_samples() -> dict[str, Message]:
    h = Header(stamp_ns=1_700_000_000_000_000_000, frame_id="C")
    rgb = np.arange(4 * 5 * 3, dtype=np.uint8).reshape(4, 5, 3)
    return {
        "TactileFrame": TactileFrame(
            header=h, rgb=rgb, depth_m=np.full((4, 5), 0.02, np.float32), source="sim"
        ),
        "ContourMeasurement": ContourMeasurement(
            header=h,
            contact=True,
            s1=np.array([80.0, 120.0, 0.021]),
            s2=np.array([240.0, 118.0, 0.0205]),
            xi=np.array([0.001, 0.1, 0.01, 0.0207]),
            covariance=np.eye(6) * 1e-6,
            processing_time_s=0.004,
            method="nnalf",
        ),
        "FeatureEstimate": FeatureEstimate(
            header=h, initialized=True, x=np.arange(10.0), P=np.eye(10), last_measurement_stamp_ns=5
        ),
        "TwistCommand": TwistCommand(
            header=h, twist=np.array([0.01, 0, 0.001, 0, 0.02, 0.1]), solve_time_s=0.001, estimate_stamp_ns=3
        ),
        "AppliedTwist": AppliedTwist(
            header=h, twist=np.zeros(6), reason=AppliedReason.DEADMAN, command_seq=4
        ),
        "JointState": JointState(header=h, q=np.linspace(-1, 1, 7), q_dot=np.full(7, 0.1)),
        "SafetyStatus": SafetyStatus(
            header=h, mode=SafetyMode.STOPPED, reason=StopReason.NO_CONTACT, since_ns=9, detail="lost"
        ),
        "Health": Health(
            header=h,
            service="x",
            pid=1,
            state=ServiceState.DEGRADED,
            uptime_s=1.5,
            received={"a": 3},
            rates_hz={"b": 50.0},
            errors=["e"],
            details={"k": 1.5, "s": "t", "n": None, "b": True},
        ),
        "RefereeStatus": RefereeStatus(
            header=h,
            t_s=1.0,
            contact=True,
            xi_true=np.zeros(4),
            contact_point=np.array([0.5, 0.0, 0.1]),
            path_error_m=0.001,
            progress_m=0.1,
            length_m=0.3,
        ),
        "TrialReport": TrialReport(
            header=h, end_reason="done", metrics={"rmse": [0.1, 0.2], "completed": True}
        ),
        "LogLine": LogLine(header=h, level=LogLevel.INFO, text="ready", service="ticker"),
    }


def test_every_message_type_round_trips(bus: BusConfig, robot: str) -> None:
    samples = message_samples()
    assert set(samples) == set(MESSAGE_TYPES), "a message type without a sample here"
    with open_session(bus, "tool") as sender, open_session(bus, "tool") as receiver:
        pairs = []
        for name, message in samples.items():
            key = data_key(robot, "wire", name)
            pairs.append(
                (message, Publisher(sender, key, type(message)), Subscriber(receiver, key, type(message)))
            )
        assert wait_until(lambda: all(p.matched for _, p, _ in pairs))
        for message, publisher, subscriber in pairs:
            for seq in (0, 1):
                publisher.put(message)
                got = subscriber.receive(timeout_s=2.0)
                assert type(got) is type(message) and got.header.seq == seq
                assert encode(got) == encode(message)
            assert subscriber.rejected == 0 and subscriber.received == 2


# --- nodes used below ------------------------------------------------------------------------------


class Ticker(Node):
    service = "ticker"
    outputs: ClassVar = {"q": Output(JointState)}

    def __init__(self, rate_hz: float = 50.0) -> None:
        super().__init__(rate_hz=rate_hz)
        self.ticks: list[float] = []

    def on_timer(self, now_ns: int) -> Emits:
        self.ticks.append(time.monotonic())
        return [Emit("q", joints(now_ns))]


class Sink(Node):
    """Records what reaches it; raises on a twist faster than 1 m/s (a handler bug)."""

    service = "sink"
    inputs: ClassVar = {"twist": Input(TwistCommand, "src/twist")}
    outputs: ClassVar = {"applied": Output(AppliedTwist, StreamKind.COMMAND)}

    def __init__(self) -> None:
        super().__init__(rate_hz=None)
        self.got: list[TwistCommand] = []
        self.threads: set[int] = set()

    def on_input(self, port: str, message: Message, now_ns: int) -> Emits:
        assert isinstance(message, TwistCommand)
        self.threads.add(threading.get_ident())
        self.got.append(message)
        if message.twist[0] > 1.0:
            raise RuntimeError("too fast for this sink")
        if message.twist[0] < 0:
            return [Emit("nowhere", message), Emit("applied", message)]  # unknown stream, wrong type
        return []


def put_raw(tool: zenoh.Session, key: str, payloads: list[bytes]) -> None:
    for payload in payloads:
        tool.put(key, payload)


def health(tool: zenoh.Session, robot: str, service: str) -> Health:
    answer = query_health(tool, robot, service, timeout_s=10.0)
    assert answer is not None, f"no health from {service}"
    return answer


def test_malformed_inputs_are_rejected_and_counted(bus: BusConfig, tool: zenoh.Session, robot: str) -> None:
    valid = twist(0.01)
    wire = valid.model_dump(mode="python")

    def with_twist(values: list[float]) -> bytes:
        array = np.array(values, dtype=np.float64)
        data = {**wire, "twist": {"dtype": "<f8", "shape": [6], "data": array.tobytes()}}
        return msgpack.packb(data, use_bin_type=True)

    bad = [
        b"\xc1\xc1 garbage",
        encode(valid)[:-7],  # truncated
        encode(joints()),  # a valid message of another type
        with_twist([np.nan, 0, 0, 0, 0, 0]),
        with_twist([5.0, 0, 0, 0, 0, 0]),  # 5 m/s
    ]
    node = Sink()
    src = Impersonation(tool, robot, "src")  # the one session the sink trusts on src/twist
    with running(node, robot, bus, tool=tool):
        put_raw(tool, data_key(robot, "src", "twist"), [*bad, encode(src.signed(valid))])
        assert wait_until(lambda: len(node.got) == 1)
        time.sleep(0.05)
        answer = health(tool, robot, "sink")
    assert [m.twist[0] for m in node.got] == [0.01]
    assert answer.received == {"twist": 6} and answer.rejected == {"twist": 5}
    reasons = "\n".join(answer.errors)
    assert "not msgpack" in reasons and "not a valid TwistCommand" in reasons
    assert "NaN" in reasons and "out of range" in reasons
    assert answer.state is ServiceState.READY  # bad input is the sender's fault, not this node's


def test_a_raising_handler_is_reported_and_the_node_goes_on(
    bus: BusConfig, tool: zenoh.Session, robot: str, capsys: pytest.CaptureFixture[str]
) -> None:
    node = Sink()
    key = data_key(robot, "src", "twist")
    src = Impersonation(tool, robot, "src")
    with running(node, robot, bus, tool=tool):
        put_raw(tool, key, [encode(src.signed(twist(x))) for x in (1.5, -0.1, 1.6, 0.02)])
        assert wait_until(lambda: len(node.got) == 4)
        answer = health(tool, robot, "sink")
    assert [m.twist[0] for m in node.got] == [1.5, -0.1, 1.6, 0.02]  # it kept running
    assert answer.state is ServiceState.DEGRADED
    assert answer.details["executor.handler_errors"] == 2 and answer.details["executor.emit_errors"] == 2
    logged = capsys.readouterr().err
    assert logged.count("Traceback") == 1, logged  # once per distinct error, not per call
    text = "\n".join(answer.errors)
    assert "RuntimeError: too fast for this sink" in text
    assert "'nowhere'" in text and "which carries AppliedTwist" in text
    assert answer.published == {"applied": 0}


# --- timing ----------------------------------------------------------------------------------------


class Slow(Node):
    """15 Hz with 30 ms of (GIL-holding) work each tick, reading the fast node's newest sample."""

    service = "slow"
    inputs: ClassVar = {"q": Input(JointState, "ticker/q", newest_only=True)}
    outputs: ClassVar = {"status": Output(JointState)}

    def __init__(self) -> None:
        super().__init__(rate_hz=15.0)
        self.ticks: list[float] = []
        self.inputs_seen = 0

    def on_input(self, port: str, message: Message, now_ns: int) -> Emits:
        self.inputs_seen += 1
        return []

    def on_timer(self, now_ns: int) -> Emits:
        self.ticks.append(time.monotonic())
        end = time.perf_counter() + 0.030
        while time.perf_counter() < end:
            pass
        return [Emit("status", joints(now_ns))]


def test_a_slow_node_does_not_slow_a_fast_one(bus: BusConfig, tool: zenoh.Session, robot: str) -> None:
    fast, slow = Ticker(50.0), Slow()
    with running(fast, robot, bus), running(slow, robot, bus):
        time.sleep(2.2)
        fast_health = health(tool, robot, "ticker")
        slow_health = health(tool, robot, "slow")
    window = 1.5

    def recent_rate(ticks: list[float]) -> float:
        end = ticks[-1]
        return sum(1 for t in ticks if t > end - window) / window

    # Load slows both; what the slow node must not do is pace the fast one to its own 15 Hz (the
    # nominal ratio is 50 / 15 = 3.3). The rates themselves are a benchmark's figure.
    fast_rate, slow_rate = recent_rate(fast.ticks), recent_rate(slow.ticks)
    assert slow_rate > 0 and fast_rate > 2.0 * slow_rate, (fast_rate, slow_rate)
    assert fast_rate <= 55 and slow_rate <= 16.5, (fast_rate, slow_rate)  # never faster than asked
    fast_hz, slow_hz = fast_health.rates_hz["q"], slow_health.rates_hz["status"]
    assert 0 < slow_hz <= 16.5 and 2.0 * slow_hz < fast_hz <= 55, (fast_hz, slow_hz)
    assert slow.inputs_seen >= 3  # it reads the fast node's samples (how many is load's)


class Stutter(Ticker):
    """50 Hz, but its third tick takes 110 ms (five and a half periods)."""

    service = "stutter"

    def on_timer(self, now_ns: int) -> Emits:
        emits = super().on_timer(now_ns)
        if len(self.ticks) == 3:
            time.sleep(0.11)
        return emits


def test_a_late_timer_skips_to_its_grid_and_counts_overruns(
    bus: BusConfig, tool: zenoh.Session, robot: str
) -> None:
    node = Stutter(50.0)
    with running(node, robot, bus):
        assert wait_until(lambda: len(node.ticks) >= 12)
        answer = health(tool, robot, "stutter")
    gaps = np.diff(node.ticks)
    assert gaps[2] > 0.1  # the stall
    # No burst of catch-up ticks after it. A timer on its grid never ticks early: with the stall's
    # grid points skipped (one late tick, then the next grid point) 12 ticks span 15 periods, where
    # catching up would fit them in 11; load only skips more, and a late first tick shortens the
    # span by less than a period.
    span_periods = (node.ticks[-1] - node.ticks[0]) * 50.0
    assert len(node.ticks) <= span_periods - 1, (len(node.ticks), span_periods)
    assert answer.details["executor.timer_overruns"] >= 3  # a busy machine adds more


class SlowStart(Node):
    """Starts (loading a network, say) until the test releases it: its state is asked while it is
    surely starting, however slow the machine."""

    service = "slowstart"

    def __init__(self) -> None:
        super().__init__()
        self.release = threading.Event()

    def on_start(self, now_ns: int) -> Emits:
        self.release.wait(30.0)
        return []


def test_alive_means_started(bus: BusConfig, tool: zenoh.Session, robot: str) -> None:
    stop, ready = threading.Event(), threading.Event()
    thread = threading.Thread(
        target=run_node,
        args=(node := SlowStart(), robot, bus, ()),
        kwargs={"stop": stop, "install_signal_handlers": False, "on_ready": ready.set},
    )
    thread.start()
    try:
        assert wait_until(lambda: query_health(tool, robot, "slowstart", 0.5) is not None, 20.0)
        answer = query_health(tool, robot, "slowstart", 5.0)
        assert answer is not None and answer.state is ServiceState.STARTING
        assert alive_services(tool, robot) == set() and not ready.is_set()
        node.release.set()
        assert ready.wait(20)
        assert wait_until(lambda: alive_services(tool, robot) == {"slowstart"})
        answer = query_health(tool, robot, "slowstart", 5.0)
        assert answer is not None and answer.state is ServiceState.READY
    finally:
        node.release.set()
        stop.set()
        thread.join(5)
    assert not thread.is_alive()


class Delayed(Node):
    service = "delayed"
    outputs: ClassVar = {"q": Output(JointState)}
    ready_at = 0.0  # the wall clock's monotonic time at graph ready

    def on_graph_ready(self, now_ns: int) -> Emits:
        self.ready_at = time.monotonic()
        return [Emit("q", joints(now_ns), delay_s=0.25), Emit("q", joints(now_ns))]


def test_delayed_emits_are_published_when_due(bus: BusConfig, tool: zenoh.Session, robot: str) -> None:
    subscriber = Subscriber(tool, data_key(robot, "delayed", "q"), JointState)
    node = Delayed()
    with running(node, robot, bus, ("delayed",)):
        first = subscriber.receive(10.0)
        second = subscriber.receive(10.0)
        second_at = time.monotonic()
    assert first is not None and second is not None
    assert (first.header.seq, second.header.seq) == (0, 1)
    # Never before it is due (load can only make it later); then within the receive's timeout.
    assert second_at - node.ready_at >= 0.25


# --- liveliness, queues, requests ------------------------------------------------------------------


def probe(name: str) -> Node:
    class Probe(Node):
        service = name

        def __init__(self) -> None:
            super().__init__()
            self.graph_ready = 0

        def on_graph_ready(self, now_ns: int) -> Emits:
            self.graph_ready += 1
            return []

    return Probe()


def test_graph_ready_waits_for_every_service(bus: BusConfig, tool: zenoh.Session, robot: str) -> None:
    a, b = probe("a"), probe("b")
    watcher = AliveWatcher(tool, robot)
    with running(a, robot, bus, ("a", "b")):
        assert wait_until(lambda: alive_services(tool, robot) == {"a"})
        time.sleep(0.2)
        assert a.graph_ready == 0
        with running(b, robot, bus, ("a", "b")):
            assert wait_until(lambda: a.graph_ready == 1 and b.graph_ready == 1)
            assert alive_services(tool, robot) == {"a", "b"} and watcher.wait_for({"a", "b"}, 2.0)
            assert set(query_all_health(tool, robot)) == {"a", "b"}
        assert wait_until(lambda: alive_services(tool, robot) == {"a"})
        assert wait_until(lambda: watcher.alive == {"a"})
        assert a.graph_ready == 1
    assert wait_until(lambda: alive_services(tool, robot) == set())
    watcher.close()


class Burst(Node):
    """Blocks on its first message, so that a burst piles up behind it."""

    service = "burst"
    inputs: ClassVar = {
        "newest": Input(TwistCommand, "src/a", newest_only=True),
        "fifo": Input(TwistCommand, "src/b", queue=4),
    }

    def __init__(self) -> None:
        super().__init__()
        self.got: list[tuple[str, int]] = []
        self.release = threading.Event()

    def on_input(self, port: str, message: Message, now_ns: int) -> Emits:
        self.got.append((port, message.header.seq))
        if len(self.got) == 1:
            self.release.wait(5)
        return []


def test_newest_only_keeps_the_newest_of_a_burst(bus: BusConfig, tool: zenoh.Session, robot: str) -> None:
    node = Burst()
    a = Publisher(tool, data_key(robot, "src", "a"), TwistCommand)
    b = Publisher(tool, data_key(robot, "src", "b"), TwistCommand)
    src = Impersonation(tool, robot, "src")
    for publisher in (a, b):
        publisher.sender, publisher.epoch = src.zid, src.epoch
    with running(node, robot, bus, tool=tool):
        a.put(twist())
        assert wait_until(lambda: node.got == [("newest", 0)])
        for _ in range(19):
            a.put(twist())
        for _ in range(10):
            b.put(twist())
        time.sleep(0.3)  # the burst reaches the queues while the node is busy
        node.release.set()
        assert wait_until(lambda: ("newest", 19) in node.got and ("fifo", 9) in node.got)
        time.sleep(0.05)
        answer = health(tool, robot, "burst")
    assert [s for p, s in node.got if p == "newest"] == [0, 19]
    assert [s for p, s in node.got if p == "fifo"] == [6, 7, 8, 9]
    assert answer.details["executor.dropped.newest"] == 18 and answer.details["executor.dropped.fifo"] == 6
    assert answer.received == {"newest": 20, "fifo": 10}


def test_a_batching_queue_wakes_its_reader_when_a_batch_begins_and_when_it_is_full() -> None:
    cond = threading.Condition()
    q = SampleQueue(8, cond, notify_at=3)
    assert q.oldest_received_ns() is None
    wakes: list[int] = []
    waiting = threading.Semaphore(0)
    done = threading.Event()

    def reader() -> None:
        with cond:
            while not done.is_set():
                waiting.release()
                if cond.wait(5.0):
                    wakes.append(len(q))

    thread = threading.Thread(target=reader, daemon=True)
    thread.start()
    for n in range(3):
        if n < 2:  # the reader waits (again, after the first item's wake-up; not after the second)
            assert waiting.acquire(timeout=5.0)
        q.push(RawSample("vbt/r/a/b", b"x", 100 + n))  # taking the lock: the reader waits
        time.sleep(0.1)
    assert wakes == [1, 3], "a batch of three: a wake-up at its first item and at its third, only"
    assert q.oldest_received_ns() == 100
    done.set()
    with cond:
        cond.notify_all()
    thread.join(5.0)
    assert [s.received_ns for s in q.drain()] == [100, 101, 102] and q.oldest_received_ns() is None
    for bad in (0, 9):
        with pytest.raises(ValueError, match="notify_at"):
            SampleQueue(8, notify_at=bad)


class Recorder(Node):
    service = "rec"
    records_all: ClassVar[bool] = True

    def __init__(self) -> None:
        super().__init__(rate_hz=0.1)  # no timer tick comes to drain the recording during the test
        self.recorded: list[tuple[str, int]] = []

    def on_record(self, stream: str, payload: bytes, log_ns: int, stamp_ns: int, seq: int) -> None:
        self.recorded.append((stream, seq))


def test_a_recorder_records_in_batches_and_what_waits_at_its_stop(
    bus: BusConfig, tool: zenoh.Session, robot: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    node = Recorder()
    publisher = Publisher(tool, data_key(robot, "src", "a"), TwistCommand)
    with running(node, robot, bus, tool=tool):
        answer = health(tool, robot, "rec")  # whatever the recorder saw at its start, recorded
        seen = node.recorded[:]
        publisher.put(twist(stamp=5))
        # One sample, well under a batch: recorded once it is RECORDING_LATENCY_NS old.
        assert wait_until(lambda: ("src/a", 0) in node.recorded)
        # A sample held longer than the test lasts: only the stop records it.
        monkeypatch.setattr(zenoh_executor, "RECORDING_LATENCY_NS", 10**12)
        publisher.put(twist(stamp=6))
        time.sleep(0.3)  # it arrives, and waits
        before = node.recorded[len(seen) :]
    assert answer.details["executor.dropped.recording"] == 0
    assert [r for r in node.recorded[len(seen) :] if r[0] == "src/a"] == [("src/a", 0), ("src/a", 1)]
    assert ("src/a", 1) not in before, "a sample under a batch was recorded before its deadline"


class Controller(Node):
    service = "ctl"
    requests = ("resume", "explode")

    def __init__(self) -> None:
        super().__init__()
        self.resumed = 0
        self.threads: set[int] = set()

    def on_request(self, name: str, now_ns: int) -> dict[str, Any]:
        self.threads.add(threading.get_ident())
        if name == "explode":
            raise RuntimeError("boom")
        self.resumed += 1
        return {"resumed": True, "count": self.resumed, "at_ns": now_ns}


def test_requests_are_answered_by_the_node(bus: BusConfig, tool: zenoh.Session, robot: str) -> None:
    node = Controller()
    with running(node, robot, bus, tool=tool) as thread:
        answer = request(tool, robot, "ctl", "resume", timeout_s=2.0)
        assert answer["resumed"] is True and answer["count"] == 1
        assert abs(answer["at_ns"] - time.time_ns()) < 2e9
        assert request(tool, robot, "ctl", "resume")["count"] == 2
        assert "RuntimeError: boom" in request(tool, robot, "ctl", "explode")["error"]
        assert node.threads == {thread.ident}  # the node's own thread, not Zenoh's
        state = health(tool, robot, "ctl")
        assert "boom" in "\n".join(state.errors) and state.pid == os.getpid()
        with pytest.raises(TimeoutError):
            request(tool, robot, "nobody", "resume", timeout_s=0.5)
    assert query_health(tool, robot, "ctl", timeout_s=0.3) is None


def test_a_service_too_slow_to_answer_is_no_answer_not_an_error(tool: zenoh.Session, robot: str) -> None:
    """Zenoh answers a query whose queryable is late with an error reply ("Timeout"): the health
    query says nothing answered (None) and a request times out, as when no service is there."""
    release = threading.Event()

    def late(query: zenoh.Query) -> None:
        release.wait(5.0)

    slow = [
        tool.declare_queryable(key, late)
        for key in (health_key(robot, "slow"), request_key(robot, "slow", "resume"))
    ]
    try:
        assert query_health(tool, robot, "slow", timeout_s=0.3) is None
        with pytest.raises(TimeoutError):
            request(tool, robot, "slow", "resume", timeout_s=0.3)
    finally:
        release.set()
        for queryable in slow:
            queryable.undeclare()


def test_subscribe_robot_sees_every_stream(bus: BusConfig, tool: zenoh.Session, robot: str) -> None:
    seen: list[RawSample] = []

    def callback(sample: RawSample) -> None:
        if not seen:
            seen.append(sample)
            raise ValueError("a bad callback")  # must stay in the subscriber, not reach Zenoh
        seen.append(sample)

    with_callback = subscribe_robot(tool, robot, callback)
    into_queue = subscribe_robot(tool, robot, pattern="*/q", maxlen=8)  # not the ticker's log lines
    with running(Ticker(50.0), robot, bus):
        assert wait_until(lambda: len(seen) >= 3 and len(into_queue.queue) >= 3)
    assert with_callback.callback_errors == 1
    item = into_queue.queue.get(1.0)
    assert item is not None and item.key == data_key(robot, "ticker", "q")
    assert len(into_queue.queue) <= 8 and into_queue.queue.dropped >= 0
    with_callback.close()
    into_queue.close()


def test_peers_on_loopback(robot: str) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    listener = BusConfig(mode="peer", listen=[endpoint], connect=[])
    dialer = BusConfig(mode="peer", connect=[endpoint], connect_timeout_s=5.0)
    node = Sink()
    with running(node, robot, listener), open_session(dialer, "tool") as peer_tool:
        publisher = Publisher(peer_tool, data_key(robot, "src", "twist"), TwistCommand)
        src = Impersonation(peer_tool, robot, "src")
        publisher.sender, publisher.epoch = src.zid, src.epoch
        assert wait_until(lambda: publisher.matched)
        # Until the sink has seen the tool's session token (it refuses what it cannot place till then).
        assert wait_until(lambda: publisher.put(twist(0.03)) or len(node.got) >= 1, 5.0, 0.05)
        assert node.got[0].twist[0] == 0.03
        assert alive_services(peer_tool, robot) == {"sink"}


# --- processes and signals -------------------------------------------------------------------------

CHILD = """
import sys
import time
import numpy as np
from shared.messages import Header, JointState
from shared.pipeline.config import BusConfig
from shared.pipeline.node import Emit, Input, Node, Output
from shared.pipeline import zenoh_executor
from shared.pipeline.zenoh_executor import run_node

robot, service, endpoint, start_s = sys.argv[1], sys.argv[2], sys.argv[3], float(sys.argv[4])

class Child(Node):
    service = service
    inputs = {"q": Input(JointState, "nobody/q")}  # a callback subscriber: the exit-hang case
    outputs = {"q": Output(JointState)}
    requests = ("resume",)

    def on_start(self, now_ns):
        print("STARTING", flush=True)
        time.sleep(start_s)  # a network loading, say
        return []

    def on_timer(self, now_ns):
        return [Emit("q", JointState(header=Header(stamp_ns=now_ns), q=np.zeros(7), q_dot=np.zeros(7)))]

    def on_request(self, name, now_ns):
        return {}

    def close(self):
        print("CLOSED", flush=True)

bus = BusConfig(connect=[endpoint], connect_timeout_s=20.0)
run_node(Child(rate_hz=50.0), robot, bus, [service], on_ready=lambda: print("READY", flush=True))
print("RETURNED", flush=True)
"""

# How long a signalled child may take to exit: a busy machine delays it by seconds, a handler that
# waits for an event that never comes never exits.
SIGNAL_EXIT_TIMEOUT_S = 15.0


class Child:
    """A child process whose output lines are collected by threads (so nothing blocks)."""

    def __init__(self, args: list[str]) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, *args],
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        self.lines: queue.Queue[str] = queue.Queue()
        self.seen: list[str] = []
        for stream in (self.proc.stdout, self.proc.stderr):
            threading.Thread(target=self._read, args=(stream,), daemon=True).start()

    def _read(self, stream: Any) -> None:
        for line in stream:
            self.lines.put(line.rstrip("\n"))

    def wait_for(self, text: str, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while not any(text in line for line in self.seen):
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return False
            with contextlib.suppress(queue.Empty):
                self.seen.append(self.lines.get(timeout=remaining))
        return True

    def signal_and_wait(self, sig: int) -> tuple[int, float]:
        start = time.monotonic()
        self.proc.send_signal(sig)
        code = self.proc.wait(SIGNAL_EXIT_TIMEOUT_S)
        return code, time.monotonic() - start

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(5)


def test_signals_end_services_and_router_promptly(robot: str) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    term = Child(["-c", CHILD, robot, "term", endpoint, "0"])
    interrupt = Child(["-c", CHILD, robot, "int", endpoint, "0"])
    starting = Child(["-c", CHILD, robot, "starting", endpoint, "30"])
    nodes = [term, interrupt, starting]
    children = list(nodes)
    try:
        # All wait for a router that is not there yet; they join once it is up.
        assert all(child.wait_for("joining the bus", 15) for child in nodes)
        time.sleep(0.2)
        routing = Child(["-m", "services.router", "--listen", endpoint])
        children.append(routing)
        assert term.wait_for("READY", 15) and interrupt.wait_for("READY", 15), term.seen + interrupt.seen
        assert starting.wait_for("STARTING", 5)
        with open_session(BusConfig(connect=[endpoint], connect_timeout_s=5.0), "tool") as session:
            assert wait_until(lambda: alive_services(session, robot) == {"term", "int"})
            results = {
                "term": term.signal_and_wait(signal.SIGTERM),
                "int": interrupt.signal_and_wait(signal.SIGINT),
                "starting": starting.signal_and_wait(signal.SIGTERM),  # in the middle of start()
            }
            assert wait_until(lambda: alive_services(session, robot) == set())
        for name, (code, seconds) in results.items():
            # Ended, and cleanly: a signal that waited for the next frame or timer would never end
            # here (no frames), so the child's generous wait catches it; the time is load's.
            assert code == 0, (name, code, seconds)
        for child in nodes:
            assert child.wait_for("CLOSED", 2) and child.wait_for("RETURNED", 2), child.seen
        code, seconds = routing.signal_and_wait(signal.SIGINT)
        assert code == 0, (code, seconds)
    finally:
        for child in children:
            child.kill()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="tgkill and /proc/PID/task are Linux's")
def test_the_router_stops_on_a_signal_that_lands_on_one_of_zenohs_threads() -> None:
    # The kernel may hand a process's SIGTERM to any of its threads (seen: a router left running
    # after its supervisor was killed). Python runs the handler in the main thread only, and an
    # untimed wait there would never wake for it: the router waits in slices (SIGNAL_POLL_S).
    import ctypes

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    routing = Child(["-m", "services.router", "--listen", endpoint])
    try:
        assert routing.wait_for("router listening", 15), routing.seen
        pid = routing.proc.pid
        others = [int(t) for t in os.listdir(f"/proc/{pid}/task") if int(t) != pid]
        assert others, "a router with no thread but the main one"
        sys_tgkill = {"x86_64": 234, "aarch64": 131}.get(os.uname().machine)
        if sys_tgkill is None:
            pytest.skip(f"tgkill's syscall number on {os.uname().machine} is not written here")
        libc = ctypes.CDLL(None, use_errno=True)
        assert libc.syscall(sys_tgkill, pid, max(others), int(signal.SIGTERM)) == 0
        code = routing.proc.wait(SIGNAL_EXIT_TIMEOUT_S)
        assert code == 0, (code, routing.seen)
    finally:
        routing.kill()


# --- the router command ----------------------------------------------------------------------------


def test_router_reads_the_bus_table_of_a_graph(tmp_path: Path) -> None:
    graph = tmp_path / "graph.toml"
    graph.write_text(
        'robot = "sim"\nnodes = ["logger"]\n\n[bus]\nmode = "client"\n'
        'router_listen = ["tcp/127.0.0.1:7999"]\n\n'
        "[controller]\nrate_hz = 50.0\n"
    )
    bus = router.load_bus(graph)
    assert bus.router_listen == ["tcp/127.0.0.1:7999"]
    assert router.with_listen(bus, ["tcp/0.0.0.0:7447"]).router_listen == ["tcp/0.0.0.0:7447"]
    graph.write_text('nodes = ["logger"]\n[bus]\nmode = "client"\nrouter_listn = ["tcp/127.0.0.1:7999"]\n')
    with pytest.raises(ValueError, match=r"line 4: bus\.router_listn"):
        router.load_bus(graph)
    import argparse

    parser = argparse.ArgumentParser()
    router.add_commands(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["router", "--listen", "nonsense"])
    assert args.func(args) == 2
