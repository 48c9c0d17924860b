"""Drill (e): the services over two network namespaces, the router between them, a 2 s link cut."""

from __future__ import annotations

import importlib.util
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _drill() -> Any:
    spec = importlib.util.spec_from_file_location(
        "drill_multihost", ROOT / "benchmarks" / "drill_multihost.py"
    )
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_a_link_cut_between_hosts_stops_the_arm_and_the_run_resumes_and_completes() -> None:
    drill = _drill()
    reason = drill.unavailable()
    if reason is not None:
        pytest.skip(f"network namespaces cannot be made here: {reason}")
    result = drill.run(long=False)
    assert result["moving_before_cut"], result.get("log_tail")
    # From one deadman period after the cut to its end the arm's joints stand still.
    assert result["joint_states_during_cut"] > 0 and result["max_joint_speed_during_cut_rad_s"] == 0.0, result
    assert result["safety_stop_after_cut"] and result["resumed_after_stop"], result
    assert result["completed"], result
    assert result["passed"]
