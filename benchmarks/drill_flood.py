"""The deadman under a flood: forged twists at 10,000 a second on the twist key delay a stop by at
most one control period.

Over real Zenoh on this machine: a router on a free port, the bridge (on the simulated Gen3) and a
stand-in controller that commands 1 mm/s at 50 Hz, each under ``run_node`` in a thread of this
process. Each repetition lets the controller go silent and reads, off the bridge's own stamps, how
long after the last applied command the deadman's zero twist came: ``quiet`` with nothing else on
the bus, ``flooded`` while another session puts forged twists (a stranger's session id, v 0.05)
on the twist key at ``rate_hz``, paced in batches. ``delay_ms`` is the flooded worst minus the
quiet worst, to set against the 20 ms control period; ``forged_applied`` must be 0. The figures
are this machine's under its load (printed with them).

    nice -n 10 .venv/bin/python benchmarks/drill_flood.py [--repeats N]
"""

from __future__ import annotations

import argparse
import json
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from services.graph import FEATURE_GRAPH, GraphConfig, build_node, load_graph  # noqa: E402
from shared.bus import RawSample, data_key, open_session, subscribe_robot  # noqa: E402
from shared.messages import (  # noqa: E402
    AppliedReason,
    AppliedTwist,
    decode,
)
from shared.pipeline.config import BusConfig  # noqa: E402
from shared.pipeline.node import NS, Node  # noqa: E402
from shared.pipeline.zenoh_executor import run_node  # noqa: E402
from shared.sim.stand_ins import StandInController  # noqa: E402

RATE_HZ = 10_000.0
# The attacker: a plain Zenoh client putting forged twists at the rate in batches of 100 until
# SIGTERM; prints how many it put.
FLOODER = """
import signal, sys, time
stop = []
signal.signal(signal.SIGTERM, lambda *a: stop.append(1))
import numpy as np, zenoh
from shared.messages import Header, TwistCommand, encode
endpoint, key, rate = sys.argv[1], sys.argv[2], float(sys.argv[3])
config = zenoh.Config()
config.insert_json5("mode", '"client"')
config.insert_json5("connect/endpoints", f'["{endpoint}"]')
session = zenoh.open(config)
forged = encode(TwistCommand(header=Header(stamp_ns=time.time_ns(), seq=10**9), twist=np.full(6, 0.05)))
publisher = session.declare_publisher(key)
print("ready", flush=True)
count, began = 0, time.monotonic()
while not stop:
    for _ in range(100):
        publisher.put(forged)
    count += 100
    ahead = began + count / rate - time.monotonic()
    if ahead > 0:
        time.sleep(ahead)
print(count, flush=True)
session.close()
"""
LONG, SHORT = 20, 2
FORWARD = np.array([0.001, 0, 0, 0, 0, 0.0])


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextmanager
def nodes_running(nodes: list[Node], robot: str, bus: BusConfig, services: list[str]) -> Iterator[None]:
    stops = [threading.Event() for _ in nodes]
    readies = [threading.Event() for _ in nodes]
    threads = [
        threading.Thread(
            target=run_node,
            args=(n, robot, bus, services),
            kwargs={"stop": s, "install_signal_handlers": False, "on_ready": r.set},
            daemon=True,
        )
        for n, s, r in zip(nodes, stops, readies, strict=True)
    ]
    for thread in threads:
        thread.start()
    try:
        for ready in readies:
            if not ready.wait(60.0):
                raise TimeoutError("a node did not start")
        yield
    finally:
        for stop in stops:
            stop.set()
        for thread in threads:
            thread.join(10.0)


def wait(predicate, timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.005)
    return predicate()


def run(long: bool, repeats: int | None = None, rate_hz: float = RATE_HZ) -> dict:
    n = repeats if repeats is not None else (LONG if long else SHORT)
    robot = f"drill-flood-{int(time.time() * 1e3) % 10**9}"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    data = load_graph(FEATURE_GRAPH).with_changes(scenario="straight-edge").model_dump(mode="json")
    data["robot"] = robot
    graph = GraphConfig.model_validate(data)
    waits: dict[str, list[float]] = {"quiet": [], "flooded": []}
    sent, flood_s, forged_applied = 0, 0.0, 0
    early = {"quiet": 0, "flooded": 0}  # stops before the silence: the controller's own twists came late
    applied: list[AppliedTwist] = []

    def on_applied(sample: RawSample) -> None:
        applied.append(decode(AppliedTwist, sample.payload))

    def commanded(items: list[AppliedTwist]) -> list[AppliedTwist]:
        return [m for m in items if m.command_seq is not None and np.any(m.twist)]

    with open_session(BusConfig(router_listen=[endpoint]), "router"):
        bus = BusConfig(connect=[endpoint], connect_timeout_s=10.0)
        with open_session(bus, "tool") as tool:
            watcher = subscribe_robot(tool, robot, on_applied, pattern="bridge/applied_twist")
            key = data_key(robot, "controller", "twist")
            for k in range(2 * n):
                kind = "quiet" if k % 2 == 0 else "flooded"
                commander = StandInController()
                applied.clear()
                with nodes_running(
                    [build_node("bridge", graph), commander], robot, bus, ["bridge", "controller"]
                ):
                    if not wait(lambda: commanded(list(applied)) != [], 20.0):
                        raise RuntimeError("the bridge never applied the controller's twist")
                    flooder = None
                    began = time.monotonic()
                    if kind == "flooded":
                        # Another process, as an attacker is: in this one it would take the GIL
                        # from the bridge, which no client on the network can.
                        flooder = subprocess.Popen(
                            [sys.executable, "-c", FLOODER, endpoint, key, str(rate_hz)],
                            stdout=subprocess.PIPE,
                            text=True,
                            cwd=REPO,
                        )
                        assert flooder.stdout is not None
                        if flooder.stdout.readline().strip() != "ready":
                            raise RuntimeError("the flooder did not start")
                        began = time.monotonic()
                        time.sleep(0.5)  # flooding
                    mark = len(applied)
                    commander.silent.set()
                    time.sleep(0.05)  # whatever was on its way has arrived

                    def stop() -> tuple[AppliedTwist, AppliedTwist] | None:
                        """(the last command the bridge applied, the deadman's stop after it)."""
                        items = list(applied)
                        last = max((i for i, m in enumerate(items) if m in commanded(items)), default=None)
                        if last is None:
                            return None
                        after = (m for m in items[last:] if m.reason is AppliedReason.DEADMAN)
                        found = next(after, None)
                        return None if found is None else (items[last], found)

                    wait(lambda: stop() is not None, 5.0)
                    if flooder is not None:
                        flooder.terminate()
                        out, _ = flooder.communicate(timeout=10.0)
                        sent += int(out.strip() or 0)
                        flood_s += time.monotonic() - began
                    pair = stop()
                    if pair is None:
                        raise RuntimeError(f"no deadman stop ({kind})")
                    # Refused controller commands (late under the load) stop the arm before the
                    # silence: counted, and the stop measured from the last one applied.
                    early[kind] += int(len(applied[:mark]) and pair[1] in applied[:mark])
                    last, deadman = pair
                    waits[kind].append((deadman.header.stamp_ns - last.header.stamp_ns) / NS * 1e3)
                    forged_applied += sum(
                        1 for m in applied if np.any(m.twist) and not np.allclose(m.twist, FORWARD)
                    )
            watcher.close()

    def stats(values: list[float]) -> dict[str, float]:
        return {"median": round(float(np.median(values)), 1), "worst": round(float(max(values)), 1)}

    return {
        "repeats": n,
        "deadman_s": graph.bridge.deadman_s,
        "control_period_ms": 1e3 / graph.controller.rate_hz,
        "deadman_ms": {kind: stats(v) for kind, v in waits.items()},
        "delay_ms": round(max(waits["flooded"]) - max(waits["quiet"]), 1),
        "flood_rate_hz": round(sent / flood_s) if flood_s else 0,
        "forged_applied": forged_applied,
        "stopped_before_silence": early,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=LONG)
    parser.add_argument("--rate-hz", type=float, default=RATE_HZ)
    args = parser.parse_args()
    print(json.dumps(run(True, args.repeats, args.rate_hz)), flush=True)


if __name__ == "__main__":
    main()
