"""The graph files: the shipped ones load, and a bad one is an error naming the file, line, field."""

from pathlib import Path

import pytest

from services.graph import DEFAULT_GRAPH, FEATURE_GRAPH, SERVICES, GraphConfig, build_nodes, load_graph
from vbt_config import CONFIG_DIR


@pytest.mark.parametrize("path", sorted(CONFIG_DIR.glob("*.toml")), ids=lambda p: p.name)
def test_shipped_graphs_load(path: Path) -> None:
    graph = load_graph(path)
    assert set(graph.nodes) <= set(SERVICES)


def test_the_default_graph_is_the_six_services_and_the_referee() -> None:
    graph = load_graph(DEFAULT_GRAPH)
    assert set(graph.nodes) == {
        "sensor",
        "segmenter",
        "estimator",
        "controller",
        "bridge",
        "logger",
        "referee",
    }
    assert graph.simulation is not None and graph.simulation.scenario == "s-shape"
    features = load_graph(FEATURE_GRAPH)
    assert "features" in features.nodes and "sensor" not in features.nodes
    assert features.estimator.inputs == {"measurement": "features/measurement"}


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "graph.toml"
    path.write_text(text)
    return path


# A valid feature-level graph, 4 lines; the cases below add to it.
BASE = (
    'nodes = ["bridge", "features", "estimator", "controller", "referee"]\n'
    "[simulation]\n"
    "[estimator]\n"
    'inputs = { measurement = "features/measurement" }\n'
)


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ('nodes = ["bridge", "teleporter"]\n', ["line 1", "nodes", "teleporter"]),
        ('robot = "Sim Robot"\n' + BASE, ["line 1", "robot", "key segment"]),
        (BASE + "[bridge]\nrate_hz = -5\n", ["line 6", "bridge.rate_hz"]),
        (BASE + "[bridge]\ndeadmans = 0.1\n", ["line 6", "bridge.deadmans"]),
        (BASE + "[controller.safety]\nresume = 'sometimes'\n", ["line 6", "controller.safety.resume"]),
        ('nodes = ["features", "bridge"]\n', ["[simulation]"]),
        (
            'nodes = ["bridge", "features", "estimator", "controller", "referee"]\n[simulation]\n',
            ["estimator.inputs.measurement", "segmenter/measurement", "no service"],
        ),
        (
            BASE.replace("features/measurement", "bridge/joint_state"),
            ["estimator.inputs.measurement", "needs ContourMeasurement", "JointState"],
        ),
        (BASE + '[bus]\nconnect = ["localhost:7447"]\n', ["line 6", "bus.connect", "tcp/127.0.0.1:7447"]),
        ('nodes = ["bridge"\n', ["invalid TOML"]),
    ],
)
def test_bad_graphs_name_the_file_line_and_field(tmp_path: Path, text: str, expected: list[str]) -> None:
    path = write(tmp_path, text)
    with pytest.raises(ValueError) as error:
        load_graph(path)
    message = str(error.value)
    assert str(path) in message
    for part in expected:
        assert part in message, message


def test_a_missing_file_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="no such graph file"):
        load_graph(tmp_path / "nope.toml")


def test_scenario_paths_are_relative_to_the_graph_file(tmp_path: Path) -> None:
    (tmp_path / "edge.csv").write_text("x,y\n0,0\n0.05,0\n")
    graph = load_graph(write(tmp_path, BASE.replace("[simulation]", '[simulation]\nscenario = "edge.csv"')))
    assert graph.require_simulation("test").load_scenario().name == "edge"


def test_changes_from_the_command_line_are_validated_and_round_trip_through_json(tmp_path: Path) -> None:
    graph = load_graph(DEFAULT_GRAPH).with_changes(scenario="hexagon", controller="ibvs", vmax_mps=0.004)
    assert graph.vmax_mps() == 0.004 and graph.controller.name == "ibvs"
    with pytest.raises(ValueError):
        graph.with_changes(controller="pid")
    path = tmp_path / "graph.json"
    path.write_text(graph.to_json())
    assert load_graph(path) == graph


def test_the_feature_graph_builds_its_nodes_in_graph_order() -> None:
    graph = load_graph(FEATURE_GRAPH)
    nodes = build_nodes(graph)
    assert (
        [n.service for n in nodes]
        == graph.nodes
        == ["bridge", "features", "estimator", "controller", "referee"]
    )
    assert isinstance(graph, GraphConfig)
