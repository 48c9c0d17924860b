"""The safety drills: each one a module ``benchmarks/drill_<name>.py`` with ``run(long: bool) -> dict``.

Runs every drill it finds (or those named with ``--only``), each in its long variant unless
``--short`` (the short one is what the tests run in CI), and prints one line of JSON per drill:
the drill's own figures, its name, the variant, its wall time and the machine it ran on. A drill
that raises is reported as ``{"drill": name, "error": ...}`` and the runner exits 1.

``--write`` puts each drill's figures in docs/safety.md, in its own marked section
(``<!-- BEGIN drill-<name> -->``), under a header naming the date, the commit, the CPU, the cores
and the package versions (services/tools/provenance.py), so that the page's figures are always
the ones the command measured.

    nice -n 10 .venv/bin/python benchmarks/drills.py [--short] [--only contact_loss fuzz] [--write]
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import sys
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

from services.tools.provenance import machine_info, write_section

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

HERE = Path(__file__).resolve().parent
DOC = REPO / "docs" / "safety.md"

Drill = Callable[[bool], dict]


def discover(directory: Path = HERE) -> dict[str, Drill]:
    """Every ``drill_<name>.py`` of ``directory``: name -> its ``run``, in name order."""
    drills: dict[str, Drill] = {}
    for path in sorted(directory.glob("drill_*.py")):
        name = path.stem.removeprefix("drill_")
        # The scripts are no package: each is loaded from its file, as tests/helpers.py does.
        spec = importlib.util.spec_from_file_location(path.stem, path)
        assert spec is not None and spec.loader is not None
        module = importlib.util.module_from_spec(spec)
        sys.modules[path.stem] = module
        spec.loader.exec_module(module)
        run = getattr(module, "run", None)
        if not callable(run):
            raise ValueError(f"{path.name} has no run(long: bool) -> dict")
        drills[name] = run
    return drills


def machine() -> dict[str, Any]:
    """The machine's description for a JSON line."""
    return machine_info()


def run_one(name: str, run: Drill, long: bool) -> dict[str, Any]:
    began = time.monotonic()
    line: dict[str, Any] = {"drill": name, "variant": "long" if long else "short"}
    try:
        figures = run(long)
        if not isinstance(figures, dict):
            raise TypeError(f"run() returned a {type(figures).__name__}, not a dict")
        line.update(figures)
    except Exception as error:
        traceback.print_exc()
        line["error"] = f"{type(error).__name__}: {error}"
    line["wall_s"] = round(time.monotonic() - began, 2)
    line["machine"] = machine()
    return line


def write_doc(lines: list[dict[str, Any]], command: str, doc: Path = DOC) -> None:
    """Each drill's figures into ``doc``, in a section of its own (``drill-<name>``) under the
    provenance header: a drill run alone replaces its own figures and no other drill's."""
    for line in lines:
        shown = {k: v for k, v in line.items() if k != "machine"}
        body = f"```json\n{json.dumps(shown, sort_keys=True, indent=1)}\n```"
        write_section(doc, f"drill-{line['drill']}", body, command)


def main(argv: list[str] | None = None) -> int:
    drills = discover()
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--short", action="store_true", help="the short variants (what CI runs)")
    parser.add_argument("--only", nargs="+", choices=sorted(drills), help="only these drills")
    parser.add_argument("--write", action="store_true", help=f"write the figures in {DOC.relative_to(REPO)}")
    args = parser.parse_args(argv)
    lines = []
    for name in args.only or list(drills):
        line = run_one(name, drills[name], not args.short)
        print(json.dumps(line, sort_keys=True), flush=True)
        lines.append(line)
    failed = any("error" in line for line in lines)
    if args.write and not failed:
        command = "nice -n 10 .venv/bin/python benchmarks/drills.py " + " ".join(argv or sys.argv[1:])
        write_doc(lines, command.strip())
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
