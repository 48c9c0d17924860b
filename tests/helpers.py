"""What the tests share: free ports, unique robot names, waiting, nodes in threads, and the
benchmark scripts loaded as modules (for their smoke tests)."""

from __future__ import annotations

import contextlib
import importlib.util
import itertools
import os
import socket
import sys
import threading
import time
import types
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import zenoh

from shared.bus import alive_services
from shared.messages import Header, Message
from shared.pipeline.config import BusConfig
from shared.pipeline.node import Node
from shared.pipeline.zenoh_executor import run_node

_robots = itertools.count()
BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


def load_benchmark(name: str) -> types.ModuleType:
    """``benchmarks/NAME.py`` as the module ``NAME`` (the scripts are not a package)."""
    spec = importlib.util.spec_from_file_location(name, BENCHMARKS / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_until(predicate: Callable[[], bool], timeout_s: float = 20.0, period_s: float = 0.01) -> bool:
    """True once ``predicate`` holds; the default timeout is generous: a busy machine delays events."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(period_s)
    return predicate()


def unique_robot() -> str:
    return f"z{os.getpid()}-{next(_robots)}"


@contextlib.contextmanager
def running(
    nodes: Sequence[Node],
    robot: str,
    bus: BusConfig,
    graph_services: Sequence[str],
    tool: zenoh.Session | None = None,
    start_timeout_s: float = 20.0,
) -> Iterator[list[threading.Thread]]:
    """Each node under ``run_node`` in its own thread until the block ends. Waits until every
    node is ready (and, with ``tool``, until the tool sees their liveliness tokens, so that the
    router has routed their subscribers); then sets every stop event and joins every thread."""
    stops = [threading.Event() for _ in nodes]
    readies = [threading.Event() for _ in nodes]
    failures: list[tuple[str, BaseException]] = []

    def target(node: Node, stop: threading.Event, ready: threading.Event) -> None:
        try:
            run_node(
                node, robot, bus, graph_services, stop=stop, install_signal_handlers=False, on_ready=ready.set
            )
        except BaseException as error:  # handed to the test's thread
            failures.append((node.service, error))
            ready.set()

    threads = [
        threading.Thread(target=target, args=(n, s, r), name=f"node-{n.service}", daemon=True)
        for n, s, r in zip(nodes, stops, readies, strict=True)
    ]
    for thread in threads:
        thread.start()
    try:
        deadline = time.monotonic() + start_timeout_s
        for node, ready in zip(nodes, readies, strict=True):
            assert ready.wait(max(0.0, deadline - time.monotonic())), f"{node.service} did not start"
        if failures:
            raise failures[0][1]
        if tool is not None:
            wanted = {n.service for n in nodes}
            assert wait_until(lambda: wanted <= alive_services(tool, robot, 0.5), 10.0)
        yield threads
    finally:
        for stop in stops:
            stop.set()
        deadline = time.monotonic() + 10.0
        for thread in threads:
            thread.join(max(0.0, deadline - time.monotonic()))
    hung = [t.name for t in threads if t.is_alive()]
    assert not hung, f"{hung} did not stop"
    if failures:
        raise failures[0][1]


class Impersonation:
    """A tool session standing in for ``service``: its session token (so that subscribers trust
    what it sends as that service's) and headers naming it as the sender."""

    def __init__(self, tool: zenoh.Session, robot: str, service: str, epoch: int | None = None) -> None:
        from shared.bus import session_key

        self.zid = str(tool.zid())
        self.epoch = time.time_ns() if epoch is None else epoch
        self.seq = 0
        self.token = tool.liveliness().declare_token(session_key(robot, service, self.zid, self.epoch))

    def header(self, stamp_ns: int | None = None, seq: int | None = None) -> Header:
        """A header of the next message: stamped now (or ``stamp_ns``), numbered on (or ``seq``)."""
        self.seq += 1
        return Header(
            stamp_ns=time.time_ns() if stamp_ns is None else stamp_ns,
            seq=self.seq if seq is None else seq,
            sender=self.zid,
            epoch=self.epoch,
        )

    def signed(self, message: Message) -> Message:
        """``message`` as this service would send it: its header's sender and epoch replaced,
        numbered next (a subscriber refuses a number that does not increase)."""
        self.seq += 1
        header = message.header.model_copy(update={"sender": self.zid, "epoch": self.epoch, "seq": self.seq})
        return message.model_copy(update={"header": header})

    def close(self) -> None:
        self.token.undeclare()
