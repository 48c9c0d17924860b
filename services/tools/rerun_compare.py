"""How a re-run's outputs differ from the recorded ones (`vbt replay FILE --rerun ... --out DIR`).

Measurements are matched by capture stamp (each frame's), estimates by stamp (the nearest
recorded one within half a period: an estimate is stamped at its tick). Per stream: the counts,
the agreement on contact (on being initialized), and the median, p95 and max of the absolute
differences of s1, s2 and xi (the estimate's xi); ``DIR/summary.json`` holds it all,
``DIR/diff.csv`` one row per stream and field.
"""

from __future__ import annotations

import csv
import math
from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from services.graph import GraphConfig
from services.tools.rerun import RerunResult
from shared.messages import ContourMeasurement, FeatureEstimate
from shared.pipeline.node import NS
from shared.tactile_model import XI

POINT_FIELDS = (("u", "px"), ("v", "px"), ("Z", "m"))
XI_FIELDS = (("r", "m"), ("beta", "rad"), ("alpha", "rad"), ("delta", "m"))


def _stats(values: list[float], unit: str) -> dict[str, Any]:
    a = np.asarray([v for v in values if math.isfinite(v)], dtype=float)
    if a.size == 0:
        return {"unit": unit, "n": 0, "median": None, "p95": None, "max": None}
    return {
        "unit": unit,
        "n": int(a.size),
        "median": float(np.median(a)),
        "p95": float(np.percentile(a, 95)),
        "max": float(a.max()),
    }


def _xi_diffs(a: np.ndarray, b: np.ndarray) -> list[float]:
    d = np.abs(np.asarray(a, float) - np.asarray(b, float))
    for i in (1, 2):  # beta and alpha are angles: the short way round
        d[i] = abs((float(a[i]) - float(b[i]) + math.pi) % (2 * math.pi) - math.pi)
    return [float(x) for x in d]


def _agreement(recorded: bool, rerun: bool) -> str:
    if recorded and rerun:
        return "both"
    if recorded or rerun:
        return "recorded_only" if recorded else "rerun_only"
    return "neither"


def compare_measurements(
    recorded: Sequence[ContourMeasurement], new: Sequence[ContourMeasurement]
) -> dict[str, Any]:
    """Matched by capture stamp (each frame's measurement)."""
    old = {m.header.stamp_ns: m for m in recorded}
    fresh = {m.header.stamp_ns: m for m in new}
    matched = sorted(set(old) & set(fresh))
    contact: Counter[str] = Counter()
    diffs: dict[str, list[float]] = {}
    for stamp in matched:
        a, b = old[stamp], fresh[stamp]
        contact[_agreement(a.contact, b.contact)] += 1
        if not (a.contact and b.contact):
            continue
        for point in ("s1", "s2"):
            for i, (name, _) in enumerate(POINT_FIELDS):
                diffs.setdefault(f"{point}_{name}", []).append(
                    abs(float(getattr(a, point)[i] - getattr(b, point)[i]))
                )
        for (name, _), d in zip(XI_FIELDS, _xi_diffs(a.xi, b.xi), strict=True):
            diffs.setdefault(f"xi_{name}", []).append(d)
    units = {f"{p}_{n}": u for p in ("s1", "s2") for n, u in POINT_FIELDS} | {
        f"xi_{n}": u for n, u in XI_FIELDS
    }
    agree = contact["both"] + contact["neither"]
    return {
        "match": "capture stamp",
        "recorded": len(recorded),
        "rerun": len(new),
        "matched": len(matched),
        "only_recorded": len(set(old) - set(fresh)),
        "only_rerun": len(set(fresh) - set(old)),
        "contact": {
            "agreement": agree / len(matched) if matched else None,
            "both": contact["both"],
            "neither": contact["neither"],
            "recorded_only": contact["recorded_only"],
            "rerun_only": contact["rerun_only"],
            "recorded_in_contact": sum(m.contact for m in recorded),
            "rerun_in_contact": sum(m.contact for m in new),
        },
        "abs_diff": {name: _stats(diffs.get(name, []), unit) for name, unit in units.items()},
        "processing_time_ms": {
            "recorded_median": _median_ms([m.processing_time_s for m in recorded]),
            "rerun_median": _median_ms([m.processing_time_s for m in new]),
        },
        "methods": {
            "recorded": sorted({m.method for m in recorded}),
            "rerun": sorted({m.method for m in new}),
        },
    }


def _median_ms(values: list[float]) -> float | None:
    return float(np.median(values) * 1e3) if values else None


def compare_estimates(
    recorded: Sequence[FeatureEstimate], new: Sequence[FeatureEstimate], rate_hz: float | None
) -> dict[str, Any]:
    """Matched by stamp: the nearest recorded estimate within half a period (an estimate is
    stamped at its tick; over Zenoh the ticks jitter)."""
    tolerance = round(NS / rate_hz / 2) if rate_hz else 0
    old = sorted(recorded, key=lambda m: m.header.stamp_ns)
    stamps = np.array([m.header.stamp_ns for m in old], dtype=np.int64)
    pairs: list[tuple[FeatureEstimate, FeatureEstimate]] = []
    used: set[int] = set()
    for b in new:
        if stamps.size == 0:
            break
        s = b.header.stamp_ns
        i = int(np.searchsorted(stamps, s))
        best = min((j for j in (i - 1, i) if 0 <= j < stamps.size), key=lambda j: abs(int(stamps[j]) - s))
        if abs(int(stamps[best]) - s) <= tolerance and best not in used:
            used.add(best)
            pairs.append((old[best], b))
    initialized: Counter[str] = Counter()
    diffs: dict[str, list[float]] = {}
    for a, b in pairs:
        initialized[_agreement(a.initialized, b.initialized)] += 1
        if a.initialized and b.initialized:
            for (name, _), d in zip(XI_FIELDS, _xi_diffs(a.x[XI], b.x[XI]), strict=True):
                diffs.setdefault(f"xi_{name}", []).append(d)
    agree = initialized["both"] + initialized["neither"]
    return {
        "match": f"stamp (within {tolerance / 1e6:g} ms)",
        "recorded": len(recorded),
        "rerun": len(new),
        "matched": len(pairs),
        "only_recorded": len(recorded) - len(pairs),
        "only_rerun": len(new) - len(pairs),
        "initialized": {
            "agreement": agree / len(pairs) if pairs else None,
            "both": initialized["both"],
            "neither": initialized["neither"],
            "recorded_only": initialized["recorded_only"],
            "rerun_only": initialized["rerun_only"],
        },
        "abs_diff": {f"xi_{name}": _stats(diffs.get(f"xi_{name}", []), unit) for name, unit in XI_FIELDS},
    }


def rerun_summary(
    result: RerunResult, recording: Path, graph: GraphConfig, graph_source: str
) -> dict[str, Any]:
    """What summary.json holds: the re-run's settings, inputs and speed, and per output stream
    how the new outputs differ from the recorded ones."""
    streams: dict[str, Any] = {}
    for stream, new in result.outputs.items():
        recorded = [m for _, m in result.recorded.get(stream, [])]
        if stream == "segmenter/measurement":
            streams[stream] = compare_measurements(recorded, new)  # type: ignore[arg-type]
        elif stream == "estimator/estimate":
            streams[stream] = compare_estimates(recorded, new, graph.estimator.rate_hz)  # type: ignore[arg-type]
    wall = max(result.wall_time_s, 1e-9)
    seg = graph.segmenter
    return {
        "recording": str(recording),
        "graph": graph_source,
        "services": result.services,
        "segmenter": {"method": seg.method, "weights": seg.weights, "device": seg.device}
        if "segmenter" in result.services
        else None,
        "estimator": {
            "rate_hz": graph.estimator.rate_hz,
            "delayed_update": graph.estimator.delayed_update,
            "ekf": graph.estimator.ekf,
        }
        if "estimator" in result.services
        else None,
        "inputs": dict(result.inputs),
        "rejected_inputs": dict(result.rejected),
        "recording_span_s": result.sim_span_s,
        "wall_time_s": result.wall_time_s,
        "speed_x": result.sim_span_s / wall,
        "frames": result.frames,
        "frames_per_second": result.frames / wall if result.frames else None,
        "streams": streams,
        "faults": result.faults,
    }


def write_diff_csv(summary: dict[str, Any], path: Path) -> None:
    """One row per output stream and field: the absolute differences' statistics."""
    with path.open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["stream", "field", "unit", "n", "median", "p95", "max"])
        for stream, report in summary["streams"].items():
            for name, s in report["abs_diff"].items():
                writer.writerow(
                    [
                        stream,
                        name,
                        s["unit"],
                        s["n"],
                        *("" if s[k] is None else f"{s[k]:.6g}" for k in ("median", "p95", "max")),
                    ]
                )
