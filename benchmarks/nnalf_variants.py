"""Accuracy of NNaLF checkpoints (and inference choices) on a labelled dataset, as Table I.

For each checkpoint, each inference choice (traced fp32, eager bf16, either memory layout) and
each pixel weighting of the line fit (``per_length``, ``probability``), runs the extractor frame
by frame on a `vbt dataset make` folder (RGB in, line out, as ``vbt eval-extractors`` does) and
prints one JSON line: the mean IoU of the segmentation (at the network's size) and Table I's
numbers (position and orientation RMSE and STD over the detected frames, discrepancy rate with a
missed frame counting 100 %, missed and false detections), overall and on the multi-contact
frames. Run: ``.venv/bin/python benchmarks/nnalf_variants.py --data DIR [--modes trace-fp32 ...] -- CKPT ...``
(the ``--`` ends the list of modes). ``--mask-fit-sizes W H ...`` adds, per size, the same
numbers of the line fitted to the ground-truth masks area-resized to it.
"""

from __future__ import annotations

import argparse
import json

import cv2
import numpy as np
import torch

from services.tools.dataset_io import image_path
from services.tools.train_segmenter import line_metrics, load_split, mean_iou
from shared.perception.nnalf import line_from_probability, load_segmenter, parameter_count
from shared.perception.nnalf_extractor import NnalfExtractor, Segmenter


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoints", nargs="*")
    parser.add_argument("--data", required=True)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument(
        "--modes",
        nargs="+",
        default=["trace-fp32", "eager-bf16"],
        help="MODE-PRECISION[-LAYOUT]: trace-fp32, eager-fp32, eager-bf16, trace-fp32-contiguous ...",
    )
    parser.add_argument(
        "--weightings", nargs="+", default=["per_length"], choices=["per_length", "probability"]
    )
    parser.add_argument("--limit", type=int, default=None)
    parser.add_argument(
        "--mask-fit-sizes",
        nargs="+",
        type=int,
        default=[],
        metavar="W H",
        help="also fit the line to the ground-truth masks area-resized to each W H (the floor the "
        "input size puts under the line fit)",
    )
    args = parser.parse_args()
    if not args.checkpoints and not args.mask_fit_sizes:
        parser.error("give checkpoints, --mask-fit-sizes, or both")
    if len(args.mask_fit_sizes) % 2:
        parser.error("--mask-fit-sizes takes pairs W H")
    torch.set_num_threads(args.threads)
    cv2.setNumThreads(1)
    for ckpt in args.checkpoints:
        model = load_segmenter(ckpt)
        data = load_split(args.data, model.config.input_size, args.limit, progress=False)
        # Full-size frames as the extractor gets them.
        rgbs = [
            cv2.cvtColor(cv2.imread(str(image_path(data.root, sid))), cv2.COLOR_BGR2RGB) for sid in data.ids
        ]
        for choice in args.modes:
            mode, precision, *rest = choice.split("-")
            layout = rest[0] if rest else "channels_last"
            seg = Segmenter(load_segmenter(ckpt), mode, precision, layout)  # type: ignore[arg-type]
            ex = NnalfExtractor(seg)
            probs = [ex.segment(rgb) for rgb in rgbs]
            for weighting in args.weightings:
                lines = [
                    line_from_probability(p, data.image_size, ex.threshold, ex.min_area_px, weighting)
                    for p in probs
                ]
                row = {
                    "checkpoint": str(ckpt),
                    "input_size": list(model.config.input_size),
                    "width": model.config.width,
                    "parameters": parameter_count(model),
                    "mode": choice,
                    "weighting": weighting,
                    "dataset": str(args.data),
                    "iou": mean_iou(np.stack(probs), data),
                    "all": line_metrics(lines, data),
                    "multi_contact": line_metrics(lines, data, data.multi_contact),
                }
                print(json.dumps(row), flush=True)
    sizes = list(zip(args.mask_fit_sizes[0::2], args.mask_fit_sizes[1::2], strict=True))
    for size in sizes:
        data = load_split(args.data, size, args.limit, progress=False)
        lines = [line_from_probability(m / 255.0, data.image_size) for m in data.masks]
        row = {
            "ground_truth_masks_at": list(size),
            "dataset": str(args.data),
            "all": line_metrics(lines, data),
            "multi_contact": line_metrics(lines, data, data.multi_contact),
        }
        print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
