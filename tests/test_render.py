"""Tests of the GelSight Mini-like renderer (shared/perception/render.py)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from shared.perception import render as render_module
from shared.perception.render import (
    Bump,
    RenderParams,
    RidgeProfile,
    TactileFrame,
    TactileRenderer,
    ball_depth_map,
    calibration_presses,
    random_render_params,
    ridge_depth_map,
)
from shared.tactile_model import SensorIntrinsics, TactileModel

REAL = Path(__file__).parent / "data" / "gelsight-mini-real"
K = SensorIntrinsics()


@pytest.fixture(scope="module")
def model() -> TactileModel:
    return TactileModel(K)


@pytest.fixture(scope="module")
def renderer(model: TactileModel) -> TactileRenderer:
    return TactileRenderer(K, RenderParams(), np.random.default_rng(3), model=model)


def crest_from_features(model: TactileModel, xi: np.ndarray, extend: float = 3.0) -> np.ndarray:
    """A straight crest with features xi, running well past both image columns."""
    s1, s2 = model.points_on_columns(xi)
    X1, X2 = model.back_project(s1), model.back_project(s2)
    return np.array([X1 + (X1 - X2) * extend, X2 + (X2 - X1) * extend])


def straight_ridge(model: TactileModel, xi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    crest = crest_from_features(model, xi)
    dm = ridge_depth_map([crest], RidgeProfile(0.002, 0.004, "rounded"), K, plane_depth=xi[3] + 0.002)
    return crest, dm


def real_rgb(name: str) -> np.ndarray:
    img = cv2.imread(str(REAL / name))
    assert img is not None, name
    return img[..., ::-1]


def highpass_std(img: np.ndarray, mask: np.ndarray) -> np.ndarray:
    f = img.astype(np.float32)
    hp = f - cv2.GaussianBlur(f, (0, 0), 1.5)
    return hp[mask].std(axis=0)


# --- geometry ---------------------------------------------------------------------------------


def test_ridge_depth_map_follows_the_height_field() -> None:
    crest = np.array([[-0.02, 0.0, 0.021], [0.02, 0.0, 0.021]])
    dm = ridge_depth_map([crest], RidgeProfile(0.003, 0.006, "triangular"), K)
    assert dm.shape == (K.height, K.width) and dm.dtype == np.float32
    v = np.arange(K.height)
    for u in (40, 160, 300):
        Z = dm[:, u].astype(float)
        ok = np.isfinite(Z)
        Y = (v - K.cy) * Z / K.f
        # Triangular: Z = Z_crest + height * |Y| / half-width, along each pixel's own ray.
        np.testing.assert_allclose(Z[ok], 0.021 + 0.003 * np.abs(Y[ok]) / 0.003, atol=2e-6)
        assert np.isinf(Z[~ok]).all() and ok.sum() > 50
    assert dm[int(K.cy), 160] == pytest.approx(0.021, abs=1e-7)


def test_ridge_profiles_plane_and_bumps() -> None:
    crest = np.array([[-0.02, 0.0, 0.021], [0.02, 0.0, 0.021]])
    for shape in ("rounded", "trapezoid", "triangular"):
        dm = ridge_depth_map([crest], RidgeProfile(0.002, 0.004, shape), K, plane_depth=0.023)
        assert np.all(np.isfinite(dm)) and dm.max() == pytest.approx(0.023, abs=1e-7)
        assert dm[int(K.cy), 160] == pytest.approx(0.021, abs=1e-7)
    flat = ridge_depth_map([crest], RidgeProfile(0.002, 0.004, "trapezoid", top_fraction=0.5), K)
    # Trapezoid: flat top within a quarter of the width of the crest.
    assert np.allclose(flat[int(K.cy) - 5 : int(K.cy) + 6, 160], 0.021, atol=1e-7)
    bump = Bump(apex=(0.0, 0.0, 0.0212), radius=0.003)
    dm = ridge_depth_map([], [], K, plane_depth=0.023, bumps=[bump])
    assert dm[int(K.cy), int(K.cx)] == pytest.approx(0.0212, abs=1e-7)
    assert dm[0, 0] == pytest.approx(0.023)


def _full_image_ridge(crest: np.ndarray, profile: RidgeProfile, iterations: int = 4) -> np.ndarray:
    """The fixed point of ridge_depth_map on every pixel, in float64 (no pixel box)."""
    ax, ay = render_module._pixel_rays(K)
    lo, hi = float(crest[:, 2].min()), float(crest[:, 2].max()) + profile.height
    z_eval = np.full(ax.shape, min(max(K.z_rest, lo), hi))
    for _ in range(iterations):
        z = render_module._ridge_surface(ax, ay, z_eval, crest, profile, (lo, hi), K.f)
        z_eval = np.clip(np.where(np.isfinite(z), z, hi), lo, hi)
    return z


@pytest.mark.parametrize(
    "crest",
    [
        np.array([[-0.012, -0.008, 0.0212], [0.012, 0.008, 0.0206]]),  # diagonal, tilted in depth
        np.array([[-0.004, 0.006, 0.0210], [0.0, 0.0075, 0.0210], [0.005, 0.011, 0.0214]]),  # at the border
        np.array([[0.001, -0.02, 0.0208], [0.002, 0.02, 0.0208]]),  # vertical, beyond the image
    ],
)
def test_ridge_depth_map_box_and_float32_match_the_full_image(crest: np.ndarray) -> None:
    profile = RidgeProfile(0.003, 0.005, "rounded", asymmetry=0.2)
    dm = ridge_depth_map([crest], profile, K).astype(float)
    ref = _full_image_ridge(crest, profile)
    assert (np.isfinite(dm) == np.isfinite(ref)).mean() > 0.9995
    both = np.isfinite(dm) & np.isfinite(ref)
    assert both.sum() > 200
    assert np.quantile(np.abs(dm[both] - ref[both]), 0.999) < 1e-6


def test_ridge_flat_ends_and_asymmetry() -> None:
    crest = np.array([[-0.003, 0.0, 0.021], [0.003, 0.0, 0.021]])
    round_end = ridge_depth_map([crest], RidgeProfile(0.002, 0.004, "triangular", end_caps="round"), K)
    flat_end = ridge_depth_map([crest], RidgeProfile(0.002, 0.004, "triangular", end_caps="flat"), K)
    u_end = int(K.cx + K.f * 0.003 / 0.021) + 3  # just past the crest's end
    assert np.isfinite(round_end[int(K.cy), u_end]) and np.isinf(flat_end[int(K.cy), u_end])
    skew = ridge_depth_map([crest], RidgeProfile(0.002, 0.004, "triangular", asymmetry=0.5), K)
    col = skew[:, 160]
    below, above = np.isfinite(col[int(K.cy) :]).sum(), np.isfinite(col[: int(K.cy)]).sum()
    # The crest runs along +x, so its left (positive cross product, image rows v > cy) is wider.
    assert below > 2 * above


def test_ball_depth_map() -> None:
    dm = ball_depth_map((100.0, 150.0), 0.003, 0.0008, K)
    assert dm.shape == (K.height, K.width) and dm.dtype == np.float32
    assert dm[150, 100] == pytest.approx(K.z_rest - 0.0008, abs=2e-6)
    assert np.unravel_index(np.argmin(dm), dm.shape) == (150, 100)
    assert np.isinf(dm[0, 319])


# --- rendering --------------------------------------------------------------------------------


def test_frame_shapes_dtypes_and_mask(renderer: TactileRenderer, model: TactileModel) -> None:
    xi = np.array([0.0004, 0.2, 0.0, 0.0205])
    crest, dm = straight_ridge(model, xi)
    frame = renderer.render(dm, target_contour_C=crest)
    assert isinstance(frame, TactileFrame)
    assert frame.rgb.shape == (240, 320, 3) and frame.rgb.dtype == np.uint8
    assert frame.depth.shape == (240, 320) and frame.depth.dtype == np.float32
    assert frame.contact_mask.shape == (240, 320) and frame.contact_mask.dtype == bool
    assert frame.contour_px.ndim == 2 and frame.contour_px.shape[1] == 2 and len(frame.contour_px) > 100
    assert frame.s1.shape == (3,) and frame.s2.shape == (3,) and frame.xi.shape == (4,) and frame.has_line
    # Contact exactly where the object passes the gel's rest surface; the gel is pressed there.
    np.testing.assert_array_equal(frame.contact_mask, (K.z_rest - dm) > 0)
    assert np.all(frame.depth[frame.contact_mask] < K.z_rest)
    assert np.all(frame.depth <= K.z_rest + 1e-4) and frame.depth.min() >= dm.min() - 1e-7
    # The image changes where the gel is pressed.
    diff = np.abs(frame.rgb.astype(float) - renderer.background).max(axis=2)
    assert diff[frame.contact_mask].mean() > 20 > diff[~frame.contact_mask].mean()


def test_no_contact_gives_the_background(renderer: TactileRenderer) -> None:
    for dm in (np.full((240, 320), np.inf, np.float32), np.full((240, 320), 0.0235, np.float32)):
        frame = renderer.render(dm)
        assert not frame.contact_mask.any()
        assert np.all(frame.depth == np.float32(K.z_rest))
        assert len(frame.contour_px) == 0 and np.all(np.isnan(frame.xi)) and not frame.has_line
        residual = frame.rgb.astype(float) - renderer.background
        assert abs(residual.mean()) < 0.5 and residual.std() < 5.0


@pytest.mark.parametrize(
    "xi",
    [
        np.array([0.0, 0.0, 0.0, 0.020]),
        np.array([0.0006, 0.3, 0.0, 0.0205]),
        np.array([-0.0010, -0.5, 0.0, 0.0210]),
        np.array([0.0003, 0.1, 0.05, 0.0204]),
    ],
)
def test_ground_truth_line_matches_the_crest(
    renderer: TactileRenderer, model: TactileModel, xi: np.ndarray
) -> None:
    crest, dm = straight_ridge(model, xi)
    frame = renderer.render(dm, target_contour_C=crest)
    assert frame.has_line
    assert frame.s1[0] == K.columns[0] and frame.s2[0] == K.columns[1]
    r, beta, alpha, delta = frame.xi
    assert r == pytest.approx(xi[0], abs=2e-6)
    assert beta == pytest.approx(xi[1], abs=1e-4)
    # Z is the gel's depth at the crest (the gel conforms there): within 50 um of the crest's.
    assert delta == pytest.approx(xi[3], abs=5e-5)
    assert alpha == pytest.approx(xi[2], abs=0.02)
    # The contour pixels lie on the projected crest line.
    s1, s2 = model.points_on_columns(xi)
    d = s2[:2] - s1[:2]
    n = np.array([-d[1], d[0]]) / np.hypot(*d)
    assert np.abs((frame.contour_px - s1[:2]) @ n).max() < 0.05
    # The rendered crest (the gel's deepest row) is where the line says, on both columns.
    for s in (frame.s1, frame.s2):
        u = int(s[0])
        assert abs(np.argmin(frame.depth[:, u]) - s[1]) <= 1.0


def test_ground_truth_nan_when_the_crest_misses_a_column(renderer: TactileRenderer) -> None:
    short = np.array([[-0.001, 0.0, 0.0205], [0.003, 0.0, 0.0205]])  # u from 143 to 211 only
    dm = ridge_depth_map([short], RidgeProfile(0.002, 0.004), K)
    frame = renderer.render(dm, target_contour_C=short)
    assert frame.contact_mask.any() and len(frame.contour_px) > 0
    assert np.all(np.isnan(frame.s1)) and np.all(np.isnan(frame.xi))
    # A crest beyond the gel (no contact on the columns) has no line either.
    far = np.array([[-0.02, 0.0, 0.0225], [0.02, 0.0, 0.0225]])
    frame = renderer.render(ridge_depth_map([far], RidgeProfile(0.002, 0.004), K), target_contour_C=far)
    assert not frame.contact_mask.any() and not frame.has_line and len(frame.contour_px) == 0


def test_determinism_with_a_seed(model: TactileModel) -> None:
    crest, dm = straight_ridge(model, np.array([0.0, 0.1, 0.0, 0.0205]))
    a = TactileRenderer(K, rng=np.random.default_rng(7), model=model).render(dm, crest)
    b = TactileRenderer(K, rng=np.random.default_rng(7), model=model).render(dm, crest)
    c = TactileRenderer(K, rng=np.random.default_rng(8), model=model).render(dm, crest)
    np.testing.assert_array_equal(a.rgb, b.rgb)
    np.testing.assert_array_equal(a.depth, b.depth)
    np.testing.assert_array_equal(a.xi, b.xi)
    assert not np.array_equal(a.rgb, c.rgb)
    p1 = random_render_params(np.random.default_rng(1))
    assert p1 == random_render_params(np.random.default_rng(1)) and p1 != RenderParams()


def test_statistics_match_the_real_sensor(renderer: TactileRenderer, model: TactileModel) -> None:
    real_bg = real_rgb("background.png").astype(np.float64)
    frame = renderer.render(np.full((240, 320), np.inf, np.float32))
    # Mean colour of the background, and its shading (per-channel std across the image).
    np.testing.assert_allclose(frame.rgb.reshape(-1, 3).mean(0), real_bg.reshape(-1, 3).mean(0), atol=3.0)
    np.testing.assert_allclose(frame.rgb.reshape(-1, 3).std(0), real_bg.reshape(-1, 3).std(0), rtol=0.1)
    # Camera noise: the high-pass residual on the real contact frames, away from the contact.
    flat = np.zeros((240, 320), bool)
    flat[150:230, 20:300] = True  # below the stripes of edge_40 and edge_45
    real_noise = [highpass_std(real_rgb(f"edge_{n}_unlabeled.png"), flat) for n in (40, 45)]
    lo, hi = np.min(real_noise, axis=0), np.max(real_noise, axis=0)
    ours = highpass_std(frame.rgb, flat)
    assert np.all(ours > 0.8 * lo) and np.all(ours < 1.25 * hi), (ours, lo, hi)
    # A pressed edge: colour range like the real edge frames (saturating blue, deep red shadow).
    crest, dm = straight_ridge(model, np.array([0.0, 0.0, 0.0, 0.0205]))
    edge = renderer.render(dm, crest).rgb.reshape(-1, 3)
    real_edge = real_rgb("edge_40_unlabeled.png").reshape(-1, 3)
    assert edge[:, 2].max() >= 250 and real_edge[:, 2].max() >= 250
    assert edge[:, 0].min() < real_bg[..., 0].min() - 10


def test_calibration_presses(renderer: TactileRenderer) -> None:
    frames, backgrounds = calibration_presses(3, np.random.default_rng(0), renderer)
    assert len(frames) == len(backgrounds) == 3
    for f, bg in zip(frames, backgrounds, strict=True):
        assert f.contact_mask.any() and f.depth.min() < K.z_rest - 2e-4
        assert bg.shape == (240, 320, 3) and bg.dtype == np.uint8


def test_bad_input_raises(renderer: TactileRenderer) -> None:
    good = np.full((240, 320), np.inf, np.float32)
    with pytest.raises(ValueError):
        renderer.render(good[:-1])
    with pytest.raises(ValueError):
        renderer.render(np.full((240, 320), np.nan, np.float32))
    with pytest.raises(ValueError):
        renderer.render(np.zeros((240, 320), np.float32))
    with pytest.raises(ValueError):
        renderer.render(np.ones((240, 320), np.int32))
    with pytest.raises(ValueError):
        renderer.render(good, target_contour_C=np.zeros((3, 2)))
    with pytest.raises(ValueError):
        ridge_depth_map([np.zeros((3, 2))], RidgeProfile(0.002, 0.004), K)
    with pytest.raises(ValueError):
        ridge_depth_map([np.array([[0, 0, 0.02], [0.001, 0, -0.02]])], RidgeProfile(0.002, 0.004), K)
    with pytest.raises(ValueError):
        ridge_depth_map([np.array([[0, 0, 0.02], [0.001, 0, 0.02]])], [], K)
    with pytest.raises(ValueError):
        ridge_depth_map(np.array([[0, 0, 0.02], [0.001, 0, 0.02]]), RidgeProfile(0.002, 0.004), K)
    with pytest.raises(ValueError):
        RidgeProfile(-0.001, 0.004)
    with pytest.raises(ValueError):
        RidgeProfile(0.001, 0.004, "square")  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        RenderParams(noise_std=(1.0, -1.0, 1.0))
    with pytest.raises(ValueError):
        ball_depth_map((100.0, 100.0), 0.003, -0.001, K)
    with pytest.raises(ValueError):
        TactileRenderer(K, background=np.zeros((240, 320, 3), np.float32))
