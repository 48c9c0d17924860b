"""The `vbt` command: the services, the pipeline's supervisor, and the tools.

Each module below registers its subcommands (``add_commands``); this file only puts them
together, so that `vbt --help` lists everything and stays fast (heavy imports happen inside the
commands).
"""

from __future__ import annotations

import argparse
import importlib
import sys

# Modules with an ``add_commands(subparsers)``, in the order `vbt --help` lists them.
COMMAND_MODULES = (
    "services.supervisor",
    "services.service",
    "services.router",
    "services.access",
    "services.tools.status",
    "services.tools.run",
    "services.tools.tune",
    "services.tools.experiments",
    "services.tools.contours_cli",
    "services.tools.perception_cli",
    "services.tools.recording_cli",
    "services.tools.ros2_export",
    "services.tools.replay",
    "services.tools.report",
    "services.tools.bringup",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="vbt", description="VBT-MPC: tactile contour following by touch")
    sub = parser.add_subparsers(dest="command", required=True)
    for name in COMMAND_MODULES:
        importlib.import_module(name).add_commands(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
