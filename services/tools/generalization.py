"""Generalization: controllers on generated contours nobody tuned for (benchmarks/generalization.py).

Each contour of a seed list (shared/sim/contour_gen.py) is written as a CSV and run as a one-trial
`vbt run FILE.csv` (the same graph, the shipped gains, seed 0), at feature level or image level, on
this machine's worker processes or a Dask cluster (services/tools/cluster.py). A contour beyond
the bound (shared/sim/contour_bound.py) is counted as such and not run: no controller could follow
it, so its failure would say nothing about the controller. Failures are saved (the CSV and the
trial's summary) so that `vbt run FAILED.csv` replays one.
"""

from __future__ import annotations

import json
import math
import shutil
from concurrent.futures import Future
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from services.graph import load_graph
from services.tools.cluster import trial_executor
from services.tools.run import LEVELS, run_trial, trial_graph
from shared.sim.contour_bound import check_contour
from shared.sim.contour_gen import ContourSpec, GeneratedContour, generate, write_csv

__all__ = ["Job", "aggregate", "contour_set", "run_jobs", "run_one"]

TRIAL_SEED = 0  # every contour's one trial, as `vbt run FILE.csv` runs it


@dataclass(frozen=True)
class Job:
    csv: str
    name: str
    controller: str
    vmax: float
    level: str  # "feature" | "image"


def contour_set(seed: int, count: int, folder: Path, spec: ContourSpec | None = None) -> list[dict[str, Any]]:
    """The ``count`` contours of ``seed`` written to ``folder`` as CSVs, each with its bound check."""
    rows = []
    for contour in generate(seed, count, spec):
        path = write_csv(contour, folder)
        check = check_contour(contour.points, contour.closed)
        rows.append(_describe(contour, path, check.reasons))
    return rows


def _describe(contour: GeneratedContour, path: Path, reasons: tuple[str, ...]) -> dict[str, Any]:
    return {
        "name": contour.name,
        "kind": contour.kind,
        "start": contour.start,
        "closed": contour.closed,
        "length_m": round(contour.length_m, 5),
        "corners_deg": [round(math.degrees(t), 1) for t in contour.corners_rad],
        "csv": str(path),
        "beyond_bound": list(reasons),
    }


def run_one(job: Job) -> dict[str, Any]:
    """One trial of ``job`` in this process: its metrics (what `vbt run`'s summary says of a trial)."""
    graph = trial_graph(load_graph(LEVELS[job.level]), job.csv, job.controller, 1, TRIAL_SEED, job.vmax)
    result = run_trial(graph)
    metrics = result.metrics.to_json()
    return {
        "name": job.name,
        "controller": job.controller,
        "vmax": job.vmax,
        "level": job.level,
        "end_reason": result.end_reason,
        "wall_s": result.wall_time_s,
        **metrics,
    }


def run_jobs(jobs: list[Job], workers: int, cluster: str | None = None, on_done=None) -> list[dict[str, Any]]:
    """Every job's result, in the jobs' order: serially here with one worker and no cluster, else in
    worker processes or on the cluster. ``on_done(result)`` is called as each one finishes."""
    if cluster is None and workers <= 1:
        out = []
        for job in jobs:
            out.append(run_one(job))
            if on_done is not None:
                on_done(out[-1])
        return out
    with trial_executor(workers, cluster, preload=("services.tools.run",)) as pool:
        futures: list[Future] = [pool.submit(run_one, job) for job in jobs]
        for future in futures:
            future.add_done_callback(lambda f: on_done(f.result()) if on_done and not f.exception() else None)
        return [f.result() for f in futures]


def _rms(values: list[float]) -> float | None:
    return float(math.sqrt(np.mean(np.square(values)))) if values else None


def _median(values: list[float]) -> float | None:
    return float(np.median(values)) if values else None


def aggregate(
    contours: list[dict[str, Any]], results: list[dict[str, Any]], failures_dir: Path | None
) -> dict[str, Any]:
    """Per level, controller and speed: contours, beyond the bound, completed (rate over the
    followable ones), path error RMS over the completed trials and their feature RMSE medians,
    completion by kind and by start, and each failure (its CSV and summary saved to
    ``failures_dir``)."""
    by_name = {c["name"]: c for c in contours}
    beyond = sum(1 for c in contours if c["beyond_bound"])
    groups: dict[tuple[str, str, float], list[dict[str, Any]]] = {}
    for r in results:
        groups.setdefault((r["level"], r["controller"], r["vmax"]), []).append(r)
    rows = []
    for (level, controller, vmax), trials in sorted(groups.items()):
        done = [t for t in trials if t["completed"]]
        failures = []
        for t in trials:
            if t["completed"]:
                continue
            c = by_name[t["name"]]
            failure = {k: c[k] for k in ("name", "kind", "start", "corners_deg")}
            failure.update(end_reason=t["end_reason"], completion=round(t["completion"], 3))
            if failures_dir is not None:
                folder = failures_dir / f"{level}-{controller}-{vmax * 100:g}cmps"
                folder.mkdir(parents=True, exist_ok=True)
                shutil.copy(c["csv"], folder / Path(c["csv"]).name)
                (folder / f"{c['name']}.json").write_text(json.dumps(t, indent=2))
                failure["saved"] = str(folder / Path(c["csv"]).name)
            failures.append(failure)
        kinds: dict[str, list[int]] = {}
        starts: dict[str, list[int]] = {}
        for t in trials:
            c = by_name[t["name"]]
            kinds.setdefault(c["kind"], []).append(int(t["completed"]))
            starts.setdefault(c["start"], []).append(int(t["completed"]))
        rows.append(
            {
                "level": level,
                "controller": controller,
                "vmax_m_per_s": vmax,
                "contours": len(trials),
                "completed": len(done),
                "completion_rate": round(len(done) / len(trials), 4) if trials else None,
                "path_error_rms_mm": None
                if not done
                else round(1e3 * _rms([t["path_error_rms_m"] for t in done]), 3),
                "rmse_r_mm_median": None
                if not done
                else round(1e3 * _median([t["rmse"]["r"] for t in done]), 3),
                "rmse_beta_rad_median": None
                if not done
                else round(_median([t["rmse"]["beta"] for t in done]), 4),
                "completion_by_kind": {k: f"{sum(v)}/{len(v)}" for k, v in sorted(kinds.items())},
                "completion_by_start": {k: f"{sum(v)}/{len(v)}" for k, v in sorted(starts.items())},
                "failures": failures,
            }
        )
    return {"contours": len(contours), "beyond_bound": beyond, "runs": rows}
