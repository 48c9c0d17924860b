"""Tests of NNaLF (shared/perception/nnalf.py) and its training (services/tools/train_segmenter.py).

The architecture and the training loop are checked on tiny models; the shipped checkpoint
(shared/perception/weights/nnalf.pt) on a rendered straight ridge, on a frame without contact and
on the real GelSight Mini frames in tests/data/ (their eye-read edge angles as in
tests/test_extractors.py).
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from services.tools import train_segmenter as ts
from services.tools.dataset_io import write_dataset
from shared.perception.dataset import make_sample
from shared.perception.extractors import EXTRACTORS, Extractor, make_extractor
from shared.perception.lines import ContourLine, orientation_error_rad, position_error_px
from shared.perception.nnalf import (
    DEFAULT_WEIGHTS,
    SHIPPED_WEIGHTS,
    NnalfConfig,
    PerImageNormalise,
    ResNet18Encoder,
    UNetPlusPlus,
    line_from_probability,
    load_segmenter,
    resolve_weights,
    save_segmenter,
)
from shared.perception.nnalf_extractor import NnalfExtractor, Segmenter, make_nnalf_extractor
from shared.perception.render import RidgeProfile, TactileRenderer, ridge_depth_map
from shared.tactile_model import SensorIntrinsics, TactileModel

H, W = 240, 320
REAL_DIR = Path(__file__).parent / "data" / "gelsight-mini-real"
# The cube edge's orientation in each real frame [rad], read by eye (tests/test_extractors.py's).
REAL_EDGE_ANGLES = {"edge_25": 0.11, "edge_30": 1.53, "edge_35": 0.08, "edge_40": 0.0, "edge_45": -0.015}
# edge_30's edge leans the other way than its eye-read angle says: the crest's sharp colour
# transition (the green channel's largest horizontal gradient per row) runs from u = 80 at v = 60
# to u = 74 at v = 190, and both boundaries of the contact region lean the same way (1.60, 1.61
# rad). The check uses that measurement there, and the eye-read angle within 0.1 rad. edge_25's
# crest is at 0.182 rad (the hand label, tests/data/gelsight-mini-real/labels.json; 0.11 was the
# stripe's axis): the check uses the label there (tests/test_real_frames.py checks all the labels).
MEASURED_EDGE_ANGLES = {**REAL_EDGE_ANGLES, "edge_30": 1.615, "edge_25": 0.182}
TINY = NnalfConfig(input_size=(64, 48), width=0.125, decoder_channels=(8, 8, 16, 16), head_channels=8)


@pytest.fixture(autouse=True, scope="module")
def _one_thread() -> Iterator[None]:
    # One intra-op thread: on a loaded 2-core machine a second OpenMP thread that is descheduled
    # stalls every operator (seen here: 60 s instead of 1 s for a few training steps).
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


@pytest.fixture(autouse=True)
def _seeded() -> None:
    torch.manual_seed(0)


# --- architecture ----------------------------------------------------------------------------------


def test_output_shape_at_the_chosen_input_size() -> None:
    cfg = NnalfConfig()  # the shipped architecture's defaults
    model = UNetPlusPlus(cfg).eval()
    w, h = cfg.input_size
    with torch.no_grad():
        out = model(torch.rand(2, 3, h, w) * 255)
    assert isinstance(out, torch.Tensor) and out.shape == (2, 1, h, w)
    # A size that is not a multiple of 32 works too (the decoder upsamples to each skip's size).
    odd = UNetPlusPlus(NnalfConfig(input_size=(160, 120), width=0.25)).eval()
    with torch.no_grad():
        assert odd(torch.rand(1, 3, 120, 160) * 255).shape == (1, 1, 120, 160)


@pytest.mark.parametrize(
    "bad",
    [{"input_size": (16, 16)}, {"input_size": (64, 48, 3)}, {"width": 0.0}, {"decoder_channels": (8, 8)}],
)
def test_bad_config_raises(bad: dict) -> None:
    with pytest.raises(ValueError):
        NnalfConfig(**bad)


def test_config_json_round_trip() -> None:
    assert NnalfConfig.from_json(TINY.to_json()) == TINY
    with pytest.raises(ValueError, match="unknown"):
        NnalfConfig.from_json({**TINY.to_json(), "depth": 5})


def test_encoder_is_resnet18() -> None:
    enc = ResNet18Encoder(width=1.0)
    assert enc.out_channels == (64, 64, 128, 256, 512)
    assert [len(layer) for layer in (enc.layer1, enc.layer2, enc.layer3, enc.layer4)] == [2, 2, 2, 2]
    assert enc.conv1.kernel_size == (7, 7) and enc.conv1.stride == (2, 2)
    # ResNet18's convolutions and batch norms without the classifier: 11.18 M parameters.
    assert abs(sum(p.numel() for p in enc.parameters()) - 11_176_512) == 0
    feats = enc(torch.rand(1, 3, 96, 128))
    assert [f.shape[-1] for f in feats] == [64, 32, 16, 8, 4]
    assert ResNet18Encoder(width=0.5).out_channels == (32, 32, 64, 128, 256)


def test_unetpp_nested_nodes_and_deep_supervision() -> None:
    model = UNetPlusPlus(NnalfConfig(input_size=(64, 48), width=0.125, deep_supervision=True))
    # X^{i,j} for j = 1..4, i = 0..4-j: 4 + 3 + 2 + 1 nodes.
    assert sorted(model.nodes) == sorted(f"x_{i}_{j}" for j in range(1, 5) for i in range(5 - j))
    model.train()
    outs = model(torch.rand(2, 3, 48, 64) * 255)
    assert isinstance(outs, list) and len(outs) == 4 and all(o.shape == (2, 1, 48, 64) for o in outs)
    model.eval()
    with torch.no_grad():
        assert isinstance(model(torch.rand(1, 3, 48, 64) * 255), torch.Tensor)


def test_normalisation_cancels_background_gain_and_vignetting() -> None:
    norm = PerImageNormalise(sigma_px=10.0, scale=8.0)
    rng = np.random.default_rng(0)
    v, u = np.mgrid[0:96, 0:128].astype(np.float32)
    shading = 1.0 + 0.2 * np.exp(-((v - 48.0) ** 2) / 20.0)  # a horizontal stripe
    base = np.stack([150 * shading, 160 * shading, 200 * shading], 0) * rng.uniform(0.98, 1.02, (3, 96, 128))

    def normalised(img: np.ndarray) -> torch.Tensor:
        return norm(torch.from_numpy(img.astype(np.float32))[None])[0]

    plain = normalised(base)
    stripe = float(plain[:, 40:57, 20:108].abs().mean())
    gains = normalised(base * np.array([0.7, 1.2, 0.9])[:, None, None])  # exposure and colour balance
    assert float((plain - gains).abs().mean()) < 0.01 * stripe
    # A vignetting of 10 % at the half-diagonal: a high-pass keeps only its curvature's offset.
    vignette = 1.0 - 0.1 * ((u - 64) ** 2 + (v - 48) ** 2) / 80.0**2
    assert float((plain - normalised(base * vignette))[:, 20:76, 20:108].abs().mean()) < 0.1 * stripe
    # The stripe itself survives: bright on its centre row, against the far background.
    assert float(plain[0, 48, 20:108].mean()) > 0.5 and abs(float(plain[0, 10, 20:108].mean())) < 0.3


@pytest.mark.parametrize(
    ("h", "w", "pool", "sigma"), [(96, 128, 4, 10.0), (97, 130, 4, 7.0), (50, 61, 3, 2.0), (40, 40, 1, 3.0)]
)
def test_normalisation_in_numpy_is_torchs(h: int, w: int, pool: int, sigma: float) -> None:
    # What ONNX Runtime's segmenter feeds its network: sizes the pool does not divide, and none.
    norm = PerImageNormalise(sigma_px=sigma, scale=8.0, pool=pool)
    img = np.random.default_rng(h).integers(0, 256, (h, w, 3), dtype=np.uint8)
    img[:5] = 0  # the darkest level too
    with torch.no_grad():
        reference = norm(torch.from_numpy(img).permute(2, 0, 1)[None].float())[0].numpy()
    got = norm.numpy(img)
    assert got.dtype == np.float32 and got.shape == (3, h, w) and got.flags.c_contiguous
    np.testing.assert_allclose(got, reference, rtol=0.0, atol=1e-4)
    with pytest.raises(ValueError, match="uint8"):
        norm.numpy(img.astype(np.float32))


# --- line from probabilities -------------------------------------------------------------------------


def _band(center: tuple[float, float], angle: float, half_width: float, shape: tuple[int, int]) -> np.ndarray:
    h, w = shape
    v, u = np.mgrid[0:h, 0:w].astype(float)
    across = -(u - center[0]) * math.sin(angle) + (v - center[1]) * math.cos(angle)
    return np.clip(half_width + 0.5 - np.abs(across), 0.0, 1.0).astype(np.float32)


def test_line_from_probability_maps_back_to_sensor_pixels() -> None:
    # A band at input size 128 x 96 whose centre line is (60, 50) at 0.3 rad: in sensor pixels
    # (x 2.5) the line passes through ((60 + 0.5) 2.5 - 0.5, (50 + 0.5) 2.5 - 0.5).
    prob = _band((60.0, 50.0), 0.3, 4.0, (96, 128))
    prob[5:9, 110:115] = 0.9  # a stray blob of less probability mass: ignored
    line = line_from_probability(prob, (W, H))
    assert line is not None
    truth = ContourLine([60.5 * 2.5 - 0.5, 50.5 * 2.5 - 0.5], 0.3)
    assert position_error_px(line, truth) < 0.5
    assert orientation_error_rad(line, truth) < 0.005
    assert orientation_error_rad(line_from_probability(prob, (W, H), weighting="probability"), truth) < 0.005  # type: ignore[arg-type]
    # Two contacts: the target is the region nearest the image centre, even with less mass.
    two = np.maximum(_band((64.0, 44.0), 0.0, 3.0, (96, 128)), _band((64.0, 85.0), 0.0, 6.0, (96, 128)))
    chosen = line_from_probability(two, (W, H))
    assert chosen is not None and abs(chosen.center_px[1] - (44.5 * 2.5 - 0.5)) < 0.5
    assert line_from_probability(np.zeros((96, 128), np.float32), (W, H)) is None
    small = np.zeros((96, 128), np.float32)
    small[40:44, 60:64] = 1.0  # 16 px = 100 sensor px: under min_area_px
    assert line_from_probability(small, (W, H)) is None
    with pytest.raises(ValueError):
        line_from_probability(np.zeros((2, 96, 128)), (W, H))
    with pytest.raises(ValueError):
        line_from_probability(prob, (W, H), threshold=1.0)


def test_line_from_probability_joins_pieces_of_one_contour() -> None:
    # A band broken by a gap of 4 input px (10 sensor px, under join_gap_px) is one region: the
    # line spans both pieces. With no joining, the piece nearest the centre alone.
    band = _band((64.0, 48.0), 0.0, 4.0, (96, 128))
    band[:, :8] = 0.0
    band[:, 120:] = 0.0
    broken = band.copy()
    broken[:, 70:74] = 0.0
    whole = line_from_probability(band, (W, H))
    joined = line_from_probability(broken, (W, H))
    alone = line_from_probability(broken, (W, H), join_gap_px=0.0)
    assert whole is not None and joined is not None and alone is not None
    assert joined.length_px == pytest.approx(whole.length_px, abs=1.0)
    assert alone.length_px < 0.6 * whole.length_px
    # A gap beyond join_gap_px (16 input px = 40 sensor px) leaves the pieces apart.
    far = band.copy()
    far[:, 56:72] = 0.0
    apart = line_from_probability(far, (W, H))
    assert apart is not None and apart.length_px < 0.6 * whole.length_px


# --- training ----------------------------------------------------------------------------------------


def test_training_steps_lower_the_loss() -> None:
    model = UNetPlusPlus(TINY).train()
    rng = np.random.default_rng(1)
    images = torch.from_numpy(rng.uniform(60, 200, (4, 3, 48, 64)).astype(np.float32))
    masks = torch.zeros(4, 1, 48, 64)
    masks[:, :, 20:28, :] = 1.0
    images[:, 0, 20:28, :] *= 1.3  # the "contact" is redder
    opt = torch.optim.AdamW(model.parameters(), lr=1e-2)
    losses = []
    for _ in range(12):
        loss = ts.segmentation_loss(model(images), masks)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert all(math.isfinite(x) for x in losses)
    assert np.mean(losses[-3:]) < 0.8 * np.mean(losses[:3])


def test_line_metrics_counts_misses_false_detections_and_quantiles() -> None:
    ends = [[0.0, 100.0], [200.0, 100.0]]
    truth = ContourLine([100.0, 100.0], 0.0, length_px=200.0, endpoints_px=ends)
    n = 5
    data = ts.SplitArrays(
        Path("."),
        [str(i) for i in range(n)],
        np.zeros((n, 4, 4, 3), np.uint8),
        np.zeros((n, 4, 4), np.uint8),
        [truth, truth, truth, truth, None],
        np.array([False, True, False, True, False]),
        (W, H),
    )
    lines = [
        ContourLine([100.0, 102.0], 0.0),  # 2 px off, inside the tolerance
        ContourLine([100.0, 130.0], 0.0),  # 30 px off: every pixel a discrepancy
        None,  # missed
        ContourLine([100.0, 100.0], 0.0),
        ContourLine([10.0, 10.0], 0.0),  # on the no-contact frame: a false detection
    ]
    m = ts.line_metrics(lines, data)
    assert (m["with_contour"], m["missed"], m["false_detections"], m["frames"]) == (4, 1, 1, 5)
    assert m["position_rmse_px"] == pytest.approx(math.sqrt((4 + 900) / 3))
    assert m["position_median_px"] == pytest.approx(2.0)
    assert m["discrepancy_pct"] == pytest.approx(50.0)  # (0 + 1 + 1 + 0) / 4
    multi = ts.line_metrics(lines, data, data.multi_contact)
    assert multi["with_contour"] == 2 and multi["position_median_px"] == pytest.approx(15.0)


def test_augment_flips_image_and_mask_together() -> None:
    images = torch.zeros(8, 3, 48, 64)
    images[:, :, :, :8] = 200.0  # bright left edge
    masks = torch.zeros(8, 1, 48, 64)
    masks[:, :, :, :8] = 1.0
    out, out_masks = ts.augment(images + 20.0, masks, torch.Generator().manual_seed(3))
    assert out.shape == images.shape and out_masks.shape == masks.shape
    for i in range(8):
        bright = out[i].mean(0) > out[i].mean()
        assert float((bright == (out_masks[i, 0] > 0.5)).float().mean()) > 0.95
    assert float(out_masks[:, 0, :, -8:].sum()) > 0  # some were flipped


def test_lr_schedule_warms_up_and_decays() -> None:
    total = 1000
    assert ts.lr_at(0, total, 1e-3) < 1e-4
    assert math.isclose(max(ts.lr_at(s, total, 1e-3) for s in range(total)), 1e-3, rel_tol=1e-6)
    assert ts.lr_at(total - 1, total, 1e-3) < 0.02e-3


def test_checkpoint_round_trip_fp16_to_fp32(tmp_path: Path) -> None:
    model = UNetPlusPlus(TINY)
    model.train()
    with torch.no_grad():  # move the batch-norm statistics off their defaults
        model(torch.rand(4, 3, 48, 64) * 255)
    model.eval()
    path = tmp_path / "seg.pt"
    save_segmenter(path, model, {"iou": 0.5})
    raw = torch.load(path, weights_only=True)
    assert raw["state_dict"]["encoder.conv1.weight"].dtype == torch.float16
    loaded = load_segmenter(path)
    assert loaded.config == TINY and not loaded.training
    assert all(v.dtype in (torch.float32, torch.int64) for v in loaded.state_dict().values())
    x = torch.rand(1, 3, 48, 64) * 255
    with torch.no_grad():
        a, b = model(x), loaded(x)
    assert isinstance(a, torch.Tensor) and isinstance(b, torch.Tensor)
    assert float((torch.sigmoid(a) - torch.sigmoid(b)).abs().max()) < 0.02
    with pytest.raises(ValueError):
        load_segmenter(tmp_path / "missing.pt")
    torch.save({"something": 1}, tmp_path / "other.pt")
    with pytest.raises(ValueError):
        load_segmenter(tmp_path / "other.pt")


def _train_args(data: Path, out: Path, epochs: int, resume: bool) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    ts.add_arguments(parser)
    argv = ["--data", str(data), "--val", str(data), "--out", str(out), "--epochs", str(epochs)]
    argv += ["--batch", "3", "--input-size", "64", "48", "--width", "0.125", "--quiet"]
    argv += ["--decoder-channels", "8", "8", "16", "16", "--head-channels", "8", "--device", "cpu"]
    return parser.parse_args([*argv, "--resume"] if resume else argv)


def test_train_checkpoints_and_resume(tmp_path: Path) -> None:
    model = TactileModel()
    data = tmp_path / "data"
    write_dataset(data, [make_sample(5, i, "train", model) for i in range(6)], seed=5, split="train")
    out = tmp_path / "ck"
    assert ts.run(_train_args(data, out, epochs=1, resume=False)) == 0
    state = ts.load_state(out / ts.STATE_FILE)
    assert state["epoch"] == 1 and len(state["history"]) == 1 and "optimizer" in state
    assert (out / ts.BEST_FILE).is_file() and (out / ts.HISTORY_FILE).is_file()
    assert ts.run(_train_args(data, out, epochs=2, resume=True)) == 0
    state = ts.load_state(out / ts.STATE_FILE)
    assert state["epoch"] == 2 and [h["epoch"] for h in state["history"]] == [1, 2]
    assert set(state["history"][1]["val"]) == {"iou", "all", "multi_contact"}
    best = load_segmenter(out / ts.BEST_FILE)
    assert best.config.input_size == (64, 48)
    assert ts.run(_train_args(tmp_path / "nothing", tmp_path / "ck2", 1, False)) == 2
    assert ts.run(_train_args(data, tmp_path / "ck3", 1, True)) == 2  # nothing to resume


def test_register_adds_the_vbt_command() -> None:
    parser = argparse.ArgumentParser()
    ts.add_commands(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["train-segmenter", "--data", "d", "--val", "v", "--out", "o", "--resume"])
    assert args.func is ts.run and args.resume and args.epochs == 24
    assert ts._config_from_args(args) == NnalfConfig()  # architecture options left out: the defaults
    args = parser.parse_args(
        ["train-segmenter", "--data", "d", "--val", "v", "--out", "o", "--width", "0.25"]
    )
    assert ts._config_from_args(args).width == 0.25


# --- the shipped checkpoint --------------------------------------------------------------------------


@pytest.fixture(scope="module", params=sorted(SHIPPED_WEIGHTS))
def nnalf(request: pytest.FixtureRequest) -> NnalfExtractor:
    """Each shipped checkpoint, by its name: the checks below hold for every one."""
    return make_nnalf_extractor(weights=request.param)


def test_shipped_checkpoints_by_name(tmp_path: Path) -> None:
    assert resolve_weights(None) == DEFAULT_WEIGHTS == resolve_weights("nnalf")
    for name, path in SHIPPED_WEIGHTS.items():
        assert resolve_weights(name) == path and path.is_file(), name
        assert path.stat().st_size < 30e6, name
    other = tmp_path / "mine.pt"
    assert resolve_weights(str(other)) == other and resolve_weights(other) == other
    with pytest.raises(ValueError, match=r"no NNaLF checkpoint at .*mine\.pt"):
        make_nnalf_extractor(weights=str(other))  # not there: a clear error, naming the file


def _rendered_ridge() -> tuple[np.ndarray, np.ndarray, ContourLine]:
    """A straight rounded ridge pressed 1 mm, and its true image line (the crest's projection)."""
    k = SensorIntrinsics()
    crest = np.array([[-0.012, 0.0009, 0.0210], [0.012, -0.0007, 0.0210]])
    profile = RidgeProfile(height=0.0025, width=0.004, shape="rounded")
    depth_map = ridge_depth_map([crest], profile, k, plane_depth=0.0245)
    frame = TactileRenderer(k, rng=np.random.default_rng(4)).render(depth_map, target_contour_C=crest)
    uv = k.f * crest[:, :2] / crest[:, 2:3] + np.array([k.cx, k.cy])
    d = uv[1] - uv[0]
    return frame.rgb, frame.depth, ContourLine(uv.mean(axis=0), math.atan2(d[1], d[0]))


def test_shipped_checkpoint_is_registered_and_small() -> None:
    assert DEFAULT_WEIGHTS.is_file() and DEFAULT_WEIGHTS.stat().st_size < 30e6
    assert "nnalf" in EXTRACTORS
    ex = make_extractor("NNaLF", mode="eager")
    assert isinstance(ex, Extractor) and ex.name == "nnalf" and ex.input_kind == "rgb"  # type: ignore[attr-defined]
    with pytest.raises(ValueError, match="RGB"):
        ex.extract(np.zeros((H, W), np.uint8))  # a depth image
    for bad in (
        np.zeros((H, W, 3), np.float32),
        np.zeros((H, W, 4), np.uint8),
        np.zeros((8, 8, 3), np.uint8),
    ):
        with pytest.raises(ValueError):
            ex.extract_rgb(bad)
    with pytest.raises(ValueError):
        ex.extract_rgb([[0, 0, 0]])  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        Segmenter(load_segmenter(), mode="trace", precision="bf16")


def test_memory_layouts_give_the_same_probabilities() -> None:
    rgb, _, _ = _rendered_ridge()
    nhwc = Segmenter(load_segmenter(), mode="trace", layout="channels_last").probabilities(rgb)
    nchw = Segmenter(load_segmenter(), mode="trace", layout="contiguous").probabilities(rgb)
    assert nhwc.shape == nchw.shape
    np.testing.assert_allclose(nhwc, nchw, atol=1e-4)
    with pytest.raises(ValueError, match="layout"):
        Segmenter(load_segmenter(), mode="eager", layout="nhwc")  # type: ignore[arg-type]


def test_shipped_checkpoint_finds_a_rendered_ridge(nnalf: NnalfExtractor) -> None:
    rgb, depth, truth = _rendered_ridge()
    line = nnalf.extract_rgb(rgb)
    assert line is not None
    assert position_error_px(line, truth) < 10.0
    assert orientation_error_rad(line, truth) < 0.1
    feats = nnalf.features(rgb, depth, TactileModel())
    assert feats is not None
    s1, s2, xi = feats
    assert s1[0] == 80.0 and s2[0] == 240.0 and 0.0182 < xi[3] < 0.022


def test_shipped_checkpoint_no_contact(nnalf: NnalfExtractor) -> None:
    k = SensorIntrinsics()
    empty = np.full((k.height, k.width), np.inf, np.float32)
    frame = TactileRenderer(k, rng=np.random.default_rng(9)).render(empty)
    assert nnalf.extract_rgb(frame.rgb) is None
    if (REAL_DIR / "background.png").exists():
        background = cv2.cvtColor(cv2.imread(str(REAL_DIR / "background.png")), cv2.COLOR_BGR2RGB)
        assert nnalf.extract_rgb(background) is None


@pytest.mark.skipif(not (REAL_DIR / "background.png").exists(), reason="real GelSight frames not present")
@pytest.mark.parametrize("stem", sorted(REAL_EDGE_ANGLES))
def test_shipped_checkpoint_finds_the_real_edges(nnalf: NnalfExtractor, stem: str) -> None:
    path = REAL_DIR / f"{stem}_unlabeled.png"
    if not path.exists():
        pytest.skip(f"{path.name} not present")
    rgb = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)
    line = nnalf.extract_rgb(rgb)
    assert line is not None, stem
    assert 0 <= line.center_px[0] < W and 0 <= line.center_px[1] < H, stem
    assert orientation_error_rad(line, ContourLine([0.0, 0.0], MEASURED_EDGE_ANGLES[stem])) < 0.06, stem
    assert orientation_error_rad(line, ContourLine([0.0, 0.0], REAL_EDGE_ANGLES[stem])) < 0.1, stem
