"""Configuration pieces every graph shares: a node's section and the bus connection.

A service's section in the graph file is a :class:`NodeConfig` subclass (its parameters, its rate
and, optionally, where its input ports read from). :class:`BusConfig` says how a service reaches
the others over Zenoh: as a client of a router (the default; what compose and `vbt up` use) or as
a peer.
"""

from __future__ import annotations

import math
import re
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from shared.pipeline.node import check_source
from shared.pipeline.priority import SchedPolicy

ROBOT_NAME = re.compile(r"[a-z0-9][a-z0-9_-]{0,62}")
ENDPOINT = re.compile(r"(tcp|udp|tls|quic|unixsock-stream)/.+")


class Strict(BaseModel):
    """A config model: unknown keys are errors (a misspelt key never goes unnoticed)."""

    model_config = ConfigDict(extra="forbid", frozen=True)


class NodeConfig(Strict):
    """What every node's section may hold besides its own parameters."""

    rate_hz: float | None = Field(None, gt=0.0, le=10_000.0)
    # The process's CPU priority over Zenoh (shared/pipeline/priority.py): the control path
    # (bridge, estimator, controller) at nice 0, perception at 5, the logger and the referee at
    # 10 in the shipped graphs, so that on a small machine nothing delays the control path.
    # Below 0, or sched "fifo"/"rr" (the real-time classes, at rt_priority), needs CAP_SYS_NICE
    # or `ulimit -r`: refused, the service logs it and runs at nice instead.
    nice: int = Field(0, ge=-20, le=19)
    sched: SchedPolicy = "other"
    rt_priority: int = Field(10, ge=1, le=99)
    # port -> "service/stream": rewires an input (the defaults are the node's own).
    inputs: dict[str, str] = Field(default_factory=dict)

    @field_validator("inputs")
    @classmethod
    def _sources(cls, value: dict[str, str]) -> dict[str, str]:
        for source in value.values():
            check_source(source)
        return value


def _endpoints(value: list[str]) -> list[str]:
    for endpoint in value:
        if not ENDPOINT.fullmatch(endpoint):
            raise ValueError(f"a Zenoh endpoint looks like 'tcp/127.0.0.1:7447', got {endpoint!r}")
    return value


class TlsConfig(Strict):
    """Certificates for mTLS, PEM files; ``{user}`` in a path is the session's user (a service's
    name, an operator tool's user, or ``router``)."""

    root_ca_certificate: str
    certificate: str = "{user}.pem"
    private_key: str = "{user}.key"


class BusConfig(Strict):
    """How a service joins the bus.

    ``mode = "client"``: connect to the router at ``connect`` (retrying for up to
    ``connect_timeout_s``, forever if negative), no multicast. ``mode = "peer"``: listen on
    ``listen`` and connect to ``connect`` directly (several services on one host, no router).
    ``router_listen`` is what `vbt router` listens on.
    """

    mode: Literal["client", "peer"] = "client"
    connect: list[str] = Field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    listen: list[str] = Field(default_factory=list)
    router_listen: list[str] = Field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    connect_timeout_s: float = 30.0
    # Access control (shared.access): the router loads a default-deny config made from the graph
    # and every session authenticates. Every shipped graph turns it on.
    access_control: bool = False
    # The credentials file (shared.credentials; VBT_CREDENTIALS wins). Empty under `vbt up`: it
    # makes one per run.
    credentials: str = ""
    # mTLS instead of passwords: each session shows its user's certificate (the subject's name is
    # its common name).
    tls: TlsConfig | None = None

    @model_validator(mode="after")
    def _secure(self) -> BusConfig:
        if self.access_control and self.mode != "client":
            raise ValueError("access_control needs mode = 'client': a peer would bypass the router's rules")
        if self.tls is not None:
            plain = [e for e in (*self.connect, *self.router_listen) if not e.startswith("tls/")]
            if plain:
                raise ValueError(f"with [bus.tls] every endpoint is tls/..., got {plain}")
        return self

    @field_validator("connect", "listen", "router_listen")
    @classmethod
    def _check_endpoints(cls, value: list[str]) -> list[str]:
        return _endpoints(value)

    @field_validator("connect_timeout_s")
    @classmethod
    def _timeout(cls, value: float) -> float:
        if not math.isfinite(value):
            raise ValueError("connect_timeout_s must be finite (negative: wait forever)")
        return value


def with_port(bus: BusConfig, port: int) -> BusConfig:
    """``bus`` with every endpoint's port (where it connects, listens, and the router listens)
    replaced by ``port``: one setting for the router's port (`vbt up --port`, `vbt status --port`)."""
    if not 1 <= port <= 65535:
        raise ValueError(f"--port: a port is 1 to 65535, got {port}")

    def moved(endpoints: list[str]) -> list[str]:
        return [re.sub(r":\d+(?=$|[?#])", f":{port}", e, count=1) for e in endpoints]

    data = bus.model_dump()
    for name in ("connect", "listen", "router_listen"):
        data[name] = moved(data[name])
    return BusConfig.model_validate(data)


def check_robot_name(name: str) -> str:
    if not ROBOT_NAME.fullmatch(name):
        raise ValueError(
            f"a robot name is lower-case letters, digits, '-', '_' (a key segment), got {name!r}"
        )
    return name
