"""Speed of NNaLF's inference backends against the torch fp32 reference, of the classical
extractors, and of the simulated camera, on one CPU thread.

NNaLF: each backend (torch traced fp32, the reference; ONNX Runtime fp32; ONNX Runtime int8; and
those of any ``--weights`` checkpoint, e.g. a smaller network) times the whole frame, from the
320 x 240 RGB frame to s1, s2, xi (resize, network, line fit, ``line_to_features`` with the depth
label), and the network alone (``probabilities``). The backends take turns a pass over the frames
at a time (as a segmenter service runs one network; turns frame by frame would have each evict the
others' weights from the cache), so a busy machine slows them alike: ``ratio`` is each median over
the torch fp32 one of the same run.
The classical extractors run on the normalised depth label. ``render_fps``: a straight edge at a
random pose, its depth map and the rendered frame (``ridge_depth_map`` + ``TactileRenderer.render``),
1 / the median frame. Frames: ``--frames`` labelled frames of the training distribution
(``make_sample``), cycled ``--repeats`` times after a warm-up. Prints one JSON line (with
``machine``: CPU, cores, load, versions); ``--write`` also writes the table into
docs/perception.md (its "perception-speed" section). Run:
``nice .venv/bin/python benchmarks/perception_speed.py [--frames 40] [--repeats 400] [--write]``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from services.tools.provenance import machine_info, write_section
from shared.perception.dataset import make_sample
from shared.perception.extractors import make_extractor, normalise_depth
from shared.perception.lines import line_to_features
from shared.perception.nnalf import DEFAULT_WEIGHTS, resolve_weights
from shared.perception.nnalf_extractor import NnalfExtractor, make_nnalf_extractor
from shared.perception.render import RidgeProfile, TactileRenderer, ridge_depth_map
from shared.tactile_model import SensorIntrinsics, TactileModel

CLASSICAL = ("ealf", "eaef", "caef")
SEED = 20240  # a seed of its own, so the frames are not those of a dataset made with the defaults
DOC = Path(__file__).resolve().parents[1] / "docs" / "perception.md"


def render_fps(n: int) -> float:
    """Frames per second of pose -> depth map -> rendered frame on one core (median frame)."""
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
    return 1.0 / float(np.median(times))


def _stats(times_s: list[float], base_s: float | None = None) -> dict[str, float]:
    median = float(np.median(times_s))
    out = {"median_ms": round(1e3 * median, 3), "p99_ms": round(1e3 * float(np.percentile(times_s, 99)), 3)}
    if base_s is not None:
        out["ratio"] = round(median / base_s, 3)
    return out


def nnalf_backends(weights: list[Path]) -> dict[str, NnalfExtractor]:
    """The extractors to time, named: the shipped checkpoint's torch fp32 reference first."""
    out: dict[str, NnalfExtractor] = {}
    for ckpt in weights:
        tag = "" if ckpt == DEFAULT_WEIGHTS else f"{ckpt.stem}:"
        for name, options in (
            ("torch-fp32", {"backend": "torch"}),
            ("onnxruntime-fp32", {"backend": "onnxruntime"}),
            ("onnxruntime-int8", {"backend": "onnxruntime", "precision": "int8"}),
        ):
            try:
                out[tag + name] = make_nnalf_extractor(weights=ckpt, threads=1, **options)  # type: ignore[arg-type]
            except Exception as error:  # a backend that is not installed is reported, not fatal
                print(f"perception_speed: {tag}{name} not available: {error}", file=sys.stderr)
    return out


def time_nnalf(
    extractors: dict[str, NnalfExtractor], samples: list[Any], model: TactileModel, repeats: int
) -> dict[str, dict[str, Any]]:
    """Frame -> features and the network alone, the backends in turn on each pass over the frames."""
    frame_t: dict[str, list[float]] = {n: [] for n in extractors}
    net_t: dict[str, list[float]] = {n: [] for n in extractors}
    calls: dict[str, tuple[Callable[[int], object], Callable[[int], object]]] = {}
    for name, ex in extractors.items():

        def frame(i: int, ex: NnalfExtractor = ex) -> object:
            line = ex.extract_rgb(samples[i].rgb)
            return None if line is None else line_to_features(line, samples[i].depth, model)

        def net(i: int, ex: NnalfExtractor = ex) -> object:
            return ex.segment(samples[i].rgb)

        calls[name] = (frame, net)
        for i in range(min(10, len(samples))):  # warm-up (a traced network optimises on first use)
            frame(i)
    for start in range(0, repeats, len(samples)):
        for name, (frame, net) in calls.items():
            for r in range(start, min(start + len(samples), repeats)):
                i = r % len(samples)
                t0 = time.perf_counter()
                frame(i)
                t1 = time.perf_counter()
                net(i)
                t2 = time.perf_counter()
                frame_t[name].append(t1 - t0)
                net_t[name].append(t2 - t1)
    base = next(iter(extractors), None)
    report = {}
    for name in extractors:
        report[name] = {
            "frame": _stats(frame_t[name], float(np.median(frame_t[base])) if base else None),
            "network": _stats(net_t[name], float(np.median(net_t[base])) if base else None),
        }
    return report


def time_classical(samples: list[Any], model: TactileModel, repeats: int) -> dict[str, dict[str, float]]:
    depth_u8 = [normalise_depth(s.depth) for s in samples]
    report = {}
    for name in CLASSICAL:
        extractor = make_extractor(name)

        def to_features(i: int, extractor: Any = extractor) -> object:
            line = extractor.extract(depth_u8[i])
            return None if line is None else line_to_features(line, samples[i].depth, model)

        for i in range(min(10, len(samples))):
            to_features(i)
        times = []
        for r in range(repeats):
            t0 = time.perf_counter()
            to_features(r % len(samples))
            times.append(time.perf_counter() - t0)
        report[name] = _stats(times)
    return report


def markdown(report: dict[str, Any]) -> str:
    rows = [
        "| NNaLF backend | frame to features, median [ms] | ratio to torch fp32 | p99 [ms] "
        "| network alone, median [ms] | ratio |",
        "|---|---|---|---|---|---|",
    ]
    for name, r in report["nnalf"].items():
        f, n = r["frame"], r["network"]
        rows.append(
            f"| {name} | {f['median_ms']:.2f} | {f.get('ratio', 1.0):.2f} | {f['p99_ms']:.1f} "
            f"| {n['median_ms']:.2f} | {n.get('ratio', 1.0):.2f} |"
        )
    classical = ", ".join(f"{k} {v['median_ms']:.2f} ms" for k, v in report["classical"].items())
    rows += [
        "",
        f"Classical extractors (median, depth label to features): {classical}. Renderer: "
        f"{report['render_fps']:.0f} frames/s on one core (a straight edge at a random pose, its depth "
        f"map and the frame). {report['frames']} frames, {report['repeats']} calls each, one thread.",
    ]
    return "\n".join(rows)


def _command() -> str:
    """The command line that ran, as the docs' header names it."""
    return " ".join(["python", f"benchmarks/{Path(__file__).name}", *sys.argv[1:]])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--repeats", type=int, default=400)
    parser.add_argument("--render-frames", type=int, default=100)
    parser.add_argument(
        "--weights",
        nargs="*",
        default=[],
        help="more NNaLF checkpoints to time (a shipped one's name or a file)",
    )
    parser.add_argument("--write", action="store_true", help=f"write the table into {DOC}")
    args = parser.parse_args()
    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    fps = render_fps(args.render_frames)
    model = TactileModel()
    samples = [make_sample(SEED, i, "train", model) for i in range(args.frames)]
    extractors = nnalf_backends([DEFAULT_WEIGHTS, *(resolve_weights(w) for w in args.weights)])
    report: dict[str, Any] = {
        "nnalf": time_nnalf(extractors, samples, model, args.repeats),
        "classical": time_classical(samples, model, max(50, args.repeats // 4)),
        "render_fps": round(fps, 1),
        "frames": args.frames,
        "repeats": args.repeats,
        "threads": {"torch": torch.get_num_threads(), "cv2": cv2.getNumThreads(), "onnxruntime": 1},
        "machine": machine_info(),
    }
    print(json.dumps(report))
    if args.write:
        write_section(DOC, "perception-speed", markdown(report), _command())


if __name__ == "__main__":
    main()
