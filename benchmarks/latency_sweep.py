"""Latency sweep: how the closed loop degrades as the measurements arrive later, with and without
the latency governor (shared/controllers/governor.py).

A slower machine delays every measurement (the segmenter, the hops, the estimator's tick); the
feature-level simulation can delay them on purpose. For each scenario at its speed (`hexagon` at
1 cm/s and `s-shape` at 2 cm/s by default: the project's speed targets) and each latency range (the
simulated capture-to-availability latency, uniform in [lo, hi]; the default graph's is 40 to 70
ms), VBT-MPC runs 5 trials (``--trials``; the S-shape's push in trial 3) with the governor as
shipped and with it off (``enabled = false``), on the feature-level graph
(`vbt run`'s machinery, the tuned gains, seed 0, in worker processes). Prints one row per run:
trials completed, the worst trial's RMSE of r and beta, whether every trial is within the
paper's RMSE (0.48 mm, 0.046 rad, 0.030 rad, 0.20 mm), the mean duration; and ends with one
line of JSON:
``{"beta_rmse_worst": {SCENARIO: {"LO-HI ms": {"governor": .., "off": ..}}},
"within_paper_rmse": {..same keys..}, "duration_s": {..}}``. A few minutes on 2 cores.

    .venv/bin/python benchmarks/latency_sweep.py [--scenarios hexagon:0.01 s-shape:0.02]
        [--latencies-ms 40-70 100-140 150-200 200-260] [--trials N] [--workers N]
        [--modes governor off latency-only]

``latency-only`` is the governor with its latency cap alone (the age cap and the corner hold out
of play): beside ``governor`` it shows what those two add.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import tempfile
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from services.graph import FEATURE_GRAPH, GraphConfig, load_graph  # noqa: E402
from services.tools.run import run_trials  # noqa: E402
from shared.sim.scenarios import SCENARIO_DIR  # noqa: E402
from shared.sim.tuning import PAPER_RMSE  # noqa: E402

DEFAULT_SCENARIOS = ("hexagon:0.01", "s-shape:0.02")
DEFAULT_LATENCIES_MS = ("40-70", "100-140", "150-200", "200-260")
MODES = ("governor", "off")
# "latency-only": the governor's cap on the latency alone, its age cap and corner hold out of play
# (an age beyond any the safety monitor lets the arm move at): what each adds, on the same runs.
ALL_MODES = (*MODES, "latency-only")
OUT_OF_PLAY_S = 1e3
# The governor slows the sensor to as little as full_speed_latency_s / latency of vmax: the
# scenarios' time limits, sized for full speed, are stretched by this much.
DURATION_STRETCH = 4.0


def parse_latency(text: str) -> tuple[float, float]:
    """ "150-200" (milliseconds) -> (0.15, 0.2) [s]."""
    match = re.fullmatch(r"(\d+(?:\.\d+)?)-(\d+(?:\.\d+)?)", text)
    if match is None:
        raise ValueError(f"{text!r}: a latency range is LO-HI in milliseconds, for example 150-200")
    lo, hi = (float(v) / 1e3 for v in match.groups())
    if lo > hi:
        raise ValueError(f"{text!r}: the range's low end is above its high end")
    return lo, hi


def parse_scenario(text: str) -> tuple[str, float]:
    """ "hexagon:0.01" -> ("hexagon", 0.01): a shipped scenario and a v_max [m/s]."""
    name, _, speed = text.partition(":")
    if not (SCENARIO_DIR / f"{name}.toml").is_file():
        raise ValueError(f"{name!r}: not a scenario in config/scenarios/")
    try:
        vmax = float(speed)
    except ValueError:
        raise ValueError(f"{text!r}: give NAME:VMAX with VMAX in m/s, for example hexagon:0.01") from None
    if not 0 < vmax <= 1.0:
        raise ValueError(f"{text!r}: v_max must lie in (0, 1] m/s")
    return name, vmax


def delayed_scenario(name: str, latency_s: tuple[float, float], folder: Path) -> Path:
    """A copy of scenario ``name`` whose measurements arrive ``latency_s`` after their capture,
    with its time limit stretched for the slower runs."""
    text = (SCENARIO_DIR / f"{name}.toml").read_text(encoding="utf-8")
    setting = f"latency_s = [{latency_s[0]}, {latency_s[1]}]"
    if re.search(r"^\s*latency_s\s*=", text, flags=re.M):
        raise ValueError(f"{name}: the scenario sets its own latency; this sweep replaces none")
    text = re.sub(
        r"^max_duration_s\s*=\s*([0-9.eE+-]+)",
        lambda m: f"max_duration_s = {float(m.group(1)) * DURATION_STRETCH}",
        text,
        count=1,
        flags=re.M,
    )
    if re.search(r"^\[measurement\]", text, flags=re.M):
        text = re.sub(r"^\[measurement\]\s*$", f"[measurement]\n{setting}", text, count=1, flags=re.M)
    else:
        text += f"\n[measurement]\n{setting}\n"
    path = folder / f"{name}-latency-{latency_s[0] * 1e3:g}-{latency_s[1] * 1e3:g}ms.toml"
    path.write_text(text, encoding="utf-8")
    return path


def run_one(scenario_file: str, vmax: float, mode: str, trials: int) -> dict:
    """The trials of one scenario file with the governor as shipped or off (a worker process)."""
    data = load_graph(FEATURE_GRAPH).model_dump(mode="json")
    if mode == "off":
        data["controller"]["latency_governor"]["enabled"] = False
    elif mode == "latency-only":
        governor = data["controller"]["latency_governor"]
        governor["full_speed_age_s"] = governor["corner_overdue_s"] = OUT_OF_PLAY_S
    elif mode != "governor":
        raise ValueError(f"mode {mode!r}: one of {', '.join(ALL_MODES)}")
    graph = GraphConfig.model_validate(data)
    results = run_trials(scenario_file, "vbt-mpc", trials, vmax, 0, progress=False, graph=graph)
    metrics = [r.metrics for r in results]
    return {
        "completed": sum(m.completed for m in metrics),
        "trials": len(metrics),
        "worst_rmse": {k: max(m.rmse[k] for m in metrics) for k in PAPER_RMSE},
        "within_paper": all(
            m.completed and all(m.rmse[k] <= v for k, v in PAPER_RMSE.items()) for m in metrics
        ),
        "duration_s": sum(m.duration_s for m in metrics) / len(metrics),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenarios", nargs="+", default=list(DEFAULT_SCENARIOS), help="NAME:VMAX [m/s]")
    parser.add_argument("--latencies-ms", nargs="+", default=list(DEFAULT_LATENCIES_MS), help="LO-HI [ms]")
    parser.add_argument("--trials", type=int, default=5, help="trials per run (push in trial 3)")
    parser.add_argument("--workers", type=int, default=None, help="processes (default: one per core)")
    parser.add_argument(
        "--modes", nargs="+", default=list(MODES), choices=ALL_MODES, help="the governor as shipped, off, ..."
    )
    args = parser.parse_args(argv)
    try:
        scenarios = [parse_scenario(s) for s in args.scenarios]
        latencies = [(text, parse_latency(text)) for text in args.latencies_ms]
    except ValueError as error:
        parser.error(str(error))
    if args.trials < 1:
        parser.error("--trials: at least 1")

    with tempfile.TemporaryDirectory() as tmp:
        runs = [
            (name, vmax, label, mode, str(delayed_scenario(name, latency, Path(tmp))))
            for name, vmax in scenarios
            for label, latency in latencies
            for mode in args.modes
        ]
        with ProcessPoolExecutor(max_workers=args.workers) as pool:
            outcomes = list(
                pool.map(
                    run_one,
                    [r[4] for r in runs],
                    [r[1] for r in runs],
                    [r[3] for r in runs],
                    [args.trials] * len(runs),
                )
            )

    result: dict[str, dict] = {"beta_rmse_worst": {}, "within_paper_rmse": {}, "duration_s": {}}
    for (name, vmax, label, mode, _), out in zip(runs, outcomes, strict=True):
        worst = out["worst_rmse"]
        print(
            f"{name:>8} at {vmax * 100:.1f} cm/s, latency {label:>7} ms, {mode:>8}: "
            f"{out['completed']}/{out['trials']} completed, worst r {worst['r'] * 1e3:.3f} mm, "
            f"beta {worst['beta']:.3f} rad, paper's RMSE {'met' if out['within_paper'] else 'not met'}, "
            f"{out['duration_s']:.1f} s a trial"
        )
        key = f"{label} ms"
        result["beta_rmse_worst"].setdefault(name, {}).setdefault(key, {})[mode] = round(worst["beta"], 4)
        result["within_paper_rmse"].setdefault(name, {}).setdefault(key, {})[mode] = out["within_paper"]
        result["duration_s"].setdefault(name, {}).setdefault(key, {})[mode] = round(out["duration_s"], 1)
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
