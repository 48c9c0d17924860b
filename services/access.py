"""Access control for a graph, and `vbt credentials`.

:func:`router_acl` is the access-control config `vbt router` loads for a graph
(:func:`shared.access.acl_config` over the graph's wiring). ``vbt credentials create FILE
[--config GRAPH] [--force]`` writes a credentials file (mode 0600) with a fresh password for every
service of the graph and every operator tool: what a real robot's operator makes once and names in
the graph's ``bus.credentials`` (or ``VBT_CREDENTIALS``). The passwords are never printed.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from shared.access import ServiceWiring, SubjectKind, acl_config, users
from shared.credentials import credentials_path, write_credentials

if TYPE_CHECKING:
    from services.graph import GraphConfig


def graph_wiring(graph: GraphConfig) -> dict[str, ServiceWiring]:
    """What each service of the graph reads: its ports' sources (the graph's rewiring included)
    that a service of the graph publishes, and, for a recorder, everything."""
    from services.graph import node_class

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
    return acl_config(graph.robot, graph_wiring(graph), kind)


def resolve_bus_paths(data: dict[str, Any], base: Path) -> None:
    """The graph file's credentials and certificate paths, relative to the file's folder."""
    bus = data.get("bus")
    if not isinstance(bus, dict):
        return

    def resolve(value: Any) -> Any:
        if isinstance(value, str) and value and not Path(value).expanduser().is_absolute():
            return str(base.resolve() / value)
        return value

    bus["credentials"] = resolve(bus.get("credentials", ""))
    tls = bus.get("tls")
    if isinstance(tls, dict):
        for name in ("root_ca_certificate", "certificate", "private_key"):
            if name in tls:
                tls[name] = resolve(tls[name])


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


def cmd_credentials(args: argparse.Namespace) -> int:
    from services.graph import SERVICES, load_graph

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
    parser = subparsers.add_parser("credentials", help="make the bus's credentials file (access control)")
    sub = parser.add_subparsers(dest="action", required=True)
    create = sub.add_parser("create", help="write a credentials file with a fresh password per user")
    create.add_argument("file", help="where to write it (mode 0600)")
    create.add_argument("--config", default=None, help="a graph file: its services (default: every service)")
    create.add_argument("--force", action="store_true", help="replace an existing file")
    create.set_defaults(func=cmd_credentials)
