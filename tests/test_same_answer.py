"""The same frame, the same answer: a real GelSight Mini frame and its background give the same
contact and features through the pipeline's sensor and segmenter services (a ``folder:DIR``
source, the nodes wired in one process) as through ``vbt extract``; where the service gives no
measurement in contact, its health answer counts the reason.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from services.cli import main as vbt
from services.segmenter import SegmenterConfig, build_segmenter
from services.sensor import SensorConfig, build_sensor
from shared.messages import Header, TactileFrame
from shared.tactile_model import TactileModel

REAL_DIR = Path(__file__).parent / "data" / "gelsight-mini-real"
FRAMES = sorted(REAL_DIR.glob("edge_*.png"))
NS = 1_000_000_000

pytestmark = pytest.mark.skipif(
    len(FRAMES) < 5 or not (REAL_DIR / "background.png").is_file(), reason="real GelSight frames not present"
)


def _extract(method: str, capsys: pytest.CaptureFixture[str]) -> list[dict]:
    argv = ["extract", "--method", method, "--background", str(REAL_DIR / "background.png"), "--json"]
    assert vbt([*argv, *map(str, FRAMES)]) == 0
    return json.loads(capsys.readouterr().out)


def _through_the_services(method: str, folder: Path) -> tuple[list, dict]:
    """Each frame of ``folder`` through the sensor (folder source, depth from RGB against the
    folder's background.png) and the segmenter: the measurements in file order, the health."""
    sensor = build_sensor(SensorConfig(source=f"folder:{folder}", loop=False), None, 0, 1)
    segmenter = build_segmenter(SegmenterConfig(method=method, threads=1), TactileModel())
    sensor.start(0)
    segmenter.start(0)
    out = []
    for i in range(len(FRAMES)):
        (emit,) = sensor.on_timer((i + 1) * NS)
        frame = emit.message
        assert frame.depth_m is not None  # the sensor made it, from the folder's background
        emits = segmenter.on_input("frame", frame, (i + 1) * NS)
        assert len(emits) == 1
        out.append((frame.source, emits[0].message))
    health = segmenter.health_details()
    sensor.close()
    return out, health


@pytest.mark.parametrize("method", ["nnalf", "ealf"])
def test_real_frames_give_the_same_answer_through_the_service_and_extract(
    method: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    for path in [*FRAMES, REAL_DIR / "background.png"]:
        shutil.copy(path, tmp_path / path.name)
    extracted = {Path(r["file"]).name: r for r in _extract(method, capsys)}
    measured, health = _through_the_services(method, tmp_path)
    reasons: dict[str, int] = {}
    for name, m in measured:
        e = extracted[name]
        assert m.contact == e["measurement"], name
        if m.contact:
            np.testing.assert_allclose(m.s1, e["s1"], rtol=0, atol=1e-9)
            np.testing.assert_allclose(m.s2, e["s2"], rtol=0, atol=1e-9)
            np.testing.assert_allclose(m.xi, list(e["xi"].values()), rtol=0, atol=1e-12)
            assert (m.corner is None) == (e["corner"] is None), name
        else:
            assert e["xi"] is None and e["reason"] is not None, name
            reasons[e["reason"]] = reasons.get(e["reason"], 0) + 1
    # Every frame the service gave no measurement in contact for is counted by extract's reason.
    for reason in ("no_contour", "no_tactile_points"):
        assert health[f"no_measurement_{reason}"] == reasons.get(reason, 0), reason
    if method == "nnalf":
        # edge_30's cube edge runs near vertically through the image: NNaLF finds its line (the
        # contact extract reports), but it crosses the image columns outside the rows.
        e30 = extracted["edge_30_unlabeled.png"]
        assert e30["contact"] and not e30["measurement"] and e30["reason"] == "no_tactile_points"
        assert health["no_measurement_no_tactile_points"] >= 1
        assert sum(m.contact for _, m in measured) == 4


def test_the_service_counts_why_a_frame_gives_no_measurement() -> None:
    node = build_segmenter(SegmenterConfig(method="ealf"), TactileModel())
    node.start(0)
    small = TactileFrame(header=Header(stamp_ns=1, frame_id="gelsight"), rgb=np.zeros((10, 10, 3), np.uint8))
    assert node.on_input("frame", small, 1) == []
    flat = TactileFrame(
        header=Header(stamp_ns=2, frame_id="gelsight"),
        rgb=np.full((240, 320, 3), 120, np.uint8),
        depth_m=np.full((240, 320), 0.022, np.float32),
    )
    (emit,) = node.on_input("frame", flat, 2)
    assert not emit.message.contact

    class Broken:
        def extract(self, _: np.ndarray) -> None:
            raise RuntimeError("broken extractor")

    node.extractor = Broken()  # type: ignore[assignment]
    assert node.on_input("frame", flat, 3) == []
    health = node.health_details()
    assert health["no_measurement_wrong_size"] == 1
    assert health["no_measurement_no_contour"] == 1
    assert health["no_measurement_extractor_failed"] == 1
    assert health["no_measurement_no_tactile_points"] == 0
