"""Drill (d), soak: the pipeline under `vbt up` for a long while at its nominal rates.

The graph is the shipped one of its level (image: config/sim.toml; feature: config/sim-features.toml
with a logger) on the hexagon, a closed contour the controller follows round and round, without the
referee (it would end the run at the first lap). Every ``sample_s`` each service's resident memory
(/proc/PID/status) and its queues (the executor's waiting inputs, ``executor.queued.*``; the
estimator's ``pending`` measurements; the executor's delayed emits) are read; at the end `vbt up`
is stopped (SIGTERM) and its recording read back.

Passes when, after the warm-up (the first fifth of the run, at least 20 s), no service's resident
memory grew by 5 % or more, no queue grew (its median over the last third of the run above its
median over the first third by more than 4 items and half; a recorder's queue, drained a batch at a
time, by more than a batch), no service was restarted, and the recording is complete (every file
ends cleanly, no sequence gap on any stream but the frames, which travel with DROP congestion).

    python benchmarks/drill_soak.py [--long] [--level image|feature] [--duration S]

prints one line of JSON: the figures, the verdict and the machine (30 minutes with ``--long``,
90 s without; the figures are the machine's: a loaded one lags, and says so in ``load``).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from up_harness import UpRun, pipeline_graph, rss_bytes

from services.tools.provenance import machine_info
from services.tools.report_load import load_runs
from services.tools.report_metrics import run_entry
from shared.pipeline.zenoh_executor import RECORDING_BATCH

LONG_S, SHORT_S = 1800.0, 90.0
RSS_GROWTH_LIMIT = 0.05
WARM_UP_SHARE, WARM_UP_MIN_S = 0.2, 20.0
QUEUE_SLACK_ITEMS, QUEUE_SLACK_SHARE = 4.0, 0.5
# A recorder's queue is drained a batch at a time (up to RECORDING_BATCH samples, or every 100 ms):
# anywhere up to a batch is its normal depth, and a logger at a low priority on a loaded machine
# sits higher in that range without growing.
QUEUE_SLACK_BY_KEY = {"executor.queued.recording": float(RECORDING_BATCH)}
QUEUE_KEYS = ("executor.queued.", "executor.delayed_emits", "pending")
DROPPING_STREAMS = ("sensor/frame",)  # DROP congestion: a gap there is by design


def _queues(health: dict[str, Any] | None) -> dict[str, float]:
    details = (health or {}).get("details", {})
    return {
        k: float(v)
        for k, v in details.items()
        if isinstance(v, int | float) and not isinstance(v, bool) and any(k.startswith(q) for q in QUEUE_KEYS)
    }


def _median(values: list[float]) -> float:
    ordered = sorted(values)
    n = len(ordered)
    return 0.0 if n == 0 else (ordered[n // 2] if n % 2 else 0.5 * (ordered[n // 2 - 1] + ordered[n // 2]))


def analyse(samples: list[dict[str, Any]], duration_s: float) -> dict[str, Any]:
    """Memory growth and growing queues from the samples (each: t, rss by service, queues by
    service and key)."""
    warm = max(WARM_UP_SHARE * duration_s, WARM_UP_MIN_S)
    after = [s for s in samples if s["t"] >= warm]
    growth: dict[str, float | None] = {}
    rss_mb: dict[str, float] = {}
    for name in sorted({n for s in samples for n in s["rss"]}):
        series = [s["rss"][name] for s in after if s["rss"].get(name)]
        if len(series) < 4:
            growth[name] = None
            continue
        k = max(1, len(series) // 10)  # a tenth at each end, at least one sample: noise averaged out
        start, end = _median(series[:k]), _median(series[-k:])
        growth[name] = round((end - start) / start, 4)
        rss_mb[name] = round(end / 2**20, 1)
    growing: list[str] = []
    queue_max: dict[str, float] = {}
    third = len(after) // 3
    keys = sorted({(n, k) for s in after for n, q in s["queues"].items() for k in q})
    for name, key in keys:
        series = [s["queues"].get(name, {}).get(key) for s in after]
        values = [v for v in series if v is not None]
        if not values:
            continue
        queue_max[f"{name}/{key}"] = max(values)
        if third >= 2:
            first = _median([v for v in series[:third] if v is not None])
            last = _median([v for v in series[-third:] if v is not None])
            slack = QUEUE_SLACK_BY_KEY.get(key, QUEUE_SLACK_ITEMS)
            if last > first + max(slack, QUEUE_SLACK_SHARE * first):
                growing.append(f"{name}/{key}: {first:g} -> {last:g}")
    return {
        "warm_up_s": warm,
        "rss_growth": growth,
        "rss_mb": rss_mb,
        "queues_growing": growing,
        "queue_max": queue_max,
    }


def recording_check(folder: Path) -> dict[str, Any]:
    """Whether the run's recording is complete: clean files, no sequence gaps (but the frames')."""
    files = sorted(folder.glob("*.mcap"))
    if not files:
        return {"files": 0, "complete": False, "why": "no recording"}
    runs = load_runs(files)
    clean = all(f["clean"] for r in runs for f in run_entry(r)["files"])
    gaps: dict[str, int] = {}
    messages = 0
    for r in runs:
        entry = run_entry(r)
        messages += entry["messages"]
        for stream, missing in entry["sequence_gaps"].items():
            if stream not in DROPPING_STREAMS:
                gaps[stream] = gaps.get(stream, 0) + missing
    return {
        "files": len(files),
        "messages": messages,
        "clean": clean,
        "sequence_gaps": gaps,
        "complete": clean and not gaps,
    }


def run(
    long: bool,
    level: str = "image",
    duration_s: float | None = None,
    sample_s: float | None = None,
    workdir: Path | None = None,
    port: int | None = None,
) -> dict[str, Any]:
    """The soak (see the module docstring): its figures and ``passed``."""
    duration = duration_s or (LONG_S if long else SHORT_S)
    period = sample_s or (10.0 if long else 2.0)
    with tempfile.TemporaryDirectory(prefix="drill-soak-") as tmp:
        out = Path(workdir or tmp)
        graph = pipeline_graph(level, out, without=("referee",), port=port)
        up = UpRun(graph)
        samples: list[dict[str, Any]] = []
        restarts: dict[str, int] = {}
        try:
            if up.wait_for("every service is up", timeout_s=300.0) is None:
                up.stop()
                return {
                    "drill": "soak",
                    "passed": False,
                    "why": "the pipeline did not come up",
                    "log_tail": up.lines()[-20:],
                    **machine_info(),
                }
            t0 = time.monotonic()
            while (t := time.monotonic() - t0) < duration:
                status = up.status(1.0)
                sample: dict[str, Any] = {"t": t, "rss": {}, "queues": {}}
                for name, entry in status["services"].items():
                    if entry["pid"] is not None:
                        sample["rss"][name] = rss_bytes(entry["pid"])
                    sample["queues"][name] = _queues(entry["health"])
                    if entry["restarts"]:
                        restarts[name] = entry["restarts"]
                samples.append(sample)
                time.sleep(max(0.0, period - (time.monotonic() - t0 - t)))
        finally:
            # vbt up writes its report from the whole recording before it exits: minutes for a long run.
            code = up.stop(600.0 if long else 120.0)
        figures = analyse(samples, duration)
        record = recording_check(out / "run")
    worst = max((g for g in figures["rss_growth"].values() if g is not None), default=None)
    passed = (
        worst is not None
        and worst < RSS_GROWTH_LIMIT
        and not figures["queues_growing"]
        and not restarts
        and record["complete"]
    )
    return {
        "drill": "soak",
        "long": long,
        "level": level,
        "duration_s": duration,
        "samples": len(samples),
        "rss_growth_worst": worst,
        **figures,
        "restarts": restarts,
        "recording": record,
        "up_exit": code,
        "passed": passed,
        **machine_info(),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--long", action="store_true", help=f"{LONG_S / 60:.0f} minutes (else {SHORT_S:.0f} s)"
    )
    parser.add_argument("--level", choices=("image", "feature"), default="image")
    parser.add_argument("--duration", type=float, default=None, help="seconds, instead of the default")
    parser.add_argument("--port", type=int, default=None, help="the router's TCP port (default: a free one)")
    args = parser.parse_args()
    print(json.dumps(run(args.long, args.level, args.duration, port=args.port)))


if __name__ == "__main__":
    main()
