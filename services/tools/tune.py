"""`vbt tune`: the comparison protocol's gain search.

The search and its criterion are in `shared.sim.tuning`; this module runs the candidates (on as many
processes as there are cores) and writes the winner to `DIR/NAME.toml` (`runs/tune` by default).
The shipped gains, `config/controllers/NAME.toml` (the package `vbt_config`, which `vbt run` and
the controller service use), change only with `--install`: adopting a search's result is a
maintainer's decision, not a side effect of trying one. Gains files are read by
`shared.controllers.gains.load_tuned_overrides` (re-exported here).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from tqdm import tqdm

from services.commands import add_command
from services.graph import load_graph
from services.tools.cluster import ClusterError, add_cluster_argument, trial_executor
from services.tools.run import LEVELS, run_trial, trial_graph
from shared.controllers import CONTROLLERS
from shared.controllers import gains as gains_files
from shared.controllers.gains import load_tuned_overrides  # the one reader of gains files
from shared.sim.scenarios import load_scenario
from shared.sim.tuning import (
    GAIN_RANGE,
    REFINE_FRACTION,
    TUNING_SEED,
    TUNING_SPACES,
    TUNING_TRIALS,
    candidates,
    refinements,
    tuning_cost,
)

DEFAULT_OUT = Path("runs/tune")

# (scenario name or path, trial numbers): what each candidate is scored on.
TuningTrials = Sequence[tuple[str, Sequence[int]]]

__all__ = ["DEFAULT_OUT", "add_commands", "cmd_tune", "load_tuned_overrides", "shipped_gains_path", "tune"]


def shipped_dir() -> Path:
    """The folder of the shipped gains, config/controllers/ (in the package vbt_config)."""
    return gains_files.TUNED_DIR  # read at call time: one source of truth, the loader's


def shipped_gains_path(controller: str) -> Path:
    """Where the shipped tuned gains of a controller live (they may not exist: never tuned)."""
    return shipped_dir() / f"{controller}.toml"


def _candidate_cost(args: tuple[str, dict, TuningTrials]) -> tuple[float, list[dict]]:
    """Mean tuning cost of one candidate over the tuning trials (runs in a worker process).

    Each trial is `vbt run`'s: the feature-level graph in one process on simulated time, the
    candidate's gains as the controller's overrides.
    """
    # Imported here: `vbt --help` and the other commands need not load the pipeline.

    controller, overrides, trials = args
    base = load_graph(LEVELS["feature"])
    costs, rows = [], []
    for scenario_name, numbers in trials:
        scenario = load_scenario(scenario_name)
        for trial in numbers:
            graph = trial_graph(
                base,
                scenario_name,
                controller,
                trial,
                TUNING_SEED,
                scenario.vmax_mps,
                controller_overrides=overrides,
            )
            result = run_trial(graph)
            cost = tuning_cost(result.metrics, scenario.vmax_mps, scenario.max_duration_s)
            costs.append(cost)
            rows.append({"scenario": scenario_name, "trial": trial, "cost": cost, "end": result.end_reason})
    return float(np.mean(costs)), rows


def _toml_value(value: object) -> str:
    if isinstance(value, tuple | list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)
    return json.dumps(value)


def tune(
    controller: str,
    samples: int,
    seed: int,
    workers: int | None = None,
    out_dir: Path | str = DEFAULT_OUT,
    trials: TuningTrials = TUNING_TRIALS,
    progress: bool = True,
    cluster: str | None = None,
) -> dict:
    """Search a controller's gains; write the best to ``out_dir/CONTROLLER.toml``; the report.

    ``trials`` defaults to the comparison protocol's tuning trials (``shared.sim.tuning``); the
    report's ``path`` is the file written. ``cluster``: a Dask scheduler's address to run the
    candidates on (services/tools/cluster.py) instead of ``workers`` local processes.
    """
    if controller not in TUNING_SPACES:
        raise ValueError(f"no tuning space for {controller!r}; valid: {', '.join(sorted(TUNING_SPACES))}")
    if samples < 1:
        raise ValueError(f"samples must be at least 1 (the nominal gains), got {samples}")
    if not trials or any(not numbers for _, numbers in trials):
        raise ValueError(f"tuning trials must name at least one trial per scenario, got {trials!r}")
    for scenario_name, _ in trials:
        load_scenario(scenario_name)  # a bad scenario fails now, not in a worker after minutes
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    space = TUNING_SPACES[controller]
    n_refine = round(samples * REFINE_FRACTION)
    workers = workers or os.cpu_count() or 1
    trials = tuple((name, tuple(numbers)) for name, numbers in trials)

    def evaluate(gains: np.ndarray, stage: str) -> list[tuple[float, list[dict]]]:
        jobs = [(controller, space.to_overrides(g), trials) for g in gains]
        bar = {"total": len(jobs), "desc": f"tune {controller} {stage}", "disable": not progress}
        if cluster is None and (workers == 1 or len(jobs) == 1):  # no pool for one job or one worker
            return list(tqdm(map(_candidate_cost, jobs), **bar))
        with trial_executor(min(workers, len(jobs)), cluster) as pool:
            return list(tqdm(pool.map(_candidate_cost, jobs), **bar))

    gains = candidates(space, samples - n_refine, seed)
    outcomes = evaluate(gains, "search")
    if n_refine:
        best_first = gains[int(np.argmin([c for c, _ in outcomes]))]
        local = refinements(best_first, n_refine, seed)
        gains = np.vstack([gains, local])
        outcomes += evaluate(local, "refine")
    costs = np.array([c for c, _ in outcomes])
    best = int(np.argmin(costs))
    overrides = space.to_overrides(gains[best])
    path = out_dir / f"{controller}.toml"
    report = {
        "controller": controller,
        "samples": samples,
        "seed": seed,
        "best_cost": float(costs[best]),
        "nominal_cost": float(costs[0]),
        "best_gains": dict(zip(space.names, map(float, gains[best]), strict=True)),
        "overrides": overrides,
        "trials": outcomes[best][1],
        "path": str(path),
    }
    lines = [
        f"# Chosen by `vbt tune {controller} --samples {samples} --seed {seed}`: random search (gains",
        f"# log-uniform in {GAIN_RANGE} times the nominal ones), then {n_refine} perturbations of the best,",
        f"# on the tuning trials {list(trials)}",
        f"# (seed {TUNING_SEED}), criterion shared.sim.tuning.tuning_cost. Cost {costs[best]:.3f}"
        f" (nominal {costs[0]:.3f}).",
        f"controller = {_toml_value(controller)}",
        "",
        "[gains]",
        *(f"{k} = {_toml_value(v)}" for k, v in report["best_gains"].items()),
        "",
        "[overrides]",
        *(f"{k} = {_toml_value(v)}" for k, v in report["overrides"].items()),
        "",
    ]
    path.write_text("\n".join(lines), encoding="utf-8")
    return report


# --- the `vbt tune` command ------------------------------------------------------------------------


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def add_commands(subparsers: argparse._SubParsersAction) -> None:
    """Register `vbt tune` on the `vbt` parser."""
    cmd = add_command(
        subparsers,
        "tune",
        description=(
            "Choose a controller's gains by the comparison protocol's search (shared/sim/tuning.py) and "
            f"write them to DIR/CONTROLLER.toml (default {DEFAULT_OUT}/). The shipped gains "
            "(config/controllers/CONTROLLER.toml, which `vbt run` uses) are left alone unless you pass "
            "--install."
        ),
    )
    cmd.add_argument("controller", choices=[*sorted(CONTROLLERS), "all"])
    cmd.add_argument(
        "--samples", type=_positive_int, default=16, help="candidates, the nominal gains included"
    )
    cmd.add_argument("--seed", type=int, default=0)
    cmd.add_argument("--workers", type=_positive_int, default=None, help="processes (default: one per core)")
    add_cluster_argument(cmd)
    cmd.add_argument(
        "--out",
        default=str(DEFAULT_OUT),
        metavar="DIR",
        help=f"folder for CONTROLLER.toml (default {DEFAULT_OUT})",
    )
    cmd.add_argument(
        "--install",
        action="store_true",
        help="also replace the shipped gains config/controllers/CONTROLLER.toml (for maintainers)",
    )
    cmd.set_defaults(func=cmd_tune)


def cmd_tune(args: argparse.Namespace) -> int:
    names = sorted(CONTROLLERS) if args.controller == "all" else [args.controller]
    out = Path(args.out).expanduser()
    if out.resolve() == shipped_dir().resolve() and not args.install:
        print(
            f"vbt tune: {out} holds the shipped gains; write elsewhere, or pass --install to replace them",
            file=sys.stderr,
        )
        return 2
    # Fail before a search of many minutes, not after it.
    problem = _unwritable(out) or (_unwritable(shipped_dir()) if args.install else None)
    if problem:
        print(f"vbt tune: {problem}", file=sys.stderr)
        return 2
    written = []
    for name in names:
        try:
            report = tune(name, args.samples, args.seed, args.workers, out_dir=out, cluster=args.cluster)
            path = Path(report["path"])
            if args.install and path.resolve() != shipped_gains_path(name).resolve():
                shutil.copyfile(path, shipped_gains_path(name))
        except (ValueError, OSError, ClusterError) as error:
            print(f"vbt tune: {error}", file=sys.stderr)
            return 2
        written.append(path)
        print(
            f"{name}: cost {report['best_cost']:.3f} (nominal gains {report['nominal_cost']:.3f}), "
            f"gains {json.dumps(report['best_gains'])}, written to {path}"
        )
    if args.install:
        print(f"Installed as the shipped gains in {shipped_dir()}: `vbt run` uses them from now on.")
        return 0
    print(f"The shipped gains in {shipped_dir()} are unchanged. To use the new ones:")
    for path, name in zip(written, names, strict=True):
        print(f'  in a pipeline graph: [controller] name = "{name}", gains = "{path}"')
        print(f'  in Python: shared.controllers.gains.load_tuned_overrides("{name}", "{path}")')
    print(f"  to make them the shipped gains: copy them into {shipped_dir()}/, or rerun with --install")
    return 0


def _unwritable(folder: Path) -> str | None:
    """Why CONTROLLER.toml files cannot be written in folder (created if missing), or None."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        return f"cannot create the output folder {folder}: {error}"
    if not folder.is_dir() or not os.access(folder, os.W_OK):
        return f"cannot write in {folder}"
    return None
