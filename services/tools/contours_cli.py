"""`vbt contours`: random contours nobody tuned for, and whether a contour can be followed at all.

``vbt contours generate`` writes the contours of shared/sim/contour_gen.py as CSVs (what `vbt run
FILE.csv` reads); ``vbt contours check FILE.csv ...`` says whether each lies within the bounds of
shared/sim/contour_bound.py (exit 1 if one does not).
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from services.commands import add_command
from shared.sim.contour_bound import ContourBounds, check_contour
from shared.sim.contour_gen import KINDS, ContourSpec, generate, parse_range, write_csv
from shared.sim.scenarios import read_contour_csv


def cmd_generate(args: argparse.Namespace) -> int:
    try:
        lo, hi = parse_range(args.corners, "--corners")
        if hi >= 180.0:
            raise ValueError(f"--corners: a turn must be below 180 degrees, got {args.corners!r}")
        kinds = tuple(args.kinds or KINDS)
        spec = ContourSpec(
            corner_rad=(math.radians(lo), math.radians(hi)),
            size_m=parse_range(args.size, "--size", 0.01),
            max_vertices=args.max_vertices,
            kinds=kinds,
        )
        if args.count < 1:
            raise ValueError(f"--count must be at least 1, got {args.count}")
        if args.seed < 0:
            raise ValueError(f"--seed must be >= 0, got {args.seed}")
        out = Path(args.out)
        written = []
        for contour in generate(args.seed, args.count, spec):
            written.append(write_csv(contour, out))
            turns = " ".join(f"{math.degrees(t):+.0f}" for t in contour.corners_rad) or "-"
            print(
                f"{written[-1]}: {contour.kind}, {contour.length_m * 100:.1f} cm, start {contour.start},"
                f" corners [deg] {turns}"
            )
    except ValueError as error:
        print(f"vbt contours generate: {error}", file=sys.stderr)
        return 2
    except OSError as error:
        print(f"vbt contours generate: cannot write {args.out}: {error}", file=sys.stderr)
        return 2
    print(f"{len(written)} contours in {args.out} (run one: vbt run {written[0]})")
    return 0


def cmd_check(args: argparse.Namespace) -> int:
    bounds = ContourBounds.for_sensor(ridge_width_m=args.ridge_width_mm * 1e-3)
    worst = 0
    for name in args.files:
        try:
            points, closed = read_contour_csv(name)
        except ValueError as error:
            print(f"vbt contours check: {error}", file=sys.stderr)
            return 2
        result = check_contour(points, closed, bounds)
        if result.followable:
            print(
                f"{name}: within the bounds"
                f" (sharpest corner {math.degrees(result.sharpest_turn_rad):.0f} deg)"
            )
        else:
            worst = 1
            print(f"{name}: beyond the bound: " + "; ".join(result.reasons))
    return worst


def add_commands(sub: argparse._SubParsersAction) -> None:
    contours = add_command(sub, "contours")
    verbs = contours.add_subparsers(dest="verb", required=True)
    gen = verbs.add_parser(
        "generate",
        help="random closed and open polylines and smooth curves as contour CSVs",
        description="Random contours as CSV (x,y in metres): closed polygons and open polylines with"
        " convex and concave corners, smooth closed and open curves; each contour from its own seed"
        " (SEED, its index), so contour i is the same whatever --count; a random start at a corner or"
        " mid-edge.",
    )
    gen.add_argument("--seed", type=int, default=0)
    gen.add_argument("--count", type=int, default=10)
    gen.add_argument("--corners", default="30:150", help="each corner's turn MIN:MAX [degrees] (30:150)")
    gen.add_argument("--size", default="1:8", help="side lengths MIN:MAX [cm] (1:8)")
    gen.add_argument("--max-vertices", type=int, default=6, help="most corners of a polygon (6)")
    gen.add_argument(
        "--kinds",
        nargs="+",
        choices=["polygon", "polyline", "smooth-closed", "smooth-open"],
        help="the kinds made, in turn (default all four)",
    )
    gen.add_argument("--out", default="runs/contours", help="folder for the CSVs (runs/contours)")
    gen.set_defaults(func=cmd_generate)
    check = verbs.add_parser("check", help="whether contours lie within what the sensor can follow")
    check.add_argument("files", nargs="+", help="contour CSVs")
    check.add_argument("--ridge-width-mm", type=float, default=2.0, help="the ridge's width [mm] (2)")
    check.set_defaults(func=cmd_check)
