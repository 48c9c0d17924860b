"""Access control for a graph, and `vbt credentials`.

:func:`router_acl` is the access-control config `vbt router` loads for a graph
(:func:`shared.access.acl_config` over the graph's wiring). ``vbt credentials create FILE
[--config GRAPH] [--force]`` writes a credentials file (mode 0600) with a fresh password for every
service of the graph and every operator tool: what a real robot's operator makes once and names in
the graph's ``bus.credentials`` (or ``VBT_CREDENTIALS``). The passwords are never printed.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
from pathlib import Path
from typing import Any

from services.commands import add_command
from services.graph import SERVICES, GraphConfig, load_graph, node_class
from services.ros2 import access_keys
from shared.access import ROS2_SERVICE, Ros2Keys, ServiceWiring, SubjectKind, acl_config, users
from shared.credentials import credentials_path, write_credentials


def graph_wiring(graph: GraphConfig) -> dict[str, ServiceWiring]:
    """What each service of the graph reads: its ports' sources (the graph's rewiring included)
    that a service of the graph publishes, and, for a recorder, everything."""
    streams = graph.stream_types
    wiring: dict[str, ServiceWiring] = {}
    for name in graph.nodes:
        cls = node_class(name)
        overrides = getattr(graph, name).inputs
        sources = [overrides.get(port, spec.source) for port, spec in cls.inputs.items()]
        wiring[name] = ServiceWiring(tuple(s for s in sources if s in streams), cls.records_all)
    return wiring


def router_acl(graph: GraphConfig) -> dict[str, Any] | None:
    """The router's access-control config for ``graph``; None when the graph has it off."""
    if not graph.bus.access_control:
        return None
    kind: SubjectKind = "cert_common_names" if graph.bus.tls is not None else "usernames"
    return acl_config(graph.robot, graph_wiring(graph), kind, ros2_keys(graph))


def ros2_keys(graph: GraphConfig) -> Ros2Keys | None:
    """The ROS 2 keys of the graph's ros2 service, None where the graph has none."""
    if ROS2_SERVICE not in graph.nodes:
        return None

    keys = access_keys(graph)
    return Ros2Keys(
        topics=tuple(keys["put"]),
        services=tuple(keys["queryable"]),
        liveliness=tuple(keys["liveliness"]),
        asks=tuple(keys["query"]),
    )


def with_run_credentials(graph: GraphConfig, out: Path) -> GraphConfig:
    """``graph`` with this run's credentials: under access control with passwords and no
    credentials file named (the graph's or ``VBT_CREDENTIALS``), a fresh one in ``out``
    (``out/credentials``, mode 0600, replaced each run)."""
    bus = graph.bus
    if not bus.access_control or bus.tls is not None or credentials_path(bus.credentials) is not None:
        return graph
    path = write_credentials(out / "credentials", users(graph.nodes), overwrite=True).resolve()
    data = graph.model_dump(mode="json")
    data["bus"]["credentials"] = str(path)
    return type(graph).model_validate(data)


def _live_dir() -> Path:
    return Path(os.environ.get("VBT_CACHE_DIR") or "~/.cache/vbt-mpc").expanduser() / "live"


def live_pointer(graph: GraphConfig) -> Path:
    """Where `vbt up` says which credentials its run uses, for the tools of the same user (`vbt
    status`, `vbt resume` in another terminal): one file per robot and router endpoint."""
    endpoint = (graph.bus.connect or graph.bus.router_listen or ["peer"])[0]
    name = "".join(c if c.isalnum() or c in "-_." else "_" for c in f"{graph.robot}@{endpoint}")
    return _live_dir() / name


def register_live_run(graph: GraphConfig) -> Path | None:
    """Name this run's credentials file in :func:`live_pointer` (mode 0600 in a 0700 folder), or
    None where the run has no credentials file of its own to share."""
    credentials = credentials_path(graph.bus.credentials)
    if not graph.bus.access_control or graph.bus.tls is not None or credentials is None:
        return None
    pointer = live_pointer(graph)
    text = json.dumps({"credentials": str(credentials.resolve()), "pid": os.getpid()})
    try:
        pointer.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
        fd = os.open(pointer, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(text)
    except OSError:  # an unwritable cache: the tools then need --config DIR/graph.json
        return None
    return pointer


def unregister_live_run(pointer: Path | None) -> None:
    if pointer is None:
        return
    with contextlib.suppress(OSError, ValueError):
        if json.loads(pointer.read_text()).get("pid") == os.getpid():  # not a newer run's
            pointer.unlink()


def with_live_credentials(graph: GraphConfig) -> GraphConfig:
    """A tool's graph with the credentials of the live `vbt up` run on the same robot and router
    (its :func:`live_pointer`), where the graph names none and ``VBT_CREDENTIALS`` is unset; the
    graph itself otherwise (a session without credentials is then refused at open, as it should)."""
    bus = graph.bus
    if not bus.access_control or bus.tls is not None or credentials_path(bus.credentials) is not None:
        return graph
    try:
        found = json.loads(live_pointer(graph).read_text())
        credentials, pid = str(found["credentials"]), int(found["pid"])
        os.kill(pid, 0)  # that run is still alive
    except (OSError, ValueError, KeyError, TypeError):
        return graph
    data = graph.model_dump(mode="json")
    data["bus"]["credentials"] = credentials
    return type(graph).model_validate(data)


def cmd_credentials(args: argparse.Namespace) -> int:
    try:
        names = list(load_graph(args.config).nodes) if args.config else list(SERVICES)
    except ValueError as error:
        print(f"vbt credentials: {error}", file=sys.stderr)
        return 2
    path = Path(args.file).expanduser()
    try:
        write_credentials(path, users(names), overwrite=args.force)
    except FileExistsError:
        print(f"vbt credentials: {path} exists (--force replaces it)", file=sys.stderr)
        return 1
    except OSError as error:
        print(f"vbt credentials: {path}: {error.strerror}", file=sys.stderr)
        return 1
    print(f"wrote {path} (mode 0600): users {', '.join(users(names))}")
    return 0


def add_commands(subparsers: Any) -> None:
    """Register `vbt credentials create`."""
    parser = add_command(subparsers, "credentials")
    sub = parser.add_subparsers(dest="action", required=True)
    create = sub.add_parser("create", help="write a credentials file with a fresh password per user")
    create.add_argument("file", help="where to write it (mode 0600)")
    create.add_argument("--config", default=None, help="a graph file: its services (default: every service)")
    create.add_argument("--force", action="store_true", help="replace an existing file")
    create.set_defaults(func=cmd_credentials)
