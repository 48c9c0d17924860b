"""Tests of the classical contour extractors EaLF, EaEF, CaEF (shared/perception/extractors.py).

Synthetic depth images: a ridge with a Gaussian cross-section (sigma 8 px, 1.5 mm deep) along a
known line, crossing the image or ending inside it, a curved (circular) stripe, and the gel at
rest. The real GelSight Mini frames in tests/data/ (RGB only) are checked through a pseudo-depth.
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from shared.perception.extractors import (
    EXTRACTORS,
    BinariseParams,
    Extractor,
    binarise,
    make_extractor,
    morphological_skeleton,
    normalise_depth,
)
from shared.perception.lines import ContourLine, line_to_features, orientation_error_rad, position_error_px
from shared.tactile_model import TactileModel

H, W = 240, 320
Z_REST = 0.022
NAMES = ("ealf", "eaef", "caef")
REAL_DIR = Path(__file__).parent / "data" / "gelsight-mini-real"


def ridge_depth(
    center: tuple[float, float],
    angle: float,
    half_length: float | None = None,
    depth_m: float = 1.5e-3,
    sigma_px: float = 8.0,
    noise_m: float = 0.0,
    seed: int = 0,
) -> np.ndarray:
    """Depth [m] of a ridge pressed along a line (a segment of +-half_length px if given)."""
    v, u = np.mgrid[0:H, 0:W].astype(float)
    du, dv = u - center[0], v - center[1]
    along = du * math.cos(angle) + dv * math.sin(angle)
    across = -du * math.sin(angle) + dv * math.cos(angle)
    beyond = (
        np.zeros_like(along) if half_length is None else along - np.clip(along, -half_length, half_length)
    )
    depth = Z_REST - depth_m * np.exp(-(beyond**2 + across**2) / (2 * sigma_px**2))
    if noise_m > 0.0:
        depth = depth + np.random.default_rng(seed).normal(0.0, noise_m, depth.shape)
    return depth


def arc_depth(
    center: tuple[float, float], radius: float, depth_m: float = 1.5e-3, sigma_px: float = 8.0
) -> np.ndarray:
    v, u = np.mgrid[0:H, 0:W].astype(float)
    dist = np.hypot(u - center[0], v - center[1]) - radius
    return Z_REST - depth_m * np.exp(-(dist**2) / (2 * sigma_px**2))


@pytest.fixture(scope="module", params=NAMES)
def extractor(request: pytest.FixtureRequest) -> Extractor:
    return make_extractor(request.param)


# Straight ridges (centre, angle) crossing the image, including the axis-aligned and steep cases.
CROSSING = [
    ((160.0, 120.0), 0.0),
    ((150.0, 130.0), 0.4),
    ((175.0, 105.0), -0.7),
    ((140.0, 120.0), 1.2),
    ((160.0, 120.0), math.pi / 2),
    ((190.0, 140.0), -0.15),
]
SEGMENTS = [((160.0, 120.0), 0.0), ((140.0, 110.0), 0.6), ((180.0, 130.0), -1.0), ((150.0, 125.0), 1.45)]


@pytest.mark.parametrize(("center", "angle"), CROSSING)
def test_clean_crossing_ridge(extractor: Extractor, center: tuple[float, float], angle: float) -> None:
    line = extractor.extract(normalise_depth(ridge_depth(center, angle)))
    assert line is not None
    truth = ContourLine(center, angle)
    assert position_error_px(line, truth) < 1.5
    assert orientation_error_rad(line, truth) < 0.01


@pytest.mark.parametrize(("center", "angle"), SEGMENTS)
def test_clean_segment_ridge_midpoint(
    extractor: Extractor, center: tuple[float, float], angle: float
) -> None:
    line = extractor.extract(normalise_depth(ridge_depth(center, angle, half_length=70.0)))
    assert line is not None
    truth = ContourLine(center, angle, length_px=140.0)
    assert position_error_px(line, truth) < 1.5
    assert position_error_px(line, truth, kind="midpoint") < 3.0
    assert orientation_error_rad(line, truth) < 0.01
    assert 120.0 < line.length_px < 260.0  # skeleton extent or ellipse major axis: the segment's scale


@pytest.mark.parametrize("seed", range(3))
def test_robust_to_depth_noise_and_specks(extractor: Extractor, seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    center = (160.0 + rng.uniform(-30, 30), 120.0 + rng.uniform(-20, 20))
    angle = rng.uniform(-0.9, 0.9)
    # Noise of 0.1 mm rms (7 % of the indentation) and a few deep one-pixel specks (dust).
    depth = ridge_depth(center, angle, half_length=None if seed % 2 else 80.0, noise_m=1e-4, seed=seed)
    ys, xs = rng.integers(0, H, 15), rng.integers(0, W, 15)
    depth[ys, xs] = Z_REST - 1.2e-3
    line = extractor.extract(normalise_depth(depth))
    assert line is not None
    truth = ContourLine(center, angle)
    assert position_error_px(line, truth) < 2.0
    assert orientation_error_rad(line, truth) < 0.02


def test_curved_stripe(extractor: Extractor) -> None:
    # Arc of radius 400 px whose top (tangent angle 0) is at (160, 120); its chord across the
    # image sags 32 px. By symmetry the line is horizontal and centred on u = 160, somewhere
    # between the arc's top and its chord.
    line = extractor.extract(normalise_depth(arc_depth((160.0, 520.0), 400.0)))
    assert line is not None
    assert abs(line.angle_rad) < 0.02
    assert abs(line.center_px[0] - 160.0) < 3.0
    assert 118.0 < line.center_px[1] < 152.0


def test_no_contact_gives_none(extractor: Extractor) -> None:
    rng = np.random.default_rng(7)
    at_rest = Z_REST + rng.normal(0.0, 2e-5, (H, W))
    assert extractor.extract(normalise_depth(at_rest)) is None
    assert extractor.extract(np.zeros((H, W), np.uint8)) is None
    assert extractor.extract(np.full((H, W), 200, np.uint8)) is None  # pressed all over: no contour
    faint = ridge_depth((160.0, 120.0), 0.3, depth_m=1e-4)  # 0.1 mm: below the contact level
    assert extractor.extract(normalise_depth(faint)) is None


@pytest.mark.parametrize(
    "image",
    [
        np.zeros((H, W), np.float32),
        np.zeros((H, W, 3), np.uint8),
        np.zeros((8, 8), np.uint8),
        np.zeros(W, np.uint8),
    ],
)
def test_bad_images_raise(extractor: Extractor, image: np.ndarray) -> None:
    with pytest.raises(ValueError):
        extractor.extract(image)


def test_bad_image_type_raises(extractor: Extractor) -> None:
    with pytest.raises(ValueError):
        extractor.extract([[0] * W] * H)  # type: ignore[arg-type]


def test_ridge_features_through_line_to_features(extractor: Extractor) -> None:
    # End to end: depth image of a straight contour -> extractor -> s1, s2, xi.
    model = TactileModel()
    xi = np.array([0.5e-3, 0.3, 0.0, 0.0205])
    s1, s2 = model.points_on_columns(xi)
    center = (s1[:2] + s2[:2]) / 2
    angle = math.atan2(s2[1] - s1[1], s2[0] - s1[0])
    depth = ridge_depth(tuple(center), angle, depth_m=Z_REST - xi[3])
    line = extractor.extract(normalise_depth(depth))
    assert line is not None
    result = line_to_features(line, depth, model)
    assert result is not None
    xi_hat = result[2]
    assert abs(xi_hat[0] - xi[0]) < 0.05e-3  # r within 0.05 mm (under a pixel)
    assert abs(xi_hat[1] - xi[1]) < 0.01
    assert abs(xi_hat[2] - xi[2]) < 0.01
    assert abs(xi_hat[3] - xi[3]) < 2e-6


# --- pieces ------------------------------------------------------------------------------------------


def test_normalise_depth_maps_indentation_to_brightness() -> None:
    depth = ridge_depth((160.0, 120.0), 0.0, depth_m=2e-3)
    img = normalise_depth(depth)
    assert img.dtype == np.uint8 and img.shape == (H, W)
    assert img[120, 160] == 255 and img[0, 0] == 0
    # Shallow contact and noise are not stretched to full range.
    assert abs(int(normalise_depth(ridge_depth((160.0, 120.0), 0.0, depth_m=0.5e-3))[120, 160]) - 128) <= 1
    depth_nan = depth.copy()
    depth_nan[:10] = np.nan
    assert normalise_depth(depth_nan)[:10].max() == 0
    # z_rest=None: the median as the rest level (an unknown offset).
    np.testing.assert_array_equal(normalise_depth(depth + 0.003, z_rest=None), img)
    with pytest.raises(ValueError):
        normalise_depth(np.zeros((H, W), np.uint8))
    with pytest.raises(ValueError):
        normalise_depth(np.zeros((2, H, W)))
    with pytest.raises(ValueError):
        normalise_depth(depth, min_full_scale_m=0.0)


def test_binarise_keeps_the_stripe_and_drops_specks() -> None:
    img = normalise_depth(ridge_depth((160.0, 120.0), 0.0))
    img[10:13, 10:13] = 255  # a 3 x 3 speck: survives the opening, not the region filter
    img[200:210, 20:32] = 255  # a 120-px artefact: under min_region_px
    mask = binarise(img)
    assert mask is not None and mask.dtype == np.uint8
    assert mask[120, :].all() and not mask[10:13, 10:13].any() and not mask[200:210, 20:32].any()
    rows = np.flatnonzero(mask[:, 160])
    assert abs(rows.mean() - 120.0) < 0.5
    assert binarise(img, BinariseParams(min_region_px=1, min_region_share=0.0))[205, 25] == 255  # type: ignore[index]


def test_skeleton_of_a_bar_is_its_centre_line() -> None:
    mask = np.zeros((H, W), np.uint8)
    mask[100:121, 40:281] = 255
    skeleton = morphological_skeleton(mask)
    ys, xs = np.nonzero(skeleton)
    assert np.all(mask[ys, xs] == 255)
    central = (xs > 60) & (xs < 260)
    assert np.all(ys[central] == 110)
    full = morphological_skeleton(np.full((H, W), 255, np.uint8))  # no medial axis, and no endless loop
    assert not full.any()


def test_registry_and_factory() -> None:
    assert set(NAMES) <= set(EXTRACTORS)
    for name in NAMES:
        e = make_extractor(name)
        assert isinstance(e, Extractor) and e.name == name
    assert make_extractor(" EaLF ").name == "ealf"
    assert make_extractor("caef", min_distance_px=4.0).min_distance_px == 4.0  # type: ignore[attr-defined]
    with pytest.raises(ValueError, match=r"unknown extractor 'hough'.*caef"):
        make_extractor("hough")
    with pytest.raises(TypeError):
        EXTRACTORS["x"] = make_extractor  # type: ignore[index]


# --- real GelSight Mini frames (RGB only) ----------------------------------------------------------

# Orientation [rad] of the contact stripe in each frame, read off the images by eye (they are
# unlabelled): the axis of the colour-change footprint, which is what the pseudo-depth below shows.
# In edge_30 the cube's edge itself (the crest) leans the other way, to 1.62 rad: the depth
# reconstructed from RGB puts it there for every method (tests/test_perception_cli.py).
REAL_EDGE_ANGLES = {"edge_25": 0.11, "edge_30": 1.53, "edge_35": 0.08, "edge_40": 0.0, "edge_45": -0.015}


def _pseudo_depth_u8(rgb: np.ndarray, background: np.ndarray) -> np.ndarray:
    """Colour change from the background as a stand-in for depth, normalised to [0, 255].

    The slow illumination drift between frames is removed (a wide Gaussian high-pass): a
    reconstructed depth map would not have it, and in edge_35 it is a larger region than the stripe.
    """
    diff = np.linalg.norm(rgb.astype(np.float32) - background.astype(np.float32), axis=2)
    diff = np.clip(diff - cv2.GaussianBlur(diff, (0, 0), 25), 0.0, None)
    return np.rint(diff * (255.0 / max(float(diff.max()), 1.0))).astype(np.uint8)


@pytest.mark.skipif(not (REAL_DIR / "background.png").exists(), reason="real GelSight frames not present")
def test_real_frames_sanity(extractor: Extractor) -> None:
    background = cv2.imread(str(REAL_DIR / "background.png"))
    assert extractor.extract(_pseudo_depth_u8(background, background)) is None
    for stem, angle in REAL_EDGE_ANGLES.items():
        path = REAL_DIR / f"{stem}_unlabeled.png"
        if not path.exists():
            continue
        line = extractor.extract(_pseudo_depth_u8(cv2.imread(str(path)), background))
        assert line is not None, stem
        assert 0 <= line.center_px[0] < W and 0 <= line.center_px[1] < H, stem
        assert orientation_error_rad(line, ContourLine([0.0, 0.0], angle)) < 0.06, stem
