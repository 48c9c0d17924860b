"""The `vbt` command: the services, the pipeline's supervisor, and the tools.

The commands and their modules are listed in services/commands.py; `vbt NAME ...` imports only
NAME's module, so that `vbt --help` and each command start fast.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from services.commands import COMMANDS, modules


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The `vbt` parser: every command in full, or (``command`` given) that command's module's in
    full and every other one by its name and summary only (never parsed: the command line names
    ``command``)."""
    parser = argparse.ArgumentParser(prog="vbt", description="VBT-MPC: tactile contour following by touch")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    full = modules() if command is None else [COMMANDS[command].module] if command in COMMANDS else []
    for module in modules():
        if module in full:
            importlib.import_module(module).add_commands(sub)
        else:
            for name, c in COMMANDS.items():
                if c.module == module:
                    sub.add_parser(name, help=c.summary, add_help=False)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    # The command is the first word; before it there may only be -h: then the summaries alone.
    command = argv[0] if argv and not argv[0].startswith("-") else ""
    args = build_parser(command).parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
