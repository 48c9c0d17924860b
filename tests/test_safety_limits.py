"""Bounds from the task and sane limits: the bridge holds every axis within the graph's vmax (v_x)
and its multiples (the rest), in simulation too; a graph that weakens a watchdog or a bound past its
sane limit is refused naming the file, the line and the key, unless it says ``unsafe_override``,
which the summary then reports."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from services.bridge import BridgeNode
from services.cli import main
from services.graph import DEFAULT_GRAPH, FEATURE_GRAPH, build_node, load_graph
from services.safety_limits import ARM_MAX_LINEAR_MPS, problems, task_bounds, waived
from shared.messages import AppliedReason, AppliedTwist, Header, TwistCommand
from vbt_config import CONFIG_DIR

SHIPPED = sorted(CONFIG_DIR.glob("*.toml"))
CONTROLLER = "c0ffee"  # the controller's session id the bridge binds to


@pytest.mark.parametrize("path", SHIPPED, ids=[p.name for p in SHIPPED])
def test_every_shipped_graph_keeps_the_sane_limits(path: Path) -> None:
    graph = load_graph(path)
    assert not graph.unsafe_override and problems(graph) == [] and waived(graph) == []
    bounds = task_bounds(graph)
    vmax = graph.vmax_mps()
    assert bounds.upper[0] == pytest.approx(vmax) and bounds.lower[0] == pytest.approx(-vmax)
    m = graph.bridge.vmax_multiples
    for axis in range(1, 6):
        assert bounds.upper[axis] <= m[axis - 1] * vmax + 1e-12
        assert bounds.lower[axis] >= -m[axis - 1] * vmax - 1e-12
        assert bounds.upper[axis] <= graph.bridge.twist_upper[axis]


def test_the_simulated_bridge_clamps_to_the_task_not_to_the_authors_box() -> None:
    graph = load_graph(FEATURE_GRAPH).with_changes(scenario="hexagon")  # vmax 0.4 cm/s
    vmax = graph.vmax_mps()
    bridge = build_node("bridge", graph)
    assert isinstance(bridge, BridgeNode)
    bridge.start(0)
    bridge.on_sessions("controller", {CONTROLLER: 1}, 0)  # bound to this controller's session
    bridge.on_graph_ready(0)
    wild = np.array([1.0, -0.1, 0.01, 0.0, 0.1, 1.0])  # the authors' box: the old simulation bounds
    header = Header(stamp_ns=1, seq=1, sender=CONTROLLER, epoch=1)
    (emit,) = bridge.on_input("twist", TwistCommand(header=header, twist=wild), 1)
    applied = emit.message
    assert isinstance(applied, AppliedTwist) and applied.reason is AppliedReason.CLAMPED
    m = graph.bridge.vmax_multiples
    expected = [vmax, -m[0] * vmax, min(0.01, m[1] * vmax), 0.0, min(0.1, m[3] * vmax), min(1.0, m[4] * vmax)]
    np.testing.assert_allclose(applied.twist, expected)
    assert abs(applied.twist[0]) <= vmax and abs(applied.twist[1]) < 0.1  # v_y: 1.2 cm/s, not 10
    bridge.close()

    # A slower task, tighter bounds: the same command is held to 0.2 cm/s.
    slow = graph.with_changes(vmax_mps=0.002)
    assert task_bounds(slow).upper[:2] == pytest.approx((0.002, m[0] * 0.002))


UNSAFE = [
    ("[bridge]\ndeadman_s = 1e9", "bridge.deadman_s", "1e+09 s is past the sane limit of 0.5 s"),
    ("[bridge]\ntwist_upper = [100.0, 0.1, 0.01, 0.0, 0.1, 1.0]", "bridge.twist_upper", "v_x 100 m/s"),
    ("[controller.safety]\nmax_measurement_age_s = 1e9", "controller.safety.max_measurement_age_s", "1 s"),
    ("[estimator]\nmax_joint_state_age_s = 5.0", "estimator.max_joint_state_age_s", "5 s is past"),
    ("[controller.safety]\nmax_estimate_periods = 1000", "controller.safety.max_estimate_periods", "20 s"),
    ("[controller]\nvmax_mps = 0.9", "controller.vmax_mps", "0.9 m/s is past the sane limit"),
    (
        "[bridge]\nvmax_multiples = [1.0, 2.5, 0.0, 25.0, 250.0]\ntwist_lower = [-0.5, 0.05, 0, 0, 0, 0]",
        "bridge.vmax_multiples",
        "leave v_y no range",
    ),
]


BASE = """robot = "sim"
nodes = ["bridge", "features", "estimator", "controller", "referee"]

[simulation]
scenario = "straight-edge"

[estimator]
inputs = { measurement = "features/measurement" }

[controller.safety]
resume = "auto"
"""


def _graph_file(tmp_path: Path, extra: str, override: bool = False) -> Path:
    """A feature-level graph with ``extra`` TOML (its first line a table header) merged in."""
    table = extra.partition("\n")[0]
    text = BASE.replace(table, extra, 1) if table in BASE else f"{BASE}\n{extra}\n"
    if override:
        text = "unsafe_override = true\n" + text
    path = tmp_path / "graph.toml"
    path.write_text(text)
    return path


@pytest.mark.parametrize(("extra", "key", "message"), UNSAFE, ids=[u[1] for u in UNSAFE])
def test_a_graph_past_a_sane_limit_is_refused_naming_file_line_and_key(
    tmp_path: Path, extra: str, key: str, message: str
) -> None:
    path = _graph_file(tmp_path, extra)
    with pytest.raises(ValueError) as error:
        load_graph(path)
    text = str(error.value)
    line = next(
        i for i, t in enumerate(path.read_text().splitlines(), 1) if t.startswith(key.rsplit(".", 1)[1])
    )
    assert f"{path}, line {line}: {key}: " in text and message in text and "unsafe_override = true" in text
    graph = load_graph(_graph_file(tmp_path, extra, override=True))  # allowed, and said
    assert graph.unsafe_override and any(w.startswith(f"{key}: ") for w in waived(graph))


def test_an_overridden_limit_is_in_the_run_summary(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = _graph_file(tmp_path, "[bridge]\ndeadman_s = 0.8", override=True)
    out = tmp_path / "out"
    assert main(["run", "straight-edge", "--config", str(path), "--trials", "1", "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert [w.split(":")[0] for w in summary["unsafe_override"]] == ["bridge.deadman_s"]
    assert "warning: unsafe_override: bridge.deadman_s" in capsys.readouterr().err
    clean = load_graph(DEFAULT_GRAPH)
    assert waived(clean) == [] and ARM_MAX_LINEAR_MPS == 0.5
