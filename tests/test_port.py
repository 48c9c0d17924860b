"""One setting for the router's port: `vbt up --port` and `vbt status --port` (with_port)."""

from __future__ import annotations

import pytest

from services.graph import load_graph
from services.tools.status import _tool_graph
from shared.pipeline.config import BusConfig, with_port


def test_every_endpoint_moves_to_the_port() -> None:
    bus = BusConfig(
        connect=["tcp/127.0.0.1:7447", "tcp/router:7447#iface=lo"],
        listen=["udp/0.0.0.0:7000"],
        router_listen=["tcp/0.0.0.0:7447"],
    )
    moved = with_port(bus, 7467)
    assert moved.connect == ["tcp/127.0.0.1:7467", "tcp/router:7467#iface=lo"]
    assert moved.listen == ["udp/0.0.0.0:7467"] and moved.router_listen == ["tcp/0.0.0.0:7467"]
    assert moved.mode == bus.mode and moved.connect_timeout_s == bus.connect_timeout_s
    for bad in (0, 65536, -1):
        with pytest.raises(ValueError, match="port"):
            with_port(bus, bad)


def test_the_status_tool_and_up_take_the_port() -> None:
    graph = _tool_graph(None, 7467)
    assert graph.bus.connect == ["tcp/127.0.0.1:7467"]
    assert load_graph(None).bus.connect == ["tcp/127.0.0.1:7447"]  # the graph itself is unchanged
    from services.cli import build_parser

    args = build_parser().parse_args(["up", "--port", "7467"])
    assert args.port == 7467
