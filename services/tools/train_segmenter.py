"""`vbt train-segmenter`: train NNaLF's UNet++ segmenter (shared/perception/nnalf.py) on datasets
written by `vbt dataset make` (layout in services/tools/dataset_io.py).

    vbt train-segmenter --data DIR --val DIR --out CKPT_DIR [--epochs E] [--batch B] [--lr LR]
        [--resume] [--device cpu|cuda] [--input-size W H] [--width M] ...

Data: every image is resized once to the network's input size (``cv2.INTER_AREA``, as at
inference) and held in memory with its target mask, area-resized to a soft mask (the share of
each input pixel inside it). ``--target crest`` (the default): a band of ``--band-px`` (5) sensor
pixels either side of the target's labelled crest pixels (:func:`crest_band`), so that
the fitted line follows the crest (the label) rather than the footprint's axis, which an
asymmetric edge (a tilted cube: one face wide, the other steep) pulls aside and turns.
``--target footprint``: the whole contact footprint (the first shipped network's). Augmentation, on
the fly per batch: horizontal and vertical flips (image and mask together), per-channel gain,
gamma and offset (colour jitter; gamma scales the shading's log contrast), a smooth
multiplicative illumination field, Gaussian blur and camera noise.

Loss: binary cross-entropy on the logits plus the soft Dice loss of the probabilities (over the
batch), summed over the deep-supervision outputs when the model has them. AdamW, a linear
warm-up over the first ``WARMUP_SHARE`` of the steps and a cosine decay to 1 % of ``--lr``; the
rate is a function of the step, so a resumed run continues the same schedule.

Each epoch: validation on ``--val`` (no augmentation): the mean IoU over the frames with a target
(probability > 0.5 against mask > 0.5, at the input size) and Table I's numbers of the fitted lines
(``line_from_probability``, the shipped extractor's fit): position and orientation RMSE over the
detected frames, the discrepancy rate (a missed frame counts 100 %), missed and false detections,
overall and on the multi-contact frames. The best epoch is the one with the lowest
:func:`selection_score`. Files in ``--out``:

- ``last.pt``: the training state after each epoch (model, optimiser, epoch, best score, history,
  random states), what ``--resume`` continues from;
- ``nnalf.pt``: the best epoch's inference checkpoint (``save_segmenter``: fp16, with its
  validation numbers), the file to ship as ``shared/perception/weights/nnalf.pt``;
- ``history.json``: the per-epoch training loss, validation numbers and time.

torch (and ``shared.perception.nnalf``) is imported inside the functions that use it, so that
registering the command (:func:`register`, :func:`add_arguments`) does not add torch's import
time (over a second) to every `vbt` start.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from tqdm import tqdm

from services.commands import add_command
from services.tools.dataset_io import DatasetReader, ground_truth_line, image_path, label_path
from shared.perception.lines import ContourLine, score_frame, table_one
from shared.perception.nnalf import (
    NnalfConfig,
    UNetPlusPlus,
    line_from_probability,
    parameter_count,
    resize_mask,
    resize_rgb,
    save_segmenter,
)

STATE_FILE = "last.pt"
BEST_FILE = "nnalf.pt"
HISTORY_FILE = "history.json"
STATE_FORMAT = "vbt-nnalf-training-state"
WARMUP_SHARE = 0.05
MIN_LR_SHARE = 0.01
# Table I's NNaLF numbers (position RMSE [px], orientation RMSE [rad], discrepancy [%]): the
# scales that make the three validation errors comparable in the selection score.
PAPER_SCALES = (10.4, 0.034, 9.15)


# --- data ----------------------------------------------------------------------------------------


@dataclass
class SplitArrays:
    """A dataset folder resized to the network's input, in memory."""

    root: Path
    ids: list[str]
    images: np.ndarray  # (N, h, w, 3) uint8 RGB
    masks: np.ndarray  # (N, h, w) uint8: the soft target mask times 255
    lines: list[ContourLine | None]  # ground-truth lines (sensor pixels, with extent), None without a contour
    multi_contact: np.ndarray  # (N,) bool
    image_size: tuple[int, int]  # (width, height) of the sensor images

    def __len__(self) -> int:
        return len(self.ids)


TARGETS = ("crest", "footprint")
GAP_PX = 30  # [px] crest pixels at most this far apart (in order along the crest) are joined


def crest_band(shape: tuple[int, int], contour_px: np.ndarray, band_px: float) -> np.ndarray:
    """The pixels of an (H, W) image within ``band_px`` of the crest pixels ``contour_px`` (K x 2,
    [u, v], in order along the crest: the dataset's, all in contact), uint8 0/1.

    Not cut to the contact footprint: on a strongly asymmetric ridge the steep side's footprint
    is narrower than the band, and cutting it there would move the band's axis off the crest
    (by about 2 px; the band's own line fit is within 1 px of the label without the cut).
    """
    h, w = shape
    band = np.zeros((h, w), np.uint8)
    uv = np.rint(np.asarray(contour_px, dtype=float).reshape(-1, 2)).astype(int)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    uv = uv[inside]
    if len(uv) == 0:
        return band
    band[uv[:, 1], uv[:, 0]] = 1
    # Join neighbours along the crest up to GAP_PX apart: crest pixels judged just outside the
    # footprint (a crest on its edge: a very asymmetric ridge) must not split the band.
    for a, b in itertools.pairwise(uv):
        if 1 < abs(a - b).max() <= GAP_PX:
            cv2.line(band, (int(a[0]), int(a[1])), (int(b[0]), int(b[1])), 1)
    r = max(math.floor(band_px), 0)
    disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    return cv2.dilate(band, disc)


def load_split(
    root: str | Path,
    input_size: tuple[int, int],
    limit: int | None = None,
    progress: bool = True,
    target: str = "footprint",
    band_px: float = 5.0,
) -> SplitArrays:
    """Read a `vbt dataset make` folder (images, masks, lines) at the network's input size; the
    masks are the target's contact footprint or (``target="crest"``) the :func:`crest_band` of its
    crest."""

    if target not in TARGETS:
        raise ValueError(f"target must be one of {TARGETS}, got {target!r}")
    if not (math.isfinite(band_px) and band_px >= 1.0):
        raise ValueError(f"--band-px must be >= 1, got {band_px}")

    reader = DatasetReader(root)
    entries = reader.entries if limit is None else reader.entries[: max(int(limit), 0)]
    if not entries:
        raise ValueError(f"{root}: no samples to read")
    w, h = input_size
    images = np.empty((len(entries), h, w, 3), np.uint8)
    masks = np.empty((len(entries), h, w), np.uint8)
    lines: list[ContourLine | None] = []
    multi = np.zeros(len(entries), bool)
    image_size: tuple[int, int] | None = None
    for i, entry in enumerate(tqdm(entries, desc=f"reading {Path(root).name}", disable=not progress)):
        sid = entry["id"]
        bgr = cv2.imread(str(image_path(root, sid)), cv2.IMREAD_COLOR)
        if bgr is None:
            raise ValueError(f"{image_path(root, sid)}: missing or not an image")
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        size = (rgb.shape[1], rgb.shape[0])
        if image_size is None:
            image_size = size
        elif size != image_size:
            raise ValueError(f"{image_path(root, sid)}: size {size} differs from the others' {image_size}")
        try:
            with np.load(label_path(root, sid)) as data:  # only the keys used: the depth is not read
                mask = data["mask"]
                center = data["center_px"].astype(float)
                angle = float(data["angle_rad"])
                contour = data["contour_px"].reshape(-1, 2).astype(float)
                multi[i] = bool(data["multi_contact"])
        except (OSError, KeyError, EOFError) as error:
            raise ValueError(f"{label_path(root, sid)}: cannot read labels ({error})") from error
        if mask.shape != rgb.shape[:2]:
            raise ValueError(f"{label_path(root, sid)}: mask shape {mask.shape} differs from the image's")
        if target == "crest":
            mask = crest_band(mask.shape, contour, band_px)
        images[i] = resize_rgb(rgb, input_size)
        masks[i] = np.rint(resize_mask(mask, input_size) * 255.0).astype(np.uint8)
        lines.append(ground_truth_line(center, angle, contour))
    assert image_size is not None
    return SplitArrays(Path(root), [e["id"] for e in entries], images, masks, lines, multi, image_size)


# --- augmentation and loss -----------------------------------------------------------------------


def _gaussian_blur(x: torch.Tensor, sigma: float) -> torch.Tensor:
    import torch.nn.functional as F  # noqa: N812 (the usual name)

    radius = max(1, math.ceil(2.5 * sigma))
    t = torch.arange(-radius, radius + 1, dtype=x.dtype, device=x.device)
    k = torch.exp(-0.5 * (t / sigma) ** 2)
    k = k / k.sum()
    c = x.shape[1]
    x = F.conv2d(
        F.pad(x, (radius, radius, 0, 0), mode="replicate"), k.view(1, 1, 1, -1).repeat(c, 1, 1, 1), groups=c
    )
    return F.conv2d(
        F.pad(x, (0, 0, radius, radius), mode="replicate"), k.view(1, 1, -1, 1).repeat(c, 1, 1, 1), groups=c
    )


def augment(
    images: torch.Tensor, masks: torch.Tensor, gen: torch.Generator
) -> tuple[torch.Tensor, torch.Tensor]:
    """Random flips (image and mask), colour jitter, illumination, blur and noise of a batch.

    ``images`` (N, 3, h, w) float in 8-bit levels, ``masks`` (N, 1, h, w) in [0, 1]; ``gen`` a
    CPU generator (the draws are made on the CPU, so a seed gives the same batch on any device).
    """
    import torch.nn.functional as F  # noqa: N812

    n = images.shape[0]
    dev = images.device

    def rand(*shape: int) -> torch.Tensor:
        return torch.rand(*shape, generator=gen).to(dev)

    for dim, p in ((3, 0.5), (2, 0.5)):
        flip = (rand(n) < p).view(n, 1, 1, 1)
        images = torch.where(flip, images.flip(dim), images)
        masks = torch.where(flip, masks.flip(dim), masks)
    x = images.clamp(0.0, 255.0) / 255.0
    gamma = 0.75 + 0.6 * rand(n, 3, 1, 1)  # scales the shading's log contrast per channel
    x = x.clamp_min(1e-4) ** gamma
    gain = (0.8 + 0.4 * rand(n, 1, 1, 1)) * (0.85 + 0.3 * rand(n, 3, 1, 1))
    offset = (rand(n, 3, 1, 1) - 0.5) * (16.0 / 255.0)
    x = x * gain + offset
    # A smooth illumination field (a drifting light), on a 3 x 4 grid, +-6 %, on half the images.
    h, w = x.shape[-2:]
    field = F.interpolate((rand(n, 1, 3, 4) - 0.5) * 0.12, size=(h, w), mode="bicubic", align_corners=False)
    x = x * (1.0 + field * (rand(n, 1, 1, 1) < 0.5))
    # Optics blur on a third of the batch (one sigma a batch).
    blur_sigma = 0.3 + 0.9 * float(torch.rand(1, generator=gen))
    blurred = _gaussian_blur(x, blur_sigma)
    x = torch.where((rand(n, 1, 1, 1) < 0.33), blurred, x)
    noise_std = 3.0 / 255.0 * rand(n, 1, 1, 1)
    x = x + noise_std * torch.randn(x.shape, generator=gen).to(dev)
    out = (x * 255.0).clamp(0.0, 255.0)
    return out.contiguous(memory_format=torch.channels_last), masks


def segmentation_loss(
    outputs: torch.Tensor | Sequence[torch.Tensor], target: torch.Tensor, dice_weight: float = 1.0
) -> torch.Tensor:
    """BCE (logits) + soft Dice over the batch, averaged over the deep-supervision outputs."""
    import torch.nn.functional as F  # noqa: N812

    outs = [outputs] if isinstance(outputs, torch.Tensor) else list(outputs)
    total = torch.zeros((), device=target.device)
    for logits in outs:
        logits = logits.float()
        bce = F.binary_cross_entropy_with_logits(logits, target)
        p = torch.sigmoid(logits)
        dice = 1.0 - (2.0 * (p * target).sum() + 1.0) / (p.sum() + target.sum() + 1.0)
        total = total + bce + dice_weight * dice
    return total / len(outs)


def lr_at(step: int, total_steps: int, base_lr: float) -> float:
    """Linear warm-up, then cosine decay to ``MIN_LR_SHARE`` of ``base_lr``."""
    warm = max(1, round(WARMUP_SHARE * total_steps))
    if step < warm:
        return base_lr * (step + 1) / warm
    t = min(1.0, (step - warm) / max(1, total_steps - warm))
    return base_lr * (MIN_LR_SHARE + (1.0 - MIN_LR_SHARE) * 0.5 * (1.0 + math.cos(math.pi * t)))


def _batch(data: SplitArrays, idx: np.ndarray, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    images = torch.from_numpy(data.images[idx]).to(device).permute(0, 3, 1, 2).float()
    masks = torch.from_numpy(data.masks[idx]).to(device).unsqueeze(1).float() / 255.0
    return images.contiguous(memory_format=torch.channels_last), masks


# --- validation ----------------------------------------------------------------------------------


def predict(model: UNetPlusPlus, data: SplitArrays, device: torch.device, batch: int = 32) -> np.ndarray:
    """Probabilities (N, h, w) float32 of a split, in eval mode."""

    was_training = model.training
    model.eval()
    out = np.empty(data.masks.shape, np.float32)
    with torch.no_grad():
        for start in range(0, len(data), batch):
            idx = np.arange(start, min(start + batch, len(data)))
            images, _ = _batch(data, idx, device)
            logits = model(images)
            assert isinstance(logits, torch.Tensor)
            out[idx] = torch.sigmoid(logits.float())[:, 0].cpu().numpy()
    model.train(was_training)
    return out


def line_metrics(
    lines: Sequence[ContourLine | None],
    data: SplitArrays,
    subset: np.ndarray | None = None,
) -> dict[str, Any]:
    """Table I's numbers of detected lines against a split's labels (``table_one``, as
    `vbt eval-extractors`), over the frames of the boolean ``subset`` (default: all)."""
    chosen = range(len(data)) if subset is None else np.flatnonzero(subset)
    return table_one([score_frame(lines[i], data.lines[i]) for i in chosen])


def mean_iou(prob: np.ndarray, data: SplitArrays) -> float:
    """Mean IoU over the frames with a target (probability > 0.5 against mask > 0.5)."""
    ious = []
    for p, m in zip(prob, data.masks, strict=True):
        target = m > 127
        if not target.any():
            continue
        pred = p > 0.5
        ious.append(float(np.logical_and(pred, target).sum()) / float(np.logical_or(pred, target).sum()))
    return float(np.mean(ious)) if ious else float("nan")


def evaluate(
    model: UNetPlusPlus,
    data: SplitArrays,
    device: torch.device,
    threshold: float = 0.5,
    min_area_px: float = 150.0,
) -> dict[str, Any]:
    """Validation numbers of the model on a split: IoU, and Table I's numbers overall and multi-contact."""

    prob = predict(model, data, device)
    lines = [line_from_probability(p, data.image_size, threshold, min_area_px) for p in prob]
    return {
        "iou": mean_iou(prob, data),
        "all": line_metrics(lines, data),
        "multi_contact": line_metrics(lines, data, data.multi_contact),
    }


def selection_score(metrics: dict[str, Any]) -> float:
    """Lower is better: the sum of the three validation errors, each over Table I's NNaLF value."""
    m = metrics["all"]
    values = (m["position_rmse_px"], m["orientation_rmse_rad"], m["discrepancy_pct"])
    if any(v is None or not math.isfinite(v) for v in values):
        return math.inf
    return float(sum(v / s for v, s in zip(values, PAPER_SCALES, strict=True)))


# --- checkpoints ---------------------------------------------------------------------------------


def _atomic_save(obj: Any, path: Path) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(obj, tmp)
    tmp.replace(path)


def save_state(
    path: Path, model: UNetPlusPlus, optimizer: torch.optim.Optimizer, state: dict[str, Any]
) -> None:
    """The resumable training state (fp32 model, optimiser, epoch, best score, history, RNG)."""

    _atomic_save(
        {
            "format": STATE_FORMAT,
            "config": model.config.to_json(),
            "model": {k: v.detach().cpu() for k, v in model.state_dict().items()},
            "optimizer": optimizer.state_dict(),
            "torch_rng": torch.get_rng_state(),
            **state,
        },
        path,
    )


def load_state(path: Path) -> dict[str, Any]:
    """A training state written by :func:`save_state`; ValueError if there is none."""

    if not path.is_file():
        raise ValueError(f"--resume: no training state at {path}")
    data = torch.load(path, map_location="cpu", weights_only=False)  # our own file (optimiser state)
    if not isinstance(data, dict) or data.get("format") != STATE_FORMAT:
        raise ValueError(f"{path} is not a segmenter training state")
    return data


# --- training ------------------------------------------------------------------------------------


def _device(name: str | None) -> torch.device:
    if name in (None, "auto"):
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise ValueError("--device cuda: CUDA is not available")
    if name not in ("cpu", "cuda"):
        raise ValueError(f"--device must be cpu, cuda or auto, got {name!r}")
    return torch.device(name)


def _config_from_args(args: argparse.Namespace) -> NnalfConfig:
    """The architecture the options ask for; options left out (None) take NnalfConfig's defaults."""

    d = NnalfConfig()
    size = d.input_size if args.input_size is None else args.input_size
    channels = d.decoder_channels if args.decoder_channels is None else args.decoder_channels
    return NnalfConfig(
        input_size=(int(size[0]), int(size[1])),
        width=d.width if args.width is None else float(args.width),
        decoder_channels=tuple(int(c) for c in channels),  # type: ignore[arg-type]
        head_channels=d.head_channels if args.head_channels is None else int(args.head_channels),
        deep_supervision=bool(args.deep_supervision),
    )


def _fmt_metrics(m: dict[str, Any]) -> str:
    a = m["all"]

    def f(v: float | None, d: int) -> str:
        return "n/a" if v is None else f"{v:.{d}f}"

    return (
        f"IoU {m['iou']:.3f}, pos {f(a['position_rmse_px'], 2)} px, "
        f"ori {f(a['orientation_rmse_rad'], 4)} rad, "
        f"disc {f(a['discrepancy_pct'], 2)} %, missed {a['missed']}/{a['with_contour']}, "
        f"false {a['false_detections']}; multi pos {f(m['multi_contact']['position_rmse_px'], 2)} px, "
        f"disc {f(m['multi_contact']['discrepancy_pct'], 2)} %"
    )


def train(args: argparse.Namespace) -> dict[str, Any]:
    """Train (or resume) as the arguments say; returns the final history entry and best score."""

    device = _device(args.device)
    if device.type == "cpu" and args.threads is not None:
        torch.set_num_threads(int(args.threads))
    cv2.setNumThreads(1)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    state_path = out / STATE_FILE
    resumed: dict[str, Any] | None = load_state(state_path) if args.resume else None
    if resumed is not None:
        config = NnalfConfig.from_json(resumed["config"])
        asked = _config_from_args(args)
        if asked != config and not args.quiet:
            print(f"--resume: continuing with the saved architecture {config}", file=sys.stderr)
    else:
        config = _config_from_args(args)
    torch.manual_seed(int(args.seed))
    model = UNetPlusPlus(config).to(device).to(memory_format=torch.channels_last)  # type: ignore[call-overload]
    optimizer = torch.optim.AdamW(
        model.parameters(), lr=float(args.lr), weight_decay=float(args.weight_decay)
    )
    history: list[dict[str, Any]] = []
    best_score, best_epoch, start_epoch = math.inf, 0, 0
    if resumed is not None:
        model.load_state_dict(resumed["model"])
        optimizer.load_state_dict(resumed["optimizer"])
        torch.set_rng_state(resumed["torch_rng"])
        history = list(resumed.get("history", []))
        best_score = float(resumed.get("best_score", math.inf))
        best_epoch = int(resumed.get("best_epoch", 0))
        start_epoch = int(resumed["epoch"])
    progress = not args.quiet
    target, band_px = str(args.target), float(args.band_px)
    if resumed is not None and "target" in resumed:
        target, band_px = str(resumed["target"]), float(resumed["band_px"])
    train_data = load_split(args.data, config.input_size, args.limit, progress, target, band_px)
    val_data = load_split(args.val, config.input_size, args.val_limit, progress, target, band_px)
    if not args.quiet:
        print(
            f"NNaLF UNet++/ResNet18 width {config.width}, input {config.input_size}, "
            f"{parameter_count(model) / 1e6:.2f} M parameters; {len(train_data)} train / {len(val_data)} val "
            f"images; target {target}"
            + (f" (band {band_px:g} px)" if target == "crest" else "")
            + f"; {device}, epochs {start_epoch + 1}..{args.epochs}",
            file=sys.stderr,
        )
    batch = int(args.batch)
    if batch < 1 or int(args.epochs) < 1:
        raise ValueError("--batch and --epochs must be >= 1")
    steps_per_epoch = max(1, len(train_data) // batch)
    total_steps = steps_per_epoch * int(args.epochs)
    autocast = torch.autocast(device.type, dtype=torch.bfloat16, enabled=bool(args.bf16))
    t_start = time.perf_counter()
    last: dict[str, Any] = {}
    for epoch in range(start_epoch, int(args.epochs)):
        t0 = time.perf_counter()
        model.train()
        order = np.random.default_rng([int(args.seed), epoch]).permutation(len(train_data))
        gen = torch.Generator().manual_seed(int(args.seed) * 100003 + epoch)
        losses = []
        bar = tqdm(range(steps_per_epoch), desc=f"epoch {epoch + 1}/{args.epochs}", disable=not progress)
        for step in bar:
            lr = lr_at(epoch * steps_per_epoch + step, total_steps, float(args.lr))
            for group in optimizer.param_groups:
                group["lr"] = lr
            idx = np.sort(order[step * batch : (step + 1) * batch])
            images, masks = _batch(train_data, idx, device)
            images, masks = augment(images, masks, gen)
            with autocast:
                outputs = model(images)
            loss = segmentation_loss(outputs, masks)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            losses.append(float(loss.detach()))
            bar.set_postfix(loss=f"{np.mean(losses[-20:]):.4f}", lr=f"{lr:.2e}", refresh=False)
        bar.close()
        metrics = evaluate(model, val_data, device)
        score = selection_score(metrics)
        improved = best_epoch == 0 or score < best_score  # the first epoch always gives a model
        if improved:
            best_score, best_epoch = score, epoch + 1
            save_segmenter(
                out / BEST_FILE,
                model,
                {
                    "epoch": epoch + 1,
                    "score": score,
                    "val": metrics,
                    "val_dir": str(args.val),
                    "target": target,
                    "band_px": band_px,
                },
            )
        last = {
            "epoch": epoch + 1,
            "train_loss": float(np.mean(losses)),
            "lr_end": lr_at((epoch + 1) * steps_per_epoch - 1, total_steps, float(args.lr)),
            "val": metrics,
            "score": score if math.isfinite(score) else None,  # JSON has no infinity
            "epoch_s": time.perf_counter() - t0,
        }
        history.append(last)
        save_state(
            state_path,
            model,
            optimizer,
            {
                "epoch": epoch + 1,
                "best_score": best_score,
                "best_epoch": best_epoch,
                "history": history,
                "target": target,
                "band_px": band_px,
            },
        )
        (out / HISTORY_FILE).write_text(json.dumps(history, indent=1) + "\n")
        if not args.quiet:
            print(
                f"epoch {epoch + 1}: loss {last['train_loss']:.4f}, {_fmt_metrics(metrics)}, "
                f"score {score:.3f}{' (best)' if improved else ''}, {last['epoch_s']:.0f} s",
                file=sys.stderr,
            )
        if args.max_minutes is not None and (time.perf_counter() - t_start) / 60.0 > float(args.max_minutes):
            if not args.quiet:
                print(
                    f"stopping after epoch {epoch + 1}: --max-minutes {args.max_minutes} reached",
                    file=sys.stderr,
                )
            break
    return {"last": last, "best_score": best_score, "best_epoch": best_epoch, "history": history}


# --- the command ---------------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of `vbt train-segmenter` (no torch import: registering the command stays cheap)."""
    parser.add_argument("--data", required=True, help="training set (a `vbt dataset make` folder)")
    parser.add_argument("--val", required=True, help="validation set (another seed's folder)")
    parser.add_argument("--out", required=True, help="checkpoint folder (last.pt, nnalf.pt, history.json)")
    parser.add_argument(
        "--epochs", type=int, default=24, help="total epochs (a resumed run counts the done ones)"
    )
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--lr", type=float, default=2e-3, help="peak learning rate (AdamW)")
    parser.add_argument("--weight-decay", type=float, default=1e-4)
    parser.add_argument("--resume", action="store_true", help="continue from OUT/last.pt")
    parser.add_argument(
        "--device", choices=("auto", "cpu", "cuda"), default="auto", help="default: cuda if available"
    )
    # Architecture options default to None = NnalfConfig's defaults (the shipped architecture).
    parser.add_argument(
        "--input-size", type=int, nargs=2, metavar=("W", "H"), default=None, help="network input (128 96)"
    )
    parser.add_argument("--width", type=float, default=None, help="encoder channel multiplier (0.5)")
    parser.add_argument(
        "--decoder-channels",
        type=int,
        nargs=4,
        metavar="C",
        default=None,
        help="UNet++ node channels, levels 1/2 .. 1/16 (16 32 64 128)",
    )
    parser.add_argument("--head-channels", type=int, default=None, help="full-size block's channels (16)")
    parser.add_argument("--deep-supervision", action="store_true", help="add X^{0,1..3}'s heads to the loss")
    parser.add_argument("--bf16", action="store_true", help="bfloat16 autocast for the forward pass")
    parser.add_argument(
        "--target",
        choices=TARGETS,
        default="crest",
        help="what the network marks: a band around the target's crest (default) or its whole footprint",
    )
    parser.add_argument(
        "--band-px", type=float, default=5.0, help="the crest band's half-width [sensor px] (default 5)"
    )
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--limit", type=int, default=None, help="use the first N training images")
    parser.add_argument("--val-limit", type=int, default=None, help="use the first N validation images")
    parser.add_argument(
        "--max-minutes", type=float, default=None, help="stop after the epoch that passes this"
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bars or epoch lines")


def run(args: argparse.Namespace) -> int:
    """`vbt train-segmenter`: 0 on success, 2 on bad input."""
    try:
        result = train(args)
    except ValueError as error:
        print(f"vbt train-segmenter: {error}", file=sys.stderr)
        return 2
    best = Path(args.out) / BEST_FILE
    print(
        json.dumps(
            {
                "best_epoch": result["best_epoch"],
                "best_score": result["best_score"] if math.isfinite(result["best_score"]) else None,
                "checkpoint": str(best),
                "epochs_done": len(result["history"]),
            }
        )
    )
    return 0


def add_commands(sub: argparse._SubParsersAction) -> None:
    """Add `train-segmenter` to the `vbt` subcommands (``args.func(args)`` runs it)."""
    parser = add_command(sub, "train-segmenter")
    add_arguments(parser)
    parser.set_defaults(func=run)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="vbt train-segmenter", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
