"""Fill the code-generation cache for a graph: ``python -m services.tools.codegen_cache --config G``.

The image's build stage runs this with a C compiler (deploy/Dockerfile): it builds the graph's
nodes (the MPC, the EKF, the simulated arm: each compiles its generated C into
``shared.codegen.cache_dir()``) and runs them for ``--seconds`` of simulated time, so
that what compiles on first use compiles too. The runtime image copies the cache and carries no
compiler; the libraries' names are keyed by their source, so the services load them as built.

Exit status 1 if any function fell back to its slow path ("code generation off" logged), so that
an image that would run the slow path fails to build instead.
"""

from __future__ import annotations

import argparse
import logging
import sys

from services.graph import GraphConfig, load_graph
from services.tools.run import SimTrial
from shared.codegen import cache_dir

SLOW_PATH_TEXT = ("code generation off", "compiled HPIPM off")


class _SlowPathLog(logging.Handler):
    """The slow-path warnings logged while the cache fills."""

    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.lines: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        text = record.getMessage()
        if any(t in text for t in SLOW_PATH_TEXT):
            self.lines.append(text)


def without_logger(graph: GraphConfig) -> GraphConfig:
    """The graph with no logger: filling a cache records nothing."""
    data = graph.model_dump(mode="json")
    data["nodes"] = [n for n in graph.nodes if n != "logger"]
    return GraphConfig.model_validate(data)


def fill_cache(graph: GraphConfig, seconds: float) -> list[str]:
    """Build and run the graph's nodes for ``seconds`` [s] of simulated time; the slow-path
    warnings logged meanwhile (none: every library is in the cache)."""
    handler = _SlowPathLog()
    root = logging.getLogger()
    root.addHandler(handler)
    try:
        trial = SimTrial(without_logger(graph))
        try:
            trial.run(until_s=seconds)
        finally:
            trial.close()
    finally:
        root.removeHandler(handler)
    return handler.lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m services.tools.codegen_cache", description=__doc__)
    parser.add_argument("--config", required=True, help="the graph whose nodes to build (a simulation)")
    parser.add_argument("--seconds", type=float, default=2.0, help="simulated time to run [s]")
    args = parser.parse_args(argv)
    try:
        graph = load_graph(args.config)
        if not args.seconds > 0:
            raise ValueError(f"--seconds must be positive, got {args.seconds}")
        slow = fill_cache(graph, args.seconds)
    except ValueError as error:
        print(f"codegen_cache: {error}", file=sys.stderr)
        return 2
    libraries = sorted(p.name for p in cache_dir().glob("*.so"))
    print(f"codegen_cache: {len(libraries)} libraries in {cache_dir()}: {', '.join(libraries)}")
    if slow:
        print("codegen_cache: the slow path was taken:\n  " + "\n  ".join(slow), file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
