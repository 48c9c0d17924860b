"""The ros2 service: the pipeline's streams in rmw_zenoh's wire format, as a plain Zenoh client
receives them and rosbags decodes them; its liveliness tokens; its type hashes; the operator's
stop and resume as std_srvs/srv/Trigger over rmw_zenoh's service keys."""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np
import pytest
import zenoh
from zenoh.ext import Int64, z_serialize

from services.graph import FEATURE_GRAPH, GraphConfig, build_node, load_graph
from services.ros2 import Ros2Config, access_keys, build, namespace_of, topic_table
from shared.bus import subscribe_robot
from shared.messages import (
    AppliedReason,
    AppliedTwist,
    FeatureEstimate,
    Header,
    Health,
    JointState,
    SafetyStatus,
    ServiceState,
    TactileFrame,
    TwistCommand,
    decode,
)
from shared.pipeline.config import BusConfig
from shared.ros2 import wire
from shared.ros2.convert import TOPICS, Converter, contact_frame
from shared.ros2.types import CONTOUR_FEATURES, TRIGGER, TRIGGER_REQUEST, TRIGGER_RESPONSE, ros_types
from shared.safety import SafetyMode, StopReason, Verdict
from tests.helpers import running, wait_until
from vbt_config import CONFIG_DIR

# Published by ROS 2 itself (rosidl's generated type descriptions), the same in Jazzy and Kilted.
KNOWN_HASHES = {
    "sensor_msgs/msg/Image": "RIHS01_d31d41a9a4c4bc8eae9be757b0beed306564f7526c88ea6a4588fb9582527d47",
    "sensor_msgs/msg/JointState": "RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e",
    "geometry_msgs/msg/TwistStamped": (
        "RIHS01_5f0fcd4f81d5d06ad9b4c4c63e3ea51b82d6ae4d0558f1d475229b1121db6f64"
    ),
    TRIGGER: "RIHS01_eeff2cd6fa5ad9d27cdf4dec64818317839b62f212a91e6b5304b634b2062c5f",
    TRIGGER_REQUEST: "RIHS01_d010825374ce8918e72bfd826c82603e60f45419e932ea976f807b74a863a199",
}
STAMP = 1_766_000_000_123_456_789
OPERATOR_BLOCKER = "stopped by an operator: waiting for a resume request"


# --- 1. the format, pure ---------------------------------------------------------------------------


@pytest.mark.parametrize("distro", ["kilted", "jazzy"])
def test_every_type_hash_is_rosbags_rihs01_of_that_distribution(distro: str) -> None:
    types = ros_types(distro)
    for spec in TOPICS.values():
        assert types.type_hash(spec.ros_type) == types.store.hash_rihs01(spec.ros_type)
    for ros_type, known in KNOWN_HASHES.items():
        assert types.type_hash(ros_type) == known, ros_type
    assert types.type_hash(CONTOUR_FEATURES).startswith("RIHS01_")
    with pytest.raises(ValueError, match="not a type"):
        types.type_hash("vbt_msgs/msg/Nothing")


def test_keys_and_the_default_qos_are_rmw_zenohs() -> None:
    assert wire.qos_field(wire.Qos()) == "::,10:,:,:,,"  # a ROS 2 publisher's default QoS
    assert wire.qos_field(wire.Qos(depth=42)) == "::,:,:,:,,"
    best_effort = wire.Qos(wire.Reliability.BEST_EFFORT, wire.Durability.TRANSIENT_LOCAL, depth=1)
    assert wire.qos_field(best_effort) == "2:1:,1:,:,:,,"
    assert wire.parse_qos_field(wire.qos_field(best_effort)) == best_effort
    image_hash = KNOWN_HASHES["sensor_msgs/msg/Image"]
    key = wire.data_key(0, "/sim/tactile/image", "sensor_msgs/msg/Image", image_hash)
    assert key == f"0/sim/tactile/image/sensor_msgs::msg::dds_::Image_/{image_hash}"
    assert wire.dds_type(TRIGGER) == "std_srvs::srv::dds_::Trigger_"
    for bad in ("", "sim", "/sim/", "/sim//x", "/sim/9x", "/sim-1"):
        with pytest.raises(ValueError):
            wire.check_name(bad)
    with pytest.raises(ValueError):
        wire.data_key(233, "/x", "sensor_msgs/msg/Image", image_hash)


def test_tokens_parse_by_rmw_zenohs_rules() -> None:
    topic = wire.Topic(
        "/sim/joint_states", "sensor_msgs/msg/JointState", KNOWN_HASHES["sensor_msgs/msg/JointState"]
    )
    node = wire.Entity(0, "1a2b3c", 0, 0, wire.EntityKind.NODE, "/sim", "vbt")
    pub = wire.Entity(0, "1a2b3c", 0, 1, wire.EntityKind.PUBLISHER, "/sim", "vbt", topic=topic)
    assert node.token() == "@ros2_lv/0/1a2b3c/0/0/NN/%/%sim/vbt"
    assert pub.token() == (
        "@ros2_lv/0/1a2b3c/0/1/MP/%/%sim/vbt/%sim%joint_states/sensor_msgs::msg::dds_::JointState_/"
        f"{topic.type_hash}/::,10:,:,:,,"
    )
    assert wire.parse_token(node.token()) == node
    assert wire.parse_token(pub.token()) == pub
    root = wire.Entity(3, "ff", 0, 0, wire.EntityKind.NODE, "/", "vbt")
    assert root.token() == "@ros2_lv/3/ff/0/0/NN/%/%/vbt" and wire.parse_token(root.token()) == root
    assert len(pub.gid()) == 16 and pub.gid() != node.gid()
    bad = [
        "@ros2_lv/0/z/0/0/NN/%/%",  # too few parts
        "@ros2_xx/0/z/0/0/NN/%/%/vbt",  # another admin space
        "@ros2_lv/0/z/0/0/XX/%/%/vbt",  # an unknown kind
        "@ros2_lv/0/z/0/1/MP/%/%/vbt",  # a publisher without its topic
        pub.token().replace("::,10:,:,:,,", "::,10:,:"),  # an unsplittable QoS
        pub.token().replace("/0/1/MP/", "/0/x/MP/"),  # an entity id that is no number
    ]
    for token in bad:
        with pytest.raises(ValueError):
            wire.parse_token(token)


def test_the_attachment_is_what_zenohs_serializer_writes() -> None:
    gid = bytes(range(16))
    data = wire.attachment(7, STAMP, gid)
    assert len(data) == 33
    # rmw_zenoh serializes (int64, int64, a byte string) with Zenoh's serializer: the same bytes.
    assert data == z_serialize((Int64(7), Int64(STAMP), gid)).to_bytes()
    assert wire.parse_attachment(data) == wire.Attachment(7, STAMP, gid)
    for bad in (b"", data[:-1], data[:16] + b"\x0f" + data[17:]):
        with pytest.raises(ValueError):
            wire.parse_attachment(bad)


def test_the_contact_frame_lies_on_the_contour_line() -> None:
    xi = np.array([0.002, 0.3, 0.1, 0.021])
    position, R = contact_frame(xi)
    r, beta, alpha, delta = xi
    # The nearest point of the line to the optical axis, at depth delta; x along the tangent.
    assert np.isclose(-np.sin(beta) * position[0] + np.cos(beta) * position[1], r)
    assert np.isclose(np.cos(beta) * position[0] + np.sin(beta) * position[1], 0.0)
    assert np.isclose(position[2], delta)
    assert np.allclose(R[:, 0], [np.cos(alpha) * np.cos(beta), np.cos(alpha) * np.sin(beta), np.sin(alpha)])
    assert np.allclose(R.T @ R, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0)


def test_the_namespace_comes_from_the_robot() -> None:
    assert namespace_of("sim", Ros2Config()) == "/sim"
    assert namespace_of("lab-gen3", Ros2Config()) == "/lab_gen3"
    assert namespace_of("9", Ros2Config(namespace="/arm")) == "/arm"
    with pytest.raises(ValueError, match="namespace"):
        namespace_of("9lab", Ros2Config())
    with pytest.raises(ValueError):
        Ros2Config(namespace="no/leading/slash")


# --- 2. what a plain Zenoh client receives -----------------------------------------------------------


def pipeline_messages() -> list[Any]:
    rng = np.random.default_rng(1)
    frame = TactileFrame(
        header=Header(stamp_ns=STAMP, seq=3, frame_id="gelsight"),
        rgb=rng.integers(0, 256, (24, 32, 3), dtype=np.uint8),
        depth_m=rng.uniform(0.018, 0.022, (24, 32)).astype(np.float32),
    )
    state = JointState(
        header=Header(stamp_ns=STAMP + 1, frame_id="base"),
        q=np.radians([0.0, 20.0, 180.0, -100.0, 0.0, -60.0, 90.0]),
        q_dot=np.array([0.01, -0.02, 0.0, 0.03, 0.0, 0.0, -0.01]),
    )
    twist = TwistCommand(
        header=Header(stamp_ns=STAMP + 2, frame_id="sensor"),
        twist=np.array([0.01, 0.0, 0.001, 0.0, 0.05, 0.2]),
    )
    x = np.array([80.0, 118.0, 0.0205, 240.0, 121.0, 0.0207, 0.0012, 0.05, 0.01, 0.0206])
    P = np.diag(np.arange(1.0, 11.0)) * 1e-6
    estimate = FeatureEstimate(
        header=Header(stamp_ns=STAMP + 3, frame_id="sensor"),
        initialized=True,
        x=x,
        P=P,
        curvature=12.5,
        missing_frames=2,
    )
    return [frame, state, twist, estimate]


def ros2_graph(robot: str, bus: BusConfig, base: str = "ros2.toml", **ros2: Any) -> GraphConfig:
    data = load_graph(CONFIG_DIR / base).model_dump(mode="json")
    data["robot"], data["bus"] = robot, bus.model_dump(mode="json")
    data["ros2"] = {**data.get("ros2", {}), "image_max_hz": None, "tf_max_hz": None, **ros2}
    if "ros2" not in data["nodes"]:
        data["nodes"].append("ros2")
    return GraphConfig.model_validate(data)


class Received:
    """Every sample under a key expression: its key, payload and attachment."""

    def __init__(self, session: zenoh.Session, key: str) -> None:
        self.samples: list[tuple[str, bytes, bytes | None]] = []
        self._lock = threading.Lock()
        self.subscriber = session.declare_subscriber(key, self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        attachment = None if sample.attachment is None else sample.attachment.to_bytes()
        with self._lock:
            self.samples.append((str(sample.key_expr), sample.payload.to_bytes(), attachment))

    def on(self, key: str) -> list[tuple[bytes, bytes | None]]:
        with self._lock:
            return [(p, a) for k, p, a in self.samples if k == key]


@pytest.mark.parametrize("distro", ["kilted", "jazzy"])
def test_what_a_plain_zenoh_subscriber_receives_decodes_to_the_pipelines_messages(
    distro: str, robot: str, bus: BusConfig, tool: zenoh.Session
) -> None:
    graph = ros2_graph(robot, bus, distro=distro, services=False)
    node = build(graph)
    types = ros_types(distro)
    namespace = namespace_of(robot, graph.ros2)
    table = topic_table(types, namespace)
    keys = {t: wire.data_key(0, topic.name, topic.ros_type, topic.type_hash) for t, topic in table.items()}
    assert sorted(access_keys(graph)["put"]) == sorted(keys.values())
    received = Received(tool, "0/**")
    node.start(time.time_ns())
    try:
        # Liveliness: the node's token and one per publisher, each parsing by rmw_zenoh's rules.
        def tokens() -> list[str]:
            return [
                str(r.ok.key_expr)
                for r in tool.liveliness().get(f"{wire.ADMIN_SPACE}/**", timeout=2.0)
                if r.ok
            ]

        assert wait_until(lambda: len(tokens()) >= 1 + len(TOPICS), 10.0)
        entities = [wire.parse_token(t) for t in tokens()]
        nodes = [e for e in entities if e.kind is wire.EntityKind.NODE]
        publishers = {e.topic.name: e for e in entities if e.kind is wire.EntityKind.PUBLISHER}
        assert [(e.namespace, e.node) for e in nodes] == [(namespace, "vbt")]
        assert {e.zid for e in entities} == {str(node.link.session.info.zid())}
        assert len({e.entity_id for e in entities}) == len(entities)
        for topic_id, topic in table.items():
            assert publishers[topic.name].topic == topic, topic_id
        assert publishers[f"{namespace}/tactile/image"].topic.ros_type == "sensor_msgs/msg/Image"
        assert "/tf" in publishers and "/diagnostics" in publishers
        # Wait for the router to route the subscriber to the publishers, then publish.
        frame, state, twist, estimate = messages = pipeline_messages()
        ports = ["frame", "joint_state", "twist", "estimate"]
        expected = {"image", "depth", "joint_states", "tf", "cmd_twist", "contour_features", "contact_pose"}
        assert wait_until(
            lambda: (node.on_input(ports[0], frame, time.time_ns()), bool(received.on(keys["image"])))[1],
            10.0,
        )
        for port, message in zip(ports[1:], messages[1:], strict=True):
            node.on_input(port, message, time.time_ns())
        assert wait_until(lambda: all(received.on(keys[t]) for t in expected), 10.0)

        def last(topic_id: str) -> tuple[Any, wire.Attachment]:
            payload, attachment = received.on(keys[topic_id])[-1]
            assert payload[:4] == wire.CDR_HEADER_LE
            assert attachment is not None
            parsed = wire.parse_attachment(attachment)
            assert parsed.gid == publishers[table[topic_id].name].gid()
            return types.deserialize(payload, table[topic_id].ros_type), parsed

        image, a = last("image")
        assert (image.height, image.width, image.encoding, image.step) == (24, 32, "rgb8", 96)
        assert image.header.frame_id == "gelsight"
        assert image.header.stamp.sec * 10**9 + image.header.stamp.nanosec == STAMP
        assert np.array_equal(np.asarray(image.data).reshape(24, 32, 3), frame.rgb)
        assert a.sequence == len(received.on(keys["image"]))  # numbered from 1
        depth, _ = last("depth")
        assert depth.encoding == "32FC1" and depth.is_bigendian == 0 and depth.step == 4 * 32
        assert np.array_equal(np.frombuffer(bytes(depth.data), "<f4").reshape(24, 32), frame.depth_m)
        js, _ = last("joint_states")
        assert list(js.name) == [f"joint_{i}" for i in range(1, 8)] and js.header.frame_id == "base"
        assert np.array_equal(js.position, state.q) and np.array_equal(js.velocity, state.q_dot)
        tf, _ = last("tf")
        frames = [(t.header.frame_id, t.child_frame_id) for t in tf.transforms]
        assert frames == [("base", "sensor"), ("sensor", "gelsight")]
        from shared.kinematics import Gen3Kinematics

        T = Gen3Kinematics().sensor_pose(state.q)
        tr = tf.transforms[0].transform.translation
        assert np.allclose([tr.x, tr.y, tr.z], T[:3, 3])
        cmd, _ = last("cmd_twist")
        got = [
            cmd.twist.linear.x,
            cmd.twist.linear.y,
            cmd.twist.linear.z,
            cmd.twist.angular.x,
            cmd.twist.angular.y,
            cmd.twist.angular.z,
        ]
        assert np.array_equal(got, twist.twist) and cmd.header.frame_id == "sensor"
        features, _ = last("contour_features")
        assert features.initialized and features.missing_frames == 2 and features.curvature == 12.5
        assert np.array_equal([features.r, features.beta, features.alpha, features.delta], estimate.x[6:])
        assert np.array_equal(np.asarray(features.covariance).reshape(4, 4), estimate.P[6:, 6:])
        pose, _ = last("contact_pose")
        position, _R = contact_frame(estimate.x[6:])
        assert np.allclose([pose.pose.position.x, pose.pose.position.y, pose.pose.position.z], position)
        # /diagnostics: from the health of the graph's services; none runs here, so all are stale.
        assert wait_until(lambda: bool(received.on(keys["diagnostics"])), 10.0)
        diagnostics, _ = last("diagnostics")
        stale = {s.name for s in diagnostics.status if s.level == 3}
        assert stale == {f"{robot}/{n}" for n in graph.nodes if n != "ros2"}
    finally:
        node.close()
        received.subscriber.undeclare()
    assert wait_until(lambda: not tokens(), 10.0), "the tokens outlived the link"


def test_an_estimate_before_contact_has_features_but_no_pose() -> None:
    c = Converter(ros_types("kilted"))
    nan = np.full(10, np.nan)
    pairs = c.convert(
        FeatureEstimate(header=Header(stamp_ns=1), initialized=False, x=nan, P=np.full((10, 10), np.nan))
    )
    assert [t for t, _ in pairs] == ["contour_features"] and not pairs[0][1].initialized


def test_diagnostics_name_every_service_by_its_state() -> None:
    c = Converter(ros_types("kilted"))
    h = [
        Health(
            header=Header(stamp_ns=1),
            service="bridge",
            pid=3,
            state=ServiceState.READY,
            uptime_s=2.0,
            rates_hz={"joint_state": 125.0},
        ),
        Health(
            header=Header(stamp_ns=1),
            service="controller",
            pid=4,
            state=ServiceState.DEGRADED,
            uptime_s=2.0,
            errors=["stopped"],
        ),
    ]
    array = c.diagnostics("sim", h, STAMP, ["sensor"])
    by_name = {s.name: s for s in array.status}
    assert {n: s.level for n, s in by_name.items()} == {"sim/bridge": 0, "sim/controller": 2, "sim/sensor": 3}
    assert {kv.key: kv.value for kv in by_name["sim/bridge"].values}["rate_hz/joint_state"] == "125.00"
    assert by_name["sim/controller"].message == "stopped"
    types = ros_types("kilted")
    again = types.deserialize(
        types.serialize(array, TOPICS["diagnostics"].ros_type), TOPICS["diagnostics"].ros_type
    )
    assert [s.name for s in again.status] == [s.name for s in array.status]


# --- 3. the operator's services -----------------------------------------------------------------------


def call_trigger(
    session: zenoh.Session, key: str, sequence: int, attachment: bool = True
) -> tuple[bool, Any]:
    """A plain Zenoh client's service call in rmw_zenoh's format: (ok, Trigger response or error text)."""
    types = ros_types("kilted")
    request = types.serialize(types.message(TRIGGER_REQUEST), TRIGGER_REQUEST)
    gid = bytes(range(100, 116))
    extra = {"attachment": wire.attachment(sequence, time.time_ns(), gid)} if attachment else {}
    for reply in session.get(key, payload=request, timeout=10.0, **extra):
        if reply.ok is None:
            return False, reply.err.payload.to_bytes().decode()
        parsed = wire.parse_attachment(reply.ok.attachment.to_bytes())
        assert (parsed.sequence, parsed.gid) == (sequence, gid)  # the request's, as rmw_zenoh answers
        return True, types.deserialize(reply.ok.payload.to_bytes(), TRIGGER_RESPONSE)
    raise AssertionError(f"no reply on {key}")


def test_a_plain_zenoh_client_calling_stop_stops_the_arm(
    robot: str, bus: BusConfig, tool: zenoh.Session
) -> None:
    graph = ros2_graph(robot, bus, base=FEATURE_GRAPH.name).with_changes(scenario="straight-edge")
    nodes = [build_node(n, graph) for n in graph.nodes]
    ros2_node = nodes[graph.nodes.index("ros2")]
    controller = nodes[graph.nodes.index("controller")]
    statuses: list[SafetyStatus] = []
    applied: list[AppliedTwist] = []

    def on_sample(sample: Any) -> None:
        if sample.key.endswith("/controller/safety"):
            statuses.append(decode(SafetyStatus, sample.payload))
        elif sample.key.endswith("/bridge/applied_twist"):
            applied.append(decode(AppliedTwist, sample.payload))

    subscribe_robot(tool, robot, on_sample)
    with running(nodes, robot, bus, graph.nodes, tool):
        assert wait_until(lambda: any(s.mode is SafetyMode.RUNNING for s in statuses), 60.0), "never running"
        keys = ros2_node.link.service_keys
        assert set(keys) == {"stop", "resume"}
        assert sorted(access_keys(graph)["queryable"]) == sorted(keys.values())
        assert f"vbt/{robot}/controller/stop" in access_keys(graph)["query"]
        tokens = [
            str(r.ok.key_expr) for r in tool.liveliness().get(f"{wire.ADMIN_SPACE}/**", timeout=2.0) if r.ok
        ]
        servers = [wire.parse_token(t) for t in tokens if "/SS/" in t]
        assert sorted(e.topic.name for e in servers) == [
            f"/{robot.replace('-', '_')}/resume",
            f"/{robot.replace('-', '_')}/stop",
        ]
        assert all(e.topic.type_hash == KNOWN_HASHES[TRIGGER] for e in servers)
        # A resume without rmw_zenoh's attachment is refused, and changes nothing.
        ok, text = call_trigger(tool, keys["resume"], 1, attachment=False)
        assert not ok and "attachment" in text
        before = len(statuses)
        ok, response = call_trigger(tool, keys["stop"], 2)
        assert ok and response.success, response
        bridge = nodes[graph.nodes.index("bridge")]
        assert bridge.latch.latched  # the arm stopped at once (a latch keeps its first reason)
        assert wait_until(lambda: len(statuses) > before + 5, 20.0)
        # Every status since the stop says STOPPED by the operator (a late estimate on a loaded
        # machine does not replace the reason while the operator's stop holds).
        assert wait_until(lambda: statuses[-1].reason is StopReason.OPERATOR, 10.0), statuses[-1]
        first = next(i for i, s in enumerate(statuses) if s.reason is StopReason.OPERATOR)
        assert first >= before
        assert all(s.mode is SafetyMode.STOPPED and s.reason is StopReason.OPERATOR for s in statuses[first:])
        n = len(applied)
        assert wait_until(lambda: len(applied) >= n + 10, 10.0)
        assert all(not np.any(a.twist) for a in applied[n + 2 :]), "the arm moved after the stop"
        assert any(a.reason is AppliedReason.STOPPED for a in applied), "the bridge never latched the stop"
        time.sleep(0.5)  # an automatic resume would undo an operator's stop by now
        assert statuses[-1].mode is SafetyMode.STOPPED
        ok, response = call_trigger(tool, keys["resume"], 3)
        # Resumed now, or blocked for the moment (a late estimate on a loaded machine): the
        # request stands, and this graph (resume = "auto") then resumes by itself.
        assert ok and (response.success or response.message.startswith("not resumed")), response
        # The operator's hold is lifted: running again, or stopped only by what holds now.
        assert wait_until(lambda: statuses[-1].reason is not StopReason.OPERATOR, 20.0), statuses[-1]
        assert controller.safety.resume_blocker(Verdict.OK, None) != OPERATOR_BLOCKER
    assert ros2_node.link.counts.requests == {"stop": 1, "resume": 2}
    assert ros2_node.link.counts.refused == {"stop": 0, "resume": 1}


def test_under_access_control_only_the_operator_sees_the_topics_and_calls_the_services(
    robot: str, tmp_path: Any
) -> None:
    from services.access import router_acl
    from shared.access import OPERATOR_USER, STATUS_USER, users
    from shared.bus import open_session
    from shared.credentials import write_credentials
    from tests.helpers import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    plain = BusConfig(connect=[endpoint], router_listen=[endpoint], connect_timeout_s=5.0)
    graph = ros2_graph(robot, plain, base=FEATURE_GRAPH.name).with_changes(scenario="straight-edge")
    credentials = write_credentials(tmp_path / "credentials", users(graph.nodes))
    data = graph.model_dump(mode="json")
    data["bus"] |= {"access_control": True, "credentials": str(credentials)}
    graph = GraphConfig.model_validate(data)
    bus = graph.bus
    keys = access_keys(graph)
    joint_states = next(k for k in keys["put"] if "/joint_states/" in k)
    with (
        open_session(bus, "router", acl=router_acl(graph)),
        open_session(bus, "tool", user=OPERATOR_USER) as operator,
        open_session(bus, "tool", user=STATUS_USER) as status,
    ):
        seen = {OPERATOR_USER: Received(operator, joint_states), STATUS_USER: Received(status, joint_states)}
        nodes = [build_node(n, graph) for n in graph.nodes]
        ros2_node = nodes[graph.nodes.index("ros2")]
        bridge = nodes[graph.nodes.index("bridge")]
        with running(nodes, robot, bus, graph.nodes, operator):
            # The ros2 service joined as itself, published, and its topics reach the operator.
            assert wait_until(lambda: len(seen[OPERATOR_USER].on(joint_states)) > 5, 60.0), "no joint states"
            tokens = [
                str(r.ok.key_expr)
                for r in operator.liveliness().get(f"{wire.ADMIN_SPACE}/0/**", timeout=2.0)
                if r.ok
            ]
            assert any("/SS/" in t for t in tokens), tokens  # its service servers
            stop_key = ros2_node.link.service_keys["stop"]
            # Anyone but the operator: its subscription and its call go nowhere.
            assert seen[STATUS_USER].on(joint_states) == []
            assert list(status.get(stop_key, timeout=1.0)) == []
            # (The bridge may have latched already, for a late twist on a loaded machine: what
            # tells the calls apart is whether the ros2 service took one.)
            assert ros2_node.link.counts.requests["stop"] == 0
            ok, response = call_trigger(operator, stop_key, 1)
            assert ok and response.success, response
            assert ros2_node.link.counts.requests["stop"] == 1 and bridge.latch.latched


def test_a_one_process_trial_refuses_the_ros2_service(robot: str) -> None:
    from services.tools.run import SimTrial

    graph = ros2_graph(robot, BusConfig(), base=FEATURE_GRAPH.name)
    with pytest.raises(ValueError, match="vbt up"):
        SimTrial(graph)


def test_the_speed_benchmark_prints_one_json_line(
    capsys: pytest.CaptureFixture[str], monkeypatch: Any
) -> None:
    import json
    import sys

    from tests.helpers import load_benchmark

    bench = load_benchmark("ros2_speed")
    monkeypatch.setattr(sys, "argv", ["ros2_speed.py", "--repeats", "10"])
    bench.main()
    (line,) = capsys.readouterr().out.splitlines()
    result = json.loads(line)
    assert set(result["streams"]) == {"frame", "joint_state", "twist", "estimate"}
    assert all(s["ros2_us"] > 0 and s["msgpack_us"] > 0 for s in result["streams"].values())


def test_an_operator_stop_holds_until_an_operator_resume() -> None:
    from shared.safety import SafetyConfig, SafetyMonitor

    monitor = SafetyMonitor(SafetyConfig(resume="auto"))
    monitor.update(0.0, Verdict.OK, 0.0)
    assert monitor.running
    monitor.operator_stop(1.0)
    assert (monitor.mode, monitor.reason) == (SafetyMode.STOPPED, StopReason.OPERATOR)
    # A good verdict with fresh contact resumes an automatic graph, but not an operator's stop.
    monitor.update(2.0, Verdict.OK, 2.0)
    monitor.update(2.1, StopReason.NO_ESTIMATE, 2.0)  # nor does another stop replace its reason
    assert (monitor.mode, monitor.reason) == (SafetyMode.STOPPED, StopReason.OPERATOR)
    assert monitor.resume_blocker(Verdict.OK, 2.0) == OPERATOR_BLOCKER
    monitor.request_resume(0.5)  # a request older than the stop lifts nothing
    assert monitor.resume_blocker(Verdict.OK, 2.0) == OPERATOR_BLOCKER
    monitor.request_resume(3.0)
    assert monitor.resume_blocker(Verdict.OK, 3.0) is None
    monitor.update(3.1, Verdict.OK, 3.1)
    assert monitor.running
    # With resume = "on_request" the operator's resume is the one it waits for, and enough.
    strict = SafetyMonitor(SafetyConfig(resume="on_request"))
    strict.update(0.0, Verdict.OK, 0.0)
    strict.operator_stop(1.0)
    strict.update(2.0, Verdict.OK, 2.0)
    assert not strict.running
    strict.request_resume(2.5)
    strict.update(2.6, Verdict.OK, 2.6)
    assert strict.running


def test_the_bridge_latches_an_operators_stop_and_publishes_it_on_its_next_tick(robot: str) -> None:
    graph = ros2_graph(robot, BusConfig(), base=FEATURE_GRAPH.name).with_changes(scenario="straight-edge")
    bridge = build_node("bridge", graph)
    t0 = 1_000_000_000
    bridge.start(t0)
    bridge.on_graph_ready(t0)
    answer = bridge.on_request("stop", t0 + 1000)
    # Latched (it keeps its first reason, here no controller bound), the wait for a resume restarted.
    assert answer["stopped"] and answer["latched"] and bridge.latch.since_ns == t0 + 1000
    emits = bridge.on_timer(t0 + 8_000_000)
    applied = [e.message for e in emits if e.stream == "applied_twist"]
    assert applied and applied[0].reason is AppliedReason.STOPPED and not applied[0].twist.any()
    later = bridge.on_timer(t0 + 16_000_000)  # published once
    assert not [e for e in later if e.stream == "applied_twist"]
