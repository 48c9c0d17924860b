"""Tuned gains files: what `vbt tune` chose for a controller, as config overrides.

A gains file is TOML with a ``[gains]`` table (the search's multipliers, for the record) and an
``[overrides]`` table (fields of the controller's config). The shipped ones are
``config/controllers/NAME.toml``; `vbt tune` writes new ones elsewhere (``runs/tune``).
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

from vbt_config import CONFIG_DIR

TUNED_DIR = CONFIG_DIR / "controllers"


def load_tuned_overrides(controller: str, path: str | Path | None = None) -> dict[str, Any]:
    """The config overrides in a gains file: ``path``, or the shipped file of ``controller``
    ({} if that controller ships none). A given file that is missing or malformed is an error."""
    if path is None:
        file = TUNED_DIR / f"{controller}.toml"
        if not file.exists():
            return {}
    else:
        file = Path(path).expanduser()
        if not file.is_file():
            raise ValueError(f"{file}: no such gains file")
    try:
        data = tomllib.loads(file.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as error:
        raise ValueError(f"{file}: cannot read: {error}") from error
    except tomllib.TOMLDecodeError as error:
        raise ValueError(f"{file}: not valid TOML: {error}") from error
    named = data.get("controller")
    if named is not None and named != controller:
        raise ValueError(f"{file}: holds the gains of {named!r}, not of {controller!r}")
    overrides = data.get("overrides")
    if not isinstance(overrides, dict):
        raise ValueError(f"{file}: needs an [overrides] table")
    return {k: tuple(v) if isinstance(v, list) else v for k, v in overrides.items()}
