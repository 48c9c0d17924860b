"""The extractors on the five real GelSight Mini frames, against their hand labels
(tests/data/gelsight-mini-real/labels.json, method in LABELS.md; benchmarks/real_frames.py).

The shipped NNaLF must meet the paper's Table I figures on them (position RMSE 10.4 px,
orientation RMSE 0.034 rad); the labels themselves are checked against the crest of the depth
reconstructed from RGB, an independent reading of the same frames.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from tests.helpers import load_benchmark

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "tests" / "data" / "gelsight-mini-real"
FRAMES = [f"edge_{n}_unlabeled.png" for n in (25, 30, 35, 40, 45)]
# The paper's Table I, NNaLF: the target on real frames, met by the shipped weights (see the
# weights' README for today's figures).
POSITION_RMSE_PX = 10.4
ORIENTATION_RMSE_RAD = 0.034

pytestmark = pytest.mark.skipif(
    not all((DATA / name).exists() for name in [*FRAMES, "background.png", "labels.json"]),
    reason="real GelSight frames or their labels not present",
)


def test_every_frame_is_labelled_in_the_extractors_convention() -> None:
    bench = load_benchmark("real_frames")
    labels = bench.load_labels(DATA)
    assert sorted(labels) == FRAMES
    for name, line in labels.items():
        assert -math.pi / 2 < line.angle_rad <= math.pi / 2, name
        assert line.endpoints_px is not None and 150.0 < line.length_px < 175.0, name  # a 10 mm cube edge
        # The midpoint lies on the line between its ends.
        assert np.allclose(line.endpoints_px.mean(axis=0), line.center_px, atol=0.1), name
        assert line.distance_px(line.endpoints_px).max() < 0.1, name
    # edge_30's crest is near vertical and leans to negative angles (x falls as y grows).
    assert -1.56 < labels["edge_30_unlabeled.png"].angle_rad < -1.50


def test_labels_agree_with_the_crest_of_the_depth_from_rgb() -> None:
    from services.tools.perception_cli import load_colour_model, read_rgb
    from shared.perception.depth_from_rgb import depth_from_rgb
    from shared.perception.lines import fit_line_weighted, orientation_error_rad

    labels = load_benchmark("real_frames").load_labels(DATA)
    background = read_rgb(DATA / "background.png")
    model = load_colour_model()
    for name, line in labels.items():
        h = -depth_from_rgb(read_rgb(DATA / name), background, model)
        # The deepest point across the labelled line, every pixel along it (10 px from the ends).
        across = np.arange(-10.0, 10.01, 0.25)
        start, end = line.endpoints_px
        along = (end - start) / np.linalg.norm(end - start)
        crest = []
        for s in np.arange(10.0, line.length_px - 10.0):
            p = start + s * along
            q = (p + across[:, None] * line.normal).astype(np.float32)
            profile = cv2.remap(h, q[:, 0][None], q[:, 1][None], cv2.INTER_LINEAR)[0]
            crest.append(q[int(np.argmax(profile))])
        fitted = fit_line_weighted(np.array(crest, dtype=float))
        assert orientation_error_rad(fitted, line) < 0.01, name
        assert line.distance_px(fitted.center_px[None, :])[0] < 1.0, name


def test_shipped_nnalf_meets_table_one_on_the_real_frames(capsys: pytest.CaptureFixture[str]) -> None:
    bench = load_benchmark("real_frames")
    assert bench.main(["--methods", "nnalf"]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["methods"]["nnalf"]
    assert result["missed"] == 0 and not result["contact_on_background"]
    assert result["position_rmse_px"] <= POSITION_RMSE_PX
    assert result["orientation_rmse_rad"] <= ORIENTATION_RMSE_RAD


def test_benchmark_rejects_bad_input(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bench = load_benchmark("real_frames")
    assert bench.main(["--data", str(tmp_path), "--methods", "ealf"]) == 2
    assert "labels" in capsys.readouterr().err
    assert bench.main(["--methods", "ealf", "--weights", str(tmp_path / "none.pt")]) == 2
    assert "no checkpoint" in capsys.readouterr().err


# --- what the training does for real frames: the wide domain and the crest band ------------------


def test_mini_render_draws_are_those_of_the_first_version() -> None:
    from shared.perception.render import RenderParams, random_render_params

    p = random_render_params(np.random.default_rng(1))
    # Values of the first version's random_render_params: the mini datasets (Table I's test
    # split) are remade byte for byte, and no grain is drawn.
    assert p.blur_sigma_px == pytest.approx(0.5980966639926827, abs=1e-15)
    assert p.n_specks == 60 and p.light_azimuth[0] == pytest.approx(-1.808105276160037, abs=1e-15)
    assert p.background_texture == 0.0 == RenderParams().background_texture
    with pytest.raises(ValueError, match="domain"):
        random_render_params(np.random.default_rng(1), domain="real")


def test_wide_domain_is_wider_and_reproducible() -> None:
    from shared.perception.dataset import ASYMMETRY, WIDE_ASYMMETRY, sample_scene
    from shared.perception.render import random_render_params

    wide = [random_render_params(np.random.default_rng([3, i]), domain="wide") for i in range(200)]
    mini = [random_render_params(np.random.default_rng([3, i])) for i in range(200)]
    assert wide[0] == random_render_params(np.random.default_rng([3, 0]), domain="wide")
    for attr in ("blur_sigma_px", "background_gain"):
        spread = [np.ptp([getattr(p, attr) for p in ps]) for ps in (wide, mini)]
        assert spread[0] > 1.5 * spread[1], attr
    assert max(p.background_texture for p in wide) > 2.0 and max(p.n_specks for p in wide) > 200
    scenes = [sample_scene(np.random.default_rng([4, i]), "train", domain="wide") for i in range(300)]
    asym = {s.kind: max(abs(p.asymmetry) for p in s.profiles[:1]) for s in scenes if s.target is not None}
    straight = [s for s in scenes if s.kind == "straight"]
    assert max(abs(s.profiles[0].asymmetry) for s in straight) > 0.6 > ASYMMETRY
    assert all(abs(s.profiles[0].asymmetry) <= ASYMMETRY for s in scenes if s.kind == "corner")
    assert max(asym.values()) <= WIDE_ASYMMETRY
    # Some straight edges end in view at both ends (a finite cube edge), with flat end caps.
    both = [s for s in straight if s.shape["end_in_view"] == 2.0]
    assert both and all(s.profiles[0].end_caps == "flat" and len(s.crests[0]) == 2 for s in both)
    assert all(s.domain == "wide" for s in scenes)


def test_crest_band_follows_the_crest() -> None:
    from services.tools.train_segmenter import crest_band
    from shared.perception.dataset import make_sample
    from shared.perception.lines import fit_line_weighted, orientation_error_rad

    sample = next(
        s
        for s in (make_sample(6, i, "train", domain="wide") for i in range(40))
        if s.kind == "straight" and s.line is not None and abs(s.scene.profiles[0].asymmetry) > 0.4
    )
    band = crest_band(sample.target_mask.shape, sample.contour_px, 5.0)
    assert band.any()
    ys, xs = np.nonzero(band)
    fitted = fit_line_weighted(np.stack([xs, ys], axis=1).astype(float))
    assert sample.line.distance_px(fitted.center_px[None, :])[0] < 1.0
    assert orientation_error_rad(fitted, sample.line) < 0.01
    # The band reaches 5 px either side (plus the crest pixels' rounding); the footprint of this
    # asymmetric ridge is wider and its axis off the crest.
    assert sample.line.distance_px(np.stack([xs, ys], axis=1).astype(float)).max() <= 6.0
    ys, xs = np.nonzero(sample.target_mask)
    footprint = fit_line_weighted(np.stack([xs, ys], axis=1).astype(float))
    assert sample.line.distance_px(footprint.center_px[None, :])[0] > 2.0
