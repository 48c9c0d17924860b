"""The pipeline's graph: which services run, their parameters and rates, how they are wired.

A graph is one TOML file in config/ (``config/sim.toml``: the six services and the referee on the
simulator, images in the loop; ``config/sim-features.toml``: the same at feature level;
``config/compose.toml``: the simulation as docker compose runs it). :class:`GraphConfig`
validates it; every error names the file, the line and the field. :func:`build_nodes` makes the
node of each service; the same nodes run in one process on simulated time (``vbt run``,
:func:`services.tools.run.run_trial`) or one per process over Zenoh (``vbt service``, ``vbt up``).

Graph order (the in-process executor's order at one instant, and the supervisor's start order):
bridge, sensor, segmenter, features, estimator, controller, referee, logger, ros2 (off by default:
``config/ros2.toml`` turns it on).
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import Field, PrivateAttr, ValidationError, field_validator, model_validator

from services import (
    bridge,
    controller,
    estimator,
    features,
    logger,
    referee,
    ros2,
    safety_limits,
    segmenter,
    sensor,
)
from services.bridge import BridgeConfig
from services.controller import ControllerNodeConfig
from services.estimator import EstimatorConfig
from services.features import FeaturesConfig
from services.logger import LoggerConfig
from services.referee import RefereeConfig
from services.ros2 import Ros2Config
from services.segmenter import SegmenterConfig
from services.sensor import SensorConfig
from shared.messages import Message
from shared.pipeline.config import BusConfig, Strict, check_robot_name
from shared.pipeline.node import Node
from shared.pipeline.sim_executor import Link
from shared.sim.scenarios import Scenario, load_scenario
from shared.tactile_model import TactileModel
from shared.tomlconfig import read_toml, validate_toml
from vbt_config import CONFIG_DIR

SERVICES = (
    "bridge", "sensor", "segmenter", "features", "estimator", "controller", "referee", "logger", "ros2",
)  # fmt: skip
SIMULATION_ONLY = ("features", "referee")
DEFAULT_GRAPH = CONFIG_DIR / "sim.toml"
FEATURE_GRAPH = CONFIG_DIR / "sim-features.toml"


class LinkConfig(Strict):
    latency_s: tuple[float, float] = (0.0, 0.0)
    drop_probability: float = Field(0.0, ge=0.0, lt=1.0)

    def link(self) -> Link:
        return Link(self.latency_s, self.drop_probability)


class SimulationConfig(Strict):
    """What a simulated run is: the scenario (a name, a TOML file or a contour CSV), the trial
    (its start pose and pushes) and the seed; and, for the in-process executor, how streams
    travel beyond what the scenario's measurement model says."""

    scenario: str = "s-shape"
    trial: int = Field(1, ge=1)
    seed: int = 0
    links: dict[str, LinkConfig] = Field(default_factory=dict)
    _scenario: Scenario | None = PrivateAttr(None)

    def load_scenario(self) -> Scenario:
        if self._scenario is None:
            self._scenario = load_scenario(self.scenario)
        return self._scenario


class GraphConfig(Strict):
    robot: str = "sim"
    nodes: list[str]
    # Each service (and `vbt router`) ends by itself once the referee reports (docker compose's
    # graph; `vbt up` ends its services itself): services/run_end.py.
    end_with_referee: bool = False
    # Lets settings past the sane limits of services/safety_limits.py through (reported in the
    # log and the summary); never on a real robot.
    unsafe_override: bool = False
    bus: BusConfig = BusConfig()
    simulation: SimulationConfig | None = None
    bridge: BridgeConfig = BridgeConfig()
    sensor: SensorConfig = SensorConfig()
    segmenter: SegmenterConfig = SegmenterConfig()
    features: FeaturesConfig = FeaturesConfig()
    estimator: EstimatorConfig = EstimatorConfig()
    controller: ControllerNodeConfig = ControllerNodeConfig()
    referee: RefereeConfig = RefereeConfig()
    logger: LoggerConfig = LoggerConfig()
    ros2: Ros2Config = Ros2Config()

    @field_validator("robot")
    @classmethod
    def _robot(cls, value: str) -> str:
        return check_robot_name(value)

    @field_validator("nodes")
    @classmethod
    def _nodes(cls, value: list[str]) -> list[str]:
        unknown = [n for n in value if n not in SERVICES]
        if unknown:
            raise ValueError(f"unknown services {unknown}; the services are {', '.join(SERVICES)}")
        if len(set(value)) != len(value) or not value:
            raise ValueError(f"list each service once (and at least one), got {value}")
        return sorted(value, key=SERVICES.index)

    @model_validator(mode="after")
    def _wiring(self) -> GraphConfig:
        sim_only = [n for n in self.nodes if n in SIMULATION_ONLY]
        if sim_only and self.simulation is None:
            raise ValueError(f"{sim_only} run in simulation only: the graph needs a [simulation] table")
        if "sensor" in self.nodes and self.sensor.source == "sim" and self.simulation is None:
            raise ValueError("sensor.source = 'sim' needs a [simulation] table")
        # Every input reads a stream that a node of the graph publishes, with the right message type.
        streams = {f"{n}/{s}": spec.message for n in self.nodes for s, spec in node_class(n).outputs.items()}
        for name in self.nodes:
            cls = node_class(name)
            overrides = getattr(self, name).inputs
            for port, spec in cls.inputs.items():
                source = overrides.get(port, spec.source)
                if source not in streams and not spec.required and port not in overrides:
                    continue  # an optional input the graph has no publisher of
                if source not in streams:
                    raise ValueError(
                        f"{name}.inputs.{port} reads {source!r}, which no service of this graph publishes "
                        f"(the graph's streams: {', '.join(sorted(streams))})"
                    )
                if streams[source] is not spec.message:
                    raise ValueError(
                        f"{name}.inputs.{port} needs {spec.message.__name__}, {source!r} carries "
                        f"{streams[source].__name__}"
                    )
            unknown = sorted(set(overrides) - set(cls.inputs))
            if unknown:
                raise ValueError(f"{name}.inputs: no port {unknown}; its ports are {sorted(cls.inputs)}")
        return self

    @model_validator(mode="after")
    def _safety_limits(self) -> GraphConfig:
        safety_limits.check(self)  # a ValidationError naming each key past its limit
        return self

    # --- what the nodes ask of the graph ----------------------------------------------------------

    def require_simulation(self, what: str) -> SimulationConfig:
        if self.simulation is None:
            raise ValueError(f"{what} needs a [simulation] table in the graph")
        return self.simulation

    def scenario(self) -> Scenario | None:
        return None if self.simulation is None else self.simulation.load_scenario()

    def vmax_mps(self) -> float:
        """The controller's v_max: its own setting, else the scenario's."""
        if self.controller.vmax_mps is not None:
            return self.controller.vmax_mps
        scenario = self.scenario()
        if scenario is None:
            raise ValueError("controller.vmax_mps is needed when the graph has no [simulation] scenario")
        return scenario.vmax_mps

    def xi_desired(self) -> np.ndarray:
        return np.asarray(self.controller.overrides.get("xi_desired", (0.0, 0.0, 0.0, 0.020)), dtype=float)

    @cached_property
    def stream_types(self) -> dict[str, type[Message]]:
        """Every stream of the graph ("service/stream") and its message type."""
        return {f"{n}/{s}": spec.message for n in self.nodes for s, spec in node_class(n).outputs.items()}

    def sim_links(self) -> dict[str, Link]:
        """How streams travel in the in-process executor: at image level the scenario's dropped
        frames and the segmenter's latency (feature level: the simulated features model both),
        then the graph's own [simulation.links]."""
        links: dict[str, Link] = {}
        scenario = self.scenario()
        if scenario is not None and "sensor" in self.nodes and "segmenter" in self.nodes:
            m = scenario.measurement
            links["sensor/frame"] = Link(drop_probability=m.drop_probability)
            links["segmenter/measurement"] = Link(latency_s=m.latency_s)
        if self.simulation is not None:
            links.update({k: v.link() for k, v in self.simulation.links.items()})
        return links

    def with_changes(
        self,
        *,
        scenario: str | None = None,
        controller: str | None = None,
        vmax_mps: float | None = None,
        trial: int | None = None,
        seed: int | None = None,
        out_dir: str | None = None,
        nodes: Sequence[str] | None = None,
        source: str | None = None,
    ) -> GraphConfig:
        """A copy with the command line's changes, validated again (``source``: the sensor's
        camera, ``--source``, which wins over the graph file's)."""
        data = self.model_dump(mode="json")
        if scenario is not None or trial is not None or seed is not None:
            sim = data.get("simulation") or {}
            if scenario is not None:
                sim["scenario"] = scenario
            if trial is not None:
                sim["trial"] = trial
            if seed is not None:
                sim["seed"] = seed
            data["simulation"] = sim
        if controller is not None:
            data["controller"]["name"] = controller
        if vmax_mps is not None:
            data["controller"]["vmax_mps"] = vmax_mps
        if out_dir is not None:
            data["logger"]["out_dir"] = out_dir
        if nodes is not None:
            data["nodes"] = list(nodes)
        if source is not None:
            data["sensor"]["source"] = source
        try:
            return GraphConfig.model_validate(data)
        except ValidationError as error:  # what the command line asked for, in its own words
            problems = "; ".join(
                f"{'.'.join(str(p) for p in e['loc']) or 'graph'}: {e['msg']}" for e in error.errors()[:3]
            )
            raise ValueError(problems) from None

    def to_json(self) -> str:
        return json.dumps(self.model_dump(mode="json"), indent=2)


def node_class(name: str) -> type[Node]:
    classes: dict[str, type[Node]] = {
        "bridge": bridge.BridgeNode,
        "sensor": sensor.SensorNode,
        "segmenter": segmenter.SegmenterNode,
        "features": features.FeaturesNode,
        "estimator": estimator.EstimatorNode,
        "controller": controller.ControllerNode,
        "referee": referee.RefereeNode,
        "logger": logger.LoggerNode,
        "ros2": ros2.Ros2Node,
    }
    return classes[name]


def _resolve_bus_paths(data: dict[str, Any], base: Path) -> None:
    """The graph file's credentials and certificate paths, relative to the file's folder."""
    bus = data.get("bus")
    if not isinstance(bus, dict):
        return

    def resolve(value: Any) -> Any:
        if isinstance(value, str) and value and not Path(value).expanduser().is_absolute():
            return str(base.resolve() / value)
        return value

    bus["credentials"] = resolve(bus.get("credentials", ""))
    tls = bus.get("tls")
    if isinstance(tls, dict):
        for name in ("root_ca_certificate", "certificate", "private_key"):
            if name in tls:
                tls[name] = resolve(tls[name])


def _prepare(data: dict[str, Any], base: Path) -> None:
    """Paths in the graph file are relative to the file."""
    _resolve_bus_paths(data, base)
    sim = data.get("simulation")
    if isinstance(sim, dict) and isinstance(sim.get("scenario"), str):
        candidate = Path(sim["scenario"]).expanduser()
        if candidate.suffix.lower() in (".toml", ".csv") and not candidate.is_absolute():
            sim["scenario"] = str((base / candidate).resolve())


def load_graph(path: str | Path | None = None) -> GraphConfig:
    """The graph in ``path`` (TOML, or the JSON `vbt up` writes); ValueError naming the file,
    the line and the field."""
    p = Path(path).expanduser() if path is not None else DEFAULT_GRAPH
    if not p.is_file():
        raise ValueError(f"{p}: no such graph file")
    if p.suffix.lower() == ".json":
        try:
            data = json.loads(p.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as error:
            raise ValueError(f"{p}: cannot read the graph: {error}") from None
        text = ""
    else:
        data, text = read_toml(p)
    return validate_toml(GraphConfig, data, p, text, "graph", prepare=lambda d: _prepare(d, p.parent))


NodeFactory = Callable[[GraphConfig, TactileModel], Node]


def build_node(name: str, graph: GraphConfig, model: TactileModel | None = None) -> Node:
    """The node of one service of the graph (``model`` is shared in one process)."""
    model = model or TactileModel()
    if name == "bridge":
        return bridge.build(graph)
    if name == "sensor":
        return sensor.build(graph)
    if name == "segmenter":
        return segmenter.build_segmenter(graph.segmenter, model)
    if name == "features":
        return features.build(graph, model)
    if name == "estimator":
        return estimator.build(graph, model)
    if name == "controller":
        return controller.build(graph, model)
    if name == "referee":
        return referee.build(graph, model)
    if name == "logger":
        return logger.build(graph)
    if name == "ros2":
        return ros2.build(graph)
    raise ValueError(f"unknown service {name!r}; the services are {', '.join(SERVICES)}")


def build_nodes(graph: GraphConfig, names: Sequence[str] | None = None) -> list[Node]:
    """The graph's nodes (all, or ``names``), in graph order, sharing one tactile model."""
    model = TactileModel()
    return [build_node(n, graph, model) for n in (names or graph.nodes)]
