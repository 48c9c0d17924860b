"""The labelled tactile dataset on disk (written by `vbt dataset make`, read by the evaluation and
the segmenter's training).

Layout of a dataset folder ``DIR`` (ids are the sample indices, zero-padded to 6 digits)::

    DIR/index.json           {"seed", "split", ["domain",] "n", "samples": [{"id": "000000", "kind",
                              "contact", "multi_contact"}, ...]}
    DIR/images/000000.png    the tactile image, RGB (stored by OpenCV, so in BGR order on disk
                              as PNG readers expect: any viewer shows the right colours)
    DIR/labels/000000.npz    depth (float32 H x W, m), mask (uint8 H x W, 0/1: the target
                              contour's contact footprint), contour_px (int32 K x 2, [u, v]),
                              center_px (float64 2, [x, y]), angle_rad (float64), s1, s2 (float64
                              3), xi (float64 4), contact (bool), multi_contact (bool)

The ground-truth line is (center_px, angle_rad), NaN without contact; read back, its segment is the
extent of ``contour_px`` along it (``with_extent``); s1, s2, xi are NaN where
the target crest is not in contact on both image columns. See ``shared/perception/dataset.py``
for the definitions. No per-sample background image is stored: extractors that work on depth
take the ``depth`` label (the paper's depth input), and a method that must recover depth from
the RGB image alone uses the depth-from-RGB model (``vbt extract`` does).
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from shared.perception.dataset import Sample
from shared.perception.lines import ContourLine, with_extent

INDEX_FILE = "index.json"
IMAGES_DIR = "images"
LABELS_DIR = "labels"
LABEL_KEYS = (
    "depth",
    "mask",
    "contour_px",
    "center_px",
    "angle_rad",
    "s1",
    "s2",
    "xi",
    "contact",
    "multi_contact",
)


def sample_id(index: int) -> str:
    """The id of sample ``index``: at least 6 digits, zero-padded."""
    if index < 0:
        raise ValueError(f"sample index must be >= 0, got {index}")
    return f"{index:06d}"


def image_path(root: str | Path, sid: str) -> Path:
    return Path(root) / IMAGES_DIR / f"{sid}.png"


def label_path(root: str | Path, sid: str) -> Path:
    return Path(root) / LABELS_DIR / f"{sid}.npz"


def write_sample(root: str | Path, sid: str, sample: Sample) -> dict[str, Any]:
    """Write one sample's image and labels; returns its index entry."""
    root = Path(root)
    (root / IMAGES_DIR).mkdir(parents=True, exist_ok=True)
    (root / LABELS_DIR).mkdir(parents=True, exist_ok=True)
    rgb = np.asarray(sample.rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"sample {sid}: rgb must be (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
    path = image_path(root, sid)
    if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
        raise OSError(f"could not write {path}")
    np.savez_compressed(
        label_path(root, sid),
        depth=np.asarray(sample.depth, dtype=np.float32),
        mask=np.asarray(sample.target_mask, dtype=np.uint8),
        contour_px=np.asarray(sample.contour_px, dtype=np.int32).reshape(-1, 2),
        center_px=np.asarray(sample.center_px, dtype=np.float64),
        angle_rad=np.float64(sample.angle_rad),
        s1=np.asarray(sample.s1, dtype=np.float64),
        s2=np.asarray(sample.s2, dtype=np.float64),
        xi=np.asarray(sample.xi, dtype=np.float64),
        contact=np.bool_(sample.contact),
        multi_contact=np.bool_(sample.multi_contact),
    )
    return {
        "id": sid,
        "kind": sample.kind,
        "contact": bool(sample.contact),
        "multi_contact": bool(sample.multi_contact),
    }


def write_index(
    root: str | Path, seed: int, split: str, entries: Sequence[dict[str, Any]], domain: str = "mini"
) -> Path:
    """Write ``index.json`` (entries sorted by id)."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    samples = sorted(entries, key=lambda e: e["id"])
    # The domain only when not the default: indexes of "mini" datasets read as they always did.
    meta: dict[str, Any] = {"seed": int(seed), "split": str(split)}
    if domain != "mini":
        meta["domain"] = str(domain)
    head = json.dumps({**meta, "n": len(samples)})[:-1]
    # One sample per line: readable, and diffs of two indexes line up.
    body = ",\n".join("  " + json.dumps(e) for e in samples)
    path = root / INDEX_FILE
    path.write_text(f'{head}, "samples": [\n{body}\n]}}\n' if samples else f'{head}, "samples": []}}\n')
    return path


def write_dataset(root: str | Path, samples: Sequence[Sample], seed: int, split: str) -> Path:
    """Write samples 0 .. n-1 (ids in that order) and the index; returns the index's path."""
    entries = [write_sample(root, sample_id(i), s) for i, s in enumerate(samples)]
    return write_index(root, seed, split, entries)


def ground_truth_line(center: np.ndarray, angle: float, contour_px: np.ndarray) -> ContourLine | None:
    """The labelled line: midpoint and angle, its segment the crest pixels' extent; None without
    contact (NaN) or without crest pixels."""
    if not (np.all(np.isfinite(center)) and math.isfinite(angle)) or len(contour_px) == 0:
        return None
    return with_extent(ContourLine(center_px=center, angle_rad=angle), np.asarray(contour_px, dtype=float))


def read_sample(root: str | Path, sid: str) -> dict[str, Any]:
    """One sample as a dict: ``id``, ``rgb`` ((H, W, 3) uint8, RGB order), the label keys of the
    module docstring (``mask`` as bool) and ``line`` (the ground-truth ContourLine or None).
    Raises ValueError for a missing or malformed file."""
    img_file, lab_file = image_path(root, sid), label_path(root, sid)
    bgr = cv2.imread(str(img_file), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError(f"{img_file}: missing or not an image")
    try:
        with np.load(lab_file) as data:
            missing = [k for k in LABEL_KEYS if k not in data.files]
            if missing:
                raise ValueError(f"{lab_file}: missing label keys {missing}")
            labels = {k: data[k] for k in LABEL_KEYS}
    except (OSError, EOFError) as error:
        raise ValueError(f"{lab_file}: cannot read labels ({error})") from error
    out: dict[str, Any] = {"id": sid, "rgb": cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)}
    out["depth"] = labels["depth"].astype(np.float32)
    out["mask"] = labels["mask"].astype(bool)
    out["contour_px"] = labels["contour_px"].astype(np.int32).reshape(-1, 2)
    out["center_px"] = labels["center_px"].astype(np.float64)
    out["angle_rad"] = float(labels["angle_rad"])
    for k in ("s1", "s2", "xi"):
        out[k] = labels[k].astype(np.float64)
    out["contact"] = bool(labels["contact"])
    out["multi_contact"] = bool(labels["multi_contact"])
    if out["depth"].shape != out["rgb"].shape[:2] or out["mask"].shape != out["rgb"].shape[:2]:
        raise ValueError(f"{lab_file}: depth/mask shape does not match the image {out['rgb'].shape[:2]}")
    out["line"] = ground_truth_line(out["center_px"], out["angle_rad"], out["contour_px"])
    return out


class DatasetReader:
    """A dataset folder: its index and its samples (by position or by id), see the module docstring."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        index_file = self.root / INDEX_FILE
        try:
            index = json.loads(index_file.read_text())
        except FileNotFoundError as error:
            raise ValueError(f"{self.root} is not a dataset folder: no {INDEX_FILE}") from error
        except json.JSONDecodeError as error:
            raise ValueError(f"{index_file}: not valid JSON ({error})") from error
        for key in ("seed", "split", "n", "samples"):
            if key not in index:
                raise ValueError(f"{index_file}: missing key {key!r}")
        if len(index["samples"]) != index["n"]:
            raise ValueError(f"{index_file}: n = {index['n']} but {len(index['samples'])} samples listed")
        self.seed: int = int(index["seed"])
        self.split: str = str(index["split"])
        self.domain: str = str(index.get("domain", "mini"))
        self.entries: list[dict[str, Any]] = list(index["samples"])
        self._by_id = {e["id"]: e for e in self.entries}

    def __len__(self) -> int:
        return len(self.entries)

    @property
    def ids(self) -> list[str]:
        return [e["id"] for e in self.entries]

    def __getitem__(self, key: int | str) -> dict[str, Any]:
        """Sample by position (int) or id (str); the index's ``kind`` is added."""
        entry = self.entries[key] if isinstance(key, int) else self._by_id.get(key)
        if entry is None:
            raise KeyError(f"no sample {key!r} in {self.root}")
        out = read_sample(self.root, entry["id"])
        out["kind"] = entry["kind"]
        return out

    def __iter__(self) -> Iterator[dict[str, Any]]:
        for i in range(len(self)):
            yield self[i]
