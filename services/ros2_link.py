"""The ros2 service's link to the ROS 2 graph: one Zenoh session that is, to rmw_zenoh, a ROS 2
context with one node (the ``ros2`` node's device, as the arm is the bridge's).

On :meth:`ZenohRos2Link.open` it joins the bus (the graph's router, as every service), declares
the node's liveliness token, one publisher and token per topic, and, unless switched off, the
``stop`` and ``resume`` services (std_srvs/srv/Trigger queryables and their tokens). Everything
follows :mod:`shared.ros2.wire`.

A request on a service is queued by Zenoh's thread and answered by the link's own worker thread,
which calls :func:`services.tools.operator.operator_request` (what `vbt resume` calls) on this
session, and replies with a Trigger response and an attachment carrying the request's sequence
number and the client's GID, as rmw_zenoh's server does. A resume request must be a well-formed
Trigger request with its attachment (else an error reply, nothing sent); a stop request stops
whatever its bytes, and says so if they were malformed (when in doubt, stop).

The same worker publishes ``/diagnostics`` every ``diagnostics_period_s`` (monotonic clock): one
status per service of the graph from its health answer, STALE for a service that gave none.
"""

from __future__ import annotations

import contextlib
import queue
import threading
import time
from collections.abc import Callable, Collection, Mapping
from dataclasses import dataclass, field
from typing import Any

import zenoh

from shared.access import ROS2_SERVICE
from shared.bus import STREAM_QOS, BusError, log, open_session, query_all_health
from shared.pipeline.config import BusConfig
from shared.pipeline.node import StreamKind
from shared.ros2 import wire
from shared.ros2.types import TRIGGER, TRIGGER_REQUEST, TRIGGER_RESPONSE, RosTypes

MAX_REQUEST_BYTES = 64  # a Trigger request is 5 bytes of CDR
MAX_PENDING_REQUESTS = 16  # beyond, answered "busy" at once
DEGRADED_WINDOW_S = 10.0  # a problem this recent reads DEGRADED in health
ROS_SERVICES = ("stop", "resume")
Operator = Callable[[zenoh.Session, str], Any]  # (session, "stop" | "resume") -> OperatorAnswer


@dataclass
class _Publication:
    topic: wire.Topic
    entity: wire.Entity
    publisher: Any = None
    token: Any = None
    gid: bytes = b""
    sequence: int = 0
    published: int = 0


@dataclass
class LinkCounts:
    requests: dict[str, int] = field(default_factory=lambda: dict.fromkeys(ROS_SERVICES, 0))
    refused: dict[str, int] = field(default_factory=lambda: dict.fromkeys(ROS_SERVICES, 0))
    diagnostics: int = 0


class ZenohRos2Link:
    """See the module docstring. ``topics``: topic id -> fully qualified :class:`wire.Topic`;
    ``kinds``: topic id -> the stream kind (priority, congestion) its publisher gets;
    ``operator``: what answers a stop or resume (None: no services)."""

    def __init__(
        self,
        bus: BusConfig,
        robot: str,
        types: RosTypes,
        *,
        domain_id: int,
        namespace: str,
        node_name: str,
        topics: Mapping[str, wire.Topic],
        kinds: Mapping[str, StreamKind],
        operator: Operator | None,
        graph_services: Collection[str] = (),
        diagnostics: Callable[[Mapping[str, Any], Collection[str], int], Any] | None = None,
        diagnostics_period_s: float = 1.0,
        request_timeout_s: float = 2.0,
    ) -> None:
        self.bus, self.robot, self.types = bus, robot, types
        self.domain_id = wire.check_domain(domain_id)
        self.namespace = wire.check_name(namespace, "a namespace") if namespace != "/" else "/"
        self.node_name = node_name
        self.topics = dict(topics)
        self.kinds = dict(kinds)
        self.operator = operator
        self.graph_services = tuple(graph_services)
        self.make_diagnostics = diagnostics
        self.diagnostics_period_s = diagnostics_period_s
        self.request_timeout_s = request_timeout_s
        self.counts = LinkCounts()
        self.errors: list[str] = []
        self._last_error_t: float | None = None
        self.session: zenoh.Session | None = None
        self.zid = ""
        self._stack = contextlib.ExitStack()
        self._publications: dict[str, _Publication] = {}
        self._declared: list[Any] = []  # tokens and queryables, undeclared on close
        self._requests: queue.Queue[tuple[str, str, zenoh.Query]] = queue.Queue(MAX_PENDING_REQUESTS)
        self._stop = threading.Event()
        self._worker: threading.Thread | None = None
        self.service_keys: dict[str, str] = {}
        self._service_gids: dict[str, bytes] = {}

    # --- what the node calls --------------------------------------------------------------------

    def open(self) -> None:
        self.session = self._stack.enter_context(open_session(self.bus, "service", user=ROS2_SERVICE))
        self.zid = str(self.session.info.zid())
        node = self._entity(0, wire.EntityKind.NODE, None)
        self._declared.append(self.session.liveliness().declare_token(node.token()))
        entity_id = 0
        for topic_id, topic in self.topics.items():
            entity_id += 1
            pub = _Publication(topic, self._entity(entity_id, wire.EntityKind.PUBLISHER, topic))
            priority, congestion = STREAM_QOS[self.kinds.get(topic_id, StreamKind.STATE)]
            key = wire.data_key(self.domain_id, topic.name, topic.ros_type, topic.type_hash)
            pub.publisher = self.session.declare_publisher(
                key, priority=priority, congestion_control=congestion
            )
            pub.token = self.session.liveliness().declare_token(pub.entity.token())
            pub.gid = pub.entity.gid()
            self._publications[topic_id] = pub
        if self.operator is not None:
            service_hash = self.types.type_hash(TRIGGER)
            for name in ROS_SERVICES:
                entity_id += 1
                full = wire.resolve(name, self.namespace)
                topic = wire.Topic(full, TRIGGER, service_hash)
                entity = self._entity(entity_id, wire.EntityKind.SERVICE, topic)
                key = wire.data_key(self.domain_id, full, TRIGGER, service_hash)
                self.service_keys[name] = key
                self._service_gids[name] = entity.gid()
                self._declared.append(
                    self.session.declare_queryable(key, lambda q, n=name, k=key: self._on_query(n, k, q))
                )
                self._declared.append(self.session.liveliness().declare_token(entity.token()))
        if self.operator is not None or self.make_diagnostics is not None:
            self._worker = threading.Thread(target=self._work, name="ros2-link", daemon=True)
            self._worker.start()

    def publish(self, topic_id: str, payload: bytes, now_ns: int) -> None:
        """Put one CDR message on a topic, with its attachment (from one thread: the node's)."""
        pub = self._publications[topic_id]
        pub.sequence += 1  # rmw_zenoh numbers each publisher's messages from 1
        pub.publisher.put(payload, attachment=wire.attachment(pub.sequence, now_ns, pub.gid))
        pub.published += 1

    def tokens(self) -> list[str]:
        """Every liveliness token this link declared (the node's first)."""
        out = [self._entity(0, wire.EntityKind.NODE, None).token()]
        out += [p.entity.token() for p in self._publications.values()]
        return out

    def published(self) -> dict[str, int]:
        return {topic_id: p.published for topic_id, p in self._publications.items()}

    def close(self) -> None:
        self._stop.set()
        if self._worker is not None:
            self._worker.join(timeout=self.request_timeout_s + 1.0)
        while True:  # queries left waiting get an answer rather than their caller's timeout
            try:
                _, _key, query = self._requests.get_nowait()
            except queue.Empty:
                break
            self._reply_error(query, "the ros2 service is stopping")
        for item in [*self._declared, *(p.token for p in self._publications.values())]:
            with contextlib.suppress(Exception):
                item.undeclare()
        for p in self._publications.values():
            with contextlib.suppress(Exception):
                p.publisher.undeclare()
        self._declared.clear()
        self._publications.clear()
        self._stack.close()
        self.session = None

    # --- inside --------------------------------------------------------------------------------

    def _entity(self, entity_id: int, kind: wire.EntityKind, topic: wire.Topic | None) -> wire.Entity:
        return wire.Entity(
            domain_id=self.domain_id,
            zid=self.zid,
            node_id=0,
            entity_id=entity_id,
            kind=kind,
            namespace=self.namespace,
            node=self.node_name,
            topic=topic,
        )

    def _on_query(self, name: str, key: str, query: zenoh.Query) -> None:
        """Zenoh's thread: queue the request for the worker (or refuse it at once when busy)."""
        try:
            self._requests.put_nowait((name, key, query))
        except queue.Full:
            self.counts.refused[name] += 1
            self._reply_error(query, "busy: too many requests waiting")

    def _work(self) -> None:
        next_diagnostics = time.monotonic()
        while not self._stop.is_set():
            wait = max(0.0, next_diagnostics - time.monotonic()) if self.make_diagnostics else 0.5
            try:
                name, key, query = self._requests.get(timeout=min(wait, 0.5))
            except queue.Empty:
                if self.make_diagnostics is not None and time.monotonic() >= next_diagnostics:
                    next_diagnostics = time.monotonic() + self.diagnostics_period_s
                    self._diagnostics()
                continue
            self._serve(name, key, query)

    def _diagnostics(self) -> None:
        assert self.session is not None and self.make_diagnostics is not None
        try:
            healths = query_all_health(
                self.session, self.robot, timeout_s=min(0.5, self.diagnostics_period_s)
            )
            silent = [s for s in self.graph_services if s not in healths]
            message = self.make_diagnostics(healths, silent, time.time_ns())
            self.publish(
                "diagnostics",
                self.types.serialize(message, self.topics["diagnostics"].ros_type),
                time.time_ns(),
            )
            self.counts.diagnostics += 1
        except Exception as error:  # a failed round is reported; the next one tries again
            self._error(f"diagnostics: {type(error).__name__}: {error}")

    def _serve(self, name: str, key: str, query: zenoh.Query) -> None:
        self.counts.requests[name] += 1
        problem = None
        request_attachment: wire.Attachment | None = None
        try:
            raw = query.attachment
            request_attachment = wire.parse_attachment(b"" if raw is None else raw.to_bytes())
            payload = b"" if query.payload is None else query.payload.to_bytes()
            if len(payload) > MAX_REQUEST_BYTES:
                raise ValueError(f"a Trigger request of {len(payload)} bytes (at most {MAX_REQUEST_BYTES})")
            self.types.deserialize(payload, TRIGGER_REQUEST)
        except ValueError as error:
            problem = str(error)
        if problem is not None and name != "stop":
            self.counts.refused[name] += 1
            self._error(f"{name}: refused a malformed request: {problem}")
            self._reply_error(query, f"not a std_srvs/srv/Trigger request in rmw_zenoh's format: {problem}")
            return
        assert self.operator is not None and self.session is not None
        try:
            result = self.operator(self.session, name)
            success, message = bool(result.success), str(result.message)
        except (TimeoutError, BusError) as error:
            success, message = False, f"{name} failed: {error}"
        except Exception as error:  # never end the worker: the next request is answered too
            success, message = False, f"{name} failed: {type(error).__name__}: {error}"
        if problem is not None:
            message = f"{message} (the request was malformed: {problem})"
        log(f"ros2: {name} requested over ROS 2: {message}")
        response = self.types.message(TRIGGER_RESPONSE, success=success, message=message)
        sequence = request_attachment.sequence if request_attachment is not None else 0
        gid = request_attachment.gid if request_attachment is not None else self._service_gids[name]
        try:
            query.reply(
                key,
                self.types.serialize(response, TRIGGER_RESPONSE),
                attachment=wire.attachment(sequence, time.time_ns(), gid),
            )
        except Exception as error:
            self._error(f"{name}: reply failed: {type(error).__name__}: {error}")
        finally:
            with contextlib.suppress(Exception):
                query.drop()

    def _reply_error(self, query: zenoh.Query, text: str) -> None:
        try:
            query.reply_err(text.encode())
        except Exception as error:
            self._error(f"error reply failed: {type(error).__name__}: {error}")
        finally:
            with contextlib.suppress(Exception):
                query.drop()

    def _error(self, text: str) -> None:
        self.errors = [*self.errors[-7:], text[:300]]
        self._last_error_t = time.monotonic()

    def troubled(self, window_s: float = DEGRADED_WINDOW_S) -> bool:
        """Whether something went wrong in the last ``window_s`` (a refused request, a failed
        diagnostics round or reply): the node's health reads DEGRADED for that long."""
        return self._last_error_t is not None and time.monotonic() - self._last_error_t < window_s
