"""Speed of the contour extractors (Table I's time column) and of the labelled frame renderer.

``render_fps``: the renderer on one core, as the simulator calls it each frame: a straight edge
pressed at a random pose (``ridge_depth_map``, the object's depth along each pixel's ray) turned
into the gel's deformation, shading, blur and noise (``TactileRenderer.render``), 1 / the median
time of a frame over ``--render-frames`` poses. Then it makes ``--frames`` labelled frames of the
training distribution (``make_sample``: the scene with distractors, the frame and the labels,
which render the target alone again; ``labelled_sample_fps`` is their rate) and times each
extractor on them, from its input image to the features (the line, then s1, s2 and xi by
``line_to_features`` with the depth label), ``--repeats`` calls cycling over the frames after a
warm-up: the classical methods on the normalised depth label (``normalise_depth``, not timed),
NNaLF on the RGB image with 2 torch threads (the 2-core budget). Prints one JSON line::

    {"nnalf_ms": {"median", "p99"} | null, "ealf_ms": ..., "eaef_ms": ..., "caef_ms": ...,
     "render_fps": ..., "labelled_sample_fps": ..., "frames": ..., "repeats": ..., "threads": {...}}

``nnalf_ms`` is null when ``make_extractor("nnalf")`` fails (the reason goes to stderr). Run:
``nice .venv/bin/python benchmarks/perception_speed.py [--frames 40] [--repeats 200]``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import cv2
import numpy as np
import torch

from shared.perception.dataset import make_sample
from shared.perception.extractors import Extractor, make_extractor, normalise_depth
from shared.perception.lines import line_to_features
from shared.perception.render import RidgeProfile, TactileRenderer, ridge_depth_map
from shared.tactile_model import SensorIntrinsics, TactileModel

METHODS = ("nnalf", "ealf", "eaef", "caef")
SEED = 20240  # a seed of its own, so the frames are not those of a dataset made with the defaults


def render_fps(n: int) -> float:
    """Frames per second of pose -> depth map -> rendered frame on one core (median frame)."""
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    k = SensorIntrinsics()
    rng = np.random.default_rng(SEED)
    renderer = TactileRenderer(k, rng=rng)
    times = []
    for i in range(n + 3):
        angle = rng.uniform(-np.pi / 2, np.pi / 2)  # the edge's direction and offset in the image
        offset = rng.uniform(-0.002, 0.002)
        d = 0.012 * np.array([np.cos(angle), np.sin(angle)])
        c = offset * np.array([-np.sin(angle), np.cos(angle)])
        crest_z = k.z_rest - rng.uniform(0.0002, 0.0012)  # the press [m]
        crest = np.array([[*(c - d), crest_z], [*(c + d), crest_z + rng.uniform(-3e-4, 3e-4)]])
        profile = RidgeProfile(height=rng.uniform(0.002, 0.004), width=rng.uniform(0.003, 0.006))
        t0 = time.perf_counter()
        base = float(crest[:, 2].max()) + profile.height  # the ridge stands on a plane
        depth_map = ridge_depth_map([crest], profile, k, plane_depth=base)
        renderer.render(depth_map, target_contour_C=crest)
        if i >= 3:  # after a warm-up
            times.append(time.perf_counter() - t0)
    cv2.setNumThreads(threads)
    return 1.0 / float(np.median(times))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--repeats", type=int, default=200)
    parser.add_argument("--render-frames", type=int, default=100)
    args = parser.parse_args()
    torch.set_num_threads(1)
    fps = render_fps(args.render_frames)
    torch.set_num_threads(2)
    model = TactileModel()
    t0 = time.perf_counter()
    samples = [make_sample(SEED, i, "train", model) for i in range(args.frames)]
    sample_fps = args.frames / (time.perf_counter() - t0)
    depth_u8 = [normalise_depth(s.depth) for s in samples]
    rgb = [s.rgb for s in samples]
    report: dict[str, object] = {}
    for name in METHODS:
        try:
            extractor = make_extractor(name)
        except Exception as error:  # unregistered or its weights missing: reported, not fatal
            print(f"perception_speed: {name} not available: {error}", file=sys.stderr)
            report[f"{name}_ms"] = None
            continue
        images = rgb if getattr(extractor, "input_kind", "depth") == "rgb" else depth_u8

        def to_features(i: int, extractor: Extractor = extractor, images: list = images) -> object:
            line = extractor.extract(images[i])
            return None if line is None else line_to_features(line, samples[i].depth, model)

        for i in range(min(10, len(images))):  # warm-up (a traced network compiles on first use)
            to_features(i)
        times = []
        for r in range(args.repeats):
            t1 = time.perf_counter()
            to_features(r % len(images))
            times.append((time.perf_counter() - t1) * 1e3)
        report[f"{name}_ms"] = {
            "median": round(float(np.median(times)), 3),
            "p99": round(float(np.percentile(times, 99)), 3),
        }
    report["render_fps"] = round(fps, 1)
    report["labelled_sample_fps"] = round(sample_fps, 1)
    report["frames"] = args.frames
    report["repeats"] = args.repeats
    report["threads"] = {"torch": torch.get_num_threads(), "cv2": cv2.getNumThreads()}
    print(json.dumps(report))


if __name__ == "__main__":
    main()
