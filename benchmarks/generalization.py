"""Generalization: VBT-MPC (and the baselines) on generated contours nobody tuned for.

``--count`` contours (100) of ``--seed`` (shared/sim/contour_gen.py: polygons and open polylines
with convex and concave corners of 30 to 150 degrees, sides of 1 to 8 cm, smooth closed and open
curves, each starting at a corner or mid-edge) run at feature level at each ``--speeds`` (0.5 and
1 cm/s), and the first ``--image-count`` (20) at image level at ``--image-speed`` (0.5 cm/s), one
trial each with the shipped gains. A contour beyond the bound (shared/sim/contour_bound.py: a
corner sharper than the gel resolves, a bend tighter than the columns span, two pieces in one
view) is counted and not run. Prints one row per run and ends with one line of JSON: per level,
controller and speed the completion rate, the path error RMS over the completed trials, their
median feature RMSE, completion by kind and by start, and each failure (saved under
``OUT/failures/`` for `vbt run FAILED.csv`), with the machine's CPU, cores and load. ``--write``
puts the table into docs/generalization.md under a header naming the command and the machine.

    .venv/bin/python benchmarks/generalization.py [--seed 2026] [--count 100]
        [--controllers vbt-mpc decoupled ibvs] [--speeds 0.005 0.01] [--image-count 20]
        [--jobs N | --cluster ADDRESS] [--out DIR] [--write]

The whole of it is about an hour of CPU on 2 cores for VBT-MPC alone (most of it at image level);
``--count 10 --image-count 0`` is the sample CI runs (tests/test_generalization.py).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from services.tools.cluster import ClusterError, add_cluster_argument  # noqa: E402
from services.tools.generalization import Job, aggregate, contour_set, run_jobs  # noqa: E402
from services.tools.provenance import machine_info, write_section  # noqa: E402
from shared.controllers import CONTROLLERS  # noqa: E402
from shared.sim.contour_gen import ContourSpec, parse_range  # noqa: E402

SEED = 2026
DOC = REPO / "docs" / "generalization.md"


def _positive(text: str) -> float:
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be positive, got {text}")
    return value


def _count(text: str) -> int:
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {text}")
    return value


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seed", type=int, default=SEED, help=f"the contours' seed (default {SEED})")
    parser.add_argument("--count", type=_count, default=100, help="contours at feature level (100)")
    parser.add_argument("--controllers", nargs="+", default=["vbt-mpc"], choices=sorted(CONTROLLERS))
    parser.add_argument("--speeds", nargs="+", type=_positive, default=[0.005, 0.01], help="v_max [m/s]")
    parser.add_argument("--image-count", type=_count, default=20, help="of them, run at image level too (20)")
    parser.add_argument("--image-speed", type=_positive, default=0.005, help="image level's v_max [m/s]")
    parser.add_argument("--corners", default="30:150", help="corner turns MIN:MAX [degrees] (30:150)")
    parser.add_argument("--size", default="1:8", help="side lengths MIN:MAX [cm] (1:8)")
    parser.add_argument("--jobs", type=int, default=None, help="worker processes (default: one per core)")
    add_cluster_argument(parser)
    parser.add_argument(
        "--out", default=None, help="contours, failures and results.json (default: a temp dir)"
    )
    parser.add_argument("--write", action="store_true", help=f"write the table into {DOC.relative_to(REPO)}")
    parser.add_argument(
        "--write-from",
        metavar="RESULTS",
        default=None,
        help="write the table of an earlier run's OUT/results.json (its command and machine in the header)",
    )
    args = parser.parse_args(argv)
    if args.jobs is not None and args.jobs < 1:
        parser.error(f"--jobs must be at least 1, got {args.jobs}")
    if args.count == 0 and args.image_count == 0:
        parser.error("nothing to run: --count and --image-count are both 0")
    if args.image_count > max(args.count, 0) and args.count:
        parser.error(f"--image-count {args.image_count} is more than --count {args.count}")
    try:
        args.spec = ContourSpec(
            corner_rad=tuple(v * 3.141592653589793 / 180 for v in parse_range(args.corners, "--corners")),
            size_m=parse_range(args.size, "--size", 0.01),
        )
    except ValueError as error:
        parser.error(str(error))
    return args


def table(summary: dict) -> str:
    lines = [
        f"{summary['contours']} contours of seed {summary['seed']},"
        f" {summary['beyond_bound']} beyond the bound.",
        "",
        "| level | controller | v_max [cm/s] | completed | path error RMS [mm] | RMSE r [mm] (median) |"
        " RMSE β [rad] (median) | by kind |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in summary["runs"]:
        kinds = ", ".join(f"{k} {v}" for k, v in r["completion_by_kind"].items())
        lines.append(
            f"| {r['level']} | {r['controller']} | {r['vmax_m_per_s'] * 100:g}"
            f" | {r['completed']}/{r['contours']}"
            f" ({100 * r['completion_rate']:.0f} %) | {r['path_error_rms_mm']} | {r['rmse_r_mm_median']} |"
            f" {r['rmse_beta_rad_median']} | {kinds} |"
        )
    return "\n".join(lines)


def write_saved(path: Path) -> int:
    """The table of a saved run, under the header of the run that measured it."""
    try:
        summary = json.loads(path.read_text())
        command, info = summary["command"], summary["machine"]
        write_section(
            DOC,
            "generalization-image"
            if summary["runs"] and all(r["level"] == "image" for r in summary["runs"])
            else "generalization",
            table(summary),
            command,
            info,
        )
    except (OSError, ValueError, KeyError, TypeError) as error:
        print(f"generalization.py: {path}: not a results.json of this benchmark ({error!r})", file=sys.stderr)
        return 2
    print(f"wrote {DOC}")
    return 0


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.write_from is not None:
        return write_saved(Path(args.write_from))
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="generalization-"))
    n = max(args.count, args.image_count)
    contours = contour_set(args.seed, n, out / "contours", args.spec)
    feature = [c for c in contours[: args.count] if not c["beyond_bound"]]
    image = [c for c in contours[: args.image_count] if not c["beyond_bound"]]
    jobs = [
        Job(c["csv"], c["name"], ctrl, v, "feature")
        for v in args.speeds
        for ctrl in args.controllers
        for c in feature
    ]
    jobs += [
        Job(c["csv"], c["name"], ctrl, args.image_speed, "image") for ctrl in args.controllers for c in image
    ]
    workers = args.jobs or len(os.sched_getaffinity(0))
    start = time.perf_counter()

    def show(r: dict) -> None:
        print(
            f"{r['level']:7s} {r['controller']:9s} {r['vmax'] * 100:4.2g} cm/s {r['name']}:"
            f" {r['end_reason']},"
            f" completion {r['completion']:.0%}, path error {1e3 * r['path_error_rms_m']:.2f} mm",
            flush=True,
        )

    try:
        results = run_jobs(jobs, workers, args.cluster, on_done=show)
    except ClusterError as error:
        print(f"generalization.py: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("generalization.py: interrupted", file=sys.stderr)
        return 130
    command = "python benchmarks/generalization.py " + " ".join(sys.argv[1:] if argv is None else argv)
    summary = {
        "benchmark": "generalization",
        "command": command.strip(),
        "seed": args.seed,
        **aggregate(contours[:n], results, out / "failures"),
        "wall_s": round(time.perf_counter() - start, 1),
        "out": str(out),
        "machine": machine_info(),
    }
    (out / "results.json").write_text(json.dumps(summary, indent=2))
    if args.write:
        section = "generalization-image" if not args.count else "generalization"
        write_section(DOC, section, table(summary), summary["command"])
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
