"""NNaLF's time per frame, from the RGB image (240 x 320 x 3 uint8) to the line and the features.

For each checkpoint given (default: the shipped one) and each inference choice (eager or traced
and frozen; fp32 or bf16 autocast; channels_last (NHWC) or contiguous (NCHW) memory) prints one
JSON line with the median and the 90th percentile [ms] of: the network alone (``probabilities``:
resize, normalisation, UNet++, sigmoid), the whole extractor (``extract_rgb``: plus the line fit)
and the features (``features``: plus ``line_to_features``). Frames: rendered straight ridges of
the test-style renderer. Run: ``.venv/bin/python benchmarks/nnalf_speed.py [--threads 2] [CKPT
...]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import torch

from shared.perception.nnalf import DEFAULT_WEIGHTS, UNetPlusPlus, load_segmenter, parameter_count
from shared.perception.nnalf_extractor import NnalfExtractor, Segmenter
from shared.perception.render import RidgeProfile, TactileRenderer, ridge_depth_map
from shared.tactile_model import SensorIntrinsics, TactileModel


def _frames(n: int) -> list[tuple[np.ndarray, np.ndarray]]:
    k = SensorIntrinsics()
    rng = np.random.default_rng(0)
    renderer = TactileRenderer(k, rng=rng)
    out = []
    for _ in range(n):
        y0, y1 = rng.uniform(-0.002, 0.002, 2)
        crest = np.array([[-0.012, y0, 0.0208], [0.012, y1, 0.0208]])
        dm = ridge_depth_map([crest], RidgeProfile(0.0025, 0.004), k, plane_depth=0.0245)
        f = renderer.render(dm, target_contour_C=crest)
        out.append((f.rgb, f.depth))
    return out


def _times_ms(fn: Callable[[np.ndarray, np.ndarray], object], frames: list, repeats: int) -> list[float]:
    for rgb, depth in frames[:3]:
        fn(rgb, depth)
    ts = []
    for r in range(repeats):
        rgb, depth = frames[r % len(frames)]
        t0 = time.perf_counter()
        fn(rgb, depth)
        ts.append((time.perf_counter() - t0) * 1e3)
    return ts


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoints", nargs="*", default=[str(DEFAULT_WEIGHTS)])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=100)
    parser.add_argument(
        "--input-size",
        nargs=2,
        type=int,
        metavar=("W", "H"),
        help="run each checkpoint's weights at another input size (timing an untrained size: the "
        "network alone is meaningful, its line fit of an untrained segmentation is not)",
    )
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    cv2.setNumThreads(1)
    frames = _frames(8)
    model_k = TactileModel()

    def load(ckpt: str) -> UNetPlusPlus:
        model = load_segmenter(ckpt)
        if args.input_size is None:
            return model
        config = dataclasses.replace(model.config, input_size=tuple(args.input_size))
        resized = UNetPlusPlus(config)  # the same weights: the input size changes no parameter
        resized.load_state_dict(model.state_dict())
        return resized.eval()

    for ckpt in args.checkpoints:
        model = load(ckpt)
        choices = [
            *(("eager", "fp32", "channels_last"), ("eager", "bf16", "channels_last")),
            *(("trace", "fp32", "channels_last"), ("eager", "fp32", "contiguous")),
            ("trace", "fp32", "contiguous"),
        ]
        for mode, precision, layout in choices:
            seg = Segmenter(load(ckpt), mode, precision, layout)  # type: ignore[arg-type]
            ex = NnalfExtractor(seg)
            row: dict[str, object] = {
                "checkpoint": Path(ckpt).name,
                "input_size": list(model.config.input_size),
                "width": model.config.width,
                "parameters": parameter_count(model),
                "mode": mode,
                "precision": precision,
                "layout": layout,
                "threads": args.threads,
            }
            for name, fn in (
                ("network", lambda rgb, depth, ex=ex: ex.segment(rgb)),
                ("extract_rgb", lambda rgb, depth, ex=ex: ex.extract_rgb(rgb)),
                ("features", lambda rgb, depth, ex=ex: ex.features(rgb, depth, model_k)),
            ):
                ts = _times_ms(fn, frames, args.repeats)
                row[f"{name}_median_ms"] = round(float(np.median(ts)), 2)
                row[f"{name}_p90_ms"] = round(float(np.percentile(ts, 90)), 2)
            print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
