"""The pipeline under `vbt up`, watched from outside: what the drills (benchmarks/drill_*.py) and
their tests share. Not a drill itself (the runner runs only ``drill_*.py``).

:func:`pipeline_graph` writes a graph of its own (its own router port and robot name, so that no
other run's messages reach it); :class:`UpRun` starts `vbt up` on it as a child process, reads its
log, asks every service's health over the bus, and stops it (and everything it started) at the end.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
import uuid
from pathlib import Path
from typing import Any

from services.graph import DEFAULT_GRAPH, FEATURE_GRAPH, GraphConfig, load_graph
from services.tools.status import collect_status
from shared.access import users
from shared.credentials import write_credentials

REPO = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def pipeline_graph(
    level: str,
    out: Path,
    *,
    scenario: str = "hexagon",
    without: tuple[str, ...] = (),
    port: int | None = None,
    changes: dict[str, dict[str, Any]] | None = None,
) -> Path:
    """``out/graph.json``: the shipped graph of ``level`` ("image": config/sim.toml, "feature":
    config/sim-features.toml with a logger) on ``scenario``, less the services ``without``, on its
    own port and robot, recording into ``out/run``; ``changes``: section -> keys to set."""
    graph = load_graph(DEFAULT_GRAPH if level == "image" else FEATURE_GRAPH)
    nodes = [n for n in {*graph.nodes, "logger"} if n not in without]
    graph = graph.with_changes(scenario=scenario, out_dir=str(out / "run"), nodes=nodes)
    data = graph.model_dump(mode="json")
    endpoint = f"tcp/127.0.0.1:{port or free_port()}"
    data["bus"]["connect"] = [endpoint]
    data["bus"]["router_listen"] = [endpoint]
    data["robot"] = f"drill-{uuid.uuid4().hex[:10]}"
    if data["bus"].get("access_control"):  # one credentials file for vbt up and the drill's own sessions
        path = write_credentials(out / "credentials", users(data["nodes"]), overwrite=True)
        data["bus"]["credentials"] = str(path.resolve())
    for section, values in (changes or {}).items():
        data[section].update(values)
    graph = GraphConfig.model_validate(data)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "graph.json"
    path.write_text(graph.to_json())
    return path


class UpRun:
    """`vbt up --config GRAPH --out OUT/run` as a child, its output in ``OUT/up.log``."""

    def __init__(self, graph_path: Path, *args: str, nice: int = 0) -> None:
        self.graph_path = graph_path
        self.out = graph_path.parent
        graph = load_graph(graph_path)
        data = graph.model_dump(mode="json")
        data["bus"]["connect_timeout_s"] = 2.0  # the watcher's own session: never wait forever
        self.tool_graph = GraphConfig.model_validate(data)
        self.robot = graph.robot
        self.port = int(graph.bus.router_listen[0].rsplit(":", 1)[1])
        self.log_path = self.out / "up.log"
        self._log = self.log_path.open("w")
        prefix = ["nice", "-n", str(nice)] if nice else []
        out = ["--out", str(self.out / "run")]
        self.process = subprocess.Popen(
            [*prefix, sys.executable, "-m", "services.cli", "up", "--config", str(graph_path), *out, *args],
            cwd=REPO,
            stdout=self._log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
            start_new_session=True,
        )

    def lines(self) -> list[str]:
        return self.log_path.read_text(errors="replace").splitlines()

    def wait_for(self, text: str, timeout_s: float, start: int = 0) -> int | None:
        """The index of the first log line from ``start`` on holding ``text``; None on timeout or
        when `vbt up` ended first."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            lines = self.lines()
            for i in range(start, len(lines)):
                if text in lines[i]:
                    return i
            if self.process.poll() is not None:
                return None
            time.sleep(0.2)
        return None

    def started(self) -> dict[str, list[int]]:
        """Every pid the supervisor said it started, by service, in order."""
        pids: dict[str, list[int]] = {}
        for line in self.lines():
            if line.startswith("[supervisor] started "):
                name, _, rest = line[len("[supervisor] started ") :].partition(" (pid ")
                pid = rest.split(";")[0].split(")")[0]
                if pid.isdigit():
                    pids.setdefault(name, []).append(int(pid))
        return pids

    def status(self, timeout_s: float = 1.0) -> dict[str, Any]:
        return collect_status(self.tool_graph, timeout_s)

    def stop(self, timeout_s: float = 120.0) -> int | None:
        """SIGTERM to `vbt up` (it stops its services and writes the summary and the report),
        then SIGKILL to whatever of this run is left; its exit status (None if it had to be killed)."""
        code: int | None = None
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
            with contextlib.suppress(subprocess.TimeoutExpired):
                code = self.process.wait(timeout=timeout_s)
        else:
            code = self.process.returncode
        if self.process.poll() is None:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(self.process.pid, signal.SIGKILL)
            self.process.wait(timeout=10.0)
        for pids in self.started().values():
            for pid in pids:
                if _ours(pid, str(self.out / "run" / "graph.json")):  # what the services read
                    with contextlib.suppress(ProcessLookupError, PermissionError):
                        os.killpg(pid, signal.SIGKILL)  # each child leads its own group
        self._log.close()
        return code

    def summary(self) -> dict[str, Any]:
        return json.loads((self.out / "run" / "summary.json").read_text())


def _ours(pid: int, marker: str) -> bool:
    """Whether ``pid`` is a live process of this run (its command line names this run's graph)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()[0]
        cmdline = Path(f"/proc/{pid}/cmdline").read_bytes()
    except (OSError, IndexError):
        return False
    return state != "Z" and marker.encode() in cmdline


def rss_bytes(pid: int) -> int | None:
    """The resident memory of ``pid`` (VmRSS), None if it is gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    except OSError:
        return None
    return None
