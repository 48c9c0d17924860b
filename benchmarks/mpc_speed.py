"""Speed of VBT-MPC in a closed-loop `s-shape` run through the graph, against IPOPT on the same problems.

Runs trial 1 of the `s-shape` scenario at feature level (config/sim-features.toml: bridge,
features, estimator, controller, referee) as `vbt run` does, in one process on simulated time
(:class:`services.tools.run.SimTrial`), with the default (real-time iteration) MPC, and times
every MPC step and every node handler (``on_input``, ``on_timer``). A second run hands each step's
estimate also to a twin controller that solves the full nonlinear problem with IPOPT (its own warm
start, its own previous twist), so both solve the same sequence of problems in the same run.

Speed against real time: ``realtime_factor`` is the whole closed loop through the graph
(simulated seconds per wall second of the run, executor included); ``simulator_realtime_factor``
counts only the simulator's nodes (bridge: the simulated arm; features: the touch world and the
simulated measurements), which is what a controller under test is run against.
``closed_loop_ms_per_step`` is the time each node's handlers take per control period (50 Hz), and
``executor`` the rest of the wall time (scheduling, delivering messages); ``estimator_ms_per_step``
and ``controller_ms_per_step`` split the two heaviest nodes (the EKF's predict and update, the
sensor twist, the controller's step; ``rest``: messages and bookkeeping).

The machine may be shared, so the closed loop runs ``--repeats`` times (median of each figure)
and, interleaved with it in the same process, the same trial in each of ``VARIANTS`` (the
simulated arm's numpy integration instead of its compiled step; the EKF's prediction compiled;
the referee at half its rate; the graph with its logger recording every message, as `vbt run`
does, which the others leave out; the same with the raw channels only, no Foxglove views):
``variants`` gives each one's bridge and estimator cost and real-time factor, and their ratios
to the code as it is, run by run, which a busy machine disturbs far less than the absolute
numbers (and what the variant does to the trial's RMSE).

About two minutes on one free core (fifteen closed-loop runs, then the IPOPT run, about
half of it; ``--no-ipopt`` skips that, ``--no-variants`` the variants, ``--seconds S`` cuts each run;
``--no-codegen`` runs the MPC's interpreted CasADi functions instead of the compiled ones;
``--noise white`` the paper's white measurement noise instead of the scenario's model). Prints
one line of JSON at the end ("codegen": what the MPC compiled, see ``VbtMpc.compiled``):
{"mpc_step_ms": {"median", "p99"}, "codegen", "ipopt_ms": {"median", "p99"}, "speedup_vs_ipopt",
 "realtime_factor", "simulator_realtime_factor", "closed_loop_ms_per_step": {...},
 "estimator_ms_per_step": {...}, "controller_ms_per_step": {...}, "variants": {...}, ...}
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.controller import ControllerNode
from services.graph import FEATURE_GRAPH, GraphConfig, load_graph
from services.tools.run import SimTrial, trial_graph
from shared.controllers import Controller, ControlOutput, make_controller
from shared.controllers.gains import load_tuned_overrides
from shared.estimator import FeatureEKF
from shared.estimator_codegen import compiled_propagate
from shared.sim.scenarios import load_scenario
from shared.tactile_model import TactileModel

SIMULATOR_NODES = ("bridge", "features")  # the simulated arm, touch world and measurements


class NodeTimes:
    """Wall time of each node's handlers, by service, and of chosen methods of the objects they
    use (wraps the instances' bound methods, which are looked up at each call)."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}

    def wrap(self, name: str, fn: Callable[..., Any]) -> Callable[..., Any]:
        def timed(*args: Any, **kwargs: Any) -> Any:
            start = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - start

        return timed

    def instrument(self, trial: SimTrial) -> None:
        for name, node in trial.nodes.items():
            node.on_input = self.wrap(name, node.on_input)  # type: ignore[method-assign]
            node.on_timer = self.wrap(name, node.on_timer)  # type: ignore[method-assign]
            if node.records_all:
                node.on_record = self.wrap(name, node.on_record)  # type: ignore[method-assign]
        estimator = trial.nodes["estimator"]
        ekf = estimator.ekf  # type: ignore[attr-defined]
        for method in ("predict", "update"):
            setattr(ekf, method, self.wrap(f"estimator.{method}", getattr(ekf, method)))
        kinematics = estimator.kinematics  # type: ignore[attr-defined]
        kinematics.sensor_twist = self.wrap("estimator.sensor_twist", kinematics.sensor_twist)


def split(times: NodeTimes, node: str, parts: tuple[str, ...], periods: float) -> dict[str, float]:
    """A node's time per period [ms] by part (``rest``: what its handlers spent elsewhere)."""
    out = {p: times.seconds.get(f"{node}.{p}", 0.0) / periods * 1e3 for p in parts}
    out["rest"] = max(times.seconds.get(node, 0.0) / periods * 1e3 - sum(out.values()), 0.0)
    return out


class TimedController:
    """The controller node's controller, its step times kept; with a twin, an IPOPT solve of the
    same problem at every step. Everything else goes to the wrapped controller."""

    def __init__(self, controller: Controller, twin: Controller | None = None) -> None:
        self.controller = controller
        self.twin = twin
        self.mpc_ms: list[float] = []
        self.ipopt_ms: list[float] = []

    def __getattr__(self, name: str) -> Any:
        return getattr(self.controller, name)

    def step(self, t: float, x: np.ndarray, **kwargs: Any) -> ControlOutput:
        out = self.controller.step(t, x, **kwargs)
        self.mpc_ms.append(out.solve_time_s * 1e3)
        if self.twin is not None:
            start = time.perf_counter()
            self.twin.step(t, x, **kwargs)
            self.ipopt_ms.append((time.perf_counter() - start) * 1e3)
        return out

    def reset(self) -> None:
        self.controller.reset()
        if self.twin is not None:
            self.twin.reset()

    # note_applied goes to the real controller only: the twin keeps its own previous twist (the
    # applied one is RTI's, and telling the twin would reset its warm start at every step).


def stats(values: list[float]) -> dict[str, float]:
    a = np.asarray(values[1:])  # the first step after the start does extra iterations
    return {"median": round(float(np.median(a)), 3), "p99": round(float(np.percentile(a, 99)), 3)}


def controller_node(trial: SimTrial) -> ControllerNode:
    node = trial.nodes["controller"]
    assert isinstance(node, ControllerNode)
    return node


def numpy_arm(trial: SimTrial) -> None:
    """The simulated arm integrates with numpy instead of its compiled step (the reference)."""
    trial.nodes["bridge"].arm.arm.compiled = False  # type: ignore[attr-defined]


def compiled_ekf(trial: SimTrial) -> None:
    """The EKF's prediction step compiled (shared/estimator_codegen.py), as the estimator would
    run it with the hook of that module's docstring."""
    ekf = trial.nodes["estimator"].ekf  # type: ignore[attr-defined]
    fast = compiled_propagate(ekf)
    if fast is not None:
        ekf._propagate = fast


def ekf_compiled_already() -> bool:
    """Whether the estimator runs the compiled prediction itself (then that variant is the code
    as it is, and is left out)."""
    return "_propagate" in FeatureEKF(TactileModel()).__dict__


def referee_25hz(trial: SimTrial) -> None:
    """The referee's ground truth at 25 Hz instead of 50 (its metrics then sample half as often)."""
    trial.nodes["referee"].rate_hz = 25.0


def raw_channels_only(trial: SimTrial) -> None:
    """The logger without Foxglove's views: the raw channels alone (``[logger] views = false``)."""
    logger = trial.nodes["logger"]
    logger.config = logger.config.model_copy(update={"views": False})  # type: ignore[attr-defined]


# The variants run beside the code as it is, interleaved: what each change is worth. RECORDED is
# the graph with its logger, recording every message as `vbt run` does (the others run without);
# RECORDED_RAW the same without the views.
RECORDED = "recorded, as vbt run"
RECORDED_RAW = "recorded, raw channels only"
VARIANTS: dict[str, Callable[[SimTrial], None] | None] = {
    "as is": None,
    "numpy arm": numpy_arm,
    "compiled EKF prediction": compiled_ekf,
    "referee at 25 Hz": referee_25hz,
    RECORDED: None,
    RECORDED_RAW: raw_channels_only,
}


def closed_loop(
    graph: GraphConfig, variant: Callable[[SimTrial], None] | None = None, until_s: float | None = None
) -> dict[str, Any]:
    """One closed-loop trial through the graph (to its end, or ``until_s`` [s] of simulated time),
    every node timed, ``variant`` applied first."""
    trial = SimTrial(graph)
    if variant is not None:
        variant(trial)
    node = controller_node(trial)
    timed = TimedController(node.controller)
    node.controller = timed  # type: ignore[assignment]
    times = NodeTimes()
    times.instrument(trial)
    try:
        trial.run(until_s)
    finally:
        trial.close()
    wall = trial.wall_time_s
    simulated = trial.executor.elapsed_s
    periods = max(simulated * graph.controller.rate_hz, 1.0)
    nodes = {k: v for k, v in times.seconds.items() if "." not in k}
    simulator = sum(nodes.get(k, 0.0) for k in SIMULATOR_NODES)
    per_step = {k: v / periods * 1e3 for k, v in nodes.items()}
    per_step["executor"] = max(wall - sum(nodes.values()), 0.0) / periods * 1e3
    controller = {"step": sum(timed.mpc_ms) / periods}  # the controller's own solve-time figure
    controller["rest"] = max(per_step.get("controller", 0.0) - controller["step"], 0.0)
    return {
        "realtime_factor": simulated / wall,
        "simulator_realtime_factor": simulated / max(simulator, 1e-9),
        "closed_loop_ms_per_step": per_step,
        "estimator_ms_per_step": split(times, "estimator", ("predict", "update", "sensor_twist"), periods),
        "controller_ms_per_step": controller,
        "mpc_ms": timed.mpc_ms,
        "codegen": getattr(timed.controller, "compiled", None),
        "rmse": trial.referee.metrics().rmse,  # type: ignore[attr-defined]
        "trial": {
            "end": trial.referee.end_reason,  # type: ignore[attr-defined]
            "simulated_s": round(simulated, 2),
            "wall_s": round(wall, 2),
            "mpc_steps": len(timed.mpc_ms),
        },
    }


def median_of(runs: list[dict[str, Any]], key: str) -> Any:
    """The median over runs of a figure, or of each entry of a figure that is a dict."""
    first = runs[0][key]
    if isinstance(first, dict):
        return {k: round(float(np.median([r[key][k] for r in runs])), 3) for k in first}
    return round(float(np.median([r[key] for r in runs])), 2)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="s-shape")
    parser.add_argument("--no-ipopt", action="store_true", help="skip the IPOPT twin (quick run)")
    parser.add_argument("--no-codegen", action="store_true", help="the MPC's interpreted CasADi functions")
    parser.add_argument("--repeats", type=int, default=3, help="closed-loop runs of each variant (median)")
    parser.add_argument(
        "--seconds", type=float, default=None, help="simulated seconds of each run (default: the whole trial)"
    )
    parser.add_argument(
        "--no-variants", dest="variants", action="store_false", help="only the code as it is, no variants"
    )
    parser.add_argument(
        "--noise", choices=("scenario", "white"), default="scenario", help="the measurement error model"
    )
    args = parser.parse_args(argv)
    if args.repeats < 1:
        parser.error("--repeats must be at least 1")
    if args.seconds is not None and not args.seconds > 0.0:
        parser.error("--seconds must be positive")
    scenario = load_scenario(args.scenario)
    overrides = {"codegen": False} if args.no_codegen else None
    recordings = tempfile.TemporaryDirectory(prefix="vbt-mpc-speed-")

    def make_graph(record: bool) -> GraphConfig:
        graph = trial_graph(
            load_graph(FEATURE_GRAPH),
            args.scenario,
            "vbt-mpc",
            1,
            0,
            scenario.vmax_mps,
            controller_overrides=overrides,
            out_dir=recordings.name if record else None,
            record=record,
        )
        if args.noise == "white":
            sim = graph.require_simulation("the benchmark")
            loaded = sim.load_scenario()
            measurement = loaded.measurement.model_copy(update={"model": "white"})
            sim._scenario = loaded.model_copy(update={"measurement": measurement})
        return graph

    graph = make_graph(record=False)

    # 1. The closed loop through the graph, each node's handlers timed, interleaved with the same
    # trial in each variant, the order turned at each repeat so that a drift in the machine's load
    # hits every variant alike.
    names = list(VARIANTS) if args.variants else ["as is"]
    if ekf_compiled_already() and "compiled EKF prediction" in names:
        names.remove("compiled EKF prediction")
    graphs = {name: make_graph(record=True) if name in (RECORDED, RECORDED_RAW) else graph for name in names}
    runs: dict[str, list[dict[str, Any]]] = {name: [] for name in names}
    with recordings:
        for r in range(args.repeats):
            for name in names[r % len(names) :] + names[: r % len(names)]:
                runs[name].append(closed_loop(graphs[name], VARIANTS[name], args.seconds))
    main_runs = runs["as is"]
    last = main_runs[-1]
    figures: dict[str, Any] = {
        "mpc_step_ms": stats([ms for run in main_runs for ms in run["mpc_ms"][1:]]),
        "codegen": last["codegen"],
        "realtime_factor": median_of(main_runs, "realtime_factor"),
        "simulator_realtime_factor": median_of(main_runs, "simulator_realtime_factor"),
        "closed_loop_ms_per_step": median_of(main_runs, "closed_loop_ms_per_step"),
        "estimator_ms_per_step": median_of(main_runs, "estimator_ms_per_step"),
        "controller_ms_per_step": median_of(main_runs, "controller_ms_per_step"),
        "repeats": args.repeats,
        "realtime_factor_runs": [round(run["realtime_factor"], 2) for run in main_runs],
        "trial": last["trial"],
    }
    # Each variant against the code as it is, run by run (a pair ran back to back): the ratios of
    # the per-period costs of the bridge and the estimator, and of the real-time factors.
    variants: dict[str, dict[str, float]] = {}
    for name in names[1:]:
        pairs = list(zip(runs[name], main_runs, strict=True))

        def ratio(key: str, pairs: list = pairs) -> float:
            costs = [v["closed_loop_ms_per_step"][key] / a["closed_loop_ms_per_step"][key] for v, a in pairs]
            return round(float(np.median(costs)), 2)

        variants[name] = {
            "bridge_ms_per_step": median_of(runs[name], "closed_loop_ms_per_step")["bridge"],
            "estimator_ms_per_step": median_of(runs[name], "closed_loop_ms_per_step")["estimator"],
            "realtime_factor": median_of(runs[name], "realtime_factor"),
            "bridge_cost_over_as_is": ratio("bridge"),
            "estimator_cost_over_as_is": ratio("estimator"),
            "referee_cost_over_as_is": ratio("referee"),
            "realtime_factor_over_as_is": round(
                float(np.median([v["realtime_factor"] / a["realtime_factor"] for v, a in pairs])), 3
            ),
            # What the variant does to the trial's score (rounding, or the referee's sampling).
            "rmse_over_as_is": {
                k: round(float(np.median([v["rmse"][k] / a["rmse"][k] for v, a in pairs])), 4)
                for k in main_runs[0]["rmse"]
            },
        }
    if variants:
        figures["variants"] = variants
    print(
        f"closed loop: {last['trial']['end']}, {last['trial']['simulated_s']} s simulated, "
        f"{figures['realtime_factor']}x real time (median of {args.repeats}); "
        f"MPC step median {figures['mpc_step_ms']['median']} ms",
        file=sys.stderr,
    )

    # 2. The same run with IPOPT solving each step's problem beside the real-time iterations.
    if not args.no_ipopt:
        trial = SimTrial(graph)
        node = controller_node(trial)
        c = graph.controller
        overrides = {**load_tuned_overrides(c.name, c.gains), **c.overrides}
        overrides = {k: tuple(v) if isinstance(v, list) else v for k, v in overrides.items()}
        overrides["solver"] = "ipopt"
        twin = make_controller(c.name, TactileModel(), vmax=graph.vmax_mps(), **overrides)
        wrapper = TimedController(node.controller, twin)
        node.controller = wrapper  # type: ignore[assignment]
        try:
            trial.run()
        finally:
            trial.close()
        figures["mpc_step_ms_with_twin"] = stats(wrapper.mpc_ms)
        figures["ipopt_ms"] = stats(wrapper.ipopt_ms)
        figures["speedup_vs_ipopt"] = round(
            figures["ipopt_ms"]["median"] / figures["mpc_step_ms"]["median"], 1
        )
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
