"""The perception commands of `vbt`: the labelled dataset, contour extraction, Table I.

- ``vbt dataset make --n N --seed S --split train|test --out DIR``: render a labelled dataset
  (``shared/perception/dataset.py``; layout in ``services/tools/dataset_io.py``) with one process per
  core; sample i is ``default_rng([S, i])``, so any worker count gives the same files.
- ``vbt dataset depth-model [--out NPZ]``: refit the shipped colour-to-gradient model (depth from
  RGB, ``shared/perception/depth_from_rgb.py``) on the renderer's ball presses.
- ``vbt extract --method M [--background PNG] [--overlay DIR] [--json] IMAGE...``: the contour in
  any 320 x 240 tactile PNG, real or simulated (below).
- ``vbt eval-extractors --dataset DIR --out DIR [--methods ...]``: Table I and Figure 7 (below).

Extraction from an RGB PNG. The classical methods take the depth image normalised to [0, 255]
(section IV.C), so the depth comes from the depth-from-RGB model (:data:`COLOUR_MODEL_PATH`,
fitted on the renderer's calibration presses of the measured Mini, refit with ``vbt dataset
depth-model``) against the sensor's no-contact image: ``--background`` if given, else the image's
own estimate (:func:`estimate_background`: a robust degree-4 polynomial fit of each channel, the
contact's pixels rejected as outliers: the background of a Mini is smooth, its vignetting a low
order surface). NNaLF (``make_extractor("nnalf")``, an extractor whose ``input_kind`` is "rgb")
takes the RGB image itself; the depth is still reconstructed for the tactile points' Z. The
tactile points and features come from ``line_to_features``, at a corner from its edges (unless
``--no-corners``): the segmenter service's code path (``shared/perception/frame_measure.py``), so
that a frame and its background give the same answer here and through the pipeline.
``measurement`` says whether the segmenter would publish a measurement in contact, ``reason`` why
not (``frame_measure.REASONS``), ``corner`` the corner in view. ``time_ms`` covers the whole chain
after reading the file (background estimate, depth, extraction, features).

Table I (``eval-extractors``). Classical methods get the ``depth`` label normalised
(``normalise_depth``), NNaLF the RGB image, as in the paper. Per frame with a target contour: the
position error (``position_error_px``: the detected midpoint's distance from the true line), the
orientation error (``orientation_error_rad``) and the pixel discrepancy (``line_discrepancy``: the
share of the true line's pixels more than 10 px from the detected line; ``crest_discrepancy``,
against the labelled crest pixels, goes to ``details.json`` and ``per_frame.csv`` only, its floor
being the true line's own on curved contours). **A missed detection** (no line on a frame with a
contour) counts as a discrepancy of 100 % in the discrepancy rate and is left out of the position
and orientation RMSE and STD, but counted (``missed`` in ``details.json`` and the Markdown table).
Frames without contact count only for the false detections and the time. RMSE = sqrt(mean(e^2)),
STD = the standard deviation of e (over the detected frames); ``time_ms`` is the mean time of the
extractor's call on its prepared input (every frame of the subset), its STD in ``details.json``.
Subsets: "all" and "multi_contact" (the frames whose ``multi_contact`` flag is set).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import multiprocessing as mp
import os
import sys
import time
from collections import Counter
from collections.abc import Sequence
from functools import lru_cache
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

import shared.perception
from services.commands import add_command
from services.tools.dataset_io import DatasetReader, sample_id, write_index, write_sample
from shared.perception.dataset import DOMAINS, SPLITS, make_sample
from shared.perception.depth_from_rgb import ColourGradientModel, fit_colour_to_gradient
from shared.perception.extractors import Extractor, make_extractor, normalise_depth
from shared.perception.frame_measure import REASONS, frame_depth, measure_frame
from shared.perception.lines import (
    ContourLine,
    crest_discrepancy,
    score_frame,
    table_one,
)
from shared.perception.render import TactileRenderer, calibration_presses
from shared.tactile_model import FEATURE_NAMES, SensorIntrinsics, TactileModel

METHODS = ("nnalf", "ealf", "eaef", "caef")
COLOUR_MODEL_PATH = Path(shared.perception.__file__).parent / "data" / "colour_to_gradient.npz"
WEIGHTS_HELP = "NNaLF's checkpoint: a shipped one by name (nnalf) or a file (default: nnalf)"
DEFAULT_TEST_SEED = 1  # `dataset make --split test` without --seed: another seed than train's 0
TABLE_KEYS = (
    "position_rmse_px",
    "position_std_px",
    "orientation_rmse_rad",
    "orientation_std_rad",
    "discrepancy_pct",
    "time_ms",
)


# --- depth from RGB -----------------------------------------------------------------------------


def fit_default_colour_model(n_presses: int = 40, seed: int = 0) -> ColourGradientModel:
    """The colour-to-gradient model of the measured Mini (the renderer's default parameters),
    fitted on ``n_presses`` simulated ball presses, as a GelSight calibration does."""
    rng = np.random.default_rng(seed)
    frames, backgrounds = calibration_presses(n_presses, rng, TactileRenderer(rng=rng))
    return fit_colour_to_gradient(frames, backgrounds, rng=np.random.default_rng(seed))


def load_colour_model(path: Path = COLOUR_MODEL_PATH) -> ColourGradientModel:
    """The shipped colour-to-gradient model; fitted on the fly (with a warning) if the file is
    missing or unreadable (e.g. written by an older version of ``depth_from_rgb``)."""
    try:
        return ColourGradientModel.load(path)
    except (OSError, ValueError, KeyError) as error:
        print(
            f"warning: cannot load {path} ({error}); fitting the colour model now "
            "(`vbt dataset depth-model` refits the shipped file)",
            file=sys.stderr,
        )
    return fit_default_colour_model()


@lru_cache(maxsize=8)
def _poly_basis(h: int, w: int, step: int, degree: int, full_w: int, full_h: int) -> np.ndarray:
    """Monomials x^i y^j (i + j <= degree) of the centres of an (h, w) grid of step x step blocks
    of a (full_h, full_w) image, x and y scaled by half the width; (h w, terms), read-only."""
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    x = ((u + 0.5) * step - full_w / 2) / (full_w / 2)
    y = ((v + 0.5) * step - full_h / 2) / (full_w / 2)
    x_pow, y_pow = [np.ones_like(x)], [np.ones_like(y)]
    for _ in range(degree):
        x_pow.append(x_pow[-1] * x)
        y_pow.append(y_pow[-1] * y)
    cols = [x_pow[i] * y_pow[j] for i in range(degree + 1) for j in range(degree + 1 - i)]
    basis = np.stack(cols, axis=-1).reshape(-1, len(cols))
    basis.setflags(write=False)
    return basis


def estimate_background(rgb: np.ndarray, degree: int = 4, step: int = 4, iterations: int = 5) -> np.ndarray:
    """A no-contact image estimated from a contact frame itself, uint8 RGB (H, W, 3).

    Per channel, a least squares polynomial of ``degree`` in the pixel position, fitted on the
    image downsampled by ``step`` (area averaging); ``iterations`` times, the pixels whose
    largest channel residual exceeds 3 robust standard deviations (at least 3 levels) are
    dropped and the fit repeated, so that the contact's colour changes do not enter it.
    """
    img = np.asarray(rgb)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise ValueError(f"rgb must be an (H, W, 3) uint8 image, got {img.shape} {img.dtype}")
    h, w = img.shape[:2]
    small = cv2.resize(img, (w // step, h // step), interpolation=cv2.INTER_AREA).astype(np.float64)
    A = _poly_basis(small.shape[0], small.shape[1], step, degree, w, h)
    Y = small.reshape(-1, 3)
    keep = np.ones(len(A), dtype=bool)
    coef = np.zeros((A.shape[1], 3))
    for _ in range(iterations):
        if keep.sum() < 2 * A.shape[1]:
            break
        Ak = A[keep]
        # Normal equations: the basis is well conditioned on [-1, 1] and this is 10x faster than lstsq.
        coef = np.linalg.solve(Ak.T @ Ak + 1e-9 * np.eye(A.shape[1]), Ak.T @ Y[keep])
        residual = np.abs(Y - A @ coef).max(axis=1)
        keep = residual < max(3.0 * 1.4826 * float(np.median(residual[keep])), 3.0)
    full = (_poly_basis(h, w, 1, degree, w, h) @ coef).reshape(h, w, 3)
    return np.clip(full + 0.5, 0.0, 255.0).astype(np.uint8)


# --- reading images -----------------------------------------------------------------------------


def read_rgb(path: str | Path, intrinsics: SensorIntrinsics | None = None) -> np.ndarray:
    """A tactile image file as (H, W, 3) uint8 RGB; ValueError with the reason if it is not one."""
    k = intrinsics or SensorIntrinsics()
    p = Path(path)
    if not p.is_file():
        raise ValueError("no such file")
    img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError("not a readable image (corrupt or not a PNG/JPEG)")
    if img.dtype != np.uint8:
        raise ValueError(f"expected an 8-bit colour image, got {img.dtype} samples")
    if img.ndim == 2 or img.shape[2] not in (3, 4):
        raise ValueError("expected a colour (RGB) tactile image, got a single-channel one")
    if img.shape[:2] != (k.height, k.width):
        raise ValueError(f"image is {img.shape[1]} x {img.shape[0]} px, expected {k.width} x {k.height}")
    return cv2.cvtColor(img[..., :3], cv2.COLOR_BGR2RGB)


def _load_extractor(
    method: str,
    threads: int | None = None,
    backend: str = "auto",
    precision: str = "auto",
    weights: str | None = None,
) -> tuple[Extractor | None, str]:
    """The extractor of ``method`` and "" or None and why it is not available."""
    if method != "nnalf" and weights is not None:
        return None, f"{method}: --weights are NNaLF's"
    options: dict[str, Any] = {}
    if method == "nnalf":
        options.update(backend=backend, precision=precision)
        if threads is not None:
            options["threads"] = threads
    if weights is not None:
        options["weights"] = weights
    try:
        return make_extractor(method, **options), ""
    except ValueError as error:  # a bad option or checkpoint: its own words say what to change
        return None, f"{method}: {error}"
    except Exception as error:  # any other failure to build it (unregistered, no torch) means unavailable
        if method == "nnalf":
            return None, (
                f"nnalf is not available: {error} (the NNaLF segmenter must be registered in "
                "shared.perception.extractors.EXTRACTORS as 'nnalf', with its weights)"
            )
        return None, f"{method}: {error}"


def _takes_rgb(extractor: Extractor) -> bool:
    return getattr(extractor, "input_kind", "depth") == "rgb"


# --- vbt dataset make -----------------------------------------------------------------------------

_WORKER_MODEL: TactileModel | None = None


def _worker_init() -> None:
    global _WORKER_MODEL
    cv2.setNumThreads(1)  # one process per core already
    _WORKER_MODEL = TactileModel()


def _make_one(job: tuple[str, int, str, int, str]) -> dict[str, Any]:
    out, seed, split, index, domain = job
    global _WORKER_MODEL
    if _WORKER_MODEL is None:
        _WORKER_MODEL = TactileModel()
    sample = make_sample(seed, index, split, _WORKER_MODEL, domain)
    return write_sample(out, sample_id(index), sample)


def make_dataset(
    out: Path,
    n: int,
    seed: int,
    split: str,
    workers: int | None = None,
    progress: bool = True,
    domain: str = "mini",
) -> list[dict[str, Any]]:
    """Render and write samples 0 .. n-1 of ``(seed, split, domain)`` and the index; returns its entries."""
    if n < 1:
        raise ValueError(f"--n must be >= 1, got {n}")
    if split not in SPLITS:
        raise ValueError(f"--split must be one of {SPLITS}, got {split!r}")
    if seed < 0:
        raise ValueError(f"--seed must be >= 0, got {seed}")
    out.mkdir(parents=True, exist_ok=True)
    if domain not in DOMAINS:
        raise ValueError(f"--domain must be one of {DOMAINS}, got {domain!r}")
    jobs = [(str(out), seed, split, i, domain) for i in range(n)]
    n_workers = max(1, min(workers or os.cpu_count() or 1, n))
    bar = tqdm(total=n, desc=f"{split} dataset", unit="img", disable=not progress, mininterval=0.5)
    entries = []
    if n_workers == 1:
        _worker_init()
        for job in jobs:
            entries.append(_make_one(job))
            bar.update()
    else:
        # Not "fork": a process that has already used OpenCV's or BLAS's thread pools can hand a
        # forked child a held lock, and the child then hangs in its first cv2 call.
        method = "forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn"
        with mp.get_context(method).Pool(n_workers, initializer=_worker_init) as pool:
            for entry in pool.imap_unordered(_make_one, jobs, chunksize=4):
                entries.append(entry)
                bar.update()
    bar.close()
    write_index(out, seed, split, entries, domain)
    return sorted(entries, key=lambda e: e["id"])


def cmd_dataset_make(args: argparse.Namespace) -> int:
    seed = args.seed if args.seed is not None else (DEFAULT_TEST_SEED if args.split == "test" else 0)
    out = Path(args.out)
    try:
        entries = make_dataset(
            out, args.n, seed, args.split, args.workers, progress=not args.quiet, domain=args.domain
        )
    except ValueError as error:
        print(f"vbt dataset make: {error}", file=sys.stderr)
        return 2
    kinds = Counter(e["kind"] for e in entries)
    multi = sum(e["multi_contact"] for e in entries)
    print(
        f"{len(entries)} {args.split} samples (seed {seed}) in {out}: "
        + ", ".join(f"{k} {v}" for k, v in sorted(kinds.items()))
        + f"; multi-contact {multi}"
    )
    return 0


def cmd_depth_model(args: argparse.Namespace) -> int:
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    model = fit_default_colour_model(args.presses, args.seed)
    model.save(out)
    print(f"colour-to-gradient model (degree {model.degree}, threshold {model.threshold:.4f}) in {out}")
    return 0


# --- vbt extract ----------------------------------------------------------------------------------


def extract_rgb_image(
    rgb: np.ndarray,
    extractor: Extractor,
    colour_model: ColourGradientModel,
    model: TactileModel,
    background: np.ndarray | None = None,
    corners: bool = True,
) -> tuple[ContourLine | None, dict[str, Any]]:
    """The contour of one RGB tactile image and its JSON result (less ``file``), see the module
    docstring: the segmenter service's code path (``measure_frame``) on the depth from RGB."""
    t0 = time.perf_counter()
    bg = background if background is not None else estimate_background(rgb)
    depth = frame_depth(rgb, None, bg, colour_model, model)
    measured = measure_frame(rgb, depth, extractor, model, corners)
    line = measured.line
    elapsed = (time.perf_counter() - t0) * 1e3
    result: dict[str, Any] = {"contact": line is not None}
    result["center_px"] = None if line is None else [float(c) for c in line.center_px]
    result["angle_rad"] = None if line is None else float(line.angle_rad)
    if measured.features is None:
        result.update(s1=None, s2=None, xi=None)
    else:
        s1, s2, xi = measured.features
        result["s1"] = [float(x) for x in s1]
        result["s2"] = [float(x) for x in s2]
        result["xi"] = {name: float(x) for name, x in zip(FEATURE_NAMES, xi, strict=True)}
    # What the segmenter service would publish: in contact only with features, else why not.
    result["measurement"] = measured.contact
    result["reason"] = measured.reason
    result["corner"] = None if measured.corner is None else [float(x) for x in measured.corner]
    result["time_ms"] = elapsed
    return line, result


def draw_overlay(rgb: np.ndarray, line: ContourLine | None, label: str) -> np.ndarray:
    """The image (BGR, for cv2.imwrite) with the detected contour line and its midpoint drawn."""
    img = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    if line is None:
        cv2.putText(img, f"{label}: no contact", (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1)
        return img
    if line.endpoints_px is not None and line.length_px > 1.0:
        a, b = line.endpoints_px
    else:  # no extent known: draw it across the image
        half = line.direction * max(img.shape[:2])
        a, b = line.center_px - half, line.center_px + half
    pa = (round(float(a[0])), round(float(a[1])))
    pb = (round(float(b[0])), round(float(b[1])))
    cv2.line(img, pa, pb, (0, 0, 255), 2, cv2.LINE_AA)
    c = (round(float(line.center_px[0])), round(float(line.center_px[1])))
    cv2.circle(img, c, 4, (0, 255, 255), -1, cv2.LINE_AA)
    text = f"{label}: angle {line.angle_rad:+.3f} rad"
    cv2.putText(img, text, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1)
    return img


def _format_result(result: dict[str, Any]) -> str:
    if "error" in result:
        return f"{result['file']}: error: {result['error']}"
    if not result["contact"]:
        return f"{result['file']}: no contact ({result['time_ms']:.1f} ms)"
    x, y = result["center_px"]
    text = f"{result['file']}: contour at ({x:.1f}, {y:.1f}) px, angle {result['angle_rad']:+.4f} rad"
    if result["xi"] is None:
        text += "; no measurement: " + REASONS.get(result.get("reason") or "", "no tactile points")
    else:
        xi = result["xi"]
        text += (
            f"; r {xi['r'] * 1e3:+.3f} mm, beta {xi['beta']:+.4f} rad, alpha {xi['alpha']:+.4f} rad,"
            f" delta {xi['delta'] * 1e3:.3f} mm"
        )
    return text + f" ({result['time_ms']:.1f} ms)"


def cmd_extract(args: argparse.Namespace) -> int:
    extractor, why = _load_extractor(args.method, None, args.backend, args.precision, args.weights)
    if extractor is None:
        print(f"vbt extract: {why}", file=sys.stderr)
        return 2
    background = None
    if args.background is not None:
        try:
            background = read_rgb(args.background)
        except ValueError as error:
            print(f"vbt extract: background {args.background}: {error}", file=sys.stderr)
            return 2
    colour_model = load_colour_model()
    model = TactileModel()
    overlay = Path(args.overlay) if args.overlay else None
    if overlay is not None:
        overlay.mkdir(parents=True, exist_ok=True)
    results, failed = [], 0
    for name in args.images:
        try:
            rgb = read_rgb(name)
            line, result = extract_rgb_image(rgb, extractor, colour_model, model, background, args.corners)
        except ValueError as error:
            failed += 1
            result, line, rgb = {"error": str(error)}, None, None
            print(f"vbt extract: {name}: {error}", file=sys.stderr)
        result = {"file": str(name), **result}
        results.append(result)
        if overlay is not None and rgb is not None:
            target = overlay / f"{Path(name).stem}_{args.method}.png"
            if not cv2.imwrite(str(target), draw_overlay(rgb, line, args.method)):
                print(f"vbt extract: could not write {target}", file=sys.stderr)
        if not args.json:
            print(_format_result(result))
    if args.json:
        print(json.dumps(results, indent=1))
    return 1 if failed else 0


# --- vbt eval-extractors ----------------------------------------------------------------------------


def _subset_metrics(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Table I's numbers (and the details) of one method over the frames ``rows``."""
    numbers = table_one([r["score"] for r in rows])
    crest = [r["crest_discrepancy"] for r in rows if r["score"].has_contour]
    times = np.array([r["time_ms"] for r in rows], dtype=float)
    table = {key: numbers[key] for key in TABLE_KEYS if key != "time_ms"}
    table["time_ms"] = float(times.mean()) if len(times) else None
    details = {key: value for key, value in numbers.items() if key not in table}
    details.update(
        no_contact_frames=sum(1 for r in rows if not r["score"].has_contour),
        time_std_ms=float(times.std()) if len(times) else None,
        time_p99_ms=float(np.percentile(times, 99)) if len(times) else None,
        crest_discrepancy_pct=100.0 * float(np.mean(crest)) if crest else None,
    )
    return {"table": table, "details": details}


def _fmt(value: float | None, digits: int) -> str:
    return "n/a" if value is None else f"{value:.{digits}f}"


def _markdown(
    table: dict[str, Any], details: dict[str, Any], methods: Sequence[str], floor: dict[str, float | None]
) -> str:
    lines = ["# Contour extractors (Table I)", ""]
    titles = {"all": "All frames with a contour", "multi_contact": "Multi-contact frames"}
    for subset in ("all", "multi_contact"):
        lines += [
            f"## {titles[subset]}",
            "",
            "| Method | Position [px] RMSE ± STD | Orientation [rad] RMSE ± STD | Discrepancy rate (%) "
            "| Time [ms] mean ± STD | Missed / frames |",
            "|---|---|---|---|---|---|",
        ]
        for m in methods:
            t = table[subset].get(m)
            if t is None:
                lines.append(f"| {m.upper()} | not available (see details.json) | | | | |")
                continue
            d = details[subset][m]
            lines.append(
                f"| {m.upper()} | {_fmt(t['position_rmse_px'], 1)} ± {_fmt(t['position_std_px'], 1)} "
                f"| {_fmt(t['orientation_rmse_rad'], 3)} ± {_fmt(t['orientation_std_rad'], 3)} "
                f"| {_fmt(t['discrepancy_pct'], 2)} | {_fmt(t['time_ms'], 2)} ± {_fmt(d['time_std_ms'], 2)} "
                f"| {d['missed']} / {d['with_contour']} |"
            )
        lines.append("")
    lines.append(
        "Discrepancy rate: the share of the ground-truth line's pixels more than 10 px from the "
        "detected line. Missed detections count 100 % in it and are left out of the RMSE and STD. "
        "Classical methods get the depth label normalised to [0, 255], NNaLF the RGB image. "
        "Against the labelled crest pixels instead (details.json), even the ground-truth line "
        f"scores {_fmt(floor['all'], 2)} % (multi-contact {_fmt(floor['multi_contact'], 2)} %): "
        "the bend of curved and cornered contours."
    )
    return "\n".join(lines) + "\n"


def _box_plots(rows: dict[str, list[dict[str, Any]]], methods: Sequence[str], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")  # files only
    import matplotlib.pyplot as plt

    names = [m for m in methods if m in rows]
    found = {
        m: [r["score"] for r in rows[m] if r["score"].has_contour and r["score"].detected] for m in names
    }
    pos = [[sc.position_px for sc in found[m]] for m in names]
    ori = [[sc.orientation_rad for sc in found[m]] for m in names]
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.8))
    for ax, data, label in ((axes[0], pos, "position error [px]"), (axes[1], ori, "orientation error [rad]")):
        shown = [d if d else [np.nan] for d in data]
        ax.boxplot(shown, tick_labels=[m.upper() for m in names], showfliers=True)
        ax.set_ylabel(label)
        ax.grid(axis="y", alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def evaluate_extractors(
    dataset: Path,
    out: Path,
    methods: Sequence[str],
    progress: bool = True,
    threads: int | None = None,
    backend: str = "auto",
    precision: str = "fp32",
    weights: str | None = None,
) -> tuple[dict[str, Any], dict[str, str]]:
    """Run the methods over a dataset and write table.json, table.md, details.json, per_frame.csv
    and the box plots (figure7.png, figure7_multi_contact.png); returns the table and the reasons
    of the methods that were not available. ``threads``: NNaLF's torch threads (process-wide; None
    leaves torch's default); ``weights``: NNaLF's checkpoint (a shipped one's name or a file)."""
    reader = DatasetReader(dataset)
    if len(reader) == 0:
        raise ValueError(f"{dataset}: the dataset has no samples")
    extractors: dict[str, Extractor] = {}
    reasons: dict[str, str] = {}
    for m in methods:
        ex, why = _load_extractor(m, threads, backend, precision, weights if m == "nnalf" else None)
        if ex is None:
            reasons[m] = why
        else:
            extractors[m] = ex
    rows: dict[str, list[dict[str, Any]]] = {m: [] for m in extractors}
    contours: dict[str, np.ndarray] = {}
    true_lines: dict[str, ContourLine] = {}
    multi: set[str] = set()
    for sample in tqdm(reader, total=len(reader), desc="eval-extractors", unit="img", disable=not progress):
        sid = sample["id"]
        true_line: ContourLine | None = sample["line"]
        contours[sid] = sample["contour_px"]
        if true_line is not None:  # read_sample gives a line only with crest pixels
            true_lines[sid] = true_line
        if sample["multi_contact"]:
            multi.add(sid)
        depth_u8 = normalise_depth(sample["depth"])
        for m, ex in extractors.items():
            image = sample["rgb"] if _takes_rgb(ex) else depth_u8
            t0 = time.perf_counter()
            line = ex.extract(image)
            elapsed = (time.perf_counter() - t0) * 1e3
            crest = math.nan if true_line is None else crest_discrepancy(line, sample["contour_px"])
            rows[m].append(
                {
                    "id": sid,
                    "score": score_frame(line, true_line),
                    "time_ms": elapsed,
                    "crest_discrepancy": crest,
                }
            )
    table: dict[str, Any] = {"all": {}, "multi_contact": {}}
    details: dict[str, Any] = {"all": {}, "multi_contact": {}}
    for m in methods:
        for subset in ("all", "multi_contact"):
            if m not in extractors:
                table[subset][m] = None
                details[subset][m] = {"unavailable": reasons[m]}
                continue
            chosen = rows[m] if subset == "all" else [r for r in rows[m] if r["id"] in multi]
            metrics = _subset_metrics(chosen)
            table[subset][m] = metrics["table"]
            details[subset][m] = metrics["details"]
    # The crest discrepancy of the ground-truth line itself: the floor that a curved or cornered
    # contour's bend puts under every straight line, and why Table I compares lines instead.
    floor: dict[str, float | None] = {}
    for subset in ("all", "multi_contact"):
        chosen = [sid for sid in true_lines if subset == "all" or sid in multi]
        shares = [crest_discrepancy(true_lines[sid], contours[sid]) for sid in chosen]
        floor[subset] = 100.0 * float(np.mean(shares)) if shares else None
    out.mkdir(parents=True, exist_ok=True)
    (out / "table.json").write_text(json.dumps(table, indent=1) + "\n")
    info = {
        "dataset": str(dataset),
        "seed": reader.seed,
        "split": reader.split,
        "n": len(reader),
        "ground_truth_line_crest_discrepancy_pct": floor,
    }
    (out / "details.json").write_text(json.dumps({**info, **details}, indent=1) + "\n")
    (out / "table.md").write_text(_markdown(table, details, methods, floor))
    with (out / "per_frame.csv").open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(
            [
                *("id", "method", "multi_contact", "has_contour", "detected", "position_error_px"),
                *("orientation_error_rad", "discrepancy", "crest_discrepancy", "time_ms"),
            ]
        )
        for m, method_rows in rows.items():
            for r in method_rows:
                sc = r["score"]
                writer.writerow(
                    [
                        *(r["id"], m, r["id"] in multi, sc.has_contour, sc.detected),
                        *(sc.position_px, sc.orientation_rad, sc.discrepancy),
                        r["crest_discrepancy"],
                        round(r["time_ms"], 4),
                    ]
                )
    if rows:
        _box_plots(rows, methods, out / "figure7.png", f"{reader.split} set, {len(reader)} frames")
        multi_rows = {m: [r for r in rs if r["id"] in multi] for m, rs in rows.items()}
        _box_plots(
            multi_rows, methods, out / "figure7_multi_contact.png", f"multi-contact, {len(multi)} frames"
        )
    return table, reasons


def cmd_eval_extractors(args: argparse.Namespace) -> int:
    methods = list(dict.fromkeys(args.methods))
    try:
        _, reasons = evaluate_extractors(
            Path(args.dataset),
            Path(args.out),
            methods,
            not args.quiet,
            args.threads,
            getattr(args, "backend", "auto"),
            getattr(args, "precision", "fp32"),
            getattr(args, "weights", None),
        )
    except ValueError as error:
        print(f"vbt eval-extractors: {error}", file=sys.stderr)
        return 2
    for why in reasons.values():
        print(f"vbt eval-extractors: skipped: {why}", file=sys.stderr)
    if len(reasons) == len(methods):
        return 2
    print((Path(args.out) / "table.md").read_text(), end="")
    print(f"table.json, table.md, details.json, per_frame.csv and figure7*.png in {args.out}")
    return 0


# --- registration -------------------------------------------------------------------------------


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value}")
    return value


def add_commands(sub: argparse._SubParsersAction) -> None:
    """Register the perception subcommands on the `vbt` parser."""
    dataset = add_command(sub, "dataset")
    dataset_sub = dataset.add_subparsers(dest="dataset_command", required=True)
    make = dataset_sub.add_parser("make", help="render a labelled dataset (images, labels, index.json)")
    make.add_argument("--n", type=int, required=True, help="number of samples")
    make.add_argument(
        "--seed", type=int, default=None, help=f"seed (default: 0 for train, {DEFAULT_TEST_SEED} for test)"
    )
    make.add_argument("--split", choices=SPLITS, required=True, help="train or held-out test shapes")
    make.add_argument("--out", required=True, help="output folder")
    make.add_argument("--workers", type=int, default=None, help="processes (default: one per core)")
    make.add_argument(
        "--domain",
        choices=DOMAINS,
        default="mini",
        help="render parameters and edge geometry around the measured Mini (default), or the wide "
        "domain randomisation NNaLF trains on",
    )
    make.add_argument("--quiet", action="store_true", help="no progress bar")
    make.set_defaults(func=cmd_dataset_make)
    depth_model = dataset_sub.add_parser(
        "depth-model", help="refit the depth-from-RGB colour model on simulated calibration presses"
    )
    depth_model.add_argument("--out", default=str(COLOUR_MODEL_PATH))
    depth_model.add_argument("--presses", type=int, default=40)
    depth_model.add_argument("--seed", type=int, default=0)
    depth_model.set_defaults(func=cmd_depth_model)

    extract = add_command(sub, "extract")
    extract.add_argument("--method", choices=METHODS, required=True)
    extract.add_argument("--background", default=None, help="the sensor's no-contact image (PNG)")
    extract.add_argument("--overlay", default=None, help="folder for the images with the contour drawn")
    extract.add_argument("--json", action="store_true", help="print a JSON list, one object per image")
    extract.add_argument(
        "--no-corners",
        dest="corners",
        action="store_false",
        help="the extractor's line alone, no corner (the segmenter's corners = false)",
    )
    extract.add_argument(
        "--backend",
        choices=("auto", "torch", "onnxruntime"),
        default="auto",
        help="NNaLF's inference (the segmenter's backend; auto: ONNX Runtime on the CPU)",
    )
    extract.add_argument(
        "--precision",
        choices=("auto", "fp32", "int8"),
        default="auto",
        help="NNaLF's (the segmenter's precision; auto: int8 on ONNX Runtime, fp32 on torch)",
    )
    extract.add_argument("--weights", default=None, help=WEIGHTS_HELP)
    extract.add_argument("images", nargs="+", help="tactile images, 320 x 240 RGB")
    extract.set_defaults(func=cmd_extract)

    evaluate = add_command(sub, "eval-extractors")
    evaluate.add_argument("--dataset", required=True, help="a folder written by `vbt dataset make`")
    evaluate.add_argument("--out", required=True, help="output folder")
    evaluate.add_argument("--methods", nargs="+", choices=METHODS, default=list(METHODS))
    evaluate.add_argument(
        "--threads",
        type=_positive_int,
        default=None,
        help="NNaLF's torch threads (default: torch's; 1 on a machine whose other cores are busy)",
    )
    evaluate.add_argument(
        "--backend", choices=("auto", "torch", "onnxruntime"), default="auto", help="NNaLF's inference"
    )
    evaluate.add_argument(
        "--precision",
        choices=("auto", "fp32", "int8"),
        default="fp32",
        help="NNaLF's (default fp32, Table I's reference; auto: the segmenter's default)",
    )
    evaluate.add_argument("--weights", default=None, help=WEIGHTS_HELP)
    evaluate.add_argument("--quiet", action="store_true", help="no progress bar")
    evaluate.set_defaults(func=cmd_eval_extractors)
