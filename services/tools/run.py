"""`vbt run`: simulated trials, the graph in one process on simulated time.

Each trial builds the graph's nodes (``config/sim-features.toml`` at feature level, where the
simulated features stand in for sensor and segmenter; ``config/sim.toml`` at image level, where
frames are rendered and segmented) and runs them in the in-process executor as fast as the CPU
allows, until the referee says the run is over. The referee's report is the trial's result.

With ``jobs`` > 1 the trials run in that many worker processes (each builds its own graph; a
trial is seeded by its number, so it comes out the same in any process): the results come back
in trial order and each trial's recording gets the file name it would have had in a serial run,
so a parallel run's summary and recordings are the serial run's. With ``cluster`` they run on a
Dask distributed cluster instead (services/tools/cluster.py), with the same results.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from collections.abc import Callable
from concurrent.futures import as_completed
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from services.commands import add_command
from services.graph import DEFAULT_GRAPH, FEATURE_GRAPH, GraphConfig, build_nodes, load_graph
from services.referee import RefereeNode
from services.safety_limits import waived as unsafe_waived
from services.tools.cluster import ClusterError, add_cluster_argument, trial_executor
from services.tools.figures import write_trial_figures
from services.tools.report import write_run_report
from shared.controllers import CONTROLLERS
from shared.pipeline.sim_executor import SimExecutor
from shared.sim.scenarios import list_scenarios, load_scenario
from shared.sim.trial import TrialResult
from shared.tactile_model import FEATURE_NAMES

LEVELS = {"feature": FEATURE_GRAPH, "image": DEFAULT_GRAPH}
# Simulated time the executor may run past the scenario's limit (the referee ends the run first).
_GRACE_S = 1.0


class SimTrial:
    """One simulated trial of a graph, built and ready to run in the in-process executor.

    ``nodes`` are the graph's nodes by service name; ``run`` goes to the end of the trial (or to
    ``until_s`` of simulated time), ``result`` says how it went. Tests reach into the nodes
    between runs to inject faults.
    """

    def __init__(self, graph: GraphConfig, wire: bool = False) -> None:
        if "referee" not in graph.nodes:
            raise ValueError("a simulated trial needs the referee in the graph's nodes")
        if "ros2" in graph.nodes:  # its link is a Zenoh session: there is no bus in one process
            raise ValueError("the ros2 service speaks to ROS 2 over Zenoh: run this graph with `vbt up`")
        self.graph = graph
        self.sim = graph.require_simulation("a simulated trial")
        self.scenario = self.sim.load_scenario()
        built = build_nodes(graph)
        self.nodes = {n.service: n for n in built}
        self.referee = self.nodes["referee"]
        assert isinstance(self.referee, RefereeNode)
        # A recorded run is stamped from its wall-clock start (whole milliseconds), not from 1970.
        epoch_ns = time.time_ns() // 1_000_000 * 1_000_000 if "logger" in graph.nodes else 0
        self.executor = SimExecutor(
            built, graph.sim_links(), seed=[self.sim.seed, self.sim.trial, 2], wire=wire, epoch_ns=epoch_ns
        )
        self.wall_time_s = 0.0

    def run(
        self,
        until_s: float | None = None,
        on_progress: Callable[[float, float], None] | None = None,
    ) -> None:
        """Run to the end of the trial (the referee's verdict), or to ``until_s`` [s]."""
        referee = self.referee
        last = [-1.0]

        def progress(_: int) -> None:
            if on_progress is not None and referee.progress > last[0] + 1e-4:
                last[0] = referee.progress
                on_progress(referee.progress, referee.followable_length)

        end = self.scenario.max_duration_s + _GRACE_S if until_s is None else until_s
        start = time.perf_counter()
        self.executor.run(end, stop=lambda: referee.done, after_event=progress)
        if referee.done:
            # The verdict's instant to its end: the logger gets the report the referee just published.
            self.executor.run(self.executor.elapsed_s)
        self.wall_time_s += time.perf_counter() - start

    def close(self) -> None:
        self.executor.close()

    def result(self) -> TrialResult:
        referee = self.referee
        return TrialResult(
            scenario=self.scenario.name,
            controller=self.graph.controller.name,
            trial=self.sim.trial,
            seed=self.sim.seed,
            vmax=self.graph.vmax_mps(),
            metrics=referee.metrics(),
            series=referee.series(),
            contour_points=referee.world.contour.points.copy(),
            xi_desired=self.graph.xi_desired(),
            end_reason=referee.end_reason or "not finished",
            wall_time_s=self.wall_time_s,
        )


def run_trial(
    graph: GraphConfig,
    on_progress: Callable[[float, float], None] | None = None,
    wire: bool = False,
) -> TrialResult:
    """One trial of the graph's simulation (its scenario, trial and seed) in one process.

    ``on_progress(covered_m, length_m)`` is called as the referee's progress grows; ``wire``
    sends every message through the wire format, as over Zenoh.
    """
    trial = SimTrial(graph, wire)
    try:
        trial.run(on_progress=on_progress)
    finally:
        trial.close()
    return trial.result()


def trial_graph(
    base: GraphConfig,
    scenario: str,
    controller: str,
    trial: int,
    seed: int,
    vmax: float | None,
    delayed_update: bool = True,
    controller_overrides: dict[str, Any] | None = None,
    out_dir: str | None = None,
    record: bool = False,
) -> GraphConfig:
    """The base graph set up for one trial (the command line's choices); with ``record`` the
    logger records it into ``out_dir``, without it the graph has no logger (the tuning and the
    experiments need no recording, and go faster without)."""
    graph = base.with_changes(
        scenario=scenario, controller=controller, trial=trial, seed=seed, vmax_mps=vmax, out_dir=out_dir
    )
    data = graph.model_dump(mode="json")
    nodes = [n for n in data["nodes"] if n != "logger"]
    data["nodes"] = [*nodes, "logger"] if record else nodes
    data["estimator"]["delayed_update"] = delayed_update
    data["controller"]["overrides"] = {**data["controller"]["overrides"], **(controller_overrides or {})}
    return GraphConfig.model_validate(data)


def default_jobs(trials: int) -> int:
    """Worker processes for ``trials`` trials: one per core this process may use, at most one per
    trial (a single trial runs in this process)."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        cores = os.cpu_count() or 1
    return max(1, min(trials, cores))


def run_trials(
    scenario_arg: str,
    controller: str,
    trials: int | None,
    vmax: float | None,
    seed: int,
    progress: bool = True,
    delayed_update: bool = True,
    controller_overrides: dict[str, Any] | None = None,
    level: str = "feature",
    graph: GraphConfig | None = None,
    out_dir: str | None = None,
    record: bool = False,
    jobs: int = 1,
    cluster: str | None = None,
) -> list[TrialResult]:
    """Trials 1..N of a scenario (N: ``trials`` or the scenario's) with one controller; with
    ``record``, each trial's recording in ``out_dir``; with ``jobs`` > 1, in that many worker
    processes, or with ``cluster`` on that Dask cluster (the same results, in trial order; see the
    module docstring)."""
    scenario = load_scenario(scenario_arg)
    n_trials = trials if trials is not None else scenario.trials
    if n_trials < 1:
        raise ValueError(f"--trials must be at least 1, got {n_trials}")
    if vmax is not None and not vmax > 0:
        raise ValueError(f"--vmax must be a positive speed [m/s], got {vmax}")
    if jobs < 1:
        raise ValueError(f"--jobs must be at least 1, got {jobs}")
    base = graph if graph is not None else load_graph(LEVELS[level])
    graphs = [
        trial_graph(
            base,
            scenario_arg,
            controller,
            trial,
            seed,
            vmax,
            delayed_update,
            controller_overrides,
            out_dir=out_dir,
            record=record,
        )
        for trial in range(1, n_trials + 1)
    ]
    if cluster is not None or min(jobs, n_trials) > 1:
        return _run_parallel(graphs, min(jobs, n_trials), f"{scenario.name} {controller}", progress, cluster)
    results = []
    for trial, g in enumerate(graphs, start=1):
        bar = tqdm(
            total=1.0,
            desc=f"{scenario.name} {controller} trial {trial}/{n_trials}",
            disable=not progress,
            leave=True,
            mininterval=0.5,
            bar_format="{desc}: {percentage:3.0f}%|{bar}| [{elapsed}]",
        )

        def advance(covered: float, length: float, bar: tqdm = bar) -> None:
            share = round(min(max(covered / length, 0.0), 1.0), 3) if length > 0 else 0.0
            if share > bar.n:
                bar.update(share - bar.n)  # tqdm rate-limits the redraws itself

        result = run_trial(g, on_progress=advance)
        bar.set_postfix_str(result.end_reason)
        bar.close()
        results.append(result)
    return results


# --- trials in worker processes ----------------------------------------------------------------


def _staging_dir(graph: GraphConfig, index: int) -> Path:
    return Path(graph.logger.out_dir) / f".trial-{index}-{os.getpid()}"


def _trial_job(job: tuple[int, dict[str, Any]]) -> tuple[int, TrialResult, list[str]]:
    """One trial in a worker: (its index, its result, its recording's files in the order written).

    The recording goes to a staging folder of its own, which the parent empties into the run's
    folder in trial order (the logger takes the next free file name; workers finishing in any
    order would otherwise shuffle the names). The recording's metadata still name the run's folder.
    """
    index, data = job
    graph = GraphConfig.model_validate(data)
    try:
        trial = SimTrial(graph)
        logger = trial.nodes.get("logger")
        staging = None
        if logger is not None:
            staging = _staging_dir(graph, index)
            logger.config = logger.config.model_copy(update={"out_dir": str(staging)})  # type: ignore[attr-defined]
        try:
            trial.run()
        finally:
            trial.close()
        files: list[str] = []
        if staging is not None and staging.is_dir():
            # The logger numbers its files from 0 in a fresh folder: their numbers are their order.
            numbered = sorted(staging.glob("*.mcap"), key=lambda p: int(p.stem.rsplit("-", 1)[1]))
            files = [str(p) for p in numbered]
        return index, trial.result(), files
    except Exception as error:
        sim = graph.simulation
        error.add_note(f"in trial {sim.trial if sim is not None else index + 1} (a worker process)")
        raise


def _place_recording(files: list[str], out_dir: Path) -> None:
    """Move a trial's staged files into ``out_dir`` under the next free ``<robot>-<n>.mcap``
    names, as its logger would have named them there; the staging folder goes."""
    for name in files:
        src = Path(name)
        robot = src.stem.rsplit("-", 1)[0]
        n = 0
        while True:
            dst = out_dir / f"{robot}-{n}.mcap"
            try:
                os.link(src, dst)  # exclusive, like the logger's own "xb": an existing file stays
                break
            except FileExistsError:
                n += 1
        src.unlink()
    if files:
        shutil.rmtree(Path(files[0]).parent, ignore_errors=True)


def _run_parallel(
    graphs: list[GraphConfig], jobs: int, desc: str, progress: bool, cluster: str | None = None
) -> list[TrialResult]:
    """The trials of ``graphs`` in ``jobs`` worker processes (or on the Dask cluster at
    ``cluster``), results in trial order."""
    n = len(graphs)
    results: list[TrialResult | None] = [None] * n
    staged: dict[int, list[str]] = {}
    placed = 0
    where = f"{jobs} processes" if cluster is None else f"the cluster at {cluster}"
    bar = tqdm(total=n, desc=f"{desc}, {n} trials in {where}", disable=not progress, unit="trial")

    def place_ready() -> None:
        nonlocal placed
        while placed < n and placed in staged:
            out = Path(graphs[placed].logger.out_dir)
            _place_recording(staged.pop(placed), out)
            placed += 1

    # An executor, not a multiprocessing.Pool: a worker that dies (killed, or a script without
    # the `if __name__ == "__main__":` guard that spawn and forkserver need) breaks it with an
    # error, where a Pool would start new workers for ever. A failed trial or Ctrl-C stops the
    # other workers at once (trial_executor).
    try:
        with trial_executor(jobs, cluster, preload=(__name__,)) as pool:
            futures = [pool.submit(_trial_job, (i, g.model_dump(mode="json"))) for i, g in enumerate(graphs)]
            for future in as_completed(futures):
                index, result, files = future.result()
                results[index] = result
                staged[index] = files
                place_ready()
                bar.set_postfix_str(f"trial {index + 1}: {result.end_reason}")
                bar.update(1)
    finally:
        bar.close()
        # Whatever finished goes where a serial run would have put it (after a failure, the
        # trials before it); a staging folder left by a stopped trial goes.
        place_ready()
        for i, g in enumerate(graphs):
            if "logger" in g.nodes:
                for folder in Path(g.logger.out_dir).glob(f".trial-{i}-*"):
                    shutil.rmtree(folder, ignore_errors=True)
    return [r for r in results if r is not None]


def summary_json(results: list[TrialResult]) -> dict[str, Any]:
    """What `summary.json` holds: the run's settings, each trial's metrics, and their aggregate."""
    first = results[0]
    trials = [{"trial": r.trial, "end_reason": r.end_reason, **r.metrics.to_json()} for r in results]
    completed = [r for r in results if r.metrics.completed]
    return {
        "scenario": first.scenario,
        "controller": first.controller,
        "vmax": first.vmax,
        "seed": first.seed,
        "trials": trials,
        "aggregate": {
            "completed": len(completed),
            "trials": len(results),
            "rmse_mean": {
                name: float(np.mean([r.metrics.rmse[name] for r in results])) for name in FEATURE_NAMES
            },
            "settling_time_s_mean": _mean_or_none([r.metrics.settling_time_s for r in results]),
            "mean_forward_speed_mean": _mean_or_none([r.metrics.mean_forward_speed for r in results]),
            "solve_time_ms_p99_max": max(r.metrics.solve_time_ms["p99"] for r in results),
            "realtime_factor": float(
                sum(r.metrics.duration_s for r in results) / max(sum(r.wall_time_s for r in results), 1e-9)
            ),
        },
    }


def _mean_or_none(values: list[float | None]) -> float | None:
    present = [v for v in values if v is not None]
    return float(np.mean(present)) if present and len(present) == len(values) else None


def cmd_run(args: argparse.Namespace) -> int:
    if args.config is not None and args.level is not None:
        print("vbt run: give --level or --config, not both (a graph file says its level)", file=sys.stderr)
        return 2
    try:
        graph = load_graph(args.config) if args.config is not None else None
        if args.trials is not None and args.trials < 1:
            raise ValueError(f"--trials must be at least 1, got {args.trials}")
        if args.vmax is not None and not args.vmax > 0:
            raise ValueError(f"--vmax must be a positive speed [m/s], got {args.vmax}")
        if args.jobs is not None and args.jobs < 1:
            raise ValueError(f"--jobs must be at least 1, got {args.jobs}")
        scenario = load_scenario(args.scenario)
        n_trials = args.trials if args.trials is not None else scenario.trials
        jobs = args.jobs if args.jobs is not None else default_jobs(n_trials)
        out = Path(args.out or f"runs/{scenario.name}-{args.controller}")
        recording = out / "recording"
        earlier = set(recording.glob("*.mcap"))
        start = time.perf_counter()
        results = run_trials(
            args.scenario,
            args.controller,
            args.trials,
            args.vmax,
            args.seed,
            level=args.level or "feature",
            graph=graph,
            out_dir=str(recording),
            record=True,
            jobs=jobs,
            cluster=args.cluster,
        )
        wall_s = time.perf_counter() - start
    except (ValueError, FileNotFoundError, ClusterError) as error:
        where = "".join(f" ({note})" for note in getattr(error, "__notes__", ()))
        print(f"vbt run: {error}{where}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # the worker processes are stopped; the finished trials' recordings kept
        print("vbt run: interrupted", file=sys.stderr)
        return 130
    out.mkdir(parents=True, exist_ok=True)
    summary = summary_json(results)
    waived = unsafe_waived(graph) if graph is not None else []
    summary["unsafe_override"] = waived  # the sane limits the graph waived
    for text in waived:
        print(f"vbt run: warning: unsafe_override: {text}", file=sys.stderr)
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    title = f"{summary['scenario']}, {args.controller}, vmax {summary['vmax'] * 100:.2f} cm/s"
    write_trial_figures(results, results[0].xi_desired, out, title)
    # The report from this run's recordings only (an earlier run into the same folder left its own).
    report_ok = write_run_report(sorted(set(recording.glob("*.mcap")) - earlier), out / "report", title)
    agg = summary["aggregate"]
    print(f"{agg['completed']}/{agg['trials']} trials completed; results in {out}/summary.json")
    simulated = sum(r.metrics.duration_s for r in results)
    print(
        f"  {simulated:.1f} s simulated in {wall_s:.1f} s ({simulated / max(wall_s, 1e-9):.1f}x real time, "
        + (f"the cluster at {args.cluster})" if args.cluster else f"{jobs} process{'es' * (jobs > 1)})")
    )
    for t in summary["trials"]:
        rmse = ", ".join(f"{k} {v:.3g}" for k, v in t["rmse"].items())
        settle = "never" if t["settling_time_s"] is None else f"{t['settling_time_s']:.2f} s"
        print(
            f"  trial {t['trial']}: {t['end_reason']}, completion {t['completion']:.0%}, "
            f"settled {settle}, rmse {rmse}"
        )
    return 0 if report_ok else 1


def add_commands(sub: argparse._SubParsersAction) -> None:
    run = add_command(sub, "run")
    run.add_argument(
        "scenario", help=f"a scenario name ({', '.join(list_scenarios())}), a scenario file or a contour CSV"
    )
    run.add_argument("--controller", default="vbt-mpc", choices=sorted(CONTROLLERS))
    run.add_argument("--trials", type=int, default=None, help="number of trials (default: the scenario's)")
    run.add_argument(
        "--vmax", type=float, default=None, help="maximum forward speed [m/s] (default: the scenario's)"
    )
    run.add_argument("--seed", type=int, default=0)
    run.add_argument(
        "--jobs",
        type=int,
        default=None,
        help="trials run at once, each in a worker process (default: one per core, at most one per trial)",
    )
    run.add_argument(
        "--level",
        choices=sorted(LEVELS),
        default=None,
        help="feature (default): simulated features; image: rendered frames through the segmenter",
    )
    run.add_argument("--config", default=None, help="a graph file instead of the level's (config/*.toml)")
    run.add_argument("--out", default=None, help="output folder (default runs/SCENARIO-CONTROLLER)")
    add_cluster_argument(run)
    run.set_defaults(func=cmd_run)
