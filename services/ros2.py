"""ros2: the pipeline's streams as ROS 2 topics, and the operator's stop and resume as ROS 2
services, in rmw_zenoh's wire format, with no ROS installed.

Off by default; ``config/ros2.toml`` is the simulation graph with it on. A ROS 2 machine (Kilted,
or Jazzy with ``distro = "jazzy"``) running rmw_zenoh whose router connects to ours sees a node
``/<namespace>/vbt`` (the namespace is the robot's name, '-' read as '_') publishing the topics of
:data:`shared.ros2.convert.TOPICS` and serving ``stop`` and ``resume`` (std_srvs/srv/Trigger): see
docs/ros2.md. Nothing is ever taken from ROS but those two requests, which go through the same
function as `vbt resume` (:func:`services.tools.operator.operator_request`).

Inputs (all optional: a graph without a sensor has no images): ``frame`` (TactileFrame,
sensor/frame, newest only), ``joint_state`` (JointState, bridge/joint_state), ``twist``
(TwistCommand, controller/twist), ``estimate`` (FeatureEstimate, estimator/estimate). No outputs:
its device is the link (:class:`services.ros2_link.ZenohRos2Link`), which publishes.

A message that cannot be converted is counted and reported in health, never raised out of a
handler; ``image_max_hz`` and ``tf_max_hz`` thin the two heavy or frequent topics.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any, ClassVar, Literal, Protocol

from pydantic import Field, field_validator

from services.ros2_link import ZenohRos2Link
from services.tools.operator import OPERATOR_REQUESTS, STOP_ORDER, operator_request
from shared.bus import request_key, robot_pattern
from shared.messages import FeatureEstimate, JointState, Message, ServiceState, TactileFrame, TwistCommand
from shared.pipeline.config import NodeConfig
from shared.pipeline.node import NS, Emits, Input, Node, StreamKind
from shared.pipeline.zenoh_executor import run_node
from shared.ros2 import wire
from shared.ros2.convert import TOPICS, Converter
from shared.ros2.types import TRIGGER, RosTypes, ros_types

if TYPE_CHECKING:
    from services.graph import GraphConfig

NODE_NAME = "vbt"
HEAVY_TOPICS = ("image", "depth")  # published as frames: dropped rather than queued


class Ros2Config(NodeConfig):
    distro: Literal["kilted", "jazzy"] = "kilted"
    domain_id: int = Field(0, ge=0, le=wire.MAX_DOMAIN_ID)  # ROS_DOMAIN_ID
    namespace: str | None = None  # "/<robot>" ('-' as '_') when not given
    image_max_hz: float | None = Field(None, gt=0.0)  # tactile/image and depth at most this often
    tf_max_hz: float | None = Field(50.0, gt=0.0)  # /tf at most this often (None: every joint state)
    diagnostics_period_s: float = Field(1.0, ge=0.1, le=60.0)
    services: bool = True  # serve stop and resume
    request_timeout_s: float = Field(2.0, gt=0.0, le=30.0)  # waiting for the controller's answer

    @field_validator("namespace")
    @classmethod
    def _namespace(cls, value: str | None) -> str | None:
        if value is None or value == "/":  # "/": the root namespace
            return value
        return wire.check_name(value, "ros2.namespace")


def namespace_of(robot: str, config: Ros2Config) -> str:
    """The ROS namespace: the configured one, else ``/<robot>`` with '-' as '_' (ROS names have
    no '-'), ValueError for a robot name that makes no ROS name (one starting with a digit)."""
    if config.namespace is not None:
        return config.namespace
    return wire.check_name(
        "/" + robot.replace("-", "_"), f"the namespace from robot {robot!r} (set ros2.namespace)"
    )


class Link(Protocol):
    """What the node needs of its link (services/ros2_link.py has the Zenoh one)."""

    def open(self) -> None: ...
    def publish(self, topic_id: str, payload: bytes, now_ns: int) -> None: ...
    def published(self) -> dict[str, int]: ...
    def close(self) -> None: ...


def topic_table(types: RosTypes, namespace: str) -> dict[str, wire.Topic]:
    """Every topic id of TOPICS as a fully qualified :class:`wire.Topic` with its type hash."""
    return {
        topic_id: wire.Topic(
            wire.resolve(spec.name, namespace), spec.ros_type, types.type_hash(spec.ros_type)
        )
        for topic_id, spec in TOPICS.items()
    }


class Ros2Node(Node):
    service = "ros2"
    inputs: ClassVar[Mapping[str, Input]] = {
        "frame": Input(TactileFrame, "sensor/frame", queue=2, newest_only=True, required=False),
        "joint_state": Input(JointState, "bridge/joint_state", queue=16, required=False),
        "twist": Input(TwistCommand, "controller/twist", queue=16, required=False),
        "estimate": Input(FeatureEstimate, "estimator/estimate", queue=16, required=False),
    }

    def __init__(self, config: Ros2Config, types: RosTypes, link: Link) -> None:
        super().__init__(None, config.inputs)
        self.config = config
        self.types = types
        self.link = link
        tf_period = 0 if config.tf_max_hz is None else round(NS / config.tf_max_hz)
        self.converter = Converter(types, tf_min_period_ns=tf_period)
        self._image_period_ns = 0 if config.image_max_hz is None else round(NS / config.image_max_hz)
        self._image_last_ns: int | None = None
        self.unconvertible = 0
        self.thinned = 0

    def on_start(self, now_ns: int) -> Emits:
        self.link.open()
        return []

    def on_input(self, port: str, message: Message, now_ns: int) -> Emits:
        if isinstance(message, TactileFrame) and self._thin_image(message.header.stamp_ns):
            self.thinned += 1
            return []
        try:
            pairs = self.converter.convert(message)
            payloads = [(topic, self.types.serialize(msg, TOPICS[topic].ros_type)) for topic, msg in pairs]
        except Exception as error:  # rosbags' errors are of many types; one bad message is no crash
            self.unconvertible += 1
            self.report_error(f"{port}: not converted to ROS 2: {type(error).__name__}: {error}")
            return []
        for topic, payload in payloads:
            self.link.publish(topic, payload, now_ns)
        return []

    def _thin_image(self, stamp_ns: int) -> bool:
        last = self._image_last_ns
        if last is not None and 0 <= stamp_ns - last < self._image_period_ns:
            return True
        self._image_last_ns = stamp_ns
        return False

    def close(self) -> None:
        self.link.close()

    def health_state(self) -> ServiceState:
        # A message that could not be converted is a handler's fault, in health's errors and
        # counted; the link's recent trouble (a refused request, a failed reply) reads DEGRADED.
        troubled = getattr(self.link, "troubled", None)
        return ServiceState.DEGRADED if troubled is not None and troubled() else ServiceState.READY

    @property
    def errors(self) -> list[str]:
        return [*super().errors, *getattr(self.link, "errors", [])][-self.MAX_ERRORS :]

    def health_details(self) -> dict[str, float | int | str | bool | None]:
        details: dict[str, Any] = {
            "distro": self.config.distro,
            "domain_id": self.config.domain_id,
            "unconvertible": self.unconvertible,
            "thinned_images": self.thinned,
        }
        details.update({f"published/{k}": v for k, v in self.link.published().items()})
        counts = getattr(self.link, "counts", None)
        if counts is not None:
            details.update({f"requests/{k}": v for k, v in counts.requests.items()})
            details.update({f"refused/{k}": v for k, v in counts.refused.items()})
            details["diagnostics"] = counts.diagnostics
        return details


def access_keys(graph: GraphConfig) -> dict[str, list[str]]:
    """The key expressions the ros2 service uses, by what it does with them, for a router's access
    control: ``put`` (its topics), ``liveliness`` (its tokens), ``queryable`` (the stop and resume
    services, which an operator's ROS 2 machine queries) and ``query`` (what it asks the graph:
    the bridge's and the controller's stop and resume, every service's health)."""
    config = graph.ros2
    types = ros_types(config.distro)
    namespace = namespace_of(graph.robot, config)
    d = config.domain_id
    topics = topic_table(types, namespace)
    service_hash = types.type_hash(TRIGGER)
    return {
        "put": [wire.data_key(d, t.name, t.ros_type, t.type_hash) for t in topics.values()],
        "liveliness": [f"{wire.ADMIN_SPACE}/{d}/**"],
        "queryable": (
            [wire.data_key(d, wire.resolve(n, namespace), TRIGGER, service_hash) for n in OPERATOR_REQUESTS]
            if config.services
            else []
        ),
        "query": [
            *(request_key(graph.robot, service, n) for service in STOP_ORDER for n in OPERATOR_REQUESTS),
            robot_pattern(graph.robot, "*/health"),
        ],
    }


def build(graph: GraphConfig) -> Ros2Node:
    """The ros2 service of a graph, with its Zenoh link on the graph's bus."""

    config = graph.ros2
    types = ros_types(config.distro)
    namespace = namespace_of(graph.robot, config)
    converter = Converter(types)

    def operator(session: Any, name: str) -> Any:
        return operator_request(session, graph.robot, name, config.request_timeout_s)

    def diagnostics(healths: Mapping[str, Any], silent: Any, stamp_ns: int) -> Any:
        return converter.diagnostics(graph.robot, healths.values(), stamp_ns, silent)

    link = ZenohRos2Link(
        graph.bus,
        graph.robot,
        types,
        domain_id=config.domain_id,
        namespace=namespace,
        node_name=NODE_NAME,
        topics=topic_table(types, namespace),
        kinds={t: StreamKind.FRAME for t in HEAVY_TOPICS},
        operator=operator if config.services else None,
        graph_services=[n for n in graph.nodes if n != "ros2"],
        diagnostics=diagnostics,
        diagnostics_period_s=config.diagnostics_period_s,
        request_timeout_s=config.request_timeout_s,
    )
    return Ros2Node(config, types, link)


def main(graph: GraphConfig) -> None:
    run_node(build(graph), graph.robot, graph.bus, graph.nodes)
