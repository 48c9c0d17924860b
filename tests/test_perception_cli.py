"""Tests of the perception commands (services/tools/perception_cli.py) and the dataset files
(services/tools/dataset_io.py): dataset make and read back, extract on rendered and real PNGs,
eval-extractors on a tiny dataset."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from services.tools import perception_cli
from services.tools.dataset_io import LABEL_KEYS, DatasetReader, label_path, read_sample
from services.tools.perception_cli import TABLE_KEYS, add_commands, estimate_background
from shared.perception.dataset import make_sample
from shared.perception.extractors import make_extractor, normalise_depth
from shared.perception.lines import ContourLine, orientation_error_rad

REAL_DIR = Path(__file__).parent / "data" / "gelsight-mini-real"
SEED, N = 4, 6
CLASSICAL = ("ealf", "eaef", "caef")


def run(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="vbt")
    add_commands(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return int(args.func(args))


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("ds") / "train"
    argv = ["dataset", "make", "--n", str(N), "--seed", str(SEED), "--split", "train", "--out", str(out)]
    assert run([*argv, "--workers", "2", "--quiet"]) == 0
    return out


def test_dataset_layout_and_read_back(dataset: Path) -> None:
    index = json.loads((dataset / "index.json").read_text())
    assert set(index) == {"seed", "split", "n", "samples"}
    assert (index["seed"], index["split"], index["n"]) == (SEED, "train", N)
    assert [e["id"] for e in index["samples"]] == [f"{i:06d}" for i in range(N)]
    for entry in index["samples"]:
        assert set(entry) == {"id", "kind", "contact", "multi_contact"}
        assert (dataset / "images" / f"{entry['id']}.png").is_file()
        with np.load(label_path(dataset, entry["id"])) as data:
            assert set(data.files) == set(LABEL_KEYS)
            assert data["depth"].dtype == np.float32 and data["mask"].dtype == np.uint8
            assert data["contour_px"].dtype == np.int32 and data["center_px"].dtype == np.float64
            assert data["xi"].shape == (4,) and data["s1"].shape == (3,)
            assert set(np.unique(data["mask"])) <= {0, 1}
            assert bool(data["contact"]) == entry["contact"]
    reader = DatasetReader(dataset)
    assert len(reader) == N and reader.seed == SEED and reader.split == "train"
    # Written by worker processes, read back: identical to the sample made here (the PNG is
    # lossless, so this also checks the RGB/BGR order).
    for i in (0, 3):
        got = reader[i]
        want = make_sample(SEED, i, "train")
        assert np.array_equal(got["rgb"], want.rgb)
        assert np.array_equal(got["depth"], want.depth)
        assert np.array_equal(got["mask"], want.target_mask)
        assert np.array_equal(got["contour_px"], want.contour_px)
        assert np.array_equal(got["xi"], want.xi, equal_nan=True)
        assert got["kind"] == want.kind and got["multi_contact"] == want.multi_contact
        if want.line is None:
            assert got["line"] is None
        else:
            assert np.allclose(got["center_px"], want.line.center_px)
            assert math.isclose(got["angle_rad"], want.line.angle_rad)
    with pytest.raises(ValueError, match="missing"):
        read_sample(dataset, "999999")


def _straight_id(dataset: Path) -> str:
    reader = DatasetReader(dataset)
    for e in reader.entries:
        if e["kind"] == "straight" and not e["multi_contact"]:
            return e["id"]
    for e in reader.entries:
        if e["contact"] and not e["multi_contact"]:
            return e["id"]
    raise AssertionError("the test dataset has no single-contact frame")


def test_extract_json_on_rendered_and_real_frames(
    dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    sid = _straight_id(dataset)
    rendered = dataset / "images" / f"{sid}.png"
    truth = read_sample(dataset, sid)["line"]
    assert run(["extract", "--method", "ealf", "--json", "--overlay", str(tmp_path), str(rendered)]) == 0
    (result,) = json.loads(capsys.readouterr().out)
    keys = {"file", "contact", "center_px", "angle_rad", "s1", "s2", "xi", "time_ms"}
    assert set(result) == keys | {"measurement", "reason", "corner"}
    assert result["contact"] is True and result["file"] == str(rendered)
    line = ContourLine(result["center_px"], result["angle_rad"])
    if read_sample(dataset, sid)["contour_px"].shape[0] > 100 and truth is not None:
        assert orientation_error_rad(line, truth) < 0.25
    assert (tmp_path / f"{sid}_ealf.png").is_file()

    real = REAL_DIR / "edge_40_unlabeled.png"
    background = REAL_DIR / "background.png"
    assert run(["extract", "--method", "caef", "--json", "--background", str(background), str(real)]) == 0
    (result,) = json.loads(capsys.readouterr().out)
    assert result["contact"] is True
    x, y = result["center_px"]
    assert 0 <= x < 320 and 0 <= y < 240
    assert orientation_error_rad(ContourLine([x, y], result["angle_rad"]), ContourLine([0, 0], 0.0)) < 0.06
    assert set(result["xi"]) == {"r", "beta", "alpha", "delta"}
    assert 0.0182 < result["xi"]["delta"] <= 0.022
    assert result["time_ms"] > 0.0
    # The no-contact image of the same sensor, against itself: no contact.
    argv = ["extract", "--method", "ealf", "--json", "--background", str(background)]
    assert run([*argv, str(background)]) == 0
    (result,) = json.loads(capsys.readouterr().out)
    assert result["contact"] is False and result["xi"] is None


def test_extract_reports_a_malformed_file_and_goes_on(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "broken.png"
    bad.write_bytes(b"\x89PNG\r\n\x1a\n this is not an image")
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), np.zeros((10, 10, 3), np.uint8))
    good = REAL_DIR / "edge_45_unlabeled.png"
    rc = run(["extract", "--method", "eaef", "--json", str(bad), str(good), str(small)])
    captured = capsys.readouterr()
    assert rc == 1
    results = json.loads(captured.out)
    assert [r["file"] for r in results] == [str(bad), str(good), str(small)]
    assert "error" in results[0] and "error" in results[2]
    assert "expected 320 x 240" in results[2]["error"]
    assert results[1]["contact"] is True
    assert str(bad) in captured.err and str(small) in captured.err
    # Without --json: one line per image, the error in it.
    assert run(["extract", "--method", "eaef", str(bad), str(good)]) == 1
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 2 and "error" in lines[0] and "contour at" in lines[1]


@pytest.mark.parametrize("method", CLASSICAL)
def test_extract_finds_the_tilted_crest_of_edge_30(method: str, capsys: pytest.CaptureFixture[str]) -> None:
    # From the RGB frame and its background, through the depth-from-RGB model: the crest of the
    # cube edge in edge_30, 1.615 rad (tests/test_nnalf.py measures it from the green channel).
    image = REAL_DIR / "edge_30_unlabeled.png"
    background = str(REAL_DIR / "background.png")
    rc = run(["extract", "--method", method, "--background", background, "--json", str(image)])
    assert rc == 0
    result = json.loads(capsys.readouterr().out)[0]
    assert result["contact"] is True
    line = ContourLine(result["center_px"], result["angle_rad"])
    assert orientation_error_rad(line, ContourLine([0.0, 0.0], 1.615)) < 0.06


def test_extract_takes_nnalf_weights_only(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    image = str(REAL_DIR / "edge_40_unlabeled.png")
    assert run(["extract", "--method", "ealf", "--weights", "nnalf", image]) == 2
    assert "--weights are NNaLF's" in capsys.readouterr().err
    missing = tmp_path / "none.pt"
    assert run(["extract", "--method", "nnalf", "--weights", str(missing), image]) == 2
    assert str(missing) in capsys.readouterr().err
    # A precision the backend has not: said in its own words, not as a missing extractor.
    assert run(["extract", "--method", "nnalf", "--backend", "torch", "--precision", "int8", image]) == 2
    err = capsys.readouterr().err
    assert "ONNX Runtime's" in err and "registered" not in err


def test_extract_nnalf_says_when_it_is_not_available(capsys: pytest.CaptureFixture[str]) -> None:
    try:
        make_extractor("nnalf")
    except Exception:
        rc = run(["extract", "--method", "nnalf", str(REAL_DIR / "edge_40_unlabeled.png")])
        assert rc == 2
        assert "nnalf is not available" in capsys.readouterr().err
    else:
        pytest.skip("nnalf is registered: covered by its own tests")


def test_eval_extractors_writes_table_one(
    dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "eval"
    argv = ["eval-extractors", "--dataset", str(dataset), "--out", str(out), "--quiet"]
    assert run([*argv, "--methods", *CLASSICAL]) == 0
    assert "EALF" in capsys.readouterr().out
    table = json.loads((out / "table.json").read_text())
    assert set(table) == {"all", "multi_contact"}
    assert set(table["all"]) == set(CLASSICAL)
    for method in CLASSICAL:
        entry = table["all"][method]
        assert set(entry) == set(TABLE_KEYS)
        assert entry["time_ms"] > 0.0
        assert 0.0 <= entry["discrepancy_pct"] <= 100.0
        if entry["position_rmse_px"] is not None:
            assert entry["position_rmse_px"] >= entry["position_std_px"] - 1e-9
        assert set(table["multi_contact"][method] or {}) <= set(TABLE_KEYS)
    details = json.loads((out / "details.json").read_text())
    n_contact = sum(e["contact"] for e in DatasetReader(dataset).entries)
    assert details["all"]["ealf"]["with_contour"] == n_contact
    for name in ("table.md", "figure7.png", "figure7_multi_contact.png", "per_frame.csv"):
        assert (out / name).is_file()
    assert run(["eval-extractors", "--dataset", str(tmp_path / "nowhere"), "--out", str(out)]) == 2


def test_eval_extractors_scores_an_exact_detector_zero(
    dataset: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # An oracle that returns each frame's ground-truth line: zero error and zero discrepancy, while
    # the crest discrepancy (a detail) keeps the bend of curved contours.
    truth = {}
    for sample in DatasetReader(dataset):
        truth[normalise_depth(sample["depth"]).tobytes()] = sample["line"]

    class Oracle:
        input_kind = "depth"

        def extract(self, depth_u8: np.ndarray) -> ContourLine | None:
            return truth[depth_u8.tobytes()]

    monkeypatch.setattr(perception_cli, "_load_extractor", lambda method, *options: (Oracle(), ""))
    table, _ = perception_cli.evaluate_extractors(dataset, tmp_path / "eval", ["ealf"], progress=False)
    entry = table["all"]["ealf"]
    assert entry["discrepancy_pct"] == 0.0
    assert entry["position_rmse_px"] == pytest.approx(0.0, abs=1e-9)
    assert entry["orientation_rmse_rad"] == pytest.approx(0.0, abs=1e-9)
    details = json.loads((tmp_path / "eval" / "details.json").read_text())
    floor = details["ground_truth_line_crest_discrepancy_pct"]["all"]
    assert details["all"]["ealf"]["crest_discrepancy_pct"] == pytest.approx(floor)
    assert details["all"]["ealf"]["missed"] == 0


def test_background_estimate_is_close_to_the_real_background() -> None:
    background = cv2.cvtColor(cv2.imread(str(REAL_DIR / "background.png")), cv2.COLOR_BGR2RGB)
    frame = cv2.cvtColor(cv2.imread(str(REAL_DIR / "edge_40_unlabeled.png")), cv2.COLOR_BGR2RGB)
    estimate = estimate_background(frame)
    assert estimate.shape == frame.shape and estimate.dtype == np.uint8
    # Within a few levels of the real no-contact image on average (the frame's exposure differs a little).
    assert np.abs(estimate.astype(float) - background).mean() < 8.0
