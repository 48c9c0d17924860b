"""One tactile frame to its contour measurement: the one code path of the segmenter service and
of ``vbt extract``, so that a frame gives the same answer through both.

:func:`frame_depth`: the frame's own depth map when it has one (a simulated sensor's), else the
depth reconstructed from its RGB against a no-contact ``background`` with the colour-to-gradient
model (``depth_from_rgb``). :func:`measure_frame`: the extractor's contour line (NNaLF on the RGB,
a classical extractor on the normalised depth), the tactile points s1, s2 and features xi on the
image columns (``line_to_features``), and, with ``corners``, the corner in view and the features
at it (``features_with_corner``, docs/design.md "Curves and corners").

A measurement is in contact only with its features (the estimator needs s1, s2, xi); a frame
without them says why in ``reason``, one of :data:`REASONS`: no contour line was found, or the
line does not give the tactile points (it is (near) vertical, crosses a column outside the image
rows, or the depth there is missing). The segmenter counts these in its health answer and
``vbt extract --json`` prints them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from shared.perception.depth_from_rgb import ColourGradientModel, depth_from_rgb
from shared.perception.extractors import normalise_depth
from shared.perception.lines import ContourLine, features_with_corner, line_to_features
from shared.tactile_model import TactileModel

Features = tuple[np.ndarray, np.ndarray, np.ndarray]
Reason = Literal["no_contour", "no_tactile_points"]
#: Why a frame gives no measurement in contact, in the words of the health answer.
REASONS: dict[str, str] = {
    "no_contour": "no contour line found",
    "no_tactile_points": "a contour line, but not across both image columns inside the rows "
    "(near vertical, or off the image there) or no depth on it",
}


@dataclass(frozen=True)
class FrameMeasurement:
    """What a frame gives: the extractor's ``line`` (sensor pixels, or None), the published
    ``features`` (s1, s2, xi; at a corner the corner's), the ``corner`` (its array, or None),
    whether a corner's point was ``extrapolated``, and the ``reason`` there are no features."""

    line: ContourLine | None
    features: Features | None
    corner: np.ndarray | None
    extrapolated: bool
    reason: Reason | None

    @property
    def contact(self) -> bool:
        """In contact: a measurement with tactile points and features."""
        return self.features is not None


def takes_rgb(extractor: Any) -> bool:
    """Whether the extractor reads the RGB frame (NNaLF) rather than the normalised depth."""
    return getattr(extractor, "input_kind", "depth") == "rgb"


def frame_depth(
    rgb: np.ndarray,
    depth_m: np.ndarray | None,
    background: np.ndarray | None,
    colour_model: ColourGradientModel,
    model: TactileModel,
) -> np.ndarray:
    """The frame's depth [m] (see the module docstring); ValueError without depth or background."""
    if depth_m is not None:
        return depth_m
    if background is None:
        raise ValueError("a frame without depth needs a no-contact background for its depth from RGB")
    return depth_from_rgb(rgb, background, colour_model, model.intrinsics)


def measure_frame(
    rgb: np.ndarray,
    depth_m: np.ndarray,
    extractor: Any,
    model: TactileModel,
    corners: bool = True,
) -> FrameMeasurement:
    """The contour measurement of one frame (see the module docstring). Extractor errors propagate."""
    if takes_rgb(extractor):
        line = extractor.extract_rgb(rgb) if hasattr(extractor, "extract_rgb") else extractor.extract(rgb)
    else:
        line = extractor.extract(normalise_depth(depth_m, model.intrinsics.z_rest))
    found = None if line is None else line_to_features(line, depth_m, model)
    corner, extrapolated = None, False
    if corners:
        corner, found, extrapolated = features_with_corner(depth_m, found, model)
    reason: Reason | None = None
    if found is None:
        reason = "no_contour" if line is None else "no_tactile_points"
    return FrameMeasurement(line, found, corner, bool(extrapolated and found is not None), reason)
