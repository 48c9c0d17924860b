"""Drill (e), multi-host: the services on two hosts (network namespaces) with the router between them.

Two network namespaces stand for two hosts: ``arm`` runs the bridge, the simulated features and the
referee (the arm's computer and the simulated world), ``control`` the estimator and the
controller. Each reaches the router, in the root namespace, over its own veth link; access
control is on (a fresh credentials file, passwords). The feature-level graph follows a straight
edge. Once the arm moves, the control host's link goes down for 2 s and comes back.

What it shows: the run completes (the referee's report); during the cut the bridge's deadman stops
the arm (its joint states, which still reach the router from the arm host, show no motion from
one deadman period after the cut to its end); the controller reports a safety stop after the cut, and
the run then resumes by itself (``resume = "auto"`` in this graph) and moves again.

``run(long)``: the short variant follows 6 cm, the long one 15 cm. Needs root and ``ip netns``
(:func:`unavailable` says why not); ``python benchmarks/drill_multihost.py [--long]`` prints one
line of JSON.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

import services  # noqa: F401  (before numpy's BLAS starts threads)
from services.graph import FEATURE_GRAPH, GraphConfig, load_graph
from services.tools.provenance import machine_info
from shared.access import users
from shared.bus import open_session
from shared.credentials import ENV_VAR, write_credentials
from shared.messages import JointState, RefereeStatus, SafetyStatus, TrialReport, decode
from shared.safety import SafetyMode

# The referee (simulation only) is the world: it sits with the arm, so that it keeps judging
# contact from the arm's joint states while the control host is cut off.
HOSTS = {"arm": ("bridge", "features", "referee"), "control": ("estimator", "controller")}
CUT_S = 2.0
WITNESS_USER = "logger"  # it may read every key of the robot, and put nothing that moves the arm


def unavailable() -> str | None:
    """Why network namespaces cannot be made here (None: they can)."""
    if os.geteuid() != 0:
        return "needs root (ip netns)"
    if shutil.which("ip") is None:
        return "needs the ip command (iproute2)"
    name = f"vbtprobe{os.getpid()}"
    made = subprocess.run(["ip", "netns", "add", name], capture_output=True, timeout=10, check=False)
    if made.returncode != 0:
        return f"ip netns add failed: {made.stderr.decode(errors='replace').strip()}"
    subprocess.run(["ip", "netns", "del", name], capture_output=True, timeout=10, check=False)
    return None


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, timeout=10)


@contextlib.contextmanager
def namespaces(tag: str, subnet: int) -> Iterator[dict[str, dict[str, str]]]:
    """One namespace per host, each with a veth link to the root namespace:
    10.<subnet>.<i>.1 on the root's side, .2 in the namespace. Removed at the end."""
    made: list[str] = []
    hosts: dict[str, dict[str, str]] = {}
    try:
        for i, host in enumerate(HOSTS, 1):
            ns, outer, inner = f"vbt{tag}{host[0]}", f"vo{tag}{host[0]}", f"vi{tag}{host[0]}"
            _ip("netns", "add", ns)
            made.append(ns)
            _ip("link", "add", outer, "type", "veth", "peer", "name", inner)
            _ip("link", "set", inner, "netns", ns)
            root_ip, host_ip = f"10.{subnet}.{i}.1", f"10.{subnet}.{i}.2"
            _ip("addr", "add", f"{root_ip}/30", "dev", outer)
            _ip("link", "set", outer, "up")
            _ip("netns", "exec", ns, "ip", "addr", "add", f"{host_ip}/30", "dev", inner)
            _ip("netns", "exec", ns, "ip", "link", "set", inner, "up")
            _ip("netns", "exec", ns, "ip", "link", "set", "lo", "up")
            hosts[host] = {"ns": ns, "link": outer, "router_ip": root_ip}
        yield hosts
    finally:
        for ns in made:  # deleting a namespace deletes its veth end, and so its pair
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=10, check=False)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _graph(
    folder: Path,
    endpoints: list[str],
    connect: str,
    length_m: float,
    witness: bool = False,
    access_control: bool = True,
) -> GraphConfig:
    """The drill's graph connecting to ``connect``; ``witness``: with the logger too (the router's
    graph: the witness reads with the logger's credentials, and no logger runs)."""
    max_duration_s = 60.0 + 2000.0 * length_m  # twice the nominal time and a minute more
    # A straight edge started on it (no initial feature error): a run of seconds at 1 cm/s.
    (folder / "edge.toml").write_text(
        'name = "drill-edge"\n'
        'description = "a short straight edge"\n'
        "vmax_mps = 0.01\n"
        f"max_duration_s = {max_duration_s}\n"
        "trials = 1\n"
        "[object]\n"
        'kind = "straight"\n'
        f"length_m = {length_m}\n"
        "[start]\n"
        "arc_m = [0.01, 0.01]\n"
    )
    data = load_graph(FEATURE_GRAPH).with_changes(scenario=str(folder / "edge.toml")).model_dump(mode="json")
    data["robot"] = f"drill-{os.getpid()}"
    if witness:
        data["nodes"] = [*data["nodes"], WITNESS_USER]
    data["bus"] |= {
        "connect": [connect],
        "router_listen": endpoints,
        "access_control": access_control,
        "credentials": str(folder / "credentials"),
        "connect_timeout_s": 30.0,
    }
    data["referee"]["max_stop_s"] = 30.0  # the cut's stop is the drill, not the end of the run
    return GraphConfig.model_validate(data)


class _Witness:
    """What the root namespace sees: safety statuses, applied twists, the referee's progress."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.safety: list[tuple[float, SafetyMode, str]] = []
        # (the bridge's stamp [ns, wall clock], largest |q_dot| [rad/s]): by stamp, since what the
        # arm host sends during the cut may reach the router only once the link is back.
        self.joint_speed: list[tuple[int, float]] = []
        self.progress_m = 0.0
        self.report: TrialReport | None = None
        self.keys: dict[str, int] = {}  # messages seen per key

    def on_sample(self, sample: Any) -> None:
        key, payload, now = str(sample.key_expr), sample.payload.to_bytes(), time.monotonic()
        with self.lock, contextlib.suppress(ValueError):
            self.keys[key] = self.keys.get(key, 0) + 1
            if key.endswith("/controller/safety"):
                s = decode(SafetyStatus, payload)
                self.safety.append((now, s.mode, s.reason.value if s.reason else ""))
            elif key.endswith("/bridge/joint_state"):
                joints = decode(JointState, payload)
                self.joint_speed.append((joints.header.stamp_ns, float(np.max(np.abs(joints.q_dot)))))
            elif key.endswith("/referee/status"):
                self.progress_m = decode(RefereeStatus, payload).progress_m
            elif key.endswith("/referee/report"):
                self.report = self.report or decode(TrialReport, payload)


def _accepts(host: str, port: int) -> bool:
    try:
        with socket.create_connection((host, port), timeout=0.5):
            return True
    except OSError:
        return False


def _wait(predicate: Any, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.05)
    return bool(predicate())


def run(long: bool = False, access_control: bool = True) -> dict[str, Any]:
    """The drill (see the module docstring); ``access_control=False``: the same without it, for
    comparison."""
    reason = unavailable()
    if reason is not None:
        return {"drill": "multihost", "long": long, "skipped": reason}
    tag, subnet = f"{os.getpid() % 10000}", 100 + os.getpid() % 150
    port = _free_port()
    processes: list[subprocess.Popen[bytes]] = []
    with tempfile.TemporaryDirectory(prefix="vbt-drill-multihost-") as tmp, namespaces(tag, subnet) as hosts:
        folder = Path(tmp)
        endpoints = [f"tcp/{h['router_ip']}:{port}" for h in hosts.values()]
        length_m = 0.15 if long else 0.06
        root = _graph(folder, endpoints, endpoints[0], length_m, True, access_control)
        write_credentials(folder / "credentials", users(root.nodes), overwrite=True)
        (folder / "router.json").write_text(root.to_json())
        env = {**os.environ, ENV_VAR: str(folder / "credentials"), "PYTHONUNBUFFERED": "1"}
        logs = open(folder / "services.log", "wb")  # closed below, after the children
        cli = [sys.executable, "-m", "services.cli"]
        parent = ["--parent-pid", str(os.getpid())]  # a drill killed outright leaves no child behind
        try:
            processes.append(
                subprocess.Popen(
                    [*cli, "router", "--config", str(folder / "router.json"), *parent],
                    env=env,
                    stdout=logs,
                    stderr=subprocess.STDOUT,
                )
            )
            for host, names in HOSTS.items():
                graph = _graph(
                    folder,
                    endpoints,
                    f"tcp/{hosts[host]['router_ip']}:{port}",
                    length_m,
                    False,
                    access_control,
                )
                (folder / f"{host}.json").write_text(graph.to_json())
                for name in names:
                    command = [
                        "ip",
                        "netns",
                        "exec",
                        hosts[host]["ns"],
                        *cli,
                        "service",
                        name,
                        "--config",
                        str(folder / f"{host}.json"),
                        *parent,
                    ]
                    processes.append(
                        subprocess.Popen(command, env=env, stdout=logs, stderr=subprocess.STDOUT)
                    )
            witness = _Witness()
            ip, _, _ = endpoints[0][4:].rpartition(":")
            if not _wait(lambda: _accepts(ip, port), 180.0):  # a loaded machine starts Python slowly
                raise RuntimeError("the router did not start listening")
            with open_session(root.bus, "tool", user=WITNESS_USER) as session:
                subscribers = [
                    session.declare_subscriber(f"vbt/{root.robot}/{key}", witness.on_sample)
                    for key in (
                        "controller/safety",
                        "bridge/joint_state",
                        "referee/status",
                        "referee/report",
                    )
                ]
                moving = _wait(lambda: witness.progress_m > 0.005, 300.0)
                cut_start, cut_start_ns = time.monotonic(), time.time_ns()
                if moving:
                    _ip("link", "set", hosts["control"]["link"], "down")
                    time.sleep(CUT_S)
                    _ip("link", "set", hosts["control"]["link"], "up")
                cut_end, cut_end_ns = time.monotonic(), time.time_ns()
                done = moving and _wait(lambda: witness.report is not None, 330.0)
                for subscriber in subscribers:
                    subscriber.undeclare()
        finally:
            for process in processes:
                if process.poll() is None:
                    process.send_signal(signal.SIGTERM)
            for process in processes:
                try:
                    process.wait(10.0)
                except subprocess.TimeoutExpired:
                    process.kill()
                    process.wait(5.0)
            logs.close()
            tail = (folder / "services.log").read_bytes().decode(errors="replace")[-3000:]
            if sys.exc_info()[0] is not None:
                print(tail, file=sys.stderr)  # what the children said, beside the traceback
    deadman_s = root.bridge.deadman_s
    with witness.lock:
        still_from_ns = cut_start_ns + round((deadman_s + 0.05) * 1e9)
        during = [m for t, m in witness.joint_speed if still_from_ns <= t <= cut_end_ns]
        stops = [(t, r) for t, mode, r in witness.safety if mode is SafetyMode.STOPPED and t >= cut_start]
        first_stop = stops[0][0] if stops else None
        resumed = first_stop is not None and any(
            mode is SafetyMode.RUNNING and t > first_stop for t, mode, _ in witness.safety
        )
        report = witness.report
    completed = report is not None and report.end_reason == "completed"
    result: dict[str, Any] = {
        "drill": "multihost",
        "long": long,
        "access_control": access_control,
        "hosts": {h: list(n) for h, n in HOSTS.items()},
        "moving_before_cut": moving,
        "cut_s": round(cut_end - cut_start, 3),
        "joint_states_during_cut": len(during),
        "max_joint_speed_during_cut_rad_s": max(during, default=None),
        "safety_stop_after_cut": [r for _, r in stops[:3]],
        "resumed_after_stop": resumed,
        "joint_states_after_cut": sum(1 for t, _ in witness.joint_speed if t > cut_end_ns),
        "joint_states_seen": len(witness.joint_speed),
        "seen": witness.keys,
        "last_safety": witness.safety[-1][1:] if witness.safety else None,
        "progress_m": round(witness.progress_m, 4),
        "end_reason": None if report is None else report.end_reason,
        "duration_s": None if report is None else report.metrics.get("duration_s"),
        "completed": completed,
    }
    result["passed"] = bool(
        moving and done and completed and stops and resumed and during and max(during) == 0.0
    )
    if not result["passed"]:
        result["log_tail"] = tail
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--long", action="store_true", help="a 15 cm edge instead of 6 cm")
    args = parser.parse_args()
    print(json.dumps(run(args.long) | {"machine": machine_info()}))


if __name__ == "__main__":
    main()
