"""Reading a TOML file into a pydantic model, with errors that name the file, the line and the key."""

from __future__ import annotations

import re
import tomllib
from collections.abc import Callable, Collection
from pathlib import Path
from typing import Any, TypeVar

from pydantic import BaseModel, ValidationError

M = TypeVar("M", bound=BaseModel)


def read_toml(path: Path) -> tuple[dict[str, Any], str]:
    """The parsed table and the text of a TOML file; ValueError naming the file otherwise."""
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: cannot read: {e}") from e
    try:
        return tomllib.loads(text), text
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"{path}: invalid TOML: {e}") from e


def validate_toml(
    model: type[M],
    data: dict[str, Any],
    path: Path,
    text: str,
    what: str,
    skip_keys: Collection[str] = (),
    prepare: Callable[[dict[str, Any]], None] | None = None,
) -> M:
    """``model`` from a parsed TOML table; ValueError listing each problem with its line."""
    if prepare is not None:
        prepare(data)
    try:
        return model.model_validate(data)
    except ValidationError as e:
        raise ValueError(describe_errors(path, text, e, what, skip_keys)) from None


def describe_errors(
    path: Path, text: str, error: ValidationError, what: str, skip_keys: Collection[str] = ()
) -> str:
    lines = []
    for err in error.errors():
        loc = tuple(str(part) for part in err["loc"])
        if err["type"] in ("union_tag_invalid", "union_tag_not_found"):
            loc = (*loc, "kind")
        line = find_line(text, loc, skip_keys)
        where = f"line {line}" if line else "line ?"
        key = ".".join(loc) if loc else "(top level)"
        lines.append(f"{path}, {where}: {key}: {err['msg']}")
    return f"{path}: invalid {what}:\n  " + "\n  ".join(lines)


def find_line(text: str, loc: tuple[str, ...], skip_keys: Collection[str] = ()) -> int | None:
    """Best-effort line number (1-based) of a key path in a TOML text; None if absent.

    ``skip_keys``: parts of a validation location that are not TOML keys (a union's tag values).
    """
    keys = [k for k in loc if not k.isdigit() and k not in skip_keys]
    if not keys:
        return None
    table: list[str] = []
    best: int | None = None
    header = re.compile(r"^\s*\[+\s*([^\]]+?)\s*\]+\s*(#.*)?$")
    for number, line in enumerate(text.splitlines(), start=1):
        m = header.match(line)
        if m:
            table = [part.strip().strip('"') for part in m.group(1).split(".")]
            if table == keys:
                best = number
            continue
        m = re.match(r"^\s*([A-Za-z0-9_\-\".]+)\s*=", line)
        if not m:
            continue
        full = table + [part.strip().strip('"') for part in m.group(1).split(".")]
        if full == keys:
            return number
        if best is None and len(full) >= 1 and full == keys[: len(full)]:
            best = number  # the enclosing key (e.g. an inline table)
    if best is None and len(keys) > 1:
        return find_line(text, loc[:-1], skip_keys)
    return best
