"""The classical tactile contour extractors of section IV.C (EaLF, EaEF, CaEF), with OpenCV.

All three take the tactile depth image normalised to [0, 255] (uint8, brighter = pressed deeper;
see :func:`normalise_depth`), first binarised to highlight the contact region
(:func:`binarise`), and return a :class:`~shared.perception.lines.ContourLine` or None when no
contact is found:

- **EaLF** (edge and line fitting): skeletonise the contact region, fit the skeleton pixels with
  a weighted least squares line (weights: the pixels' brightness, so the crest counts more than
  the spurs a skeleton grows toward the region's corners); position = the line's midpoint,
  orientation = the line's direction (for a straight line, the same at every point).
- **EaEF** (edge and ellipse fitting): Canny edges of the contact region, a morphological
  dilation to thicken and connect them, a direct least squares ellipse fit (Fitzgibbon, Pilu and
  Fisher 1999, the paper's [Andrew1999]: ``cv2.fitEllipseDirect``) to the edge pixels; the line is
  the ellipse's major axis (length, orientation), positioned at the midpoint of its endpoints.
- **CaEF** (corner and ellipse fitting): Shi-Tomasi corners of the contact region
  (``cv2.goodFeaturesToTrack``, whose ``minDistance`` discards corners too close to a stronger
  one), then the same ellipse fit and major axis as EaEF.

Choices the paper leaves open (documented here, tuned on synthetic ridges and the real frames):

- **Binarisation**: Otsu's threshold on the normalised image, but never below
  ``min_level`` (so that on a faint image Otsu does not split background noise), after a check
  that the image's peak reaches ``min_peak`` (else: no contact); then a 3 x 3 opening to drop
  isolated speckle, and a minimum region area. Canny (EaEF) and the corners (CaEF) are taken on
  this binary region, not on the grey image, as "first binarized" says of all three methods.
- **CaEF at the field-of-view border**: a contact stripe usually leaves the image, so the binary
  region is padded with background before the corner detector; the corners where the stripe meets
  the image border are then detected like any other. With fewer than 5 corners (a clean
  rectangle has 4) the ellipse is the points' second-moment ellipse (the direct fit needs 5).
- **Skeleton**: the morphological skeleton (Lantuejoul's formula, union over n of
  ``erode^n(X) - open(erode^n(X))``) with OpenCV's erode/dilate: exact for the chosen structuring
  element, a few tenths of a millisecond at 320 x 240 (``cv2.ximgproc.thinning`` is not in the
  headless wheel). The image border counts as foreground for the erosion, so a stripe that leaves
  the image grows no skeleton branches toward it.

The registry :data:`EXTRACTORS` maps names to factories; :func:`make_extractor` builds one. The
learnt NNaLF segmenter (``shared/perception/nnalf.py``) is registered as ``"nnalf"``: its factory
loads the shipped checkpoint (importing torch only then), and it takes the raw RGB frame, not the
depth image (its ``input_kind`` is ``"rgb"``, see :class:`Extractor`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import ClassVar, Protocol, runtime_checkable

import cv2
import numpy as np

from shared.perception.lines import ContourLine, fit_line_weighted

DEFAULT_Z_REST = 0.022  # [m] camera-to-gel distance at rest (SensorIntrinsics.z_rest)
MIN_FULL_SCALE_M = 1.0e-3  # [m] smallest indentation mapped to 255, so noise is never stretched to full range
_KERNEL3 = cv2.getStructuringElement(cv2.MORPH_RECT, (3, 3))


# --- input ---------------------------------------------------------------------------------------


def normalise_depth(
    depth_m: np.ndarray,
    z_rest: float | None = DEFAULT_Z_REST,
    min_full_scale_m: float = MIN_FULL_SCALE_M,
) -> np.ndarray:
    """Map a depth image [m] to the [0, 255] uint8 image the extractors take.

    Brightness is the indentation ``z_rest - depth`` (pressing lowers the depth), clipped at 0 and
    scaled so that the image's deepest indentation is 255 (the paper's normalisation to
    [0, 255]), but by no less than ``min_full_scale_m``: an image without contact then stays dark
    instead of showing its noise at full contrast. ``z_rest=None`` takes the rest level as the
    image's median (for a real reconstructed depth map whose offset is unknown; the contact must
    cover less than half the image). NaNs count as rest.
    """
    depth = np.asarray(depth_m)
    if depth.ndim != 2:
        raise ValueError(f"depth_m must be a 2-D depth image, got shape {depth.shape}")
    if not np.issubdtype(depth.dtype, np.floating):
        raise ValueError(f"depth_m must be a float array in metres, got dtype {depth.dtype}")
    if not min_full_scale_m > 0.0:
        raise ValueError(f"min_full_scale_m must be > 0, got {min_full_scale_m}")
    if z_rest is None:
        z_rest = float(np.nanmedian(depth))
        if not math.isfinite(z_rest):
            raise ValueError("depth_m holds no finite value")
    indentation = np.nan_to_num(z_rest - depth.astype(np.float32), nan=0.0, posinf=0.0, neginf=0.0)
    np.clip(indentation, 0.0, None, out=indentation)
    scale = max(float(indentation.max()), min_full_scale_m)
    return np.rint(indentation * (255.0 / scale)).astype(np.uint8)


def _check_image(depth_u8: np.ndarray) -> np.ndarray:
    if not isinstance(depth_u8, np.ndarray):
        raise ValueError(f"depth_u8 must be a numpy array, got {type(depth_u8).__name__}")
    if depth_u8.dtype != np.uint8:
        raise ValueError(f"depth_u8 must be uint8 (see normalise_depth), got dtype {depth_u8.dtype}")
    if depth_u8.ndim != 2 or min(depth_u8.shape) < 16:
        raise ValueError(f"depth_u8 must be a 2-D image of at least 16 x 16 px, got shape {depth_u8.shape}")
    return np.ascontiguousarray(depth_u8)


@dataclass(frozen=True)
class BinariseParams:
    """Thresholds of :func:`binarise` (grey levels of the normalised image, areas in pixels)."""

    min_peak: int = 64  # an image whose brightest pixel is darker has no contact
    min_level: int = 32  # floor on Otsu's threshold
    open_speckle: bool = True  # 3 x 3 opening against isolated speckle
    min_region_px: int = 150  # smaller connected regions are noise (150 px: about 0.6 mm^2 of gel)
    min_region_share: float = 0.1  # so are regions under this share of the largest one


def binarise(depth_u8: np.ndarray, params: BinariseParams | None = None) -> np.ndarray | None:
    """The contact region of a normalised depth image as a 0/255 uint8 mask, or None if no contact.

    Otsu's threshold (floored at ``min_level``) after the ``min_peak`` contact check, a 3 x 3
    opening (an image pressed all over has no contour: None), then only the connected regions
    (8-connected) of at least ``min_region_px`` pixels and ``min_region_share`` of the largest are
    kept. This drops specks and small artefacts (dust, a lighting change at the border) whose
    pixels, far from the stripe, would drag the fits; it does not make the methods multi-contact:
    two comparable contacts are both kept, as in the paper.
    """
    img = _check_image(depth_u8)
    p = params or BinariseParams()
    if int(img.max()) < p.min_peak:
        return None
    otsu, _ = cv2.threshold(img, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    _, mask = cv2.threshold(img, max(float(otsu), float(p.min_level)), 255, cv2.THRESH_BINARY)
    if p.open_speckle:
        mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, _KERNEL3)
    if cv2.countNonZero(mask) == mask.size:
        return None  # pressed all over: the region has no boundary, so no contour to extract
    n_labels, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    if n_labels <= 1:
        return None
    areas = stats[1:, cv2.CC_STAT_AREA]
    min_area = max(float(p.min_region_px), p.min_region_share * float(areas.max()))
    keep = np.flatnonzero(areas >= min_area) + 1
    if keep.size == 0:
        return None
    if keep.size < n_labels - 1:
        lut = np.zeros(n_labels, dtype=np.uint8)
        lut[keep] = 255
        mask = lut[labels]
    return mask


def morphological_skeleton(mask: np.ndarray, max_iterations: int = 512) -> np.ndarray:
    """Lantuejoul's morphological skeleton of a 0/255 uint8 mask (3 x 3 cross element), as 0/255."""
    if mask.dtype != np.uint8 or mask.ndim != 2:
        raise ValueError(f"mask must be a 2-D uint8 image, got {mask.dtype} {mask.shape}")
    element = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))
    skeleton = np.zeros_like(mask)
    current = mask.copy()
    count = cv2.countNonZero(current)
    for _ in range(max_iterations):
        eroded = cv2.erode(current, element)
        eroded_count = cv2.countNonZero(eroded)
        if eroded_count == count:
            # Nothing erodes any more (a region covering the whole image, whose border counts as
            # foreground): it has no medial axis of its own.
            break
        opened = cv2.dilate(eroded, element)
        # What the opening removes at this scale is the skeleton's layer at this distance.
        cv2.bitwise_or(skeleton, cv2.subtract(current, opened), dst=skeleton)
        if eroded_count == 0:
            break
        current, count = eroded, eroded_count
    return skeleton


def _points_of(mask: np.ndarray) -> np.ndarray:
    """(N, 2) float [x, y] of a mask's nonzero pixels."""
    nz = cv2.findNonZero(mask)
    return np.empty((0, 2)) if nz is None else nz.reshape(-1, 2).astype(float)


def _major_axis_line(points: np.ndarray) -> ContourLine | None:
    """The major axis of the direct least squares ellipse of points (N, 2), as a ContourLine."""
    if points.shape[0] < 5:
        return _moment_ellipse_line(points)
    (cx, cy), (w, h), angle_deg = cv2.fitEllipseDirect(points.astype(np.float32))
    if not all(math.isfinite(x) for x in (cx, cy, w, h, angle_deg)) or max(w, h) <= 0.0:
        return _moment_ellipse_line(points)
    # OpenCV's box: the width axis points along angle_deg (x right, y down), the height axis at +90.
    if w >= h:
        major, angle = w, math.radians(angle_deg)
    else:
        major, angle = h, math.radians(angle_deg + 90.0)
    center = np.array([cx, cy])
    half = 0.5 * major * np.array([math.cos(angle), math.sin(angle)])
    ends = np.stack([center - half, center + half])
    # The axis position is the midpoint of its endpoints: the ellipse's centre.
    return ContourLine(center_px=ends.mean(axis=0), angle_rad=angle, length_px=major, endpoints_px=ends)


def _moment_ellipse_line(points: np.ndarray) -> ContourLine | None:
    """Major axis of the second-moment ellipse (the fallback for fewer than 5 points)."""
    if points.shape[0] < 2:
        return None
    mean = points.mean(axis=0)
    cov = np.cov((points - mean).T, bias=True)
    evals, evecs = np.linalg.eigh(cov)
    if evals[1] <= 1e-12:
        return None
    direction = evecs[:, 1]
    # For points on an ellipse's boundary the semi-axis is sqrt(2 var); the fallback keeps that scale.
    major = 2.0 * math.sqrt(2.0 * evals[1])
    ends = np.stack([mean - 0.5 * major * direction, mean + 0.5 * major * direction])
    return ContourLine(
        center_px=mean, angle_rad=math.atan2(direction[1], direction[0]), length_px=major, endpoints_px=ends
    )


# --- the extractors ------------------------------------------------------------------------------


@runtime_checkable
class Extractor(Protocol):
    """A tactile contour extractor: an image in, the contour line out (None: no contact).

    Which image ``extract`` takes is the extractor's ``input_kind`` class attribute, "depth" where
    it has none: the classical methods take the normalised depth image (uint8, see
    :func:`normalise_depth`); NNaLF (``input_kind = "rgb"``) takes the sensor's raw (H, W, 3) uint8
    RGB frame and raises ValueError for a depth image. Callers choose the input with
    ``getattr(extractor, "input_kind", "depth")``.
    """

    @property
    def name(self) -> str: ...

    def extract(self, depth_u8: np.ndarray) -> ContourLine | None: ...


@dataclass(frozen=True)
class EaLF:
    """Edge and line fitting: binarise, skeletonise, weighted least squares line (section IV.C)."""

    name: ClassVar[str] = "ealf"

    binarise_params: BinariseParams = BinariseParams()
    min_skeleton_px: int = 10

    def extract(self, depth_u8: np.ndarray) -> ContourLine | None:
        img = _check_image(depth_u8)
        mask = binarise(img, self.binarise_params)
        if mask is None:
            return None
        skeleton = morphological_skeleton(mask)
        nz = cv2.findNonZero(skeleton)
        if nz is None or nz.shape[0] < self.min_skeleton_px:
            return None
        xy = nz.reshape(-1, 2)
        weights = img[xy[:, 1], xy[:, 0]].astype(float)
        try:
            return fit_line_weighted(xy.astype(float), weights)
        except ValueError:  # degenerate skeleton (a single pixel blob)
            return None


@dataclass(frozen=True)
class EaEF:
    """Edge and ellipse fitting: Canny, dilation, direct ellipse fit, major axis (section IV.C)."""

    name: ClassVar[str] = "eaef"

    binarise_params: BinariseParams = BinariseParams()
    canny_low: float = 50.0
    canny_high: float = 150.0
    dilate_iterations: int = 1

    def extract(self, depth_u8: np.ndarray) -> ContourLine | None:
        img = _check_image(depth_u8)
        mask = binarise(img, self.binarise_params)
        if mask is None:
            return None
        edges = cv2.Canny(mask, self.canny_low, self.canny_high)
        if self.dilate_iterations > 0:
            edges = cv2.dilate(edges, _KERNEL3, iterations=self.dilate_iterations)
        points = _points_of(edges)
        if points.shape[0] < 5:
            return None
        return _major_axis_line(points)


@dataclass(frozen=True)
class CaEF:
    """Corner and ellipse fitting: binarise, Shi-Tomasi corners, direct ellipse fit (section IV.C)."""

    name: ClassVar[str] = "caef"

    binarise_params: BinariseParams = BinariseParams()
    max_corners: int = 64
    quality_level: float = 0.01
    min_distance_px: float = 8.0  # corners closer than this to a stronger one are discarded
    block_size: int = 5
    border_pad_px: int = 4

    def extract(self, depth_u8: np.ndarray) -> ContourLine | None:
        img = _check_image(depth_u8)
        mask = binarise(img, self.binarise_params)
        if mask is None:
            return None
        pad = self.border_pad_px
        padded = cv2.copyMakeBorder(mask, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=0)
        corners = cv2.goodFeaturesToTrack(
            padded,
            maxCorners=self.max_corners,
            qualityLevel=self.quality_level,
            minDistance=self.min_distance_px,
            blockSize=self.block_size,
        )
        if corners is None:
            return None
        points = corners.reshape(-1, 2).astype(float) - pad
        return _major_axis_line(points)


ExtractorFactory = Callable[..., Extractor]


def _nnalf(**options: object) -> Extractor:
    """NNaLF with the shipped weights (options: see ``nnalf_extractor.make_nnalf_extractor``)."""
    # The one deferred import outside the command line: torch only in a process that runs NNaLF.
    from shared.perception.nnalf_extractor import make_nnalf_extractor

    return make_nnalf_extractor(**options)  # type: ignore[arg-type]


#: Extractor names to factories (called with keyword options).
EXTRACTORS: Mapping[str, ExtractorFactory] = MappingProxyType(
    {"ealf": EaLF, "eaef": EaEF, "caef": CaEF, "nnalf": _nnalf}
)


def make_extractor(name: str, **options: object) -> Extractor:
    """Build the extractor registered under ``name`` (case-insensitive), passing it ``options``."""
    key = name.strip().lower() if isinstance(name, str) else name
    factory = EXTRACTORS.get(key) if isinstance(key, str) else None
    if factory is None:
        raise ValueError(f"unknown extractor {name!r}: choose one of {', '.join(sorted(EXTRACTORS))}")
    return factory(**options)
