"""Zenoh access control for a graph: who may put, subscribe, query and answer on which keys.

The router enforces it (rules act only on the router, so every service is a client of it). The
default is deny; each subject is one user, a service of the graph or an operator tool, and is
allowed exactly:

- a service: to put on and answer queries under its own keys ``vbt/<robot>/<service>/**`` (its
  streams, its log lines, its health and request queryables), to declare its liveliness tokens
  ``vbt/<robot>/alive/<service>[/**]`` and watch the others' tokens, and to subscribe to (and be sent)
  what the graph wires to it; a recorder (the logger) is sent every key of the robot;
- ``supervisor`` (`vbt up`): the streams it watches, every service's health, the referee's
  metrics request, its own health queryable;
- ``status`` (`vbt status`, compose's healthchecks): every health queryable and token, read only;
- ``operator`` (`vbt resume`): what ``status`` may, and the ``resume`` requests: the only user
  that may ask the arm to move again after a stop;
- ``replay`` (`vbt replay`): put on the robot's keys but never the command keys (twist, safety,
  resume), whatever its options.

A graph with the ``ros2`` service (:class:`Ros2Keys`) adds ROS 2's keys: the service puts its
topics, declares its tokens in rmw_zenoh's liveliness space and answers its stop and resume
services, which it forwards to the graph as the operator does; only ``operator`` may call those
services (a ROS 2 machine's router authenticates as it), and it may see the topics and join the
ROS 2 graph's liveliness space.

A subject is named by username (password authentication, :mod:`shared.credentials`) or, on a
network with mTLS, by its certificate's common name (the same names). Pure: the config is a dict
for the router's ``access_control`` key.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

SUPERVISOR_USER = "supervisor"
STATUS_USER = "status"
OPERATOR_USER = "operator"
REPLAY_USER = "replay"
TOOL_USERS = (SUPERVISOR_USER, STATUS_USER, OPERATOR_USER, REPLAY_USER)

# The keys that move the arm or release a stop: only the controller puts the first two, only the
# operator asks the third.
COMMAND_STREAMS = ("controller/twist", "controller/safety")
RESUME_REQUEST = "resume"
STOP_REQUEST = "stop"  # an operator's stop: the safe direction, asked by the same user

# What the supervisor subscribes to and asks (services.supervisor.WATCHED and its report request).
SUPERVISOR_STREAMS = ("controller/twist", "controller/safety", "referee/status", "referee/report")
SUPERVISOR_REQUESTS = ("referee/metrics",)
REFEREE_REPORT = "referee/report"

SubjectKind = Literal["usernames", "cert_common_names"]
ROS2_SERVICE = "ros2"


@dataclass(frozen=True)
class Ros2Keys:
    """The ROS 2 keys of a graph's ros2 service (``services.ros2.access_keys``): its topics'
    data keys, its services' keys, rmw_zenoh's liveliness space of its domain, and the graph's
    request keys it asks (the operator's stop and resume, every health)."""

    topics: tuple[str, ...]
    services: tuple[str, ...]
    liveliness: tuple[str, ...]
    asks: tuple[str, ...]


@dataclass(frozen=True)
class ServiceWiring:
    """What one service of a graph reads: its inputs' sources ("service/stream") and, for a
    recorder, every key of the robot."""

    sources: tuple[str, ...] = ()
    records_all: bool = False


@dataclass
class Grants:
    """One subject's allowed keys, by what it does with them."""

    put: set[str] = field(default_factory=set)  # it publishes (ingress put)
    receive: set[str] = field(default_factory=set)  # it subscribes and is sent (egress put)
    answer: set[str] = field(default_factory=set)  # it declares queryables and replies
    ask: set[str] = field(default_factory=set)  # it queries and is sent the replies
    token: set[str] = field(default_factory=set)  # its own liveliness tokens
    watch: set[str] = field(default_factory=set)  # others' tokens it watches, beyond the robot's
    deny_put: set[str] = field(default_factory=set)  # never, whatever else allows it


def _prefix(robot: str) -> str:
    return f"vbt/{robot}"


def grants_for(
    robot: str, wiring: Mapping[str, ServiceWiring], ros2: Ros2Keys | None = None
) -> dict[str, Grants]:
    """Every subject's grants for a graph of ``wiring`` (service -> what it reads), with the ros2
    service's keys where the graph has it."""
    p = _prefix(robot)
    grants: dict[str, Grants] = {}
    for service, wired in wiring.items():
        g = Grants(put={f"{p}/{service}/**"}, answer={f"{p}/{service}/**"})
        # Its readiness token and the one naming its session (``.../alive/<service>/<zid>/<epoch>``).
        g.token = {f"{p}/alive/{service}", f"{p}/alive/{service}/**"}
        g.receive |= {f"{p}/{source}" for source in wired.sources}
        # Every service may hear the referee's report: with end_with_referee it ends the run
        # (services/run_end.py); only the referee may put it.
        g.receive.add(f"{p}/{REFEREE_REPORT}")
        if wired.records_all:
            g.receive.add(f"{p}/**")
        grants[service] = g
    grants[SUPERVISOR_USER] = Grants(
        receive={f"{p}/{s}" for s in SUPERVISOR_STREAMS},
        answer={f"{p}/{SUPERVISOR_USER}/**"},
        ask={f"{p}/*/health", *(f"{p}/{r}" for r in SUPERVISOR_REQUESTS)},
    )
    grants[STATUS_USER] = Grants(ask={f"{p}/*/health"})
    # ... and the operator's stop (services/tools/operator.py: the bridge's and the controller's).
    grants[OPERATOR_USER] = Grants(ask={f"{p}/*/health", f"{p}/*/{RESUME_REQUEST}", f"{p}/*/{STOP_REQUEST}"})
    grants[REPLAY_USER] = Grants(
        put={f"{p}/**"},
        deny_put={*(f"{p}/{s}" for s in COMMAND_STREAMS), f"{p}/*/{RESUME_REQUEST}"},
    )
    if ros2 is not None and ROS2_SERVICE in grants:
        add_ros2(grants, ros2)
    return grants


def add_ros2(grants: dict[str, Grants], keys: Ros2Keys) -> None:
    """The ros2 service speaks ROS 2 on its own keys and asks the graph what an operator asks: it
    is the operator's proxy, so only the operator may call its services."""
    service = grants[ROS2_SERVICE]
    service.put |= set(keys.topics)
    service.answer |= set(keys.services)
    service.ask |= set(keys.asks)
    service.token |= set(keys.liveliness)
    service.watch |= set(keys.liveliness)
    operator = grants[OPERATOR_USER]
    operator.receive |= set(keys.topics)
    operator.ask |= set(keys.services)
    # A ROS 2 node announces itself and its endpoints, and discovers the graph, by tokens.
    operator.token |= set(keys.liveliness)
    operator.watch |= set(keys.liveliness)


def _rule(
    rule_id: str, permission: str, flows: Sequence[str], messages: Sequence[str], keys: set[str]
) -> dict:
    return {
        "id": rule_id,
        "permission": permission,
        "flows": list(flows),
        "messages": list(messages),
        "key_exprs": sorted(keys),
    }


def acl_config(
    robot: str,
    wiring: Mapping[str, ServiceWiring],
    subject_kind: SubjectKind = "usernames",
    ros2: Ros2Keys | None = None,
) -> dict[str, Any]:
    """The router's ``access_control`` config for the graph: default deny, one subject per user
    (named by ``subject_kind``), one policy each; ``ros2``: the ros2 service's keys."""
    alive = {f"{_prefix(robot)}/alive/**"}
    # Declarations carry no data: everyone is told of the robot's subscribers and queryables.
    interest = {f"{_prefix(robot)}/**", *(() if ros2 is None else (*ros2.topics, *ros2.services))}
    health_all = f"{_prefix(robot)}/*/health"
    rules: list[dict] = []
    subjects: list[dict] = []
    policies: list[dict] = []
    for user, g in grants_for(robot, wiring, ros2).items():
        ids: list[str] = []

        def add(
            name: str,
            flows: Sequence[str],
            messages: Sequence[str],
            keys: set[str],
            permission: str = "allow",
            user: str = user,
            ids: list[str] = ids,
        ) -> None:
            if keys:
                rule_id = f"{user}-{name}"
                rules.append(_rule(rule_id, permission, flows, messages, keys))
                ids.append(rule_id)

        # ingress: what the subject sends the router; egress: what the router sends it.
        add("put", ["ingress"], ["put", "delete"], g.put)
        add("subscribe", ["ingress"], ["declare_subscriber"], g.receive)
        add("receive", ["egress"], ["put", "delete"], g.receive)
        # A queryable is declared and answers (ingress) and is sent queries (egress), also the
        # wildcard health queries of the tools (``vbt/<robot>/*/health``).
        add("answer", ["ingress"], ["declare_queryable", "reply"], g.answer)
        add("queried", ["egress"], ["query"], g.answer | ({health_all} if g.answer else set()))
        add("ask", ["ingress"], ["query"], g.ask)
        add("replies", ["egress"], ["reply"], g.ask)
        add("token", ["ingress"], ["liveliness_token"], g.token)
        # Everyone may watch the robot's liveliness tokens (who is up: no data, no command).
        add("watch", ["ingress"], ["declare_liveliness_subscriber", "liveliness_query"], alive | g.watch)
        add("alive", ["egress"], ["liveliness_token", "reply"], alive | g.watch)
        # Publishers send only where the router has told them of a matching subscriber (and
        # queriers of a queryable): those declarations go out to everyone; they carry no data.
        add("interest", ["egress"], ["declare_subscriber", "declare_queryable"], interest)
        add("deny-put", ["ingress", "egress"], ["put", "delete"], g.deny_put, permission="deny")
        subjects.append({"id": user, subject_kind: [user]})
        policies.append({"id": user, "subjects": [user], "rules": ids})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def users(services: Sequence[str]) -> list[str]:
    """Every user a graph of ``services`` needs credentials for."""
    return [*services, *TOOL_USERS]
