"""The real services over real Zenoh sessions on loopback, in one process.

Each node runs under ``run_node`` in its own thread (no signal handlers), every session a client
of a router on a free port, each test with its own robot name; everything is stopped and joined
at the end of each test.
"""

from __future__ import annotations

import re
import subprocess
import sys
import threading
import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh

from services.graph import DEFAULT_GRAPH, FEATURE_GRAPH, GraphConfig, build_node, load_graph
from shared.bus import (
    Publisher,
    RawSample,
    Subscriber,
    alive_key,
    data_key,
    query_health,
    source_key,
    subscribe_robot,
)
from shared.messages import (
    AppliedReason,
    AppliedTwist,
    ContourMeasurement,
    FeatureEstimate,
    Header,
    Health,
    JointState,
    Message,
    MessageError,
    SafetyStatus,
    TactileFrame,
    TwistCommand,
    decode,
    encode,
)
from shared.pipeline.config import BusConfig
from shared.pipeline.node import Node
from shared.safety import SafetyMode, StopReason
from shared.sim.stand_ins import IMAGE_SHAPE, sample_message
from tests.helpers import Impersonation, free_port, running, unique_robot, wait_until

ROOT = Path(__file__).resolve().parents[1]


def health(tool: zenoh.Session, robot: str, service: str) -> Health:
    answer = query_health(tool, robot, service, timeout_s=10.0)
    assert answer is not None, f"no health answer from {service}"
    return answer


# --- 1. the image-level graph, decoupled rates -----------------------------------------------------


def image_graph(robot: str) -> GraphConfig:
    graph = load_graph(DEFAULT_GRAPH).with_changes(scenario="straight-edge")
    data = graph.model_dump(mode="json")
    data["robot"] = robot
    # test_logger.py records; the referee only scores: left out, they would only load the machine.
    data["nodes"] = [n for n in data["nodes"] if n not in ("logger", "referee")]
    data["segmenter"]["threads"] = 1  # one torch thread: the other core serves the other nodes
    return GraphConfig.model_validate(data)


def executor_threads(before: set[threading.Thread] | None = None) -> list[str]:
    """Threads run_node starts (the nodes' own, their stop watchers, session openers), but for
    those already there ``before`` (an earlier test's opener may still wait out its timeout)."""
    return [
        t.name
        for t in threading.enumerate()
        if (t.name.startswith("node-") or t.name.endswith("-stop") or t.name == "zenoh-open")
        and t not in (before or set())
    ]


def test_image_graph_runs_at_its_rates_over_zenoh(bus: BusConfig, tool: zenoh.Session, robot: str) -> None:
    threads_before = set(threading.enumerate())
    graph = image_graph(robot)
    arrivals: dict[str, list[float]] = defaultdict(list)
    safety: list[tuple[float, bytes]] = []
    safety_key = data_key(robot, "controller", "safety")

    def on_sample(sample: RawSample) -> None:
        now = time.monotonic()
        arrivals[sample.key].append(now)  # list.append is atomic: safe from Zenoh's threads
        if sample.key == safety_key:
            safety.append((now, sample.payload))

    def first_running() -> float | None:
        for t, payload in list(safety):
            if decode(SafetyStatus, payload).mode is SafetyMode.RUNNING:
                return t
        return None

    # Only the streams measured: copying every frame too would only load the machine more.
    streams = ["controller/twist", "controller/safety", "segmenter/measurement", "estimator/estimate"]
    watchers = [subscribe_robot(tool, robot, on_sample, pattern=s) for s in [*streams, "bridge/joint_state"]]
    nodes = [build_node(name, graph) for name in graph.nodes]
    window_s = 5.0
    with running(nodes, robot, bus, graph.nodes, tool=tool):
        assert wait_until(lambda: first_running() is not None, 90.0, 0.05), "the controller never ran"
        t0 = time.monotonic() + 0.3  # past the first contact's transient
        time.sleep(t0 + window_s - time.monotonic())
        stopping = time.monotonic()
    stop_s = time.monotonic() - stopping
    for watcher in watchers:
        watcher.close()
    assert stop_s < 30.0, f"stopping took {stop_s:.1f} s"  # it stops; how fast is load's
    assert wait_until(lambda: not executor_threads(threads_before), 10.0), executor_threads(threads_before)

    def rate(service: str, stream: str) -> float:
        times = arrivals[data_key(robot, service, stream)]
        return sum(t0 <= t < t0 + window_s for t in times) / window_s

    rates = {
        "controller/twist": rate("controller", "twist"),
        "segmenter/measurement": rate("segmenter", "measurement"),
        "estimator/estimate": rate("estimator", "estimate"),
        "bridge/joint_state": rate("bridge", "joint_state"),
    }
    print(f"rates over {window_s:g} s of motion: {rates}; stopped in {stop_s:.2f} s")
    # Loose bounds: the point is that the 50 Hz loop does not wait for the 15 Hz segmenter. On a
    # loaded 2-core machine the nodes, sharing one interpreter here, lose some periods (the
    # sensor's renders and NNaLF most: 9 to 10 Hz at a load of 5; 6 to 10 on a slower machine).
    # Every stream flows, none faster than asked; the rates themselves are load's
    # (benchmarks/pipeline_latency.py measures them). Load slows the segmenter's frames most.
    assert 0 < rates["controller/twist"] <= 60, rates
    assert 0 < rates["estimator/estimate"] <= 60, rates
    assert 0 < rates["segmenter/measurement"] <= 17, rates
    assert rates["controller/twist"] > 2.0 * rates["segmenter/measurement"], rates
    assert 0 < rates["bridge/joint_state"] <= 150, rates
    statuses = [(t, decode(SafetyStatus, p)) for t, p in safety if t0 <= t < t0 + window_s]
    stops = [m for _, m in statuses if m.mode is not SafetyMode.RUNNING]
    reasons = sorted({str(m.reason) for m in stops})
    longest, since = 0.0, None  # the longest time without a running status
    for t, m in statuses:
        if m.mode is SafetyMode.RUNNING:
            since = None
        else:
            since = t if since is None else since
            longest = max(longest, t - since)
    print(f"safety: {len(stops)} of {len(statuses)} not running {reasons}, longest stop {longest:.2f} s")
    # Running on the contour. A machine shared with others may starve the estimator for three
    # control periods now and then: a timing stop, resumed by itself at the next frame in
    # contact. The contour itself is never lost, out of band or numerically broken.
    assert set(reasons) <= {StopReason.NO_ESTIMATE, StopReason.STALE_MEASUREMENT}, reasons
    # Stopped while the measurements are stale is what the monitor must do where the machine cannot
    # render and segment 15 frames a second in one interpreter (6 to 10 on a slower 2-core machine,
    # where the six processes of `vbt up` keep 15): how long it may be stopped is asked only of a
    # machine that keeps up.
    if rates["segmenter/measurement"] >= 12.0:
        assert longest < 2.0, f"stopped for {longest:.2f} s"  # resumed, not stuck; the time is load's
        assert len(stops) <= 0.75 * len(statuses), f"{len(stops)} of {len(statuses)} not running"


EXIT_CHILD = """
import sys, threading, time
from services.graph import FEATURE_GRAPH, GraphConfig, build_node, load_graph
from shared.bus import open_session, subscribe_robot
from shared.pipeline.config import BusConfig
from shared.pipeline.zenoh_executor import run_node

endpoint, robot = sys.argv[1], sys.argv[2]
graph = load_graph(FEATURE_GRAPH).with_changes(scenario="straight-edge")
bus = BusConfig(connect=[endpoint], connect_timeout_s=5.0)
with open_session(BusConfig(router_listen=[endpoint]), "router"), open_session(bus, "tool") as tool:
    seen = []
    subscribe_robot(tool, robot, seen.append)  # a callback subscriber, left declared
    stop = threading.Event()
    threads = [
        threading.Thread(target=run_node, args=(build_node(n, graph), robot, bus, graph.nodes),
                         kwargs={"stop": stop, "install_signal_handlers": False})
        for n in graph.nodes
    ]
    for t in threads:
        t.start()
    deadline = time.monotonic() + 15
    while len(seen) < 200 and time.monotonic() < deadline:
        time.sleep(0.05)
    stop.set()
    for t in threads:
        t.join(5)
    print("seen", len(seen), "alive", sum(t.is_alive() for t in threads), flush=True)
print("closed", time.monotonic(), flush=True)
"""


def test_the_process_exits_once_its_nodes_are_stopped() -> None:
    # What an open session with callbacks does to a process shows only at its exit: in a child.
    robot = unique_robot()
    child = subprocess.run(
        [sys.executable, "-c", EXIT_CHILD, f"tcp/127.0.0.1:{free_port()}", robot],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=30,
    )
    exited = time.monotonic()
    assert child.returncode == 0, child.stderr[-3000:]
    lines = dict(line.split(" ", 1) for line in child.stdout.splitlines())
    seen, alive = (int(v) for v in lines["seen"].split()[::2])
    assert seen >= 200 and alive == 0, child.stdout
    assert exited - float(lines["closed"]) < 5.0, "the process hung at exit"


# --- 2. malformed and out-of-range inputs ----------------------------------------------------------


def wire_array(values: np.ndarray) -> dict[str, object]:
    """An array as it travels, whatever its values (the model would refuse to build it)."""
    a = np.ascontiguousarray(values)
    return {"dtype": a.dtype.str, "shape": list(a.shape), "data": a.tobytes()}


def patched(message: Message, **fields: object) -> bytes:
    """``message`` on the wire with ``fields`` replaced (arrays as numpy arrays), unvalidated."""
    data = message.model_dump(mode="python")
    for name, value in fields.items():
        data[name] = wire_array(value) if isinstance(value, np.ndarray) else value
    return msgpack.packb(data, use_bin_type=True)


H = Header(stamp_ns=1_000_000_000, seq=7, frame_id="t")
HGT, W = IMAGE_SHAPE


def valid_message(model: type[Message]) -> Message:
    return sample_message(model, H)


Bad = tuple[bytes, str]  # a payload and what its rejection must say


def out_of_range(model: type[Message]) -> list[Bad]:
    """Messages of the right type with values the wire refuses, each breaking its own rule."""
    m = valid_message(model)
    nan6 = np.array([np.nan, 0, 0, 0, 0, 0])
    fast = np.array([5.0, 0, 0, 0, 0, 0])  # 5 m/s
    if model is TwistCommand:
        spin = np.array([0, 0, 0, 0, 0, 50.0])  # 50 rad/s
        return [
            (patched(m, twist=nan6), "NaN"),
            (patched(m, twist=fast), "out of range"),
            (patched(m, twist=spin), "out of range"),
        ]
    if model is AppliedTwist:
        return [
            (patched(m, twist=nan6), "NaN"),
            (patched(m, twist=fast), "out of range"),
            (patched(m, reason="teleported"), "reason"),
        ]
    if model is JointState:
        q_dot = np.zeros(7)
        q_dot[2] = 50.0  # rad/s
        return [
            (patched(m, q_dot=q_dot), "out of range"),
            (patched(m, q=np.full(7, np.nan)), "NaN"),
            (patched(m, q=np.zeros(6)), "must match"),  # q and q_dot of different lengths
        ]
    if model is ContourMeasurement:
        return [
            (patched(m, s1=np.array([np.nan, np.nan, 0.02])), "finite when in contact"),
            (patched(m, s2=np.array([220.0, 120.0, -0.02])), "must be positive"),  # a negative depth
            (patched(m, covariance=np.triu(np.ones((6, 6)))), "symmetric"),
        ]
    if model is FeatureEstimate:
        return [
            (patched(m, missing_frames=-1), "missing_frames"),
            (patched(m, last_contact_stamp_ns=-5), "last_contact_stamp_ns"),
            (patched(m, x=np.zeros(9)), "shape (10,)"),
        ]
    if model is SafetyStatus:
        return [
            (patched(m, mode="stopped"), "needs a reason"),  # a stop without its reason
            (patched(m, since_ns=-1), "since_ns"),
            (patched(m, mode="flying"), "mode"),
        ]
    if model is TactileFrame:
        return [
            (patched(m, depth_m=np.full((HGT, W), -0.02, np.float32)), "depths must be positive"),
            (patched(m, depth_m=np.full((10, 10), 0.02, np.float32)), "does not match the image"),
            (patched(m, rgb=np.zeros((HGT, W, 3), np.float32)), "dtype uint8"),
            # Twice the declared size: over the segmenter's cap, dropped before it is even copied.
            (patched(m, rgb=np.zeros((2 * HGT, W, 3), np.uint8)), "image"),
        ]
    raise AssertionError(f"no out-of-range sample of {model.__name__}")


def bad_payloads(model: type[Message]) -> list[Bad]:
    good = encode(valid_message(model))
    other = TwistCommand if model is not TwistCommand else JointState
    stamp = {"stamp_ns": -1, "seq": 0, "frame_id": ""}
    return [
        (b"\xc1\xc1 garbage \x00\xff", "not msgpack"),
        (good[: len(good) // 2], "not msgpack"),  # truncated
        (msgpack.packb([1, 2, 3]), "expected a map"),
        (encode(valid_message(other)), f"not a valid {model.__name__}"),  # a valid message of another type
        (patched(valid_message(model), header=stamp), "stamp_ns"),
        *out_of_range(model),
    ]


MODELS = [
    TwistCommand,
    AppliedTwist,
    JointState,
    ContourMeasurement,
    FeatureEstimate,
    SafetyStatus,
    TactileFrame,
]


@pytest.mark.parametrize("model", MODELS, ids=[m.__name__ for m in MODELS])
def test_each_bad_payload_breaks_the_rule_it_is_meant_to(model: type[Message]) -> None:
    # The payloads below are built past the models' checks: each must fail for its own reason,
    # and the same construction with valid values must pass (else they test the test).
    assert encode(decode(model, patched(valid_message(model)))) == encode(valid_message(model))
    for payload, reason in bad_payloads(model):
        with pytest.raises(MessageError, match=re.escape(reason)):
            decode(model, payload)


class InputLog:
    """Wraps a node's ``on_input``: what reached the node, by port."""

    def __init__(self, node: Node) -> None:
        self.calls: dict[str, list[Message]] = defaultdict(list)
        self._inner = node.on_input
        node.on_input = self  # type: ignore[method-assign]

    def __call__(self, port: str, message: Message, now_ns: int) -> list:
        self.calls[port].append(message)
        return self._inner(port, message, now_ns)


def feature_graph(robot: str) -> GraphConfig:
    graph = load_graph(FEATURE_GRAPH).with_changes(scenario="straight-edge")
    return GraphConfig.model_validate({**graph.model_dump(mode="json"), "robot": robot})


CASES = [(feature_graph, s) for s in ("bridge", "features", "estimator", "controller", "referee")] + [
    (image_graph, s) for s in ("sensor", "segmenter")
]


@pytest.mark.parametrize(("make_graph", "service"), CASES, ids=[s for _, s in CASES])
def test_bad_inputs_are_rejected_counted_and_never_reach_the_node(
    make_graph: Callable[[str], GraphConfig], service: str, bus: BusConfig, tool: zenoh.Session, robot: str
) -> None:
    node = build_node(service, make_graph(robot))
    assert node.inputs, f"{service} has no input port"
    log = InputLog(node)
    # The tool stands in for each source's service: only its valid messages may reach the node.
    senders = {source.split("/")[0] for source in node.sources.values()}
    impersonations = {s: Impersonation(tool, robot, s) for s in senders}
    with running([node], robot, bus, [service], tool=tool):
        publishers = {}
        for port, source in node.sources.items():
            publishers[port] = tool.declare_publisher(source_key(robot, source))
        assert wait_until(lambda: all(p.matching_status.matching for p in publishers.values()))
        expected: dict[str, int] = {}
        for port, publisher in publishers.items():
            model = node.inputs[port].message
            bad = bad_payloads(model)
            for k, (payload, reason) in enumerate(bad, 1):
                # One at a time: a newest-only port would replace a waiting payload unread.
                publisher.put(payload)
                assert wait_until(
                    lambda port=port, k=k: health(tool, robot, service).rejected.get(port) == k, 3.0, 0.005
                ), f"{service}.{port}: bad payload {k} not rejected"
                latest = health(tool, robot, service).errors[-1]  # the executor's, newest last
                if len(payload) > node.input_max_bytes(port):
                    reason = "over the cap"  # dropped before it is even copied, let alone decoded
                assert latest.startswith(f"input {port!r}") and reason in latest, latest
            expected[port] = len(bad)
        answer = health(tool, robot, service)
        assert answer.rejected == expected and answer.received == expected
        assert not any(log.calls.values()), f"{service} saw bad input: {dict(log.calls)}"
        # The node kept running: one valid message per port reaches it, exactly once.
        valid = {
            port: impersonations[node.sources[port].split("/")[0]].signed(
                valid_message(node.inputs[port].message)
            )
            for port in publishers
        }
        for port, publisher in publishers.items():
            publisher.put(encode(valid[port]))
        assert wait_until(lambda: all(len(log.calls[p]) == 1 for p in publishers), 20.0), dict(log.calls)
        time.sleep(0.1)
        after = health(tool, robot, service)
        for publisher in publishers.values():
            publisher.undeclare()
    for impersonation in impersonations.values():
        impersonation.close()
    assert {p: len(c) for p, c in log.calls.items()} == dict.fromkeys(publishers, 1)
    for port, (got,) in log.calls.items():
        assert encode(got) == encode(valid[port])
    assert after.rejected == expected
    assert after.received == {p: n + 1 for p, n in expected.items()}
    assert after.details["executor.handler_errors"] == 0, after.errors


def test_bad_commands_move_nothing_and_one_good_command_moves_once(
    bus: BusConfig, tool: zenoh.Session, robot: str
) -> None:
    graph = feature_graph(robot)
    bridge = build_node("bridge", graph)
    applied: list[bytes] = []
    watcher = subscribe_robot(
        tool, robot, lambda s: applied.append(s.payload), pattern="bridge/applied_twist"
    )
    key = source_key(robot, bridge.sources["twist"])
    controller = Impersonation(tool, robot, "controller")  # the session the bridge binds to
    alive = tool.liveliness().declare_token(alive_key(robot, "controller"))  # its graph-ready waits for it
    with running([bridge], robot, bus, ["bridge", "controller"], tool=tool):
        publisher = tool.declare_publisher(key)
        assert wait_until(lambda: publisher.matching_status.matching)
        assert wait_until(lambda: health(tool, robot, "bridge").details.get("running") is True)
        bad = [payload for payload, _ in bad_payloads(TwistCommand)]
        for k, payload in enumerate(bad, 1):
            publisher.put(payload)  # one at a time: a burst would overflow the port's queue of 4
            rejected = lambda k=k: health(tool, robot, "bridge").rejected.get("twist") == k  # noqa: E731
            assert wait_until(rejected, 20.0, 0.005)
        time.sleep(0.3)  # what a command would cause comes within a few ms, a deadman stop in 0.1 s
        assert applied == [], [decode(AppliedTwist, p) for p in applied]
        command = TwistCommand(header=controller.header(), twist=valid_message(TwistCommand).twist)
        publisher.put(encode(command))
        assert wait_until(lambda: len(applied) >= 1)
        time.sleep(0.3)
        publisher.undeclare()
    watcher.close()
    alive.undeclare()
    controller.close()
    answers = [decode(AppliedTwist, p) for p in applied]
    commanded = [a for a in answers if a.command_seq is not None]
    assert len(commanded) == 1, answers
    assert commanded[0].reason is AppliedReason.COMMAND and commanded[0].command_seq == command.header.seq
    assert np.array_equal(commanded[0].twist, command.twist)
    # Besides, only the deadman's stop once the command went silent (zero twist, no command).
    assert all(a.reason is AppliedReason.DEADMAN and not a.twist.any() for a in answers if a not in commanded)


def test_publisher_matched_says_whether_a_subscriber_is_there(tool: zenoh.Session, robot: str) -> None:
    publisher = Publisher(tool, data_key(robot, "src", "twist"), TwistCommand)
    assert publisher.matched is False
    subscriber = Subscriber(tool, data_key(robot, "src", "twist"), TwistCommand)
    assert wait_until(lambda: publisher.matched)
    subscriber.close()
    assert wait_until(lambda: not publisher.matched)
    publisher.close()
