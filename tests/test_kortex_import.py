"""`load_kortex_api` turns any failure to import Kinova's package into the promised one line: its
wheel pins protobuf 3.5.1, which fails on Python 3.10 and later with an AttributeError (not an
ImportError); the real-robot bridge then exits 2 with one line, no traceback."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from shared.devices.kortex import KortexUnavailableError, load_kortex_api

ROOT = Path(__file__).resolve().parents[1]
REAL_ROBOT = ROOT / "config" / "real-robot.toml"
# What protobuf 3.5.1 does on import under Python >= 3.10.
BROKEN = "import collections\ncollections.MutableMapping  # AttributeError on Python >= 3.10\n"


def _broken_package(tmp_path: Path) -> Path:
    package = tmp_path / "kortex_api"
    (package / "autogen" / "client_stubs").mkdir(parents=True)
    (package / "__init__.py").write_text(BROKEN)
    return tmp_path


def test_a_broken_kortex_api_is_one_clear_error(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.syspath_prepend(str(_broken_package(tmp_path)))
    for name in [m for m in sys.modules if m.startswith("kortex_api")]:
        monkeypatch.delitem(sys.modules, name)
    with pytest.raises(KortexUnavailableError) as error:
        load_kortex_api()
    text = str(error.value)
    assert "AttributeError" in text and "protobuf 3.5.1" in text and "pip install kortex_api-" in text
    assert "\n" not in text


def test_the_real_robot_bridge_with_a_broken_kortex_api_exits_2_with_one_line(tmp_path: Path) -> None:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(_broken_package(tmp_path)), str(ROOT)])}
    result = subprocess.run(
        [sys.executable, "-m", "services.cli", "service", "bridge", "--config", str(REAL_ROBOT)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
        env=env,
    )
    assert result.returncode == 2, result.stderr
    assert "Traceback" not in result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "fails to import (AttributeError" in lines[0], result.stderr
