"""Speed sweep: how fast each controller follows each contour, and how fast at the paper's RMSE.

For every controller (vbt-mpc, decoupled, ibvs) and scenario (`s-shape`: 5 trials with a push in
trial 3; `hexagon`: 60-degree corners; `square`: 90-degree corners), the feature-level graph runs
the scenario's trials at each v_max of a grid (`vbt run`'s machinery, the tuned gains, evaluation
seed 0, in worker processes). Per controller and scenario it reports:

- ``fastest_completing_m_per_s``: the fastest v_max at which every trial completed (the whole
  contour, no contact lost), null if none did;
- ``fastest_at_paper_rmse_m_per_s``: the fastest v_max at which, besides, every trial's RMSE of r,
  beta, alpha and delta is at or below the paper's (0.48 mm, 0.046 rad, 0.030 rad, 0.20 mm).

"Fastest" is the grid's: a speed between two grid points is not tried. ``--corner-angles A ...``
adds one-corner scenarios (3 cm of straight edge, a left turn by A degrees, 3 cm more; `corner`
is the hexagon's 60) and ``sharpest_corner_deg``: per controller, the largest turn up to which
every one in the list was followed at the first speed of the grid (0.5 cm/s by default). Prints
one row per run and ends with one line of JSON. The whole sweep takes a few minutes on 2 cores;
``--scenarios``, ``--controllers``, ``--speeds`` and ``--trials`` narrow it (the tests run one
small case).

    .venv/bin/python benchmarks/speed_sweep.py [--scenarios s-shape hexagon square]
        [--controllers vbt-mpc decoupled ibvs] [--speeds 0.01 0.02] [--trials N] [--out DIR]
        [--corner-angles 90 110 120 135 150]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from services.tools.cluster import ClusterError, add_cluster_argument  # noqa: E402
from services.tools.experiments import CONTROLLERS, RunSpec, _meets_paper, run_all  # noqa: E402

SPEEDS = {  # v_max grids [m/s]
    "s-shape": (0.01, 0.015, 0.02, 0.025, 0.03),
    "hexagon": (0.005, 0.01, 0.015, 0.02, 0.03, 0.04, 0.05),
    "square": (0.003, 0.005, 0.008, 0.01),
}
CORNER_SPEED = 0.005  # [m/s] the one-corner scenarios' speed when no --speeds are given
CORNER_EDGE_M = 0.03


def corner_scenario(turn_deg: float, folder: Path) -> Path:
    """A one-corner scenario file: an edge, a left turn by turn_deg degrees, another edge."""
    a = math.radians(turn_deg)
    end = [CORNER_EDGE_M * (1.0 + math.cos(a)), CORNER_EDGE_M * math.sin(a)]
    path = folder / f"corner-{turn_deg:g}.toml"
    path.write_text(
        f"""name = "corner-{turn_deg:g}"
description = "one corner, a left turn by {turn_deg:g} degrees (benchmarks/speed_sweep.py)"
vmax_mps = {CORNER_SPEED}
max_duration_s = 30.0

[object]
kind = "polyline"
points_m = [[0.0, 0.0], [{CORNER_EDGE_M}, 0.0], [{end[0]:.9f}, {end[1]:.9f}]]

[start]
r_m = [0.0005, 0.0005]
beta_rad = [0.05, 0.05]
delta_m = [0.0005, 0.0005]
arc_m = [0.01, 0.01]
"""
    )
    return path


def sharpest_corner(summaries: list[dict], angles: list[float]) -> dict[str, float | None]:
    """{controller: the largest turn [deg] up to which every listed corner completed, or None}."""
    names = {f"corner-{a:g}": a for a in angles}
    done: dict[str, dict[float, bool]] = {}
    for s in summaries:
        if s["scenario"] in names:
            ok = all(t["completed"] for t in s["trials"])
            done.setdefault(s["controller"], {})[names[s["scenario"]]] = ok
    out: dict[str, float | None] = {}
    for controller, by_angle in done.items():
        best = None
        for a in sorted(by_angle):
            if not by_angle[a]:
                break
            best = a
        out[controller] = best
    return out


def fastest(summaries: list[dict], criterion: str) -> dict[str, dict[str, float | None]]:
    """{controller: {scenario: the fastest v_max meeting the criterion, or None}}."""
    out: dict[str, dict[str, float | None]] = {}
    for s in summaries:
        best = out.setdefault(s["controller"], {}).setdefault(s["scenario"], None)
        completed = all(t["completed"] for t in s["trials"])
        ok = completed if criterion == "completing" else _meets_paper(s)
        if ok and (best is None or s["vmax"] > best):
            out[s["controller"]][s["scenario"]] = s["vmax"]
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenarios", nargs="*", default=list(SPEEDS))
    parser.add_argument("--controllers", nargs="+", default=list(CONTROLLERS), choices=CONTROLLERS)
    parser.add_argument(
        "--speeds", nargs="+", type=float, default=None, help="one grid for every scenario [m/s]"
    )
    parser.add_argument("--trials", type=int, default=None, help="trials per run (default: the scenario's)")
    parser.add_argument("--workers", type=int, default=None, help="processes (default: one per core)")
    add_cluster_argument(parser)
    parser.add_argument("--out", type=Path, default=None, help="keep each run's summary and figures here")
    parser.add_argument(
        "--corner-angles",
        nargs="+",
        type=float,
        default=None,
        help="also one-corner scenarios turning by these angles [deg], at the first --speeds (0.5 cm/s)",
    )
    args = parser.parse_args(argv)
    if args.corner_angles is not None and not all(0 < a < 180 for a in args.corner_angles):
        parser.error("--corner-angles: every turn must lie between 0 and 180 degrees")
    if args.speeds is not None and not all(v > 0 for v in args.speeds):
        parser.error("--speeds: every speed must be positive")
    if args.trials is not None and args.trials < 1:
        parser.error("--trials: at least 1")
    for scenario in args.scenarios:
        if args.speeds is None and scenario not in SPEEDS:
            parser.error(f"{scenario}: no speed grid for it; give --speeds")
    specs = [
        RunSpec(scenario, controller, vmax=v, trials=args.trials)
        for scenario in args.scenarios
        for controller in args.controllers
        for v in (args.speeds or SPEEDS[scenario])
    ]
    with tempfile.TemporaryDirectory() as tmp:
        out = args.out or Path(tmp)
        if args.corner_angles:
            folder = out / "scenarios"
            folder.mkdir(parents=True, exist_ok=True)
            speed = args.speeds[0] if args.speeds else CORNER_SPEED
            specs += [
                RunSpec(str(corner_scenario(a, folder)), controller, vmax=speed, trials=args.trials)
                for a in args.corner_angles
                for controller in args.controllers
            ]
        try:
            summaries = run_all(specs, out, args.workers, cluster=args.cluster)
        except ClusterError as error:
            print(f"speed_sweep.py: {error}", file=sys.stderr)
            return 2
    for s in summaries:
        trials = s["trials"]
        done = sum(t["completed"] for t in trials)
        worst = {k: max(t["rmse"][k] for t in trials) for k in ("r", "beta", "alpha", "delta")}
        print(
            f"{s['scenario']:>8} {s['controller']:>9} v_max {s['vmax'] * 100:5.2f} cm/s: "
            f"{done}/{len(trials)} completed, paper's RMSE {'met' if _meets_paper(s) else 'not met'} "
            "(worst trial: r "
            f"{worst['r'] * 1e3:.3f} mm, beta {worst['beta']:.3f}, alpha {worst['alpha']:.3f} rad, "
            f"delta {worst['delta'] * 1e3:.3f} mm)"
        )
    result: dict[str, object] = {
        "fastest_at_paper_rmse_m_per_s": fastest(summaries, "paper"),
        "fastest_completing_m_per_s": fastest(summaries, "completing"),
    }
    if args.corner_angles:
        result["sharpest_corner_deg"] = sharpest_corner(summaries, args.corner_angles)
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
