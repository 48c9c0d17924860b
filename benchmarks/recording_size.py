"""Recording size: how many bytes the logger writes per second of run, by frame setting.

Runs the image-level graph (``config/sim.toml``: frames rendered at 15 Hz and segmented) in one
process on simulated time, the S-shape trial 1, for ``--seconds`` of run, once per logger setting:

- ``default``: the frames packed without loss (PNG and zlib), every second one (``frames_hz =
  7.5``), their Foxglove views one every 5 s;
- ``every-frame``: the same with every frame recorded;
- ``raw+views``: every frame as it travelled and a view of every one (the former default);
- ``5hz``: packed, at most 5 frames a second recorded.

Each run's file size over its span of log time is its MB per second (and per minute) of run; the
frames' packed share of their raw bytes is the logger's ``frames_stored_share``. The simulated
frames carry the sensor's noise, as real ones do, so they pack as real ones would. Prints one line
of JSON (with the machine); ``--write`` also puts the table in docs/deploy.md under a provenance
header.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from services.graph import DEFAULT_GRAPH, GraphConfig, load_graph  # noqa: E402
from services.tools.provenance import machine_info, write_section  # noqa: E402
from services.tools.run import SimTrial  # noqa: E402
from shared.recording_info import info  # noqa: E402

DOC = ROOT / "docs" / "deploy.md"
SETTINGS: dict[str, dict[str, object]] = {
    "default": {},
    "every-frame": {"frames_hz": None},
    "raw+views": {"frames": "raw", "frames_hz": None, "frame_views_hz": None},
    "5hz": {"frames_hz": 5.0},
}


def graph_for(out_dir: Path, logger: dict[str, object]) -> GraphConfig:
    data = load_graph(DEFAULT_GRAPH).model_dump(mode="json")
    data["simulation"].update(scenario="s-shape", trial=1, seed=0)
    data["logger"].update(out_dir=str(out_dir), **logger)
    return GraphConfig.model_validate(data)


def measure(name: str, seconds: float, folder: Path) -> dict[str, object]:
    out = folder / name
    trial = SimTrial(graph_for(out, SETTINGS[name]))
    try:
        trial.run(until_s=seconds)
        logger = trial.nodes["logger"]
        details = logger.health_details()
    finally:
        trial.close()
    files = sorted(out.glob("*.mcap"))
    size = sum(p.stat().st_size for p in files)
    infos = [info(p) for p in files]
    start = min(i.start_ns for i in infos if i.start_ns is not None)
    end = max(i.end_ns for i in infos if i.end_ns is not None)
    span_s = (end - start) / 1e9
    frames = sum(c.messages for i in infos for c in i.channels if c.topic.endswith("/sensor/frame"))
    return {
        "setting": name,
        "span_s": round(span_s, 2),
        "bytes": size,
        "mb_per_s": round(size / span_s / 1e6, 3),
        "mb_per_min": round(size / span_s * 60 / 1e6, 1),
        "frames": frames,
        "frames_stored_share": details.get("frames_stored_share"),
    }


def table(results: list[dict[str, object]]) -> str:
    lines = [
        "| setting | MB per second of run | MB per minute | frames recorded | packed share of the frames |",
        "|---|---|---|---|---|",
    ]
    for r in results:
        share = r["frames_stored_share"]
        share_text = "-" if share is None or r["setting"].startswith("raw") else f"{share:.2f}"
        lines.append(
            f"| {r['setting']} | {r['mb_per_s']:.2f} | {r['mb_per_min']:.0f} | {r['frames']} | {share_text} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--seconds", type=float, default=20.0, help="simulated run per setting [s]")
    parser.add_argument(
        "--settings", default=",".join(SETTINGS), help=f"comma-separated, of {', '.join(SETTINGS)}"
    )
    parser.add_argument("--write", action="store_true", help=f"put the table in {DOC.relative_to(ROOT)}")
    args = parser.parse_args(argv)
    names = [n.strip() for n in args.settings.split(",") if n.strip()]
    unknown = [n for n in names if n not in SETTINGS]
    if unknown or not names or not args.seconds > 0:
        print(f"recording_size: unknown settings {unknown} or --seconds not positive", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory(prefix="vbt-recording-size-") as tmp:
        results = [measure(n, args.seconds, Path(tmp)) for n in names]
    line = {"benchmark": "recording_size", "seconds": args.seconds, "results": results, **machine_info()}
    print(json.dumps(line))
    if args.write:
        command = f"python benchmarks/recording_size.py --seconds {args.seconds:g} --write"
        write_section(DOC, "recording-size", table(results), command)
    return 0


if __name__ == "__main__":
    sys.exit(main())
