"""The `vbt` command line: every command in services/commands.py's table is its module's, `vbt
--help` loads no module of the project, a bad command is a clear error, and no function imports a
project module but the two deferrals docs/conventions.md names."""

from __future__ import annotations

import argparse
import ast
import importlib
import json
import subprocess
import sys
from pathlib import Path

import pytest

from services.cli import build_parser, main
from services.commands import COMMANDS, modules

ROOT = Path(__file__).resolve().parents[1]
# The one deferral outside the command line: torch only in a process that runs NNaLF.
DEFERRED = {("shared/perception/extractors.py", "shared.perception.nnalf_extractor")}


def registered(module: str) -> list[str]:
    sub = argparse.ArgumentParser().add_subparsers()
    importlib.import_module(module).add_commands(sub)
    return list(sub.choices)


@pytest.mark.parametrize("module", modules())
def test_each_module_registers_exactly_its_commands_of_the_table(module: str) -> None:
    assert registered(module) == [name for name, c in COMMANDS.items() if c.module == module]


def test_help_lists_every_command_and_loads_no_module_of_the_project() -> None:
    code = (
        "import json, sys\n"
        "from services.cli import main\n"
        "try:\n"
        "    main(['--help'])\n"
        "except SystemExit as done:\n"
        "    assert done.code == 0, done.code\n"
        "loaded = [m for m in sys.modules if m.split('.')[0] in ('services', 'shared', 'zenoh', 'numpy')]\n"
        "print(json.dumps(loaded))\n"
    )
    run = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert run.returncode == 0, run.stderr
    *listing, loaded = run.stdout.strip().splitlines()
    assert sorted(json.loads(loaded)) == ["services", "services.cli", "services.commands"]
    text = "\n".join(listing)
    for name, command in COMMANDS.items():
        assert name in text and command.summary.split()[0] in text


def test_a_command_parses_in_full_and_the_others_are_only_listed(capsys: pytest.CaptureFixture[str]) -> None:
    args = build_parser("status").parse_args(["status", "--json"])
    assert args.json is True and args.func.__module__ == "services.tools.status"
    with pytest.raises(SystemExit) as done:
        main(["up", "--help"])
    assert done.value.code == 0
    assert "--hung-after" in capsys.readouterr().out  # up's own options, not a placeholder's


def test_a_bad_command_or_none_is_a_usage_error(capsys: pytest.CaptureFixture[str]) -> None:
    for argv in (["nonsense"], []):
        with pytest.raises(SystemExit) as done:
            main(argv)
        assert done.value.code == 2
    err = capsys.readouterr().err
    assert "invalid choice: 'nonsense'" in err and "the following arguments are required: COMMAND" in err


def _type_checking(node: ast.If) -> bool:
    return isinstance(node.test, ast.Name | ast.Attribute) and "TYPE_CHECKING" in ast.unparse(node.test)


def function_level_imports(path: Path) -> list[tuple[int, str]]:
    """(line, module) of each import of a project module inside a function (not under TYPE_CHECKING)."""
    found: list[tuple[int, str]] = []

    def visit(node: ast.AST, in_function: bool) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.If) and _type_checking(child):
                continue
            inside = in_function or isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef)
            if inside and isinstance(child, ast.ImportFrom | ast.Import):
                if isinstance(child, ast.ImportFrom):
                    names = [child.module or ""]
                else:
                    names = [a.name for a in child.names]
                found.extend((child.lineno, n) for n in names if n.split(".")[0] in ("shared", "services"))
            visit(child, inside)

    visit(ast.parse(path.read_text()), False)
    return found


def test_no_function_imports_a_project_module_but_the_named_deferrals() -> None:
    seen = {
        (str(path.relative_to(ROOT)), module, line)
        for folder in ("shared", "services")
        for path in sorted((ROOT / folder).rglob("*.py"))
        for line, module in function_level_imports(path)
    }
    assert {(f, m) for f, m, _ in seen} == DEFERRED, sorted(seen)
