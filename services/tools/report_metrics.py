"""A report's numbers: each feature's error and its RMSE, percentiles, and summary.json.

summary.json has the fields of `vbt run`'s summary.json (the referee's report where there is one,
else computed from the recording: the referee's status, or the estimates against the desired
features with the truth-only fields unknown), plus what a recording tells: its files, each
stream's messages, rate and sequence gaps, the latency, the stops and the pushes.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from services.tools.report_files import is_raw, stream_of
from services.tools.report_load import Run
from services.tools.report_sanity import warning_lines
from shared.sim.metrics import settling_time, trial_metrics
from shared.tactile_model import FEATURE_NAMES


def feature_errors(run: Run) -> tuple[np.ndarray, np.ndarray, str]:
    """(times, errors xi_d - xi (N, 4), what they are): the truth's where there is one."""
    xi_d = run.settings.xi_desired
    if run.has("status"):
        s = run.series["status"]
        ok = np.all(np.isfinite(s["xi_true"]), axis=1)
        return s["t"][ok], xi_d - s["xi_true"][ok], "true error (referee)"
    if run.has("estimate"):
        e = run.series["estimate"]
        ok = np.all(np.isfinite(e["xi"]), axis=1)
        return e["t"][ok], xi_d - e["xi"][ok], "estimate against desired (no ground truth)"
    return np.zeros(0), np.zeros((0, 4)), "none"


def feature_rmse(errors: np.ndarray) -> dict[str, float | None]:
    if len(errors) == 0:
        return dict.fromkeys(FEATURE_NAMES)
    return {n: float(np.sqrt(np.mean(errors[:, j] ** 2))) for j, n in enumerate(FEATURE_NAMES)}


def percentiles(values: np.ndarray) -> dict[str, float | None]:
    if len(values) == 0:
        return {"median": None, "p99": None}
    return {"median": float(np.median(values)), "p99": float(np.percentile(values, 99))}


def trial_entry(run: Run, number: int) -> dict[str, Any]:
    """One trial's entry as `vbt run`'s summary.json has it: the referee's report when there is
    one, else computed from the recording (the referee's status, or the estimates). ``number``
    stands for the trial where the graph names none (a real robot's runs: their order)."""
    trial = run.settings.trial if run.settings.trial is not None else number
    if run.report is not None:
        metrics = {k: v for k, v in run.report.metrics.items() if k != "safety_stops"}
        return {"trial": trial, "end_reason": run.report.end_reason, **metrics}
    times, errors, _ = feature_errors(run)
    solve = run.series["twist"]["solve_ms"] / 1e3 if run.has("twist") else np.zeros(0)
    solve = solve[solve > 0]
    if run.has("status") and len(times):
        s = run.series["status"]
        ok = np.all(np.isfinite(s["xi_true"]), axis=1)
        length = float(s["length"][-1]) if math.isfinite(s["length"][-1]) and s["length"][-1] > 0 else 1.0
        dt = float(np.median(np.diff(s["t"]))) if len(s["t"]) > 1 else 0.02
        m = trial_metrics(
            times=times,
            feature_errors=errors,
            true_delta=s["xi_true"][ok][:, 3],
            arc_progress=s["progress"],
            covered_length=float(s["progress"][-1]),
            path_errors=s["path_error"][ok],
            solve_times_s=solve,
            contour_length=length,
            contact_lost=False,
            dt=dt,
        )
        return {"trial": trial, "end_reason": "not finished (no report recorded)", **m.to_json()}
    # No truth: what the estimates say, with the truth-only fields unknown.
    settle = settling_time(times, errors, 0.02) if len(times) else None
    speed = None
    if settle is not None and run.has("applied"):
        a = run.series["applied"]
        after = a["t"] >= times[0] + settle
        speed = float(np.mean(a["twist"][after, 0])) if after.any() else None
    delta = run.series["estimate"]["xi"][:, 3] if run.has("estimate") else np.zeros(0)
    delta = delta[np.isfinite(delta)]
    return {
        "trial": trial,
        "end_reason": "no referee",
        "completed": None,
        "completion": None,
        "contact_lost": None,
        "settling_time_s": settle,
        "mean_forward_speed": speed,
        "rmse": feature_rmse(errors),
        "max_abs_error": (
            {n: float(np.max(np.abs(errors[:, j]))) for j, n in enumerate(FEATURE_NAMES)}
            if len(errors)
            else dict.fromkeys(FEATURE_NAMES)
        ),
        "delta_range_m": [float(delta.min()), float(delta.max())] if len(delta) else [None, None],
        "path_error_rms_m": None,
        "solve_time_ms": {k: v or 0.0 for k, v in percentiles(solve * 1e3).items()},
        "duration_s": float(times[-1] - times[0]) if len(times) else 0.0,
    }


def run_entry(run: Run) -> dict[str, Any]:
    """What the recording itself says of a run: its files, streams, latency, stops, pushes."""
    streams: dict[str, dict[str, Any]] = {}
    others: dict[str, int] = {}
    for file in run.files:
        for channel in file.info.channels:
            if not is_raw(channel.topic, channel.message_encoding):
                others[channel.topic] = others.get(channel.topic, 0) + channel.messages
                continue
            name = stream_of(channel.topic)
            entry = streams.setdefault(
                name,
                {
                    "topic": channel.topic,
                    "schema": channel.schema_name,
                    "messages": 0,
                    "missing": 0,
                    "gaps": 0,
                },
            )
            entry["messages"] += channel.messages
            entry["missing"] += channel.missing
            entry["gaps"] += channel.gap_count
    # A gap across two files of one run (a logger that restarted) is no file's own gap.
    for previous, file in zip(run.files, run.files[1:], strict=False):
        before, after = previous.last_seq(), file.first_seq()
        for name in set(before) & set(after):
            step = (after[name] - before[name]) % 2**32
            if 1 < step < 2**31:
                streams[name]["missing"] += step - 1
                streams[name]["gaps"] += 1
    for name, entry in streams.items():
        times = sorted(m.log_time for f in run.files for m in f.streams.get(name, ()))
        span = (times[-1] - times[0]) / 1e9 if len(times) > 1 else 0.0
        entry["rate_hz"] = round((len(times) - 1) / span, 2) if span > 0 else None
    twist = run.series.get("twist")
    latency = twist["latency_ms"] if twist is not None else np.zeros(0)
    solve = twist["solve_ms"][twist["solve_ms"] > 0] if twist is not None else np.zeros(0)
    _, _, source = feature_errors(run)
    est_rmse = None
    if run.has("estimate"):
        e = run.series["estimate"]["xi"]
        est_rmse = feature_rmse(run.settings.xi_desired - e[np.all(np.isfinite(e), axis=1)])
    return {
        "label": run.label,
        "trial": run.settings.trial,
        "truth": run.truth,
        "errors": source,
        "duration_s": round(run.t_end_s, 3),
        "t0_ns": run.t0_ns,
        "files": [
            {
                "path": str(f.path),
                "size_bytes": f.info.size_bytes,
                "messages": f.info.messages,
                "clean": f.info.ending.clean,
                "ending": f.info.ending.detail,
            }
            for f in run.files
        ],
        "streams": dict(sorted(streams.items())),
        "messages": sum(s["messages"] for s in streams.values()),
        "sequence_gaps": {n: s["missing"] for n, s in sorted(streams.items()) if s["missing"]},
        "rejected": run.rejected,
        "skipped": {n: {"messages": k.count, "reasons": k.reasons} for n, k in sorted(run.skipped.items())},
        "warnings": warning_lines(run.skipped),
        "other_channels": dict(sorted(others.items())),
        "rates_hz": {n: s["rate_hz"] for n, s in sorted(streams.items())},
        "latency_ms": {"capture_to_twist": percentiles(latency)},
        "solve_time_ms": percentiles(solve),
        "safety_stops": [s.to_json() for s in run.stops],
        "pushes": [
            {"t": p.start_s, "duration_s": p.duration_s, "velocity_mps": list(p.velocity_mps)}
            for p in run.pushes
        ],
        "estimate_rmse_vs_desired": est_rmse,
        "contour": "from the scenario" if run.contour is not None else run.contour_note,
    }


def summary_json(runs: Sequence[Run]) -> dict[str, Any]:
    """The fields of `vbt run`'s summary.json, and what the recordings tell beside them."""
    first = runs[0].settings
    scenario = first.scenario or {}
    trials = [trial_entry(r, i) for i, r in enumerate(runs, start=1)]
    rmse_mean = {}
    for name in FEATURE_NAMES:
        values = [t["rmse"].get(name) for t in trials if isinstance(t.get("rmse"), dict)]
        present = [v for v in values if v is not None]
        rmse_mean[name] = float(np.mean(present)) if present else None
    latency = np.concatenate(
        [r.series["twist"]["latency_ms"] for r in runs if r.has("twist")] or [np.zeros(0)]
    )

    def mean_of(key: str) -> float | None:
        values = [t.get(key) for t in trials]
        return float(np.mean(values)) if values and all(isinstance(v, int | float) for v in values) else None

    p99 = [t["solve_time_ms"]["p99"] for t in trials if isinstance(t.get("solve_time_ms"), dict)]
    return {
        "scenario": scenario.get("name"),
        "controller": first.controller,
        "vmax": first.vmax,
        "seed": first.seed,
        "level": first.level,
        "trials": trials,
        "aggregate": {
            "completed": sum(1 for t in trials if t.get("completed")),
            "trials": len(trials),
            "rmse_mean": rmse_mean,
            "settling_time_s_mean": mean_of("settling_time_s"),
            "mean_forward_speed_mean": mean_of("mean_forward_speed"),
            "solve_time_ms_p99_max": max((v for v in p99 if v is not None), default=None),
            # A recording holds simulated or wall time, never both: vbt run's own figure is its own.
            "realtime_factor": None,
        },
        "truth": sorted({r.truth for r in runs}),
        "latency_ms": {"capture_to_twist": percentiles(latency)},
        "safety_stops": [{**s.to_json(), "run": r.label} for r in runs for s in r.stops],
        "recording": [str(f.path) for r in runs for f in r.files],
        "version": first.version,
        "git_commit": first.git_commit,
        "runs": [run_entry(r) for r in runs],
    }
