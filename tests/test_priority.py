"""Service priorities (shared/pipeline/priority.py): set per service in the graph, applied at a
service's start with a logged fallback where the process may not, reported in health and shown
by `vbt status`; every shipped graph puts the control path ahead of perception, perception ahead
of recording and scoring."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import zenoh
from pydantic import ValidationError

from services.graph import load_graph
from services.tools.status import _table
from shared.bus import query_health
from shared.pipeline import priority
from shared.pipeline.config import BusConfig, NodeConfig
from shared.pipeline.node import Node
from tests.helpers import running

ROOT = Path(__file__).resolve().parents[1]
CONTROL_PATH = ("bridge", "estimator", "controller")
PERCEPTION = ("sensor", "segmenter", "features")
BEHIND = ("logger", "referee")


@pytest.mark.parametrize("name", ["sim.toml", "sim-features.toml", "compose.toml", "real-robot.toml"])
def test_every_shipped_graph_orders_the_services(name: str) -> None:
    graph = load_graph(ROOT / "config" / name)
    nice = {n: getattr(graph, n).nice for n in graph.nodes}
    control = [nice[n] for n in CONTROL_PATH if n in nice]
    perception = [nice[n] for n in PERCEPTION if n in nice]
    behind = [nice[n] for n in BEHIND if n in nice]
    assert len(control) == 3 and perception, nice
    assert max(control) < min(perception), nice
    if behind:
        assert max(perception) < min(behind), nice
    assert all(getattr(graph, n).sched == "other" for n in graph.nodes)  # real time only by choice


def test_the_graph_fields_are_checked() -> None:
    assert NodeConfig(nice=-5, sched="fifo", rt_priority=20).sched == "fifo"
    for bad in ({"nice": 20}, {"nice": -21}, {"sched": "deadline"}, {"rt_priority": 0}, {"rt_priority": 100}):
        with pytest.raises(ValidationError):
            NodeConfig(**bad)  # type: ignore[arg-type]


def test_a_service_process_runs_at_its_graph_nice() -> None:
    """In a child process (this one's priority stays as it is): nice added to what it inherits."""
    code = (
        "import json; from shared.pipeline.priority import apply_priority; "
        "print(json.dumps(apply_priority('other', 10, 7, log=lambda t: print('LOG', t))))"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout.splitlines()[-1])
    assert result["priority.nice"] == min(19, os.getpriority(os.PRIO_PROCESS, 0) + 7)
    assert result.get("priority.policy", "other") == "other"


def test_refusals_are_logged_and_the_service_runs_on(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    def refuse(*args: object) -> None:
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(priority, "AUTOGROUP", tmp_path / "no-autogroup")
    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    monkeypatch.setattr(os, "setpriority", refuse)
    lines: list[str] = []
    result = priority.apply_priority("fifo", 30, -5, log=lines.append)
    assert len(lines) == 2, lines
    assert "SCHED_FIFO 30 refused" in lines[0] and "nice -5 instead" in lines[0]
    inherited = os.getpriority(os.PRIO_PROCESS, 0)
    assert "refused" in lines[1] and lines[1].endswith(f"nice {inherited}")
    assert result["priority.nice"] == inherited
    lines.clear()
    priority.apply_priority("other", 10, 0, log=lines.append)  # nothing to change: nothing to say
    assert lines == []


def test_status_shows_each_services_priority() -> None:
    def service(details: dict[str, object]) -> dict[str, object]:
        health = {"state": "ready", "rates_hz": {}, "rejected": {}, "errors": [], "details": details}
        return {"alive": True, "pid": 42, "restarts": 0, "health": health}

    status = {
        "robot": "sim",
        "supervised": True,
        "services": {
            "controller": service({"priority.policy": "fifo", "priority.rt": 20, "priority.nice": 0}),
            "logger": service({"priority.policy": "other", "priority.rt": 0, "priority.nice": 10}),
            "referee": {"alive": False, "pid": None, "restarts": None, "health": None},
        },
    }
    rows = _table(status).splitlines()
    assert "priority" in rows[1]
    assert "fifo 20" in rows[2] and "nice 10" in rows[3] and rows[4].split()[5] == "-"
    assert set(priority.current_priority()) >= {"priority.nice"}


class Idle(Node):
    service = "idle"

    def __init__(self) -> None:
        super().__init__(rate_hz=1.0)


def test_a_services_health_answer_says_what_it_runs_at(
    bus: BusConfig, tool: zenoh.Session, robot: str
) -> None:
    with running([Idle()], robot, bus, ["idle"], tool=tool):
        answer = query_health(tool, robot, "idle", timeout_s=2.0)
    assert answer is not None
    # The executor runs the node in this thread (under running(), a thread of this process).
    assert answer.details["priority.nice"] == os.getpriority(os.PRIO_PROCESS, 0)
    assert priority.describe(answer.details) == f"nice {os.getpriority(os.PRIO_PROCESS, 0)}"
