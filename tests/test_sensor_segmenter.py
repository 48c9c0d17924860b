"""The sensor and segmenter services (services/sensor.py, services/segmenter.py) with scripted
inputs and in the in-process executor, and NNaLF's device option (shared/perception/nnalf.py)."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import ClassVar

import cv2
import numpy as np
import pytest
import torch
from pydantic import ValidationError

from services.segmenter import SegmenterConfig, SegmenterNode, build_segmenter
from services.sensor import SensorConfig, SensorNode, build_sensor
from shared.devices.camera import FolderCamera
from shared.estimator import EKFConfig
from shared.kinematics import Gen3Kinematics
from shared.messages import ContourMeasurement, Header, JointState, Message, ServiceState, TactileFrame
from shared.perception.lines import ContourLine
from shared.perception.nnalf import load_segmenter, resize_rgb, to_tensor
from shared.perception.nnalf_extractor import Segmenter, make_nnalf_extractor
from shared.pipeline.node import NS, Emit, Emits, Node, Output
from shared.pipeline.sim_executor import SimExecutor
from shared.sim.scenarios import Scenario, load_scenario
from shared.sim.touch_world import TouchReading
from shared.tactile_model import TactileModel

ROOT = Path(__file__).resolve().parents[1]
REAL = ROOT / "tests" / "data" / "gelsight-mini-real"
HOME_Q = np.deg2rad([0.0, 15.0, 180.0, 230.0, 0.0, 55.0, 90.0])
XI_START = np.array([0.0008, 0.1, 0.02, 0.0205])


@pytest.fixture(scope="module", autouse=True)
def _one_thread() -> Iterator[None]:
    previous = torch.get_num_threads()
    yield
    torch.set_num_threads(previous)


@pytest.fixture(scope="module")
def model() -> TactileModel:
    return TactileModel()


@pytest.fixture(scope="module")
def scenario() -> Scenario:
    return load_scenario("s-shape")


@pytest.fixture(scope="module")
def nnalf_node(model: TactileModel) -> SegmenterNode:
    node = build_segmenter(SegmenterConfig(method="nnalf", device="cpu", threads=1), model)
    node.start(0)
    return node


@pytest.fixture(scope="module")
def on_contour(scenario: Scenario) -> tuple[np.ndarray, SensorNode]:
    """Joints that put the sensor on the s-shape with XI_START, and a simulated sensor node."""
    sensor = build_sensor(SensorConfig(), scenario, seed=0, trial=1)
    world = sensor.camera.renderer.world  # type: ignore[attr-defined]
    q = Gen3Kinematics().inverse_kinematics(world.sensor_pose_for_features(0.05, XI_START), HOME_Q)
    return q, sensor


def joint_state(q: np.ndarray, stamp_ns: int, q_dot: np.ndarray | None = None) -> JointState:
    return JointState(
        header=Header(stamp_ns=stamp_ns, frame_id="base"), q=q, q_dot=np.zeros(7) if q_dot is None else q_dot
    )


def frame_message(rgb: np.ndarray, depth: np.ndarray | None, stamp_ns: int, seq: int = 0) -> TactileFrame:
    return TactileFrame(
        header=Header(stamp_ns=stamp_ns, seq=seq, frame_id="gelsight"), rgb=rgb, depth_m=depth, source="test"
    )


def truth_at(sensor: SensorNode, q: np.ndarray) -> TouchReading:
    cam = sensor.camera
    return cam.renderer.world.sense(cam.kinematics.sensor_pose(q))  # type: ignore[attr-defined]


# --- configuration --------------------------------------------------------------------------------


@pytest.mark.parametrize("source", ["sim", "folder:/data/run1", "video:press.avi", "VIDEO: a b.mp4"])
def test_sensor_sources(source: str) -> None:
    assert SensorConfig(source=source).source == source


@pytest.mark.parametrize("source", ["", "camera:0", "folder:", "video:  ", "sim:x", "folder"])
def test_bad_sensor_sources_are_clear_errors(source: str) -> None:
    with pytest.raises(ValidationError, match="'sim', 'folder:DIR' or 'video:FILE'"):
        SensorConfig(source=source)


def test_sensor_config_defaults_and_limits() -> None:
    config = SensorConfig()
    assert (config.source, config.rate_hz, config.loop) == ("sim", 15.0, True)
    with pytest.raises(ValidationError):
        SensorConfig(rate_hz=0.0)
    with pytest.raises(ValidationError):
        SensorConfig(loops=True)  # a misspelt key


def test_sim_sensor_needs_a_scenario() -> None:
    with pytest.raises(ValueError, match="scenario"):
        build_sensor(SensorConfig(source="sim"), None, 0, 1)


@pytest.mark.parametrize(
    ("fields", "message"),
    [
        ({"method": "hough"}, "nnalf"),
        ({"method": "ealf", "weights": "w.pt"}, "NNaLF's"),
        ({"method": "caef", "device": "cuda"}, "NNaLF's"),
        ({"device": "tpu"}, "auto"),
        ({"threads": 0}, "greater"),
        ({"position_noise_px": 0.0}, "greater"),
    ],
)
def test_bad_segmenter_configs(fields: dict, message: str) -> None:
    with pytest.raises(ValidationError, match=message):
        SegmenterConfig(**fields)


def test_segmenter_background_must_be_a_sensor_image(tmp_path: Path, model: TactileModel) -> None:
    with pytest.raises(ValueError, match="not a readable"):
        build_segmenter(SegmenterConfig(method="ealf", background=str(tmp_path / "none.png")), model)
    cv2.imwrite(str(tmp_path / "small.png"), np.zeros((10, 10, 3), np.uint8))
    with pytest.raises(ValueError, match="320 x 240"):
        build_segmenter(SegmenterConfig(method="ealf", background=str(tmp_path / "small.png")), model)


# --- the sensor node -------------------------------------------------------------------------------


def test_sensor_node_reads_a_folder(tmp_path: Path) -> None:
    for name in ("edge_25_unlabeled.png", "edge_40_unlabeled.png"):
        (tmp_path / name).write_bytes((REAL / name).read_bytes())
    (tmp_path / "zz_broken.png").write_bytes(b"broken")
    node = build_sensor(SensorConfig(source=f"folder:{tmp_path}", loop=False), None, 0, 1)
    assert isinstance(node.camera, FolderCamera) and node.rate_hz == 15.0
    node.start(0)
    assert node.health_state() is ServiceState.STARTING
    (emit,) = node.on_timer(5 * NS)
    frame = emit.message
    assert emit.stream == "frame" and isinstance(frame, TactileFrame)
    assert frame.header.stamp_ns == 5 * NS and frame.header.frame_id == "gelsight"
    assert (
        frame.source == "edge_25_unlabeled.png" and frame.depth_m is None and frame.rgb.shape == (240, 320, 3)
    )
    assert node.on_timer(6 * NS)[0].message.source == "edge_40_unlabeled.png"
    assert node.on_timer(7 * NS) == []  # the broken file is skipped and the folder ends
    assert any("zz_broken.png" in e for e in node.errors)
    assert node.health_details() == {"source": f"folder:{tmp_path}", "frames": 2, "misses": 1}
    assert node.health_state() is ServiceState.DEGRADED
    node.close()
    assert not node.camera.is_connected


def test_sensor_node_with_a_missing_folder_fails_at_start(tmp_path: Path) -> None:
    node = build_sensor(SensorConfig(source=f"folder:{tmp_path / 'missing'}"), None, 0, 1)
    with pytest.raises(ValueError, match="no such folder"):
        node.start(0)


def test_sim_sensor_node_renders_at_the_joint_state(on_contour: tuple) -> None:
    q, sensor = on_contour
    sensor.start(0)
    assert sensor.on_timer(0) == []  # no joint state yet
    assert sensor.health_details()["misses"] == 1
    # The joint state is 8 ms old and the arm moving: the frame is at the joints of now.
    q_dot = np.zeros(7)
    q_dot[0] = 0.01
    sensor.on_input("joint_state", joint_state(q - 0.008 * q_dot, 92_000_000, q_dot), 95_000_000)
    (emit,) = sensor.on_timer(100_000_000)
    frame = emit.message
    assert frame.header.stamp_ns == 100_000_000 and frame.source == "sim"
    assert frame.depth_m is not None and frame.depth_m.dtype == np.float32
    np.testing.assert_allclose(sensor.camera.last_pose, sensor.camera.kinematics.sensor_pose(q), atol=1e-12)
    assert sensor.health_state() is ServiceState.READY
    # A joint state the kinematics refuses (3 joints): a miss and an error, not a crash.
    sensor.on_input("joint_state", joint_state(np.zeros(3), 200_000_000, np.zeros(3)), 200_000_000)
    assert sensor.on_timer(210_000_000) == []
    assert "shape" in sensor.errors[-1] and sensor.health_state() is ServiceState.DEGRADED
    sensor.close()


# --- the segmenter node ----------------------------------------------------------------------------


def test_segmenter_measures_a_rendered_frame(on_contour: tuple, nnalf_node: SegmenterNode) -> None:
    q, sensor = on_contour
    sensor.start(0)
    sensor.on_input("joint_state", joint_state(q, 0), 0)
    frame = sensor.on_timer(66_000_000)[0].message
    (emit,) = nnalf_node.on_input("frame", frame, 80_000_000)
    m = emit.message
    assert emit.stream == "measurement" and isinstance(m, ContourMeasurement)
    assert m.header.stamp_ns == 66_000_000 and m.header.frame_id == "gelsight"  # the capture stamp
    assert m.contact and m.method == "nnalf" and 0.0 < m.processing_time_s < 5.0
    truth = truth_at(sensor, q)
    # NNaLF's line is a chord of the curve: a few pixels off the crest, Z read a little down its flank.
    for s, s_true in ((m.s1, truth.s1), (m.s2, truth.s2)):
        assert s[0] == s_true[0] and abs(s[1] - s_true[1]) < 8.0 and abs(s[2] - s_true[2]) < 1e-4
    assert abs(m.xi[1] - truth.xi[1]) < 0.05 and abs(m.xi[0] - truth.xi[0]) < 3e-4
    # The covariance is the EKF's line model at the measured line's angle, with Table I's figures.
    theta = np.arctan2(m.s2[1] - m.s1[1], m.s2[0] - m.s1[0])
    expected = EKFConfig(meas_std_offset_px=10.4, meas_std_orientation_rad=0.034, meas_std_z_m=5e-5)
    np.testing.assert_allclose(m.covariance, expected.measurement_covariance(nnalf_node.model, theta))
    sensor.close()


@pytest.mark.parametrize("method", ["ealf", "eaef", "caef"])
def test_classical_segmenters_measure_a_rendered_frame(
    method: str, on_contour: tuple, model: TactileModel
) -> None:
    q, sensor = on_contour
    sensor.start(0)
    sensor.on_input("joint_state", joint_state(q, 0), 0)
    frame = sensor.on_timer(0)[0].message
    node = build_segmenter(SegmenterConfig(method=method, position_noise_px=5.0), model)
    node.start(0)
    (emit,) = node.on_input("frame", frame, 0)
    m = emit.message
    truth = truth_at(sensor, q)
    assert m.contact and m.method == method and node.device == "cpu"
    assert abs(m.s1[1] - truth.s1[1]) < 10.0 and abs(m.s2[1] - truth.s2[1]) < 10.0
    assert m.covariance[1, 1] < 5.0**2 * 1.5  # its own noise model, not the default's 10.4 px
    sensor.close()


def test_no_contour_is_a_measurement_without_contact(nnalf_node: SegmenterNode, on_contour: tuple) -> None:
    _, sensor = on_contour
    renderer = sensor.camera.renderer.renderer  # type: ignore[attr-defined]
    k = renderer.intrinsics
    blank = renderer.render(np.full((k.height, k.width), np.inf, np.float32))
    (emit,) = nnalf_node.on_input("frame", frame_message(blank.rgb, blank.depth, 7), 9)
    m = emit.message
    assert not m.contact and m.header.stamp_ns == 7
    assert np.isnan(m.s1).all() and np.isnan(m.xi).all() and np.isnan(m.covariance).all()


def test_bad_frames_are_reported_not_raised(nnalf_node: SegmenterNode, on_contour: tuple) -> None:
    q, sensor = on_contour
    before = dict(nnalf_node.health_details())
    small = frame_message(np.zeros((120, 160, 3), np.uint8), None, 1, seq=41)
    assert nnalf_node.on_input("frame", small, 1) == []
    assert "160 x 120" in nnalf_node.errors[-1] and "41" in nnalf_node.errors[-1]
    assert nnalf_node.health_details()["rejected"] == before["rejected"] + 1
    assert nnalf_node.health_state() is ServiceState.DEGRADED
    # The next good frame is measured as usual.
    sensor.start(0)
    sensor.on_input("joint_state", joint_state(q, 0), 0)
    frame = sensor.on_timer(0)[0].message
    assert nnalf_node.on_input("frame", frame, 0)[0].message.contact
    assert nnalf_node.health_state() is ServiceState.READY
    sensor.close()


class _Failing:
    """An extractor that breaks (a stand-in for any bug or numerical failure inside one)."""

    name = "ealf"

    def extract(self, depth_u8: np.ndarray) -> ContourLine | None:
        raise RuntimeError("the extractor broke")


def test_an_extractor_failure_is_reported_not_raised(model: TactileModel, on_contour: tuple) -> None:
    q, sensor = on_contour
    good = build_segmenter(SegmenterConfig(method="ealf"), model)
    node = SegmenterNode(SegmenterConfig(method="ealf"), _Failing(), model, good.colour_model)
    node.start(0)
    sensor.start(0)
    sensor.on_input("joint_state", joint_state(q, 0), 0)
    frame = sensor.on_timer(0)[0].message
    assert node.on_input("frame", frame, 0) == []
    assert "the extractor broke" in node.errors[-1]
    assert node.health_details()["failures"] == 1 and node.health_state() is ServiceState.DEGRADED
    sensor.close()


def test_frames_without_depth_use_the_first_frame_or_a_background(model: TactileModel) -> None:
    edge = cv2.imread(str(REAL / "edge_40_unlabeled.png"))[..., ::-1]
    background = cv2.imread(str(REAL / "background.png"))[..., ::-1]
    # No background file: the first frame (here the real no-contact image) is the background.
    node = build_segmenter(SegmenterConfig(method="ealf"), model)
    node.start(0)
    assert str(node.health_details()["background"]).startswith("none")
    first = node.on_input("frame", frame_message(background, None, 1), 1)[0].message
    assert not first.contact
    assert "first frame" in str(node.health_details()["background"])
    m = node.on_input("frame", frame_message(edge, None, 2), 2)[0].message
    # With the background file: the same numbers from the first frame on.
    with_file = build_segmenter(
        SegmenterConfig(method="ealf", background=str(REAL / "background.png")), model
    )
    with_file.start(0)
    assert with_file.health_details()["background"] == "file"
    m_file = with_file.on_input("frame", frame_message(edge, None, 2), 2)[0].message
    # edge_40: a nearly horizontal cube edge (its eye-read angle 0.0 rad), pressed a few tenths of a mm.
    assert m.contact and m_file.contact and abs(m.xi[1]) < 0.1
    np.testing.assert_allclose(m.xi, m_file.xi)
    assert 0.0200 < m.xi[3] < model.intrinsics.z_rest


def test_classical_methods_never_import_torch() -> None:
    code = (
        "import sys\n"
        "from services.segmenter import SegmenterConfig, build_segmenter\n"
        "from services.sensor import SensorConfig, build_sensor\n"
        "from shared.sim.scenarios import load_scenario\n"
        "from shared.tactile_model import TactileModel\n"
        "node = build_segmenter(SegmenterConfig(method='ealf'), TactileModel())\n"
        "build_sensor(SensorConfig(), load_scenario('straight-edge'), 0, 1)\n"
        "assert node.device == 'cpu'\n"
        "print('torch' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"


# --- NNaLF's device --------------------------------------------------------------------------------


def test_nnalf_on_cpu_and_auto_gives_the_probabilities_of_before() -> None:
    rgb = cv2.imread(str(REAL / "edge_40_unlabeled.png"))[..., ::-1].copy()
    net = load_segmenter()
    # Before the device option: the eager module on the CPU, as the checkpoint was validated.
    with torch.inference_mode():
        logits = net(to_tensor(resize_rgb(rgb, net.config.input_size), "contiguous"))
    before = torch.sigmoid(logits[0, 0]).numpy()
    cpu = Segmenter(load_segmenter(), device="cpu")
    np.testing.assert_allclose(cpu.probabilities(rgb), before, atol=1e-5)
    if not torch.cuda.is_available():
        auto = Segmenter(load_segmenter(), device="auto")
        assert auto.device.type == "cpu"
        np.testing.assert_array_equal(auto.probabilities(rgb), cpu.probabilities(rgb))
    assert before.max() > 0.9  # the edge is found (the comparison is not of empty maps)


def test_nnalf_device_errors() -> None:
    with pytest.raises(ValueError, match="device"):
        make_nnalf_extractor(device="gpu")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="no CUDA"):
            make_nnalf_extractor(device="cuda")
        with pytest.raises(ValueError, match="no CUDA"):
            Segmenter(load_segmenter(), device="cuda:0")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_nnalf_on_cuda_matches_the_cpu() -> None:
    rgb = cv2.imread(str(REAL / "edge_40_unlabeled.png"))[..., ::-1].copy()
    cpu = Segmenter(load_segmenter(), device="cpu").probabilities(rgb)
    cuda = Segmenter(load_segmenter(), device="cuda")
    assert cuda.device.type == "cuda"
    np.testing.assert_allclose(cuda.probabilities(rgb), cpu, atol=2e-3)
    assert Segmenter(load_segmenter(), device="auto").device.type == "cuda"


# --- the three wired in the in-process executor ----------------------------------------------------


class HeldArm(Node):
    """Stands in for the bridge: the joint states of an arm held still at ``q`` (125 Hz)."""

    service = "bridge"
    outputs: ClassVar[Mapping[str, Output]] = {"joint_state": Output(JointState)}

    def __init__(self, q: np.ndarray) -> None:
        super().__init__(125.0)
        self.q = q

    def on_timer(self, now_ns: int) -> Emits:
        return [Emit("joint_state", joint_state(self.q, now_ns))]


def test_sensor_and_segmenter_in_the_executor(
    on_contour: tuple, nnalf_node: SegmenterNode, scenario: Scenario
) -> None:
    q, _ = on_contour
    sensor = build_sensor(SensorConfig(), scenario, seed=0, trial=1)
    published: list[tuple[str, Message, int]] = []
    ex = SimExecutor([HeldArm(q), sensor, nnalf_node], wire=True)
    ex.tap(lambda stream, message, t: published.append((stream, message, t)))
    ex.run(0.5)
    ex.close()
    frames = [m for s, m, _ in published if s == "sensor/frame"]
    measurements = [m for s, m, _ in published if s == "segmenter/measurement"]
    assert len(frames) == 8  # 15 Hz over 0.5 s: t = 0 (the joint state of t = 0 came first) ... 0.467 s
    assert [m.header.stamp_ns for m in measurements] == [f.header.stamp_ns for f in frames]
    truth = truth_at(sensor, q)
    for m in measurements:
        assert m.contact and abs(m.s1[1] - truth.s1[1]) < 8.0 and abs(m.s2[1] - truth.s2[1]) < 8.0
        assert abs(m.xi[3] - truth.xi[3]) < 1e-4
    # Each frame's camera noise is its own: the measurements differ a little, the frames more.
    assert len({round(float(m.s1[1]), 6) for m in measurements}) > 1
    assert not sensor.camera.is_connected  # closed with the executor
