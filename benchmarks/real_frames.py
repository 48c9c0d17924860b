"""Every extractor on the five real GelSight Mini frames, against their hand labels.

The frames and labels are ``tests/data/gelsight-mini-real`` (``labels.json``, the method in its
``LABELS.md``). As ``vbt extract --background background.png`` does: NNaLF on the RGB frame, the
classical methods (EaLF, EaEF, CaEF) on the depth reconstructed from RGB against the no-contact
``background.png`` (``depth_from_rgb`` with the shipped colour model), normalised to [0, 255].
Errors as Table I's (``shared/perception/lines.py``): position = the perpendicular distance of the
detected line's midpoint from the labelled crest line [px], orientation = the angle between them
modulo pi [rad]. Prints one row per method and frame, then per method the RMSE over the frames it
detected, its misses and whether it reports a contour on ``background.png``, and ends with one
line of JSON. ``--weights CKPT ...`` adds an NNaLF row per checkpoint (``nnalf:PATH``);
``--figure PNG`` draws each row's detections (red, the midpoint yellow) over the labelled crest
line (green), one row of the five frames per method.

Run: ``.venv/bin/python benchmarks/real_frames.py [--methods nnalf ealf eaef caef] [--weights CKPT ...]
[--figure PNG]``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from services.tools.perception_cli import extract_rgb_image, load_colour_model, read_rgb
from shared.perception.extractors import Extractor, make_extractor
from shared.perception.lines import ContourLine, orientation_error_rad, position_error_px
from shared.perception.nnalf import resolve_weights
from shared.tactile_model import TactileModel

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "tests" / "data" / "gelsight-mini-real"
METHODS = ("nnalf", "ealf", "eaef", "caef")
#: The paper's Table I (NNaLF): the target on the real frames.
TARGET = {"position_rmse_px": 10.4, "orientation_rmse_rad": 0.034}


def load_labels(data: Path = DATA) -> dict[str, ContourLine]:
    """The labelled crest line of each frame in ``data/labels.json`` (file name -> line)."""
    path = data / "labels.json"
    try:
        doc = json.loads(path.read_text())
        return {
            name: ContourLine(f["center_px"], f["angle_rad"], f["length_px"], f["endpoints_px"])
            for name, f in doc["frames"].items()
        }
    except (OSError, ValueError, KeyError, TypeError) as error:
        raise ValueError(f"{path}: not a readable labels file ({error})") from error


def _rmse(values: Sequence[float]) -> float | None:
    return math.sqrt(sum(v * v for v in values) / len(values)) if values else None


def evaluate(
    extractor: Extractor, labels: dict[str, ContourLine], data: Path = DATA
) -> tuple[dict[str, Any], dict[str, ContourLine | None]]:
    """One extractor on the labelled frames: per-frame errors, RMSE, misses, background check;
    and the detected lines."""
    colour_model = load_colour_model()
    model = TactileModel()
    background = read_rgb(data / "background.png")
    frames: dict[str, Any] = {}
    lines: dict[str, ContourLine | None] = {}
    for name, truth in sorted(labels.items()):
        line, result = extract_rgb_image(read_rgb(data / name), extractor, colour_model, model, background)
        lines[name] = line
        if line is None:
            frames[name] = None
            continue
        frames[name] = {
            "position_px": position_error_px(line, truth),
            "orientation_rad": orientation_error_rad(line, truth),
            "angle_rad": result["angle_rad"],
            "center_px": result["center_px"],
        }
    empty, _ = extract_rgb_image(background, extractor, colour_model, model, background)
    found = [f for f in frames.values() if f is not None]
    return {
        "frames": frames,
        "position_rmse_px": _rmse([f["position_px"] for f in found]),
        "orientation_rmse_rad": _rmse([f["orientation_rad"] for f in found]),
        "missed": sum(f is None for f in frames.values()),
        "contact_on_background": empty is not None,
    }, lines


def _draw_line(img: np.ndarray, line: ContourLine, colour: tuple[int, int, int], half: float) -> None:
    if line.endpoints_px is not None:
        a, b = line.endpoints_px
    else:
        a, b = line.center_px - half * line.direction, line.center_px + half * line.direction
    pts = [tuple(round(float(c) * 4) for c in p) for p in (a, b)]
    cv2.line(img, pts[0], pts[1], colour, 1, cv2.LINE_AA, shift=2)


Rows = list[tuple[str, dict[str, ContourLine | None]]]


def draw_figure(path: Path, labels: dict[str, ContourLine], rows: Rows, data: Path) -> None:
    """The frames with the labelled line (green) and each row's detection (red), one row a method."""
    grid = []
    for name, lines in rows:
        tiles = []
        for frame, truth in sorted(labels.items()):
            img = cv2.imread(str(data / frame))
            _draw_line(img, truth, (0, 255, 0), 0.0)
            line = lines.get(frame)
            if line is not None:
                _draw_line(img, line, (0, 0, 255), 0.5 * max(truth.length_px, 40.0))
                cv2.circle(img, tuple(round(float(c)) for c in line.center_px), 3, (0, 255, 255), -1)
            label = f"{name} {frame[:7]}"
            cv2.putText(img, label, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1)
            tiles.append(img)
        grid.append(np.hstack(tiles))
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), np.vstack(grid))


def _fmt(value: float | None, digits: int) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    parser.add_argument(
        "--weights",
        nargs="+",
        default=[],
        help="NNaLF checkpoints to add as rows (a shipped one's name or a file)",
    )
    parser.add_argument("--data", type=Path, default=DATA, help="frames, background.png and labels.json")
    parser.add_argument(
        "--int8", action="store_true", help="add a row of NNaLF's int8 network (ONNX Runtime), 'nnalf-int8'"
    )
    parser.add_argument("--threads", type=int, default=1, help="torch threads for NNaLF (default 1)")
    parser.add_argument("--figure", type=Path, default=None, help="write the overlays to this PNG")
    args = parser.parse_args(argv)
    if args.threads < 1:
        print("real_frames: --threads must be >= 1", file=sys.stderr)
        return 2
    try:
        labels = load_labels(args.data)
        for name in (*labels, "background.png"):
            read_rgb(args.data / name)
        for w in args.weights:
            if not resolve_weights(w).is_file():
                raise ValueError(f"no checkpoint at {w}")
    except ValueError as error:
        print(f"real_frames: {error}", file=sys.stderr)
        return 2
    rows: list[tuple[str, Extractor]] = []
    for method in args.methods:
        options: dict[str, Any] = {"threads": args.threads} if method == "nnalf" else {}
        rows.append((method, make_extractor(method, **options)))
    if args.int8:
        int8 = make_extractor("nnalf", backend="onnxruntime", precision="int8", threads=args.threads)
        rows.append(("nnalf-int8", int8))
    for w in args.weights:
        rows.append((f"nnalf:{w}", make_extractor("nnalf", weights=w, threads=args.threads)))
    results: dict[str, Any] = {}
    drawn: Rows = []
    print("method | frame | position [px] | orientation [rad]")
    for name, extractor in rows:
        res, lines = evaluate(extractor, labels, args.data)
        results[name] = res
        drawn.append((name if name in (*METHODS, "nnalf-int8") else f"nnalf:{Path(name[6:]).stem}", lines))
        for frame, f in res["frames"].items():
            if f is None:
                print(f"{name} | {frame} | missed | missed")
            else:
                print(f"{name} | {frame} | {f['position_px']:.2f} | {f['orientation_rad']:.4f}")
        print(
            f"{name} | RMSE | {_fmt(res['position_rmse_px'], 2)} | {_fmt(res['orientation_rmse_rad'], 4)}"
            f" | missed {res['missed']} | contact on background: {res['contact_on_background']}"
        )
    if args.figure is not None:
        draw_figure(args.figure, labels, drawn, args.data)
    print(json.dumps({"frames": len(labels), "target": TARGET, "methods": results}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
