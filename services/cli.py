"""The `vbt` command: simulation experiments (and, as they land, perception tools)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

from services.tools.perception_cli import add_perception_commands
from services.tools.tune import load_tuned_overrides, tune
from shared.closed_loop import ClosedLoopTrial, TrialResult, TrialSetup
from shared.controllers import CONTROLLERS
from shared.sim.scenarios import list_scenarios, load_scenario
from shared.tactile_model import FEATURE_NAMES, TactileModel


def summary_json(results: list[TrialResult]) -> dict:
    """What `summary.json` holds: the run's settings, each trial's metrics, and their aggregate."""
    setup = results[0].setup
    trials = []
    for r in results:
        trials.append({"trial": r.setup.trial, "end_reason": r.end_reason, **r.metrics.to_json()})
    completed = [r for r in results if r.metrics.completed]
    return {
        "scenario": setup.scenario.name,
        "controller": setup.controller,
        "vmax": setup.vmax,
        "seed": setup.seed,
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


def run_trials(
    scenario_arg: str,
    controller: str,
    trials: int | None,
    vmax: float | None,
    seed: int,
    progress: bool = True,
    delayed_update: bool = True,
    controller_overrides: dict | None = None,
) -> list[TrialResult]:
    scenario = load_scenario(scenario_arg)
    n_trials = trials if trials is not None else scenario.trials
    speed = vmax if vmax is not None else scenario.vmax_mps
    model = TactileModel()
    overrides = {**load_tuned_overrides(controller), **(controller_overrides or {})}
    results = []
    for trial in range(1, n_trials + 1):
        setup = TrialSetup(
            scenario=scenario,
            controller=controller,
            trial=trial,
            seed=seed,
            vmax=speed,
            delayed_update=delayed_update,
            controller_overrides=overrides,
        )
        loop = ClosedLoopTrial(setup, model)
        bar = tqdm(
            total=round(loop.followable_length * 1e3, 1),
            desc=f"{scenario.name} {controller} trial {trial}/{n_trials}",
            unit="mm",
            disable=not progress,
            leave=True,
            mininterval=0.5,
            bar_format="{desc}: {percentage:3.0f}%|{bar}| {n:.1f}/{total:.1f} mm [{elapsed}]",
        )

        def advance(loop: ClosedLoopTrial, bar: tqdm = bar) -> None:
            covered = round(min(max(loop.progress, 0.0), loop.followable_length) * 1e3, 1)
            if covered > bar.n:
                bar.update(covered - bar.n)  # tqdm rate-limits the redraws itself

        result = loop.run(on_step=advance)
        bar.set_postfix_str(result.end_reason)
        bar.close()
        results.append(result)
    return results


def cmd_run(args: argparse.Namespace) -> int:
    from services.tools.figures import write_trial_figures

    try:
        results = run_trials(args.scenario, args.controller, args.trials, args.vmax, args.seed)
    except (ValueError, FileNotFoundError) as error:
        print(f"vbt run: {error}", file=sys.stderr)
        return 2
    out = Path(args.out or f"runs/{results[0].setup.scenario.name}-{args.controller}")
    out.mkdir(parents=True, exist_ok=True)
    summary = summary_json(results)
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    title = f"{summary['scenario']}, {args.controller}, vmax {summary['vmax'] * 100:.2f} cm/s"
    write_trial_figures(results, results[0].xi_desired, out, title)
    agg = summary["aggregate"]
    print(f"{agg['completed']}/{agg['trials']} trials completed; results in {out}/summary.json")
    for t in summary["trials"]:
        rmse = ", ".join(f"{k} {v:.3g}" for k, v in t["rmse"].items())
        settle = "never" if t["settling_time_s"] is None else f"{t['settling_time_s']:.2f} s"
        print(
            f"  trial {t['trial']}: {t['end_reason']}, completion {t['completion']:.0%}, "
            f"settled {settle}, rmse {rmse}"
        )
    return 0


def cmd_tune(args: argparse.Namespace) -> int:
    names = sorted(CONTROLLERS) if args.controller == "all" else [args.controller]
    for name in names:
        report = tune(name, args.samples, args.seed, args.workers)
        print(json.dumps({k: report[k] for k in ("controller", "best_cost", "nominal_cost", "best_gains")}))
    return 0


def cmd_experiments(args: argparse.Namespace) -> int:
    from services.tools.experiments import EXPERIMENTS, run_experiments

    names = args.only or list(EXPERIMENTS)
    unknown = sorted(set(names) - set(EXPERIMENTS))
    if unknown:
        print(f"vbt experiments: unknown {unknown}; valid: {', '.join(EXPERIMENTS)}", file=sys.stderr)
        return 2
    try:
        results = run_experiments(names, Path(args.out), args.workers, tables_only=args.tables_only)
    except FileNotFoundError as error:
        print(f"vbt experiments: {error}", file=sys.stderr)
        return 2
    print(f"tables in {results}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="vbt", description="VBT-MPC: tactile contour following by touch")
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="follow a contour in simulation and report the trials")
    run.add_argument(
        "scenario", help=f"a scenario name ({', '.join(list_scenarios())}), a scenario file or a contour CSV"
    )
    run.add_argument("--controller", default="vbt-mpc", choices=sorted(CONTROLLERS))
    run.add_argument("--trials", type=int, default=None, help="number of trials (default: the scenario's)")
    run.add_argument(
        "--vmax", type=float, default=None, help="maximum forward speed [m/s] (default: the scenario's)"
    )
    run.add_argument("--seed", type=int, default=0)
    run.add_argument("--out", default=None, help="output folder (default runs/SCENARIO-CONTROLLER)")
    run.set_defaults(func=cmd_run)
    tune_cmd = sub.add_parser("tune", help="choose a controller's gains by the comparison protocol's search")
    tune_cmd.add_argument("controller", choices=[*sorted(CONTROLLERS), "all"])
    tune_cmd.add_argument("--samples", type=int, default=16, help="candidates, the nominal gains included")
    tune_cmd.add_argument("--seed", type=int, default=0)
    tune_cmd.add_argument("--workers", type=int, default=None, help="processes (default: one per core)")
    tune_cmd.set_defaults(func=cmd_tune)
    experiments = sub.add_parser(
        "experiments", help="rerun the paper's simulation findings and write the tables"
    )
    experiments.add_argument("--only", nargs="+", default=None, help="experiments to run (default: all)")
    experiments.add_argument("--out", default="runs/experiments")
    experiments.add_argument("--workers", type=int, default=None, help="processes (default: one per core)")
    experiments.add_argument(
        "--tables-only", action="store_true", help="rewrite the tables from the runs saved in --out"
    )
    experiments.set_defaults(func=cmd_experiments)
    add_perception_commands(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    raise SystemExit(main())
