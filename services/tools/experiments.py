"""`vbt experiments`: the paper's simulation findings, rerun under one protocol.

Every experiment runs trials with `vbt run`'s machinery (tuned gains from config/controllers/,
evaluation seed 0, apart from the tuning seed) and writes its figures to DIR/EXPERIMENT.json, the
per-run summaries and plots under DIR/runs/, and all tables to DIR/results.md. With ``--write``
the tables also go into a docs page (docs/results.md), in a block of their own per measurement
model under the provenance header (date, commit, CPU, cores, package versions), so that every
figure there says what made it.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from services.commands import add_command
from services.graph import FEATURE_GRAPH, load_graph
from services.tools.cluster import ClusterError, add_cluster_argument, trial_executor
from services.tools.figures import write_trial_figures
from services.tools.provenance import write_section
from services.tools.run import run_trials, summary_json
from shared.safety import CONTACT_BAND_M
from shared.sim.tuning import PAPER_RMSE

EVALUATION_SEED = 0


@dataclass(frozen=True)
class RunSpec:
    scenario: str
    controller: str
    vmax: float | None = None  # None: the scenario's
    trials: int | None = None  # None: the scenario's


def _run(spec: RunSpec, out: Path, measurement_model: str | None = None) -> dict:
    """One `vbt run` (in a worker process): its summary, with figures under out/runs/;
    ``measurement_model`` ("measured" or "white") replaces the scenarios' own."""

    graph = None
    if measurement_model is not None:
        base = load_graph(FEATURE_GRAPH)
        graph = base.model_copy(
            update={"features": base.features.model_copy(update={"measurement_model": measurement_model})}
        )
    results = run_trials(
        spec.scenario, spec.controller, spec.trials, spec.vmax, EVALUATION_SEED, progress=False, graph=graph
    )
    summary = summary_json(results)
    speed = f"{summary['vmax'] * 100:.2f}".rstrip("0").rstrip(".")
    folder = out / "runs" / f"{spec.scenario}-{spec.controller}-{speed}cmps"
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "summary.json").write_text(json.dumps(summary, indent=2))
    title = f"{summary['scenario']}, {spec.controller}, vmax {speed} cm/s"
    write_trial_figures(results, results[0].xi_desired, folder, title)
    summary["folder"] = str(folder)
    return summary


def run_all(
    specs: list[RunSpec],
    out: Path,
    workers: int | None = None,
    measurement_model: str | None = None,
    cluster: str | None = None,
) -> list[dict]:
    """Every spec's run, in order: in ``workers`` local processes, or on the Dask cluster at
    ``cluster`` (services/tools/cluster.py; the figures land under ``out`` on the workers' disk)."""
    workers = workers or min(len(specs), os.cpu_count() or 1)
    with trial_executor(workers, cluster) as pool:
        return list(pool.map(_run, specs, [out] * len(specs), [measurement_model] * len(specs)))


def _fmt(value: float | None, scale: float = 1.0, digits: int = 2) -> str:
    return "—" if value is None else f"{value * scale:.{digits}f}"


def _rmse_cells(summary: dict) -> list[str]:
    trials = summary["trials"]
    cells = []
    for name, scale, digits in (("r", 1e3, 3), ("beta", 1, 3), ("alpha", 1, 3), ("delta", 1e3, 3)):
        values = np.array([t["rmse"][name] for t in trials])
        cells.append(f"{values.mean() * scale:.{digits}f} ± {values.std() * scale:.{digits}f}")
    return cells


def _meets_paper(summary: dict) -> bool:
    return all(
        t["completed"] and all(t["rmse"][k] <= PAPER_RMSE[k] for k in PAPER_RMSE) for t in summary["trials"]
    )


# --- the experiments -------------------------------------------------------------------------


CONTROLLERS = ("vbt-mpc", "decoupled", "ibvs")


def straight_edge(summaries: list[dict]) -> tuple[dict, str]:
    rows = [
        "| controller | outcome | settling time [s] | δ range [mm] | δ in band | mean v_x after settling "
        "[% of v_max] | RMSE r [mm] | RMSE β [rad] |",
        "|---|---|---|---|---|---|---|---|",
    ]
    band_lo, band_hi = CONTACT_BAND_M
    for s in summaries:
        t = s["trials"][0]
        lo, hi = t["delta_range_m"]
        speed = None if t["mean_forward_speed"] is None else t["mean_forward_speed"] / s["vmax"]
        rows.append(
            f"| {s['controller']} | {t['end_reason']} | {_fmt(t['settling_time_s'])} | "
            f"{lo * 1e3:.2f} – {hi * 1e3:.2f} | {'yes' if band_lo <= lo and hi <= band_hi else 'no'} | "
            f"{_fmt(speed, 100, 1)} | {t['rmse']['r'] * 1e3:.3f} | {t['rmse']['beta']:.3f} |"
        )
    return {"runs": summaries}, "\n".join(rows)


def _trials_table(summaries: list[dict]) -> str:
    rows = [
        "| controller | v_max [cm/s] | completed | RMSE r [mm] | RMSE β [rad] | RMSE α [rad] | RMSE δ [mm] | "
        "path error [mm] | solve p99 [ms] |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for s in summaries:
        path = np.mean([t["path_error_rms_m"] for t in s["trials"]]) * 1e3
        p99 = max(t["solve_time_ms"]["p99"] for t in s["trials"])
        rows.append(
            f"| {s['controller']} | {s['vmax'] * 100:.2f} | {s['aggregate']['completed']}/{s['aggregate']['trials']} | "
            + " | ".join(_rmse_cells(s))
            + f" | {path:.2f} | {p99:.2f} |"
        )
    return "\n".join(rows)


def s_shape(summaries: list[dict]) -> tuple[dict, str]:
    paper = (
        f"| paper (VBT-MPC, real robot) | 1.00 | 5/5 | {PAPER_RMSE['r'] * 1e3:.2f} | {PAPER_RMSE['beta']:.3f} | "
        f"{PAPER_RMSE['alpha']:.3f} | {PAPER_RMSE['delta'] * 1e3:.2f} | | |"
    )
    return {"runs": summaries}, _trials_table(summaries) + "\n" + paper


def hexagon(summaries: list[dict]) -> tuple[dict, str]:
    rows = [
        "| controller | outcome | completion | RMSE r [mm] | RMSE β [rad] | δ range [mm] |",
        "|---|---|---|---|---|---|",
    ]
    for s in summaries:
        t = s["trials"][0]
        lo, hi = t["delta_range_m"]
        rows.append(
            f"| {s['controller']} | {t['end_reason']} | {t['completion']:.0%} | {t['rmse']['r'] * 1e3:.3f} | "
            f"{t['rmse']['beta']:.3f} | {lo * 1e3:.2f} – {hi * 1e3:.2f} |"
        )
    return {"runs": summaries}, "\n".join(rows)


SWEEP_SPEEDS = {
    "s-shape": (0.01, 0.011, 0.012, 0.013, 0.015, 0.02, 0.03, 0.04, 0.05),
    "hexagon": (0.004, 0.005, 0.008, 0.01, 0.015, 0.02, 0.03, 0.04),
}


def speed_sweep(summaries: list[dict]) -> tuple[dict, str]:
    rows = [
        "| scenario | v_max [cm/s] | completed | meets the paper's RMSE | RMSE r [mm] | RMSE β [rad] | "
        "RMSE α [rad] | RMSE δ [mm] | mean v_x after settling [cm/s] |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    fastest: dict[str, float | None] = {}
    for s in summaries:
        speed = s["aggregate"]["mean_forward_speed_mean"]
        ok = _meets_paper(s)
        if ok and s["vmax"] > (fastest.get(s["scenario"]) or 0.0):
            fastest[s["scenario"]] = s["vmax"]
        fastest.setdefault(s["scenario"], None)
        rows.append(
            f"| {s['scenario']} | {s['vmax'] * 100:.2f} | {s['aggregate']['completed']}/{s['aggregate']['trials']} | "
            f"{'yes' if ok else 'no'} | " + " | ".join(_rmse_cells(s)) + f" | {_fmt(speed, 100)} |"
        )
    return {"runs": summaries, "fastest_meeting_paper_mps": fastest}, "\n".join(rows)


TABLE_II_OBJECTS = ("shoe-last", "banana", "plate", "zipper", "seam")


def table_ii(summaries: list[dict]) -> tuple[dict, str]:
    rows = [
        "| object | v_max [cm/s] | completed | r_e RMSE [m] | δ_e RMSE [m] | α_e RMSE [rad] | β_e RMSE [rad] | "
        "solve time [ms] median / p99 |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for s in summaries:
        t = s["trials"][0]
        rows.append(
            f"| {s['scenario']} | {s['vmax'] * 100:.1f} | {'yes' if t['completed'] else t['end_reason']} | "
            f"{t['rmse']['r']:.2e} | {t['rmse']['delta']:.2e} | {t['rmse']['alpha']:.2e} | {t['rmse']['beta']:.2e} | "
            f"{t['solve_time_ms']['median']:.2f} / {t['solve_time_ms']['p99']:.2f} |"
        )
    return {"runs": summaries}, "\n".join(rows)


@dataclass(frozen=True)
class Experiment:
    runs: tuple[RunSpec, ...]
    table: Callable[[list[dict]], tuple[dict, str]]  # the runs' summaries -> (data, Markdown table)


EXPERIMENTS: dict[str, Experiment] = {
    "straight-edge": Experiment(tuple(RunSpec("straight-edge", c) for c in CONTROLLERS), straight_edge),
    "s-shape": Experiment(tuple(RunSpec("s-shape", c) for c in CONTROLLERS), s_shape),
    "hexagon": Experiment(tuple(RunSpec("hexagon", c) for c in CONTROLLERS), hexagon),
    "speed-sweep": Experiment(
        tuple(RunSpec(sc, "vbt-mpc", vmax=v) for sc, speeds in SWEEP_SPEEDS.items() for v in speeds),
        speed_sweep,
    ),
    "table-ii": Experiment(tuple(RunSpec(o, "vbt-mpc") for o in TABLE_II_OBJECTS), table_ii),
}


def run_experiments(
    names: list[str],
    out: Path,
    workers: int | None = None,
    tables_only: bool = False,
    measurement_model: str | None = None,
    cluster: str | None = None,
) -> Path:
    """Run the named experiments (or, with tables_only, re-read their saved runs) and write the
    tables; results.md then gathers every experiment's table found in out."""
    out.mkdir(parents=True, exist_ok=True)
    for name in names:
        experiment = EXPERIMENTS[name]
        saved = out / f"{name}.json"
        if tables_only:
            if not saved.exists():
                raise FileNotFoundError(f"{saved}: no saved runs of {name}; run it first")
            summaries = json.loads(saved.read_text())["runs"]
        else:
            summaries = run_all(list(experiment.runs), out, workers, measurement_model, cluster)
        data, table = experiment.table(summaries)
        saved.write_text(json.dumps(data, indent=2))
        (out / f"{name}.md").write_text(table + "\n")
        print(f"\n### {name}\n\n{table}\n", flush=True)
    sections = [
        f"### {name}\n\n{(out / f'{name}.md').read_text()}"
        for name in EXPERIMENTS
        if (out / f"{name}.md").exists()
    ]
    results = out / "results.md"
    results.write_text("\n".join(sections))
    return results


# The docs page's block per measurement model, and its heading (None: the scenarios' own, measured).
PAGE_SECTIONS = {
    "measured": "## Measured model (the default)",
    "white": "## White noise (the paper's Table I: 10.4 px, 0.034 rad)",
}
DEFAULT_PAGE = "docs/results.md"
DEFAULT_OUT = "runs/experiments"


def experiments_command(args: argparse.Namespace) -> str:
    """The command line that reproduces this run's tables (what the page's header names)."""
    parts = ["vbt experiments"]
    if args.only:
        parts.append("--only " + " ".join(args.only))
    if args.measurement_model:
        parts.append(f"--measurement-model {args.measurement_model}")
    if args.out != DEFAULT_OUT:
        parts.append(f"--out {args.out}")
    if getattr(args, "cluster", None):
        parts.append(f"--cluster {args.cluster}")
    if args.tables_only:
        parts.append("--tables-only")
    parts.append("--write" if args.write == DEFAULT_PAGE else f"--write {args.write}")
    return " ".join(parts)


def write_page(results: Path, page: Path, measurement_model: str | None, command: str) -> Path:
    """Put results.md's tables into ``page`` as the block of their measurement model, under the
    provenance header for ``command``; the rest of the page (the other model's block, the text
    around) is kept as it is."""
    model = measurement_model or "measured"
    tables = results.read_text().strip()
    if not tables:
        raise ValueError(f"{results}: no tables to write")
    return write_section(page, f"experiments-{model}", f"{PAGE_SECTIONS[model]}\n\n{tables}\n", command)


def cmd_experiments(args: argparse.Namespace) -> int:
    names = args.only or list(EXPERIMENTS)
    unknown = sorted(set(names) - set(EXPERIMENTS))
    if unknown:
        print(f"vbt experiments: unknown {unknown}; valid: {', '.join(EXPERIMENTS)}", file=sys.stderr)
        return 2
    try:
        results = run_experiments(
            names, Path(args.out), args.workers, args.tables_only, args.measurement_model, args.cluster
        )
    except (FileNotFoundError, ClusterError) as error:
        print(f"vbt experiments: {error}", file=sys.stderr)
        return 2
    print(f"tables in {results}")
    if args.write:
        page = write_page(results, Path(args.write), args.measurement_model, experiments_command(args))
        print(f"written into {page}")
    return 0


def add_commands(sub: argparse._SubParsersAction) -> None:
    experiments = add_command(sub, "experiments")
    experiments.add_argument("--only", nargs="+", default=None, help="experiments to run (default: all)")
    experiments.add_argument("--out", default=DEFAULT_OUT)
    experiments.add_argument("--workers", type=int, default=None, help="processes (default: one per core)")
    add_cluster_argument(experiments)
    experiments.add_argument(
        "--tables-only", action="store_true", help="rewrite the tables from the runs saved in --out"
    )
    experiments.add_argument(
        "--measurement-model",
        choices=("measured", "white"),
        default=None,
        help="the simulated features' errors: NNaLF's measured ones (the default of the scenarios) "
        "or the paper's white noise",
    )
    experiments.add_argument(
        "--write",
        nargs="?",
        const=DEFAULT_PAGE,
        default=None,
        metavar="PAGE",
        help=f"also write the tables into PAGE (default {DEFAULT_PAGE}) under a provenance header",
    )
    experiments.set_defaults(func=cmd_experiments)
