"""`vbt router`: the Zenoh router every service of a graph is a client of.

There is no zenohd on PyPI, but a zenoh-python session in router mode is one: it listens on
``BusConfig.router_listen`` (``--listen`` replaces that) and routes between its clients until
SIGINT or SIGTERM, then closes and exits 0 within a second.

``vbt router [--config GRAPH] [--listen ENDPOINT ...]``; without ``--config`` the bus is
:class:`BusConfig`'s defaults (``tcp/127.0.0.1:7447``, no access control). With a graph whose bus
has ``access_control`` it enforces the graph's rules (:func:`services.access.router_acl`) and
admits only the users of its credentials file (or, with ``[bus.tls]``, of its CA's certificates).
Also runnable as ``python -m services.router``.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time
from pathlib import Path
from types import FrameType
from typing import Any

from pydantic import ValidationError

from services.access import router_acl
from services.commands import add_command
from services.graph import load_graph
from services.run_end import router_end
from services.service import exit_with_parent
from shared.bus import SIGNAL_POLL_S, BusError, describe_session, exit_watchdog, log, open_session
from shared.pipeline.config import BusConfig
from shared.pipeline.heartbeat import Heartbeat


def load_bus(path: Path) -> BusConfig:
    """The bus of a graph file (TOML, or the JSON `vbt up` writes); ValueError naming the file,
    the line and the field."""
    return load_graph(path).bus


def with_listen(bus: BusConfig, listen: list[str] | None) -> BusConfig:
    """``bus`` listening on ``listen`` instead (validated), or as it is when None."""
    if not listen:
        return bus
    return BusConfig.model_validate({**bus.model_dump(), "router_listen": listen})


def main(
    bus: BusConfig,
    listen: list[str] | None = None,
    end_robot: str | None = None,
    acl: dict[str, Any] | None = None,
) -> None:
    """Route until SIGINT or SIGTERM (from the main thread), or with ``end_robot`` until that
    robot's referee has reported and its services have left (services/run_end.py). BusError if it
    cannot listen. ``acl``: the access-control config it enforces (needed with
    ``bus.access_control``)."""
    bus = with_listen(bus, listen)
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        log(f"{signal.Signals(signum).name}: stopping")
        exit_watchdog()  # closing must not hang the exit
        stop.set()  # the main thread waits on this, interruptibly

    previous: dict[int, Any] = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        with open_session(bus, "router", acl=acl) as session:
            rules = "access control on (default deny)" if bus.access_control else "access control OFF"
            log(f"{describe_session(bus, 'router')}, {rules}")
            close = None
            if end_robot is not None:
                close = router_end(session, end_robot, stop)
            # In slices: a signal the kernel hands to one of Zenoh's threads sets Python's flag
            # but wakes no untimed wait, and the handler runs only when this thread wakes.
            heartbeat = Heartbeat.from_env("router")  # for a container's healthcheck
            while not stop.wait(SIGNAL_POLL_S):
                heartbeat.beat("ready", time.monotonic())
            heartbeat.write("stopped", time.monotonic())
            if close is not None:
                close()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    log("stopped")


def cmd_router(args: argparse.Namespace) -> int:
    if args.parent_pid is not None:
        exit_with_parent(args.parent_pid)
    end_robot = None
    try:
        acl = None
        if args.config:
            graph = load_graph(Path(args.config))
            bus, end_robot = graph.bus, (graph.robot if graph.end_with_referee else None)
            acl = router_acl(graph)
        else:
            bus = BusConfig()
        bus = with_listen(bus, args.listen)
    except ValidationError as error:
        print(f"vbt router: --listen: {error.errors()[0]['msg']}", file=sys.stderr)
        return 2
    except ValueError as error:
        print(f"vbt router: {error}", file=sys.stderr)
        return 2
    try:
        main(bus, end_robot=end_robot, acl=acl)
    except BusError as error:
        print(f"vbt router: {error}", file=sys.stderr)
        return 1
    return 0


def add_commands(subparsers: Any) -> None:
    """Register `vbt router`."""
    parser = add_command(subparsers, "router")
    parser.add_argument("--config", default=None, help="a graph file (its [bus] table is read)")
    parser.add_argument(
        "--parent-pid",
        type=int,
        default=None,
        help="stop when this process, the parent, dies (vbt up passes it)",
    )
    parser.add_argument(
        "--listen",
        nargs="+",
        action="extend",
        default=None,
        metavar="ENDPOINT",
        help="endpoints to listen on, e.g. tcp/0.0.0.0:7447 (default: the bus's router_listen)",
    )
    parser.set_defaults(func=cmd_router)


if __name__ == "__main__":
    _parser = argparse.ArgumentParser(prog="python -m services.router")
    add_commands(_parser.add_subparsers(dest="command"))
    _args = _parser.parse_args(["router", *sys.argv[1:]])
    sys.exit(_args.func(_args))
