"""`vbt tune`: the comparison protocol's gain search, and the tuned settings `vbt run` uses.

The search and its criterion are in `shared.sim.tuning`; this module runs the candidates (on as many
processes as there are cores), writes the winner to `config/controllers/NAME.toml` and reads it
back for the experiments.
"""

from __future__ import annotations

import json
import os
import tomllib
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
from tqdm import tqdm
from vbt_config import CONFIG_DIR

from shared.closed_loop import ClosedLoopTrial, TrialSetup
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
from shared.tactile_model import TactileModel

TUNED_DIR = CONFIG_DIR / "controllers"


def load_tuned_overrides(controller: str, directory: Path = TUNED_DIR) -> dict:
    """The config overrides the last `vbt tune` chose for a controller ({} if it was never tuned)."""
    path = directory / f"{controller}.toml"
    if not path.exists():
        return {}
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as error:
        raise ValueError(f"{path}: not valid TOML: {error}") from error
    overrides = data.get("overrides")
    if not isinstance(overrides, dict):
        raise ValueError(f"{path}: needs an [overrides] table")
    return {k: tuple(v) if isinstance(v, list) else v for k, v in overrides.items()}


def _candidate_cost(args: tuple[str, dict]) -> tuple[float, list[dict]]:
    """Mean tuning cost of one candidate over the tuning trials (runs in a worker process)."""
    controller, overrides = args
    model = TactileModel()
    costs, rows = [], []
    for scenario_name, trials in TUNING_TRIALS:
        scenario = load_scenario(scenario_name)
        for trial in trials:
            setup = TrialSetup(
                scenario=scenario,
                controller=controller,
                trial=trial,
                seed=TUNING_SEED,
                vmax=scenario.vmax_mps,
                controller_overrides=overrides,
            )
            result = ClosedLoopTrial(setup, model).run()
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
    controller: str, samples: int, seed: int, workers: int | None = None, out_dir: Path = TUNED_DIR
) -> dict:
    if controller not in TUNING_SPACES:
        raise ValueError(f"no tuning space for {controller!r}; valid: {', '.join(sorted(TUNING_SPACES))}")
    space = TUNING_SPACES[controller]
    n_refine = round(samples * REFINE_FRACTION)
    workers = workers or os.cpu_count() or 1

    def evaluate(gains: np.ndarray, stage: str) -> list[tuple[float, list[dict]]]:
        jobs = [(controller, space.to_overrides(g)) for g in gains]
        with ProcessPoolExecutor(max_workers=min(workers, len(jobs))) as pool:
            return list(
                tqdm(pool.map(_candidate_cost, jobs), total=len(jobs), desc=f"tune {controller} {stage}")
            )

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
    report = {
        "controller": controller,
        "samples": samples,
        "seed": seed,
        "best_cost": float(costs[best]),
        "nominal_cost": float(costs[0]),
        "best_gains": dict(zip(space.names, map(float, gains[best]), strict=True)),
        "overrides": overrides,
        "trials": outcomes[best][1],
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    lines = [
        f"# Chosen by `vbt tune {controller} --samples {samples} --seed {seed}`: random search (gains",
        f"# log-uniform in {GAIN_RANGE} times the nominal ones), then {n_refine} perturbations of the best,",
        f"# on the tuning trials {list(TUNING_TRIALS)}",
        f"# (seed {TUNING_SEED}), criterion shared.sim.tuning.tuning_cost. Cost {costs[best]:.3f}"
        f" (nominal {costs[0]:.3f}).",
        "[gains]",
        *(f"{k} = {_toml_value(v)}" for k, v in report["best_gains"].items()),
        "",
        "[overrides]",
        *(f"{k} = {_toml_value(v)}" for k, v in report["overrides"].items()),
        "",
    ]
    (out_dir / f"{controller}.toml").write_text("\n".join(lines))
    return report
