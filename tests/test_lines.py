"""Tests of the line geometry, line -> features, and the Table I metrics (shared/perception/lines.py)."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

from shared.perception.lines import (
    ContourLine,
    crest_depth,
    crest_discrepancy,
    discrepancy_rate,
    fit_line_grid,
    fit_line_weighted,
    line_discrepancy,
    line_pixels,
    line_to_features,
    orientation_error_rad,
    position_error_px,
    with_extent,
    wrap_half_turn,
)
from shared.tactile_model import TactileModel

H, W = 240, 320


@pytest.fixture(scope="module")
def model() -> TactileModel:
    return TactileModel()


def _line_through(p0: np.ndarray, p1: np.ndarray) -> ContourLine:
    d = np.asarray(p1, float) - np.asarray(p0, float)
    return ContourLine(
        center_px=(np.asarray(p0) + np.asarray(p1)) / 2,
        angle_rad=math.atan2(d[1], d[0]),
        length_px=float(np.hypot(*d)),
    )


def _crest_depth_map(s1: np.ndarray, s2: np.ndarray, z_rest: float = 0.022, sigma: float = 8.0) -> np.ndarray:
    """A ridge along the image line s1-s2 whose crest depth goes linearly in u from Z1 to Z2.

    The crest is flat over +-1 px across the line, so that the depth read at a column is exactly
    the crest's there.
    """
    v, u = np.mgrid[0:H, 0:W].astype(float)
    d = (s2[:2] - s1[:2]) / np.linalg.norm(s2[:2] - s1[:2])
    across = np.abs(-(u - s1[0]) * d[1] + (v - s1[1]) * d[0])
    z_crest = s1[2] + (s2[2] - s1[2]) * (u - s1[0]) / (s2[0] - s1[0])
    profile = np.exp(-(np.maximum(across - 1.0, 0.0) ** 2) / (2 * sigma**2))
    return z_rest - (z_rest - z_crest) * profile


# --- ContourLine ----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("angle", "expected"),
    [
        (0.0, 0.0),
        (math.pi, 0.0),
        (-math.pi / 2, math.pi / 2),
        (math.pi / 2, math.pi / 2),
        (3 * math.pi / 4, -math.pi / 4),
    ],
)
def test_angles_are_undirected_in_half_open_range(angle: float, expected: float) -> None:
    assert wrap_half_turn(angle) == pytest.approx(expected, abs=1e-12)
    assert ContourLine(center_px=[1.0, 2.0], angle_rad=angle).angle_rad == pytest.approx(expected, abs=1e-12)


def test_contour_line_geometry() -> None:
    line = ContourLine(center_px=[100.0, 50.0], angle_rad=math.atan2(1.0, 2.0))
    assert line.v_at(102.0) == pytest.approx(51.0)
    np.testing.assert_allclose(line.distance_px(np.array([[100.0, 50.0], [99.0, 52.0]])), [0.0, math.sqrt(5)])
    assert ContourLine(center_px=[10.0, 10.0], angle_rad=math.pi / 2).v_at(5.0) is None
    assert line.center_px.flags.writeable is False


@pytest.mark.parametrize(
    "kwargs",
    [
        {"center_px": [1.0, 2.0, 3.0], "angle_rad": 0.0},
        {"center_px": [np.nan, 2.0], "angle_rad": 0.0},
        {"center_px": [1.0, 2.0], "angle_rad": math.inf},
        {"center_px": [1.0, 2.0], "angle_rad": 0.0, "length_px": -1.0},
        {"center_px": [1.0, 2.0], "angle_rad": 0.0, "endpoints_px": np.zeros(3)},
    ],
)
def test_contour_line_rejects_bad_values(kwargs: dict) -> None:
    with pytest.raises(ValueError):
        ContourLine(**kwargs)


# --- fit_line_weighted ------------------------------------------------------------------------------


@pytest.mark.parametrize("angle", [0.0, 0.35, -1.1, math.pi / 2])
def test_fit_recovers_line_midpoint_and_extent(angle: float) -> None:
    rng = np.random.default_rng(3)
    d = np.array([math.cos(angle), math.sin(angle)])
    n = np.array([-d[1], d[0]])
    center = np.array([150.0, 110.0])
    t = rng.uniform(-60.0, 60.0, 400)
    t[:2] = [-60.0, 60.0]
    pts = center + t[:, None] * d + rng.normal(0.0, 0.3, 400)[:, None] * n
    line = fit_line_weighted(pts)
    assert orientation_error_rad(line, ContourLine(center, angle)) < 2e-3
    assert np.linalg.norm(line.center_px - center) < 0.5
    assert line.length_px == pytest.approx(120.0, abs=1.0)
    assert line.endpoints_px is not None
    np.testing.assert_allclose(line.endpoints_px.mean(axis=0), line.center_px)


def test_fit_weights_zero_out_outliers() -> None:
    x = np.linspace(0.0, 100.0, 51)
    pts = np.concatenate([np.stack([x, 0.5 * x + 10.0], axis=1), [[0.0, 200.0], [100.0, -150.0]]])
    weights = np.concatenate([np.ones(51), [0.0, 0.0]])
    line = fit_line_weighted(pts, weights)
    assert line.angle_rad == pytest.approx(math.atan(0.5), abs=1e-9)
    np.testing.assert_allclose(line.center_px, [50.0, 35.0], atol=1e-9)
    assert fit_line_weighted(pts).angle_rad != pytest.approx(math.atan(0.5), abs=1e-2)


def test_fit_weights_pull_the_line() -> None:
    # Two parallel rows; weighting one 3:1 moves the fitted (horizontal) line three quarters toward it.
    x = np.linspace(0.0, 200.0, 101)
    pts = np.concatenate([np.stack([x, np.zeros_like(x)], 1), np.stack([x, np.full_like(x, 4.0)], 1)])
    w = np.concatenate([np.full(101, 3.0), np.ones(101)])
    line = fit_line_weighted(pts, w)
    assert line.angle_rad == pytest.approx(0.0, abs=1e-12)
    assert line.center_px[1] == pytest.approx(1.0)


@pytest.mark.parametrize(
    ("points", "weights"),
    [
        (np.zeros((5, 3)), None),
        (np.zeros(10), None),
        (np.array([[1.0, 2.0]]), None),
        (np.array([[1.0, 2.0], [np.nan, 3.0]]), None),
        (np.array([[1.0, 2.0], [1.0, 2.0], [1.0, 2.0]]), None),
        (np.array([[1.0, 2.0], [3.0, 4.0]]), np.array([1.0])),
        (np.array([[1.0, 2.0], [3.0, 4.0]]), np.array([1.0, -1.0])),
        (np.array([[1.0, 2.0], [3.0, 4.0]]), np.array([0.0, 0.0])),
    ],
)
def test_fit_rejects_bad_input(points: np.ndarray, weights: np.ndarray | None) -> None:
    with pytest.raises(ValueError):
        fit_line_weighted(points, weights)


@pytest.mark.parametrize("seed", range(6))
def test_grid_fit_is_the_point_fit_of_the_grid(seed: int) -> None:
    rng = np.random.default_rng(seed)
    h, w = 96, 128
    sx, sy = (2.5, 2.5) if seed % 2 else (2.5, 3.0)
    # A stripe at a random angle, some holes and stray pixels: the region's weights.
    v, u = np.mgrid[0:h, 0:w]
    angle = rng.uniform(-math.pi / 2, math.pi / 2)
    dist = np.abs(-(u - rng.uniform(40, 90)) * math.sin(angle) + (v - rng.uniform(30, 70)) * math.cos(angle))
    weights = np.where(dist < rng.uniform(2.0, 8.0), rng.uniform(0.1, 1.0, (h, w)), 0.0)
    weights[rng.random((h, w)) < 0.05] = 0.0
    weights[rng.integers(0, h, 5), rng.integers(0, w, 5)] = 0.3
    xs, ys = (np.arange(w) + 0.5) * sx - 0.5, (np.arange(h) + 0.5) * sy - 0.5
    jj, ii = np.nonzero(weights)
    expected = fit_line_weighted(np.stack([xs[ii], ys[jj]], axis=1), weights[jj, ii])
    got = fit_line_grid(weights, xs, ys)
    assert got.angle_rad == pytest.approx(expected.angle_rad, abs=1e-12)
    np.testing.assert_allclose(got.center_px, expected.center_px, atol=1e-9)
    assert got.length_px == pytest.approx(expected.length_px, abs=1e-9)
    assert got.endpoints_px is not None and expected.endpoints_px is not None
    np.testing.assert_allclose(got.endpoints_px, expected.endpoints_px, atol=1e-9)


@pytest.mark.parametrize(
    "weights",
    [
        np.zeros((4, 5)),
        np.eye(4, 5) * [[1.0], [0.0], [0.0], [0.0]],  # one point
        np.full((4, 5), -1.0),
        np.full((4, 5), np.nan),
        np.ones((4, 4)),  # xs of 5 for 4 columns
        np.ones(5),
    ],
)
def test_grid_fit_rejects_bad_input(weights: np.ndarray) -> None:
    with pytest.raises(ValueError):
        fit_line_grid(weights, np.arange(5.0), np.arange(4.0))


# --- line_to_features -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "xi",
    [
        np.array([0.0, 0.0, 0.0, 0.020]),
        np.array([0.8e-3, 0.25, 0.05, 0.0195]),
        np.array([-1.2e-3, -0.4, -0.08, 0.0205]),
        np.array([0.3e-3, 0.6, 0.1, 0.0190]),
    ],
)
def test_line_to_features_recovers_model_features(model: TactileModel, xi: np.ndarray) -> None:
    s1, s2 = model.points_on_columns(xi)
    depth = _crest_depth_map(s1, s2)
    result = line_to_features(_line_through(s1[:2], s2[:2]), depth, model)
    assert result is not None
    f1, f2, xi_hat = result
    np.testing.assert_allclose(f1, s1, rtol=0, atol=1e-9)
    np.testing.assert_allclose(f2, s2, rtol=0, atol=1e-9)
    np.testing.assert_allclose(xi_hat, xi, rtol=0, atol=1e-9)


def test_line_to_features_reads_the_crest_next_to_the_line(model: TactileModel) -> None:
    # A line 2 px off the crest still reads the crest's depth; a one-pixel noise spike does not count.
    xi = np.array([0.0, 0.1, 0.0, 0.0195])
    s1, s2 = model.points_on_columns(xi)
    depth = _crest_depth_map(s1, s2)
    depth[round(s1[1]) + 1, round(s1[0])] = 0.010
    shift = np.array([0.0, 2.0])
    off = _line_through(s1[:2] + shift, s2[:2] + shift)
    result = line_to_features(off, depth, model)
    assert result is not None
    assert result[0][2] == pytest.approx(s1[2], abs=1e-12)
    assert result[1][2] == pytest.approx(s2[2], abs=1e-12)
    assert result[2][3] == pytest.approx(0.0195, abs=1e-12)


def test_line_to_features_none_when_line_leaves_image_or_no_depth(model: TactileModel) -> None:
    depth = np.full((H, W), 0.021)
    assert line_to_features(ContourLine([160.0, 120.0], math.pi / 2), depth, model) is None
    assert line_to_features(ContourLine([160.0, 120.0], 1.2), depth, model) is None  # v < 0 at u = 80
    assert line_to_features(ContourLine([160.0, 230.0], 0.2), depth, model) is None  # v > 239 at u = 240
    assert line_to_features(ContourLine([160.0, 120.0], 0.0), np.full((H, W), np.nan), model) is None
    assert line_to_features(ContourLine([160.0, 120.0], 0.0), depth, model) is not None


def test_line_to_features_rejects_bad_input(model: TactileModel) -> None:
    line = ContourLine([160.0, 120.0], 0.0)
    with pytest.raises(ValueError, match="shape"):
        line_to_features(line, np.full((120, 160), 0.02), model)
    with pytest.raises(ValueError, match="float"):
        line_to_features(line, np.full((H, W), 20, dtype=np.uint16), model)
    with pytest.raises(ValueError, match="ContourLine"):
        line_to_features((160.0, 120.0, 0.0), np.full((H, W), 0.02), model)  # type: ignore[arg-type]


def test_crest_depth_ignores_nans() -> None:
    depth = np.full((H, W), 0.021)
    depth[118:123, 159:162] = np.nan
    depth[119, :] = 0.020
    assert crest_depth(depth, 160.0, 120.0) == pytest.approx(0.020)


def test_crest_depth_is_the_nan_median_definition() -> None:
    # The fast paths (all finite: median of three, or np.median at the edge) against the plain
    # definition: the minimum over the window's rows of each row's NaN-ignoring median.
    rng = np.random.default_rng(7)
    for trial in range(300):
        depth = rng.uniform(0.019, 0.022, (H, W))
        if trial % 3 == 0:
            depth[rng.random((H, W)) < 0.2] = np.nan
        u, v = float(rng.choice([0, 1, W - 1, rng.uniform(0, W - 1)])), float(rng.uniform(0, H - 1))
        ui, vi = round(u), round(v)
        patch = depth[max(vi - 6, 0) : vi + 7, max(ui - 1, 0) : ui + 2]
        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            rows = np.nanmedian(patch, axis=1)
        rows = rows[np.isfinite(rows)]
        expected = float(rows.min()) if rows.size else None
        assert crest_depth(depth, u, v, 6) == expected


# --- metrics ------------------------------------------------------------------------------------------


def test_position_error_perpendicular_and_midpoint() -> None:
    true = ContourLine([100.0, 100.0], 0.0)
    detected = ContourLine([103.0, 104.0], 0.05)
    assert position_error_px(detected, true) == pytest.approx(4.0)
    assert position_error_px(detected, true, kind="midpoint") == pytest.approx(5.0)
    tilted = ContourLine([0.0, 0.0], math.pi / 4)
    assert position_error_px(ContourLine([0.0, 2.0], 0.0), tilted) == pytest.approx(math.sqrt(2))
    with pytest.raises(ValueError):
        position_error_px(detected, true, kind="area")  # type: ignore[arg-type]


@pytest.mark.parametrize(("a", "b", "err"), [(0.1, -0.1, 0.2), (1.5, -1.5, math.pi - 3.0), (0.3, 0.3, 0.0)])
def test_orientation_error_is_modulo_pi(a: float, b: float, err: float) -> None:
    e = orientation_error_rad(ContourLine([0.0, 0.0], a), ContourLine([5.0, 5.0], b))
    assert e == pytest.approx(err, abs=1e-12)


def test_crest_discrepancy_counts_pixels_beyond_tolerance() -> None:
    x = np.arange(0.0, 100.0)
    truth = np.concatenate([np.stack([x, np.full_like(x, 55.0)], 1), np.stack([x, np.full_like(x, 65.0)], 1)])
    detected = ContourLine([50.0, 50.0], 0.0)
    assert crest_discrepancy(detected, truth, tol_px=10.0) == pytest.approx(0.5)
    assert crest_discrepancy(detected, truth, tol_px=20.0) == 0.0
    assert crest_discrepancy(None, truth) == 1.0
    mask = np.zeros((H, W), dtype=bool)
    mask[55, :100] = True
    mask[65, :100] = True
    assert crest_discrepancy(detected, mask, tol_px=10.0) == pytest.approx(0.5)
    with pytest.raises(ValueError):
        crest_discrepancy(detected, np.zeros((H, W), dtype=bool))
    with pytest.raises(ValueError):
        crest_discrepancy(detected, truth, tol_px=-1.0)


def test_line_pixels_sample_the_segment_every_pixel() -> None:
    seg = ContourLine([50.0, 20.0], 0.0, length_px=10.0, endpoints_px=[[45.0, 20.0], [55.0, 20.0]])
    pts = line_pixels(seg)
    assert pts.shape == (11, 2)
    np.testing.assert_allclose(pts[:, 0], np.arange(45.0, 56.0))
    # Without endpoints: the length centred on the midpoint; a zero length gives the midpoint.
    np.testing.assert_allclose(
        line_pixels(ContourLine([50.0, 20.0], math.pi / 2, length_px=4.0))[[0, -1]],
        [[50.0, 18.0], [50.0, 22.0]],
        atol=1e-12,
    )
    np.testing.assert_allclose(line_pixels(ContourLine([3.0, 4.0], 0.3)), [[3.0, 4.0]])


def test_with_extent_spans_the_points_projected_on_the_line() -> None:
    line = with_extent(ContourLine([50.0, 50.0], 0.0), np.array([[20.0, 53.0], [90.0, 47.0], [60.0, 50.0]]))
    assert line.length_px == pytest.approx(70.0)
    np.testing.assert_allclose(line.endpoints_px, [[20.0, 50.0], [90.0, 50.0]])
    np.testing.assert_allclose(line.center_px, [50.0, 50.0])  # the labelled midpoint is kept


def test_line_discrepancy_is_zero_for_an_exact_line_and_grows_with_offset_and_tilt() -> None:
    truth = ContourLine([100.0, 100.0], 0.0, length_px=200.0, endpoints_px=[[0.0, 100.0], [200.0, 100.0]])
    assert line_discrepancy(truth, truth) == 0.0
    assert line_discrepancy(ContourLine([10.0, 109.0], 0.0), truth) == 0.0  # within 10 px everywhere
    assert line_discrepancy(ContourLine([10.0, 111.0], 0.0), truth) == 1.0
    # Tilted through the midpoint: pixels beyond |x - 100| tan(a) > 10 are errors.
    tilted = ContourLine([100.0, 100.0], math.atan(0.2))
    assert line_discrepancy(tilted, truth) == pytest.approx(100 / 201, abs=0.01)
    assert line_discrepancy(None, truth) == 1.0
    with pytest.raises(ValueError):
        line_discrepancy(truth, truth, tol_px=-1.0)
    with pytest.raises(ValueError):
        line_discrepancy(truth, np.zeros((3, 2)))  # type: ignore[arg-type]


def test_discrepancy_rate_is_the_mean_percentage() -> None:
    truth = ContourLine([50.0, 50.0], 0.0, length_px=100.0, endpoints_px=[[0.0, 50.0], [100.0, 50.0]])
    good, bad = ContourLine([50.0, 50.0], 0.0), ContourLine([50.0, 80.0], 0.0)
    assert discrepancy_rate([good, bad, None, good], [truth] * 4) == pytest.approx(50.0)
    with pytest.raises(ValueError):
        discrepancy_rate([good], [truth, truth])
    with pytest.raises(ValueError):
        discrepancy_rate([], [])
