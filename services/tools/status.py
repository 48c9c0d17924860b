"""`vbt status` and `vbt resume`: look at a running pipeline, and let it move again after a stop.

Both join the bus as a client of the graph's router (``config/sim.toml`` by default, ``--config``
for another graph, e.g. the ``DIR/graph.json`` that `vbt up` writes).

- ``vbt status [--json] [--require NAME ...]``: each service's liveliness and health (its state,
  rates, counts of rejected inputs, latest errors, the CPU priority it runs at: "nice 5", "fifo
  20"), and, when `vbt up` runs it, its pid and restarts; "hung" for one whose liveliness token
  is up but whose health does not answer (`vbt up` restarts it after ``--hung-after``). With
  ``--json``: ``{"services": {NAME: {"alive", "hung", "pid", "restarts", "health"}}}``.
  Exit 1 if a ``--require``d service is not alive (docker compose's health checks), or when the
  bus cannot be reached.
- ``vbt resume``: asks the bridge's latch and the controller to resume after a safety stop (a
  real-robot graph resumes only on request; services/resume.py). It says whether it resumed, or
  what still blocks it.
"""

from __future__ import annotations

import argparse
import json
import socket
import sys
from typing import Any

from services.access import with_live_credentials
from services.commands import add_command
from services.graph import DEFAULT_GRAPH, GraphConfig, load_graph
from services.resume import request_resume
from shared.access import OPERATOR_USER, STATUS_USER
from shared.bus import BusError, alive_services, open_session, query_all_health, request
from shared.messages import Health
from shared.pipeline.config import with_port
from shared.pipeline.priority import describe

TOOL_TIMEOUT_S = 2.0
SUPERVISOR = "supervisor"


def _tool_graph(path: str | None, port: int | None = None) -> GraphConfig:
    graph = load_graph(path)
    data = graph.model_dump(mode="json")
    if port is not None:
        data["bus"] = with_port(graph.bus, port).model_dump()
    data["bus"]["connect_timeout_s"] = TOOL_TIMEOUT_S  # a tool does not wait for a router forever
    # The credentials of the `vbt up` run on this robot and router, where none are given.
    return with_live_credentials(GraphConfig.model_validate(data))


class NotUpError(BusError):
    """No router listens where the graph connects: the pipeline is not up."""


def _refuses(endpoint: str) -> bool:
    """Whether a ``tcp/HOST:PORT`` endpoint refuses connections (nothing listens there: a sure
    answer, at once; a timeout or any other error is no answer)."""
    if not endpoint.startswith("tcp/"):
        return False
    host, _, port = endpoint[4:].rpartition(":")
    host = host.strip("[]") or "127.0.0.1"
    try:
        with socket.create_connection((host, int(port)), timeout=0.5):
            return False
    except ConnectionRefusedError:
        return True
    except (OSError, ValueError):
        return False


def check_router(graph: GraphConfig) -> None:
    """NotUpError when every router the graph connects to refuses: without this a tool waits
    out the whole connect timeout to learn the same thing."""
    bus = graph.bus
    if bus.mode == "client" and bus.connect and all(_refuses(e) for e in bus.connect):
        raise NotUpError(f"the pipeline is not up: no router listens on {', '.join(bus.connect)}")


def _health_json(health: Health | None) -> dict[str, Any] | None:
    if health is None:
        return None
    return health.model_dump(mode="json", exclude={"header"})


def collect_status(graph: GraphConfig, timeout_s: float = 1.0) -> dict[str, Any]:
    """What `vbt status --json` prints (BusError when the bus cannot be joined)."""
    check_router(graph)
    with open_session(graph.bus, "tool", user=STATUS_USER) as session:
        alive = alive_services(session, graph.robot, timeout_s)
        health = query_all_health(session, graph.robot, timeout_s)
    supervisor = health.pop(SUPERVISOR, None)
    details = {} if supervisor is None else supervisor.details
    names = [*graph.nodes, *sorted((alive | set(health)) - set(graph.nodes) - {SUPERVISOR})]
    services = {}
    for name in names:
        h = health.get(name)
        restarts = details.get(f"restarts.{name}")
        # Hung: its token is up (its process and its Zenoh session live) but its health does not
        # answer (stopped, deadlocked, stuck in a handler), or the supervisor found it so.
        hung = (name in alive and h is None) or details.get(f"hung.{name}") is True
        services[name] = {
            "alive": name in alive,
            "hung": hung,
            "pid": h.pid if h is not None else details.get(f"pid.{name}"),
            "restarts": int(restarts) if isinstance(restarts, int | float) else None,
            "health": _health_json(h),
        }
    return {"robot": graph.robot, "supervised": supervisor is not None, "services": services}


def _table(status: dict[str, Any]) -> str:
    rows = [f"robot {status['robot']}" + (" (under vbt up)" if status["supervised"] else "")]
    rows.append(
        f"{'service':<11} {'alive':<6} {'state':<9} {'pid':>7} {'restarts':>8} {'priority':<9} "
        "rates [Hz], rejected, errors"
    )
    for name, s in status["services"].items():
        h = s["health"] or {}
        rates = ", ".join(f"{k} {v:.1f}" for k, v in h.get("rates_hz", {}).items())
        rejected = sum(h.get("rejected", {}).values()) if h else 0
        errors = h.get("errors", [])
        tail = rates + (f"; {rejected} rejected" if rejected else "") + (f"; {errors[-1]}" if errors else "")
        state = "hung" if s.get("hung") else h.get("state", "-")
        rows.append(
            f"{name:<11} {'yes' if s['alive'] else 'NO':<6} {state:<9} "
            f"{s['pid'] if s['pid'] is not None else '-':>7} "
            f"{s['restarts'] if s['restarts'] is not None else '-':>8} "
            f"{describe(h.get('details', {})) if h else '-':<9} {tail}"
        )
    return "\n".join(rows)


def cmd_status(args: argparse.Namespace) -> int:
    try:
        graph = _tool_graph(args.config, args.port)
        status = collect_status(graph, args.timeout)
    except ValueError as error:
        print(f"vbt status: {error}", file=sys.stderr)
        return 2
    except NotUpError as error:
        print(f"vbt status: {error} (`vbt up` starts it)", file=sys.stderr)
        return 1
    except BusError as error:
        print(f"vbt status: {error} (is the pipeline up? `vbt up` starts it)", file=sys.stderr)
        return 1
    print(json.dumps(status, indent=2) if args.json else _table(status))
    missing = [n for n in args.require or () if not status["services"].get(n, {}).get("alive")]
    if missing:
        print(f"vbt status: not alive: {', '.join(missing)}", file=sys.stderr)
        return 1
    return 0


def cmd_resume(args: argparse.Namespace) -> int:
    try:
        graph = _tool_graph(args.config, args.port)
        check_router(graph)
        with open_session(graph.bus, "tool", user=OPERATOR_USER) as session:
            robot, timeout = graph.robot, args.timeout
            answer = request_resume(lambda service, name: request(session, robot, service, name, timeout))
    except ValueError as error:
        print(f"vbt resume: {error}", file=sys.stderr)
        return 2
    except (BusError, TimeoutError) as error:
        print(f"vbt resume: {error}", file=sys.stderr)
        return 1
    if "error" in answer:
        print(f"vbt resume: {answer['error']}", file=sys.stderr)
        return 1
    if answer.get("resumes"):
        print("resumed: the controller moves the arm again")
        return 0
    if answer.get("mode") == "running" and not answer.get("latched") and answer.get("blocked_by") is None:
        print("the controller is running: nothing to resume")
        return 0
    print(f"not resumed ({answer.get('mode')}): {answer.get('blocked_by')}")
    return 1


def add_commands(sub: argparse._SubParsersAction) -> None:
    status = add_command(sub, "status")
    status.add_argument("--config", default=None, help=f"the graph (default config/{DEFAULT_GRAPH.name})")
    status.add_argument("--json", action="store_true", help="print JSON")
    status.add_argument(
        "--require", nargs="+", default=None, metavar="NAME", help="exit 1 unless these are alive"
    )
    status.add_argument("--timeout", type=float, default=1.0, help="how long to wait for answers [s]")
    status.add_argument(
        "--port", type=int, default=None, help="the router's TCP port (as given to `vbt up --port`)"
    )
    status.set_defaults(func=cmd_status)
    resume = add_command(sub, "resume")
    resume.add_argument("--config", default=None, help=f"the graph (default config/{DEFAULT_GRAPH.name})")
    resume.add_argument("--timeout", type=float, default=2.0, help="how long to wait for the controller [s]")
    resume.add_argument(
        "--port", type=int, default=None, help="the router's TCP port (as given to `vbt up --port`)"
    )
    resume.set_defaults(func=cmd_resume)
