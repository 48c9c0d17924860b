"""From an extracted image line to tactile and contour features, and the metrics of Table I.

Every extractor (NNaLF and the classical EaLF, EaEF, CaEF of section IV.C) ends in a
:class:`ContourLine`: a straight line in the tactile image with a midpoint, an orientation and an
extent. :func:`line_to_features` turns it into the state's tactile points and contour features
(section III.A): s1, s2 are the line's intersections with the image columns of
``SensorIntrinsics.columns`` (the column-sliding correspondence of docs/design.md, "Correspondence"), their Z
is read from the depth map, and xi = E(s1, s2).

Image coordinates are pixels, x = u to the right and y = v down; angles are measured from +x
toward +y (so clockwise on screen), as undirected orientations in (-pi/2, pi/2], the same range
and sense as the contour feature beta.

Metrics (section V.B, Table I). The paper reports "edge position [px]" and "orientation [rad]",
"both defined in" its feature figure, i.e. as the image-plane analogues of (r, beta), and a
"pixel error percentage" that "quantif[ies] the discrepancy between the detected contour and the
ground truth line" (labelled contour pixels). It gives no formula, so we define:

- :func:`position_error_px`: by default the perpendicular distance of the detected midpoint from
  the true line. It is what r measures (offset across the contour) and, unlike the distance
  between midpoints, it does not depend on how much of the contour the labeller or the extractor
  happened to cover along the line. ``kind="midpoint"`` gives the midpoint distance too.
- :func:`orientation_error_rad`: the absolute difference of the orientations modulo pi, in
  [0, pi/2].
- :func:`line_discrepancy`: per frame, the share of the ground-truth line's pixels (its segment
  between its endpoints, sampled every pixel) farther than a tolerance (default
  :data:`DISCREPANCY_TOL_PX` = 10 px, about 0.63 mm on the gel, half the width of a typical
  contact stripe) from the detected (infinite) line; a frame with no detection counts 1. It is 0
  for an exact detection on any contour, and it grows with both the offset and the tilt of the
  detected line over the contour's extent. :func:`discrepancy_rate` is Table I's "Discrepancy rate
  (%)": 100 times its mean over the frames.
- :func:`crest_discrepancy`: the same share taken over the labelled crest pixels themselves. On a
  curved or cornered contour no straight line reaches them all, so it has a floor (the ground-truth
  line's own, about 30 % on our test split): we report it only as a detail.
- :func:`score_frame` gives one frame's errors (:class:`FrameScore`), :func:`table_one` a set of
  frames' Table I numbers: the one definition `vbt eval-extractors` and the segmenter's
  validation share.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from shared.tactile_model import TactileModel

DISCREPANCY_TOL_PX = 10.0  # [px] a ground-truth contour pixel farther than this from the line is an error
CREST_WINDOW_PX = 3  # [px] half-height of the window searched for the crest depth on a column


def wrap_half_turn(angle_rad: float) -> float:
    """An undirected orientation in (-pi/2, pi/2]."""
    a = (float(angle_rad) + math.pi / 2) % math.pi - math.pi / 2  # in [-pi/2, pi/2)
    return math.pi / 2 if a <= -math.pi / 2 + 1e-15 else a


@dataclass(frozen=True, eq=False)
class ContourLine:
    """A straight contour in the tactile image.

    ``center_px`` = [x, y] = [u, v] of the contour's midpoint [px]; ``angle_rad`` its direction
    (x right, y down), modulo pi, stored in (-pi/2, pi/2]; ``length_px`` its extent along the
    direction [px]; ``endpoints_px`` (2, 2) the two ends [[x0, y0], [x1, y1]] when known.
    (``eq=False``: numpy fields make field-wise equality ambiguous.)
    """

    center_px: np.ndarray
    angle_rad: float
    length_px: float = 0.0
    endpoints_px: np.ndarray | None = None

    def __post_init__(self) -> None:
        center = np.array(self.center_px, dtype=float).reshape(-1)
        if center.shape != (2,) or not np.all(np.isfinite(center)):
            raise ValueError(f"center_px must be 2 finite numbers [x, y], got {self.center_px!r}")
        if not math.isfinite(float(self.angle_rad)):
            raise ValueError(f"angle_rad must be finite, got {self.angle_rad!r}")
        length = float(self.length_px)
        if not math.isfinite(length) or length < 0.0:
            raise ValueError(f"length_px must be finite and >= 0, got {self.length_px!r}")
        center.setflags(write=False)
        object.__setattr__(self, "center_px", center)
        object.__setattr__(self, "angle_rad", wrap_half_turn(self.angle_rad))
        object.__setattr__(self, "length_px", length)
        if self.endpoints_px is not None:
            ends = np.array(self.endpoints_px, dtype=float)
            if ends.shape != (2, 2) or not np.all(np.isfinite(ends)):
                raise ValueError(f"endpoints_px must be a finite (2, 2) array, got shape {ends.shape}")
            ends.setflags(write=False)
            object.__setattr__(self, "endpoints_px", ends)

    @property
    def direction(self) -> np.ndarray:
        """Unit vector along the line, (cos a, sin a)."""
        return np.array([math.cos(self.angle_rad), math.sin(self.angle_rad)])

    @property
    def normal(self) -> np.ndarray:
        """Unit normal (-sin a, cos a): the image analogue of r's normal (points toward +v at a = 0)."""
        return np.array([-math.sin(self.angle_rad), math.cos(self.angle_rad)])

    def distance_px(self, points_px: np.ndarray) -> np.ndarray:
        """Unsigned perpendicular distances [px] of points (N, 2) from the (infinite) line."""
        pts = _as_points(points_px, "points_px", min_count=0)
        return np.abs((pts - self.center_px) @ self.normal)

    def v_at(self, u: float) -> float | None:
        """Image row v of the line at column u; None where the line is (numerically) vertical."""
        c = math.cos(self.angle_rad)
        if abs(c) < 1e-9:
            return None
        return float(self.center_px[1] + math.tan(self.angle_rad) * (u - self.center_px[0]))


def _as_points(points_px: np.ndarray, name: str, min_count: int) -> np.ndarray:
    pts = np.asarray(points_px, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError(f"{name} must have shape (N, 2) of [x, y], got {pts.shape}")
    if pts.shape[0] < min_count:
        raise ValueError(f"{name} needs at least {min_count} points, got {pts.shape[0]}")
    if not np.all(np.isfinite(pts)):
        raise ValueError(f"{name} must be finite")
    return pts


def fit_line_weighted(points_px: np.ndarray, weights: np.ndarray | None = None) -> ContourLine:
    """Weighted total least squares line through image points.

    The line passes through the weighted mean along the principal axis of the weighted covariance
    (it minimises the weighted sum of squared perpendicular distances). Its midpoint and length are
    those of the extent of the (positively weighted) points projected on the axis; the endpoints
    lie on the line at the two ends of that extent.

    Raises ValueError for bad shapes, non-finite values, negative weights, or fewer than two
    distinct positively weighted points.
    """
    pts = _as_points(points_px, "points_px", min_count=2)
    if weights is None:
        w = np.ones(pts.shape[0])
    else:
        w = np.asarray(weights, dtype=float)
        if w.shape != (pts.shape[0],):
            raise ValueError(f"weights must have shape ({pts.shape[0]},), got {w.shape}")
        if not np.all(np.isfinite(w)) or np.any(w < 0.0):
            raise ValueError("weights must be finite and non-negative")
        keep = w > 0.0
        pts, w = pts[keep], w[keep]
    w_sum = float(w.sum()) if w.size else 0.0
    if w_sum <= 0.0 or pts.shape[0] < 2:
        raise ValueError("fit_line_weighted needs at least two points with positive weight")
    mean = (w @ pts) / w_sum
    d = pts - mean
    sxx = float(w @ (d[:, 0] * d[:, 0])) / w_sum
    syy = float(w @ (d[:, 1] * d[:, 1])) / w_sum
    sxy = float(w @ (d[:, 0] * d[:, 1])) / w_sum
    if sxx + syy <= 1e-18:
        raise ValueError("fit_line_weighted needs at least two distinct points")
    # Principal axis of the 2 x 2 covariance in closed form.
    angle = 0.5 * math.atan2(2.0 * sxy, sxx - syy)
    direction = np.array([math.cos(angle), math.sin(angle)])
    t = d @ direction
    t_min, t_max = float(t.min()), float(t.max())
    center = mean + direction * (t_min + t_max) / 2.0
    ends = np.stack([mean + direction * t_min, mean + direction * t_max])
    return ContourLine(center_px=center, angle_rad=angle, length_px=t_max - t_min, endpoints_px=ends)


def fit_line_grid(weights: np.ndarray, xs: np.ndarray, ys: np.ndarray) -> ContourLine:
    """:func:`fit_line_weighted` of the points of a grid: point (xs[i], ys[j]) with weight
    ``weights[j, i]`` (>= 0; 0 is no point). The same line from the
    grid's row and column sums, without listing the points: how NNaLF fits its region, where
    listing a region's pixels and fitting them took three times as long.

    Raises ValueError as :func:`fit_line_weighted` does.
    """
    w = np.asarray(weights, dtype=float)
    x, y = np.asarray(xs, dtype=float), np.asarray(ys, dtype=float)
    if w.ndim != 2 or x.shape != (w.shape[1],) or y.shape != (w.shape[0],):
        raise ValueError(f"weights must be (len(ys), len(xs)), got {w.shape} for {x.shape}, {y.shape}")
    # Few whole-grid passes (each costs, with the network's run just before): a NaN or inf in the
    # weights makes their minimum or their sum so; a negative one, the minimum.
    w_x, w_y = w.sum(axis=0), w.sum(axis=1)
    w_sum = float(w_x.sum())
    if not (math.isfinite(w_sum) and math.isfinite(float(x.sum() + y.sum()))):
        raise ValueError("weights, xs and ys must be finite")
    if not float(w.min()) >= 0.0:
        raise ValueError("weights must be finite and non-negative")
    if int(np.count_nonzero(w)) < 2:
        raise ValueError("fit_line_grid needs at least two points with positive weight")
    mean = np.array([w_x @ x, w_y @ y]) / w_sum
    dx, dy = x - mean[0], y - mean[1]
    sxx = float(w_x @ (dx * dx)) / w_sum
    syy = float(w_y @ (dy * dy)) / w_sum
    sxy = float(dy @ (w @ dx)) / w_sum
    if sxx + syy <= 1e-18:
        raise ValueError("fit_line_grid needs at least two distinct points")
    angle = 0.5 * math.atan2(2.0 * sxy, sxx - syy)
    direction = np.array([math.cos(angle), math.sin(angle)])
    t = np.add.outer(dy * direction[1], dx * direction[0])  # each point's position along the line
    t_min = float(np.where(w > 0.0, t, np.inf).min())
    t_max = float(np.where(w > 0.0, t, -np.inf).max())
    center = mean + direction * (t_min + t_max) / 2.0
    ends = np.stack([mean + direction * t_min, mean + direction * t_max])
    return ContourLine(center_px=center, angle_rad=angle, length_px=t_max - t_min, endpoints_px=ends)


def with_extent(line: ContourLine, points_px: np.ndarray) -> ContourLine:
    """The line with its segment set to the extent of points (N >= 1, [x, y]) projected on it.

    The midpoint stays where it was (the labels store it); the endpoints are the projections'
    extremes, the length their distance. The dataset stores a ground-truth line as its midpoint
    and angle, and this gives it back the crest's extent that :func:`line_discrepancy` samples.
    """
    pts = _as_points(points_px, "points_px", min_count=1)
    t = (pts - line.center_px) @ line.direction
    t_min, t_max = float(t.min()), float(t.max())
    ends = np.stack([line.center_px + line.direction * t_min, line.center_px + line.direction * t_max])
    return ContourLine(line.center_px, line.angle_rad, length_px=t_max - t_min, endpoints_px=ends)


def crest_depth(depth_m: np.ndarray, u: float, v: float, window_px: int = CREST_WINDOW_PX) -> float | None:
    """Depth [m] of the contour at image point (u, v): the crest of the stripe on that column.

    The contour is the deepest-pressed line of the stripe (the smallest camera-to-gel distance),
    and a fitted line can sit a pixel or two off it, so we take the minimum over rows
    v - window_px .. v + window_px on column u. To keep that minimum from picking single-pixel
    noise, each row's value is first the median over the columns u - 1, u, u + 1. NaNs (holes in a
    reconstructed depth map) are ignored; None if the window holds none.
    """
    h, w = depth_m.shape
    ui, vi = round(u), round(v)
    rows = slice(max(vi - window_px, 0), min(vi + window_px + 1, h))
    cols = slice(max(ui - 1, 0), min(ui + 2, w))
    patch = depth_m[rows, cols]
    if patch.size == 0:
        return None
    finite = np.isfinite(patch)
    if finite.all() and patch.shape[1] == 3:  # the usual case: the median of three, np.median's
        a, b, c = patch[:, 0], patch[:, 1], patch[:, 2]
        per_row = np.maximum(np.minimum(a, b), np.minimum(np.maximum(a, b), c))
    elif finite.all():  # at the image's edge: np.median, a tenth of np.nanmedian's cost
        per_row = np.median(patch, axis=1)
    elif not finite.any():
        return None
    else:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN rows give NaN, dropped below
            per_row = np.nanmedian(np.where(finite, patch, np.nan), axis=1)
    per_row = per_row[np.isfinite(per_row)]
    return float(per_row.min()) if per_row.size else None


def line_to_features(
    line: ContourLine,
    depth_m: np.ndarray,
    model: TactileModel,
    crest_window_px: int = CREST_WINDOW_PX,
) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Tactile points s1, s2 = (u, v, Z) and contour features xi = E(s1, s2) of a detected line.

    s1, s2 are the line's intersections with the image columns ``model.intrinsics.columns``; Z is
    the crest depth around each (see :func:`crest_depth`). None when the line is (near) vertical,
    when an intersection falls outside the image rows, or when the depth there is missing.
    ``depth_m`` is the (height, width) depth map [m] of the model's intrinsics.
    """
    if not isinstance(line, ContourLine):
        raise ValueError(f"line must be a ContourLine, got {type(line).__name__}")
    k = model.intrinsics
    depth = np.asarray(depth_m)
    if depth.shape != (k.height, k.width):
        raise ValueError(f"depth_m must have shape ({k.height}, {k.width}), got {depth.shape}")
    if not np.issubdtype(depth.dtype, np.floating):
        raise ValueError(f"depth_m must be a float array in metres, got dtype {depth.dtype}")
    if crest_window_px < 0:
        raise ValueError(f"crest_window_px must be >= 0, got {crest_window_px}")
    points = []
    for u in k.columns:
        v = line.v_at(u)
        if v is None or not (0.0 <= v <= k.height - 1):
            return None
        z = crest_depth(depth, u, v, crest_window_px)
        if z is None or z <= 0.0:
            return None
        points.append(np.array([u, v, z]))
    s1, s2 = points
    return s1, s2, model.contour_features(s1, s2)


# --- metrics (Table I) --------------------------------------------------------------------------


def position_error_px(
    line: ContourLine, true_line: ContourLine, kind: Literal["perpendicular", "midpoint"] = "perpendicular"
) -> float:
    """Position error [px] of a detected line against the true one.

    ``"perpendicular"`` (default, see the module docstring): distance of the detected midpoint
    from the true (infinite) line. ``"midpoint"``: distance between the two midpoints.
    """
    if kind == "perpendicular":
        return float(true_line.distance_px(line.center_px[None, :])[0])
    if kind == "midpoint":
        return float(np.linalg.norm(line.center_px - true_line.center_px))
    raise ValueError(f"kind must be 'perpendicular' or 'midpoint', got {kind!r}")


def orientation_error_rad(line: ContourLine, true_line: ContourLine) -> float:
    """Absolute orientation error [rad] modulo pi, in [0, pi/2]."""
    return abs(wrap_half_turn(line.angle_rad - true_line.angle_rad))


def _contour_points(true_contour: np.ndarray) -> np.ndarray:
    arr = np.asarray(true_contour)
    if arr.ndim == 2 and arr.dtype == bool:
        ys, xs = np.nonzero(arr)
        return np.stack([xs, ys], axis=1).astype(float)
    return _as_points(arr, "true_contour", min_count=0)


def _check_tol(tol_px: float) -> None:
    if not tol_px >= 0.0:
        raise ValueError(f"tol_px must be >= 0, got {tol_px}")


def line_pixels(line: ContourLine) -> np.ndarray:
    """Points (N, 2) [x, y] every pixel along a line's segment: between its endpoints, else over
    ``length_px`` centred on its midpoint (the midpoint alone for a zero length)."""
    if line.endpoints_px is not None:
        a, b = line.endpoints_px
    else:
        half = 0.5 * line.length_px * line.direction
        a, b = line.center_px - half, line.center_px + half
    n = max(math.ceil(float(np.linalg.norm(b - a))) + 1, 1)
    return a + np.linspace(0.0, 1.0, n)[:, None] * (b - a)


def line_discrepancy(
    line: ContourLine | None, true_line: ContourLine, tol_px: float = DISCREPANCY_TOL_PX
) -> float:
    """Share in [0, 1] of the ground-truth line's pixels farther than ``tol_px`` from the detected line.

    The ground-truth line is sampled every pixel along its segment (:func:`line_pixels`); the
    detected one is taken as infinite. A missed detection (``line`` None) scores 1.
    """
    _check_tol(tol_px)
    if not isinstance(true_line, ContourLine):
        raise ValueError(f"true_line must be a ContourLine, got {type(true_line).__name__}")
    if line is None:
        return 1.0
    return float(np.mean(line.distance_px(line_pixels(true_line)) > tol_px))


def crest_discrepancy(
    line: ContourLine | None, true_contour: np.ndarray, tol_px: float = DISCREPANCY_TOL_PX
) -> float:
    """Share in [0, 1] of labelled contour pixels farther than ``tol_px`` from the detected line.

    ``true_contour``: the labelled crest pixels, (N, 2) [x, y] or a boolean (H, W) mask. A missed
    detection (``line`` None) scores 1. Raises ValueError if there are no ground-truth pixels. It
    has a floor on curved contours (see the module docstring); Table I uses
    :func:`line_discrepancy`.
    """
    _check_tol(tol_px)
    pts = _contour_points(true_contour)
    if pts.shape[0] == 0:
        raise ValueError("true_contour holds no contour pixels")
    if line is None:
        return 1.0
    return float(np.mean(line.distance_px(pts) > tol_px))


def discrepancy_rate(
    lines: Sequence[ContourLine | None],
    true_lines: Sequence[ContourLine],
    tol_px: float = DISCREPANCY_TOL_PX,
) -> float:
    """Table I's discrepancy rate [%]: 100 x the mean :func:`line_discrepancy` over the frames."""
    if len(lines) != len(true_lines):
        raise ValueError(f"got {len(lines)} lines but {len(true_lines)} ground-truth lines")
    if len(lines) == 0:
        raise ValueError("discrepancy_rate needs at least one frame")
    shares = [line_discrepancy(ln, tl, tol_px) for ln, tl in zip(lines, true_lines, strict=True)]
    return 100.0 * float(np.mean(shares))


@dataclass(frozen=True)
class FrameScore:
    """One frame's Table I errors. ``has_contour``: the frame has a true line; ``detected``: the
    extractor gave a line. ``position_px`` and ``orientation_rad`` are NaN unless both;
    ``discrepancy`` (:func:`line_discrepancy`, 1 for a miss) is NaN without a true line."""

    has_contour: bool
    detected: bool
    position_px: float = math.nan
    orientation_rad: float = math.nan
    discrepancy: float = math.nan


def score_frame(
    line: ContourLine | None, true_line: ContourLine | None, tol_px: float = DISCREPANCY_TOL_PX
) -> FrameScore:
    """The errors of a detected line (None: no detection) against the true one (None: no contour)."""
    if true_line is None:
        return FrameScore(has_contour=False, detected=line is not None)
    discrepancy = line_discrepancy(line, true_line, tol_px)
    if line is None:
        return FrameScore(has_contour=True, detected=False, discrepancy=discrepancy)
    return FrameScore(
        True, True, position_error_px(line, true_line), orientation_error_rad(line, true_line), discrepancy
    )


def _rmse_std(errors: list[float]) -> tuple[float | None, float | None]:
    if not errors:
        return None, None
    e = np.asarray(errors, dtype=float)
    return float(np.sqrt(np.mean(e * e))), float(np.std(e))


def table_one(scores: Sequence[FrameScore]) -> dict[str, float | int | None]:
    """Table I's numbers over frames: position and orientation RMSE and STD over the detected frames
    with a contour, the discrepancy rate [%] over the frames with a contour (a miss counts 100 %),
    the errors' median and 95th percentile (the RMSE is dominated by the rare frame where the wrong
    contour is picked), and the counts. None where no frame qualifies."""
    found = [sc for sc in scores if sc.has_contour and sc.detected]
    pos = [sc.position_px for sc in found]
    ori = [sc.orientation_rad for sc in found]
    disc = [sc.discrepancy for sc in scores if sc.has_contour]
    pos_rmse, pos_std = _rmse_std(pos)
    ori_rmse, ori_std = _rmse_std(ori)
    return {
        "position_rmse_px": pos_rmse,
        "position_std_px": pos_std,
        "orientation_rmse_rad": ori_rmse,
        "orientation_std_rad": ori_std,
        "discrepancy_pct": 100.0 * float(np.mean(disc)) if disc else None,
        "position_median_px": float(np.median(pos)) if pos else None,
        "position_p95_px": float(np.percentile(pos, 95)) if pos else None,
        "orientation_median_rad": float(np.median(ori)) if ori else None,
        "orientation_p95_rad": float(np.percentile(ori, 95)) if ori else None,
        "frames": len(scores),
        "with_contour": len(disc),
        "detected": len(found),
        "missed": len(disc) - len(found),
        "false_detections": sum(1 for sc in scores if not sc.has_contour and sc.detected),
    }


# --- corners (docs/design.md, "Curves and corners") ---------------------------------------------

CORNER_MIN_TURN_RAD = 0.3  # [rad] a smaller change of direction is no corner (the touch world's too)
CORNER_MIN_OFFSET_PX = 5.0  # [px] the crest must leave its end-to-end chord by this much
CORNER_MIN_ARM_PX = 12.0  # [px] each edge must show this much of itself
CORNER_BORDER_PX = 10.0  # [px] the vertex lies at least this far inside the image
# [px] ... and lie this close to its line (the median of its crest pixels): a corner's arms 0.2 to
# 1.4 px on rendered frames at delta 19 to 21 mm, the halves of the 3 cm radius arcs of `s-shape`
# 1.7 to 2.3 px.
CORNER_MAX_BOW_PX = 1.55
CREST_PRESS_M = 0.3e-3  # [m] a crest pixel is pressed at least this far below the gel's rest
CREST_RISE_M = 0.05e-3  # [m] ... and the depth rises by this much within the window across it
CREST_BLUR_PX = 3.0  # [px] the depth map is smoothed by this much first
CREST_SEARCH_PX = 9  # [px] the window (along a row or a column) a crest pixel is the minimum of


def crest_pixels(depth_m: np.ndarray, z_rest: float) -> np.ndarray:
    """Pixels (N, 2) [u, v] on the crest of the pressed stripes: the depth's minimum along a row
    or a column window across which it varies (a stripe's bottom line, in any direction)."""
    import cv2  # OpenCV only where a depth map is searched for corners

    d = np.where(np.isfinite(depth_m), depth_m, z_rest).astype(np.float32)
    d = cv2.GaussianBlur(d, (0, 0), CREST_BLUR_PX)  # a flat contact's bottom gets one middle line
    pressed = d < z_rest - CREST_PRESS_M
    crest = np.zeros(d.shape, dtype=bool)
    for shape in ((1, CREST_SEARCH_PX), (CREST_SEARCH_PX, 1)):
        kernel = np.ones(shape, np.uint8)
        low = cv2.erode(d, kernel, borderType=cv2.BORDER_REPLICATE)
        high = cv2.dilate(d, kernel, borderType=cv2.BORDER_REPLICATE)
        crest |= (d <= low + 1e-7) & (high - d > CREST_RISE_M)
    v, u = np.nonzero(crest & pressed)
    return np.stack([u, v], axis=1).astype(float)


def _wrap_turn(a: float) -> float:
    a = (a + math.pi) % (2.0 * math.pi) - math.pi
    return math.pi if a <= -math.pi + 1e-15 else a


@dataclass(frozen=True, eq=False)
class ImageCorner:
    """A corner of the contour in the image: the vertex [u, v] [px] and its depth [m], the unit
    rays from it along the incoming and the outgoing edge (2, 2) [px], the turn and the outgoing
    heading [rad] (angles from +u toward +v)."""

    vertex_px: np.ndarray
    depth_m: float
    rays: np.ndarray
    turn_rad: float
    heading_rad: float

    def as_array(self) -> np.ndarray:
        """(u, v, Z, turn, heading): ``ContourMeasurement.corner``."""
        return np.array([*self.vertex_px, self.depth_m, self.turn_rad, self.heading_rad])


def _corner_arms(
    pts: np.ndarray, a: np.ndarray, c: np.ndarray, b: np.ndarray
) -> list[tuple[ContourLine, np.ndarray]] | None:
    """The two arms (a line, its far end) of the crest pixels ``pts`` split at ``c`` between the
    ends ``a`` and ``b``, each pixel to the nearer of the segments a-c and c-b; None when an arm
    shows too little of itself or is not straight (a curve split in two bows off its lines)."""

    def seg_distance(p: np.ndarray, s0: np.ndarray, s1: np.ndarray) -> np.ndarray:
        d = s1 - s0
        t = np.clip(((p - s0) @ d) / max(float(d @ d), 1e-12), 0.0, 1.0)
        return np.linalg.norm(p - (s0 + t[:, None] * d), axis=1)

    to_a, to_b = seg_distance(pts, a, c), seg_distance(pts, c, b)
    near_vertex = np.linalg.norm(pts - c, axis=1) < 6.0  # the gel rounds the vertex: fit the arms
    arms = []
    for mine, other, end in ((to_a, to_b, a), (to_b, to_a, b)):
        arm = pts[(mine <= other) & ~near_vertex]
        if len(arm) < CORNER_MIN_ARM_PX:
            return None
        try:
            line = fit_line_weighted(arm)
        except ValueError:
            return None
        if line.length_px < CORNER_MIN_ARM_PX or float(np.median(line.distance_px(arm))) > CORNER_MAX_BOW_PX:
            return None
        arms.append((line, end))
    return arms


def find_corner(depth_m: np.ndarray, model: TactileModel) -> ImageCorner | None:
    """The contour's corner in a depth map [m], or None without one.

    The crest pixels (:func:`crest_pixels`) are split at the one farthest from the chord between
    their two ends (one step of Douglas-Peucker); each part gets a total-least-squares line, and
    their intersection is the vertex; each arm must be straight (a curve split in two is no
    corner). Where that split gives no straight arms, the crest may be a V whose vertex is one of
    those ends (both edges leave the image on one side): each end is tried as the vertex. The
    outgoing edge is the one pointing more along +u (ahead),
    the touch world's rule; the turn is from the incoming edge's direction of travel to it. None
    when the crest barely leaves its chord, an edge shows too little of itself, the turn is below
    ``CORNER_MIN_TURN_RAD``, or the vertex falls outside the image.
    """
    k = model.intrinsics
    depth = np.asarray(depth_m)
    if depth.shape != (k.height, k.width):
        raise ValueError(f"depth_m must have shape ({k.height}, {k.width}), got {depth.shape}")
    pts = crest_pixels(depth, k.z_rest)
    if len(pts) < 2 * CORNER_MIN_ARM_PX:
        return None
    # The crest's two ends: the pixel farthest from the mean, and the one farthest from that.
    a = pts[np.argmax(np.linalg.norm(pts - pts.mean(axis=0), axis=1))]
    b = pts[np.argmax(np.linalg.norm(pts - a, axis=1))]
    ab = b - a
    n_ab = float(np.linalg.norm(ab))
    if n_ab < 2 * CORNER_MIN_ARM_PX:
        return None
    offset = np.abs((pts - a) @ (np.array([-ab[1], ab[0]]) / n_ab))
    if offset.max() < CORNER_MIN_OFFSET_PX:
        return None
    c = pts[int(np.argmax(offset))]
    # Usually the crest's two ends are a and b and the vertex is c. Where both edges leave the
    # image on one side (a corner the sensor sits on, its edges ahead), the vertex is itself the
    # end farthest from the other, and the true ends are the other two: each of the three is
    # tried as the vertex, the usual split first, the first with two straight arms kept.
    for first, vertex_guess, last in ((a, c, b), (a, b, c), (c, a, b)):
        arms = _corner_arms(pts, first, vertex_guess, last)
        if arms is not None:
            break
    else:
        return None
    (l1, e1), (l2, e2) = arms
    d1, d2 = l1.direction, l2.direction
    det = float(d2[0] * d1[1] - d1[0] * d2[1])
    if abs(det) < 1e-6:
        return None
    rhs = l2.center_px - l1.center_px
    t1 = float(d2[0] * rhs[1] - d2[1] * rhs[0]) / det
    vertex = l1.center_px + t1 * d1
    m = CORNER_BORDER_PX  # at the border an edge shows too little of itself to be measured
    if not (m <= vertex[0] < k.width - m and m <= vertex[1] < k.height - m):
        return None
    rays = [d if (end - vertex) @ d >= 0.0 else -d for d, end in ((d1, e1), (d2, e2))]
    angles = [math.atan2(r[1], r[0]) for r in rays]
    out = 1 if math.cos(angles[1]) >= math.cos(angles[0]) else 0
    heading = angles[out]
    turn = _wrap_turn(heading - (angles[1 - out] + math.pi))
    if abs(turn) < CORNER_MIN_TURN_RAD:
        return None
    z = crest_depth(depth, float(vertex[0]), float(vertex[1]), window_px=6)
    if z is None or z <= 0.0:
        return None
    return ImageCorner(vertex, z, np.stack([rays[1 - out], rays[out]]), turn, heading)


def corner_to_features(
    corner: ImageCorner, depth_m: np.ndarray, model: TactileModel
) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool] | None:
    """(s1, s2, xi, extrapolated) at a corner, as the touch world defines them there.

    Each column's point is its crossing with an edge (a ray from the vertex): the incoming edge
    for a column behind the vertex, the outgoing one for a column ahead of it, where the column
    crosses both (the touch world keeps to the edge the sensor is on); a column that
    crosses neither gets the other point's edge extended past the vertex, its depth extrapolated
    linearly from that point's and the vertex's; when neither column crosses one, both get the
    outgoing edge's line at the vertex's depth. An extended edge's row may lie outside the image.
    None when a depth is missing or a line runs along a column.
    """
    k = model.intrinsics
    V = corner.vertex_px
    found: list[tuple[np.ndarray | None, int]] = []
    for u in k.columns:
        best = None
        # A column the vertex is ahead of lies on the incoming edge's side, one it is behind on
        # the outgoing edge's: that edge first (both cross it where the edges open away from the
        # column: past a sharp corner's vertex, or short of one that turns back).
        for which in (0, 1) if V[0] >= u else (1, 0):
            ray = corner.rays[which]
            if abs(ray[0]) < 1e-9 or (u - V[0]) / ray[0] <= 0.0:
                continue
            v = V[1] + ray[1] * (u - V[0]) / ray[0]
            if 0.0 <= v <= k.height - 1:
                best = (v, which)
                break
        if best is None:
            found.append((None, -1))
            continue
        z = crest_depth(depth_m, u, best[0])
        if z is None or z >= k.z_rest - CREST_PRESS_M:  # not on a pressed crest: the arm is wrong
            return None
        found.append((np.array([u, best[0], z]), best[1]))
    (p1, arm1), (p2, arm2) = found
    if p1 is not None and p2 is not None:
        return p1, p2, model.contour_features(p1, p2), False
    reach = 5.0 * k.height  # an extended edge's row may leave the image (a steep edge mid-turn)

    def on_line(u: float, ray: np.ndarray) -> float | None:
        if abs(ray[0]) < 1e-9:
            return None
        v = float(V[1] + ray[1] * (u - V[0]) / ray[0])
        return v if abs(v - k.cy) <= reach else None

    if p1 is None and p2 is None:  # neither column crosses an edge: the outgoing edge's line
        vs = [on_line(u, corner.rays[1]) for u in k.columns]
        if vs[0] is None or vs[1] is None:
            return None
        p1, p2 = (np.array([u, v, corner.depth_m]) for u, v in zip(k.columns, vs, strict=True))
    else:
        seen, arm, missing = (p1, arm1, 1) if p2 is None else (p2, arm2, 0)
        u = k.columns[missing]
        v = on_line(u, corner.rays[arm])
        if seen is None or v is None or abs(seen[0] - V[0]) < 1.0:
            return None
        z = seen[2] + (corner.depth_m - seen[2]) * (u - seen[0]) / (V[0] - seen[0])
        if z <= 0.0:
            return None
        point = np.array([u, v, z])
        p1, p2 = (seen, point) if missing == 1 else (point, seen)
    return p1, p2, model.contour_features(p1, p2), True


def features_with_corner(
    depth_m: np.ndarray,
    found: tuple[np.ndarray, np.ndarray, np.ndarray] | None,
    model: TactileModel,
) -> tuple[np.ndarray | None, tuple[np.ndarray, np.ndarray, np.ndarray] | None, bool]:
    """(corner, (s1, s2, xi), extrapolated): what the segmenter delivers for a frame whose
    extractor found ``found``. Where the depth map shows a corner, each column's crossing with
    one of its edges (a column that crosses none gets the other point's edge extended past the
    vertex), as the touch world defines them, not the extractor's line fitted across both edges;
    elsewhere the extractor's. The segmenter and the measurement of its errors
    (``benchmarks/perception_errors.py``) share it."""
    corner = find_corner(depth_m, model)
    if corner is None:
        return None, found, False
    at_corner = corner_to_features(corner, depth_m, model)
    if at_corner is None:
        return corner.as_array(), found, False
    s1, s2, xi, extrapolated = at_corner
    return corner.as_array(), (s1, s2, xi), extrapolated
