"""`vbt service NAME [--config FILE]`: one service of the graph, as its own process over Zenoh.

This is what `vbt up` starts for each service and what each docker compose container runs. It
loads the graph (``config/sim.toml`` by default, or the JSON `vbt up` writes), checks that NAME
is one of its services, and runs that service's ``main``: the node on the Zenoh executor until
SIGINT or SIGTERM (or, with the graph's ``end_with_referee``, until the referee's report:
services/run_end.py; the referee then exits with the verdict). A bad graph or a service that
cannot be built is a clear error (exit 2); a bus that cannot be joined exits 1.
"""

from __future__ import annotations

import argparse
import ctypes
import importlib
import os
import signal
import sys
from collections.abc import Callable
from contextlib import ExitStack

from services.commands import add_command
from services.graph import SERVICES, load_graph
from services.run_end import watch_for_end
from shared.bus import BusError
from shared.pipeline.priority import apply_priority

PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


def exit_with_parent(parent_pid: int) -> None:
    """Stop (SIGTERM) when process ``parent_pid``, which started this one, dies: the kernel's
    parent-death signal on Linux, so that a supervisor killed outright leaves no service running.
    If that parent is already gone (it died while this process was still importing), stop now."""
    if sys.platform.startswith("linux"):
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)  # if refused: the check below
    if os.getppid() != parent_pid:
        os.kill(os.getpid(), signal.SIGTERM)


def _say(name: str) -> Callable[[str], None]:
    return lambda text: print(f"vbt service {name}: {text}", file=sys.stderr, flush=True)


def cmd_service(args: argparse.Namespace) -> int:
    if args.parent_pid is not None:
        exit_with_parent(args.parent_pid)
    try:
        graph = load_graph(args.config)
        if args.name not in graph.nodes:
            raise ValueError(f"{args.name!r} is not a service of this graph: {', '.join(graph.nodes)}")
        module = importlib.import_module(f"services.{args.name}")
        section = getattr(graph, args.name)
        # Before the bus and the node's threads: every thread of the process inherits it.
        apply_priority(section.sched, section.rt_priority, section.nice, log=_say(args.name))
        with ExitStack() as stack:
            watch = (
                watch_for_end(stack, graph.bus, graph.robot, args.name) if graph.end_with_referee else None
            )
            module.main(graph)
        verdict = None if watch is None else watch.exit_code()
        if args.name == "referee" and verdict is not None:
            return verdict  # the run's verdict as this container's exit status (services/run_end.py)
    except ValueError as error:
        print(f"vbt service {args.name}: {error}", file=sys.stderr)
        return 2
    except BusError as error:
        print(f"vbt service {args.name}: {error}", file=sys.stderr)
        return 1
    return 0


def add_commands(sub: argparse._SubParsersAction) -> None:
    service = add_command(sub, "service")
    service.add_argument("name", choices=SERVICES, help="the service")
    service.add_argument("--config", default=None, help="the graph (default config/sim.toml)")
    service.add_argument(
        "--parent-pid",
        type=int,
        default=None,
        help="stop when this process, the parent, dies (vbt up passes it)",
    )
    service.set_defaults(func=cmd_service)
