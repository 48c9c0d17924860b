"""The real GelSight Mini (shared/devices/gelsight.py) on the fake video devices
(shared/sim/video_devices.py), in the sensor service (services/sensor.py), and ``--source``."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from pydantic import ValidationError

from services import supervisor
from services.cli import build_parser
from services.graph import DEFAULT_GRAPH, FEATURE_GRAPH, GraphConfig, load_graph
from services.sensor import (
    SAVED_BACKGROUND,
    GelSightConfig,
    SensorConfig,
    SensorNode,
    build_sensor,
    command_line_source,
    parse_source,
)
from shared.devices.camera import FRAME_SIZE, FolderCamera
from shared.devices.gelsight import Border, GelSightMini, StreamFormat, crop_and_resize, list_video_devices
from shared.messages import ServiceState, TactileFrame
from shared.pipeline.node import NS
from shared.sim.video_devices import FakeVideoDevices
from shared.tactile_model import SensorIntrinsics

REAL = Path(__file__).parent / "data" / "gelsight-mini-real"
W, H = FRAME_SIZE
MINI = "GelSight Mini R0B 28F5-K4RR: Ge"  # a real Mini's /sys/class/video4linux/videoN/name
SMALL = StreamFormat("MJPG", 640, 480, 25.0)  # the tests' stream: small, so that they are quick
Z_REST = SensorIntrinsics().z_rest


class Clock:
    """A wall clock [ns] the test moves."""

    def __init__(self, t_ns: int = 1_000 * NS) -> None:
        self.t_ns = t_ns

    def __call__(self) -> int:
        return self.t_ns

    def advance(self, seconds: float) -> int:
        self.t_ns += round(seconds * NS)
        return self.t_ns


def real_bgr(name: str) -> np.ndarray:
    return cv2.imread(str(REAL / name), cv2.IMREAD_COLOR)


EDGES = [real_bgr(f"edge_{a}_unlabeled.png") for a in (25, 30, 35, 40, 45)]
BACKGROUND_BGR = real_bgr("background.png")


def numbered(n: int, size: tuple[int, int] = (640, 480)) -> list[np.ndarray]:
    """Frames (BGR) whose every pixel's red is 10 i: a frame's identity survives crop and resize."""
    frames = []
    for i in range(n):
        f = np.zeros((size[1], size[0], 3), np.uint8)
        f[..., 2] = 10 * i
        f[..., 1] = 100
        frames.append(f)
    return frames


def red(frame_rgb: np.ndarray) -> int:
    return round(float(frame_rgb[..., 0].mean()))


def mini(
    fake: FakeVideoDevices, clock: Clock, background: np.ndarray | None = None, **kwargs: Any
) -> GelSightMini:
    """A GelSightMini on the fake devices, driven by hand (no thread); a given background by default."""
    if background is None and "background_frames" not in kwargs:
        background = np.full((H, W, 3), 128, np.uint8)
    options: dict[str, Any] = dict(stream=SMALL, stall_timeout_s=0.5, retry_interval_s=1.0)
    options.update(kwargs)
    return GelSightMini(
        background=background,
        list_devices=fake.list,
        open_capture=fake.open,
        clock=clock,
        threaded=False,
        **options,
    )


# --- finding the camera ---------------------------------------------------------------------------


def test_the_listing_reads_video4linux_names(tmp_path: Path) -> None:
    for n, name in ((3, MINI), (0, "Integrated Camera: Integrated C"), (2, MINI)):
        (tmp_path / f"video{n}").mkdir()
        (tmp_path / f"video{n}" / "name").write_text(name + "\n")
    (tmp_path / "video7").mkdir()  # no name file: unplugged while listed
    (tmp_path / "v4l-subdev0").mkdir()
    devices = list_video_devices(tmp_path)
    assert [(d.index, d.name, d.path) for d in devices] == [
        (0, "Integrated Camera: Integrated C", "/dev/video0"),
        (2, MINI, "/dev/video2"),
        (3, MINI, "/dev/video3"),
    ]
    assert list_video_devices(tmp_path / "missing") == []


def test_the_camera_is_found_by_name_among_several_devices() -> None:
    fake = FakeVideoDevices()
    fake.add("Integrated Camera: Integrated C", numbered(2), index=0)
    fake.add("USB2.0 HD UVC WebCam", numbered(2), index=1)
    fake.add(MINI, index=2, opens=False)  # a UVC camera's metadata node: listed, does not open
    fake.add(MINI, EDGES, index=3)
    cam = mini(fake, Clock())
    cam.connect()
    assert cam.problem() is None and cam.details()["camera.device"] == f"/dev/video3 ({MINI})"
    assert [c.device.index for c in fake.captures] == [2, 3]  # by name, the first that opens
    # The name is configurable, and matched case-insensitively as a part of the device's name.
    other = mini(fake, Clock(), name="usb2.0 hd")
    other.connect()
    assert other.details()["camera.device"] == "/dev/video1 (USB2.0 HD UVC WebCam)"


def test_an_absent_camera_says_what_it_looked_for_and_where() -> None:
    fake = FakeVideoDevices()
    fake.add("Integrated Camera: Integrated C", numbered(2))
    cam = mini(fake, Clock())
    cam.connect()  # never raises for a missing camera: it comes back
    problem = cam.problem()
    assert problem is not None
    assert problem.startswith(
        "GelSight Mini not found (looked for name 'GelSight Mini' in /sys/class/video4linux"
    )
    assert "'Integrated Camera: Integrated C'" in problem
    assert cam.read(0) is None


# --- the stream: format, crop, stamps -------------------------------------------------------------


def test_the_stream_format_is_requested_fourcc_first() -> None:
    fake = FakeVideoDevices()
    fake.add(MINI, EDGES)
    cam = mini(fake, Clock(), stream=StreamFormat("MJPG", 3280, 2464, 25.0))
    cam.connect()
    (capture,) = fake.captures
    props = [p for p, _ in capture.calls]
    assert props[0] == cv2.CAP_PROP_FOURCC and capture.calls[0][1] == cv2.VideoWriter_fourcc(*"MJPG")
    asked = dict(capture.calls)
    assert asked[cv2.CAP_PROP_FRAME_WIDTH] == 3280 and asked[cv2.CAP_PROP_FRAME_HEIGHT] == 2464
    assert asked[cv2.CAP_PROP_FPS] == 25.0 and asked[cv2.CAP_PROP_BUFFERSIZE] == 1
    assert cam.details()["camera.stream"] == "MJPG 3280x2464 @ 25 fps"
    assert cam.pop_warnings() == []
    # A camera with one mode: it still streams (the crop is a fraction), and the health says so.
    fixed = FakeVideoDevices()
    fixed.add(MINI, EDGES, fixed_size=(1280, 960))
    cam = mini(fixed, Clock())
    cam.connect()
    assert cam.grab_once() and cam.read(0).rgb.shape == (H, W, 3)
    (warning,) = cam.pop_warnings()
    assert "asked for MJPG 640x480 @ 25 fps, the camera gives MJPG 1280x960 @ 25 fps" in warning


def test_the_border_is_cut_off_and_the_frame_resized_to_320_x_240() -> None:
    rng = np.random.default_rng(0)
    frame = np.zeros((480, 640, 3), np.uint8)
    frame[:] = (0, 0, 255)  # a red border (BGR) that must not survive
    inner = rng.integers(0, 200, size=(336, 448, 3), dtype=np.uint8)
    frame[72:408, 96:544] = inner  # 15 % of the width and of the height each side
    out = crop_and_resize(frame, Border(0.15))
    assert out.shape == (H, W, 3) and out.dtype == np.uint8
    expected = cv2.resize(inner, (W, H), interpolation=cv2.INTER_AREA)[..., ::-1]
    np.testing.assert_array_equal(out, expected)
    # Pixels instead of a fraction: the same cut on both axes.
    frame2 = np.zeros((480, 640, 3), np.uint8)
    frame2[40:440, 40:600] = 200
    assert crop_and_resize(frame2, Border(px=40)).min() == 200
    with pytest.raises(ValueError, match="leaves nothing"):
        crop_and_resize(frame2, Border(px=240))
    # Through the camera: what the fake streams, cropped and resized.
    fake = FakeVideoDevices()
    fake.add(MINI, [frame])
    cam = mini(fake, Clock())
    cam.connect()
    assert cam.grab_once()
    np.testing.assert_array_equal(cam.read(0).rgb, expected)


def test_frames_are_stamped_when_the_read_returned_not_when_handed_out() -> None:
    fake = FakeVideoDevices()
    fake.add(MINI, numbered(5))
    clock = Clock()
    cam = mini(fake, clock)
    cam.connect()
    grabbed_at = clock.advance(0.010)
    assert cam.grab_once()
    clock.advance(0.030)  # the sensor's tick comes later
    frame = cam.read(clock())
    assert frame is not None and frame.stamp_ns == grabbed_at and frame.source == "gelsight#1"
    assert cam.read(clock()) is None  # handed out once


def run_timeline(cam: GelSightMini, clock: Clock, camera_fps: float, seconds: float) -> list[int]:
    """The camera's frames at ``camera_fps`` and the sensor's reads at 15 Hz, in time order on
    the test's clock: the stamps of the frames handed out."""
    events = [(k / camera_fps, 0) for k in range(1, int(seconds * camera_fps) + 1)]
    events += [(j / 15.0, 1) for j in range(1, int(seconds * 15) + 1)]
    start = clock()
    stamps = []
    for t, kind in sorted(events):
        clock.t_ns = start + round(t * NS)
        if kind == 0:
            assert cam.grab_once()
        elif (frame := cam.read(clock())) is not None:
            stamps.append(frame.stamp_ns)
    return stamps


@pytest.mark.parametrize(("camera_fps", "published"), [(25.0, 30), (60.0, 30), (10.0, 20)])
def test_15_hz_or_the_cameras_rate_never_a_frame_twice(camera_fps: float, published: int) -> None:
    fake = FakeVideoDevices()
    fake.add(MINI, numbered(8), fps=camera_fps)
    clock = Clock()
    cam = mini(fake, clock)
    cam.connect()
    stamps = run_timeline(cam, clock, camera_fps, 2.0)
    assert len(stamps) == published  # 2 s: min(15 Hz, the camera's rate)
    assert len(set(stamps)) == len(stamps) and stamps == sorted(stamps)
    assert cam.problem() is None


def test_the_capture_thread_streams_at_the_sensors_rate_in_real_time() -> None:
    fake = FakeVideoDevices(realtime=True)
    fake.add(MINI, numbered(8), fps=30.0)
    cam = GelSightMini(
        stream=SMALL, background=np.zeros((H, W, 3), np.uint8), list_devices=fake.list, open_capture=fake.open
    )
    cam.connect()
    try:
        deadline = time.monotonic() + 30.0  # generous: a busy machine delays the capture thread
        while cam.problem() is not None or cam.details()["camera.device"] is None:
            assert time.monotonic() < deadline, cam.problem()
            time.sleep(0.01)
        frames, t0 = [], time.monotonic()
        for j in range(1, 16):  # 1 s at 15 Hz
            time.sleep(max(0.0, t0 + j / 15.0 - time.monotonic()))
            frame = cam.read(time.time_ns())
            if frame is not None:
                age_s = (time.time_ns() - frame.stamp_ns) / NS
                assert 0.0 <= age_s < 0.5  # the newest, not one queued behind
                frames.append(frame)
        assert len(frames) >= 3  # ticks find new frames (how many is load's: a busy machine misses some)
        assert len({f.stamp_ns for f in frames}) == len(frames)
    finally:
        cam.disconnect()
    assert fake.captures[-1].released


# --- unplug, stall ----------------------------------------------------------------------------------


def gelsight_node(fake: FakeVideoDevices, clock: Clock, **gelsight: Any) -> SensorNode:
    fields: dict[str, Any] = dict(width=640, height=480, stall_timeout_s=0.5, retry_interval_s=1.0)
    fields.update(gelsight)
    config = SensorConfig(source="gelsight", gelsight=GelSightConfig(**fields))
    devices = dict(list_devices=fake.list, open_capture=fake.open, clock=clock, threaded=False)
    return build_sensor(config, None, 0, 1, gelsight_devices=devices)


def tick(node: SensorNode, clock: Clock, grab: bool = True) -> TactileFrame | None:
    """The camera delivers (if ``grab``), 1/15 s passes, the sensor ticks: its frame or None."""
    camera = node.camera
    assert isinstance(camera, GelSightMini)
    if grab:
        camera.grab_once()
    clock.advance(1 / 15)
    emits = node.on_timer(clock())
    return None if not emits else emits[0].message


def test_unplug_degrades_the_health_publishes_nothing_and_reconnects() -> None:
    fake = FakeVideoDevices()
    device = fake.add(MINI, EDGES)
    clock = Clock()
    node = gelsight_node(fake, clock, background=str(REAL / "background.png"))
    node.start(clock())
    assert node.health_state() is ServiceState.STARTING
    frame = tick(node, clock)
    assert isinstance(frame, TactileFrame) and node.health_state() is ServiceState.READY
    fake.unplug(device)
    assert tick(node, clock) is None  # the read fails: released, nothing published
    assert node.health_state() is ServiceState.DEGRADED
    assert any("the read failed (unplugged?)" in e for e in node.errors)
    listings = fake.listings
    for _ in range(45):  # 3 s: looked for again every retry_interval_s (1 s), not on every tick
        assert tick(node, clock) is None
    assert fake.listings - listings == 3
    problem = str(node.health_details()["problem"])
    assert problem.startswith(
        "GelSight Mini not found (looked for name 'GelSight Mini' in /sys/class/video4linux"
    )
    assert any(e.startswith("GelSight Mini not found (looked for name") for e in node.errors)
    assert node.health_state() is ServiceState.DEGRADED and node.misses >= 10
    fake.plug(device)
    frames = [tick(node, clock) for _ in range(17)]  # back within a retry interval
    assert frames[-1] is not None and node.health_state() is ServiceState.READY
    assert node.health_details()["problem"] is None and node.camera.details()["camera.opens"] == 2
    assert node.camera.details()["camera.losses"] == 1
    node.close()


def test_a_stall_is_reported_with_its_age_no_stale_frame_and_recovers() -> None:
    fake = FakeVideoDevices()
    device = fake.add(MINI, EDGES)
    clock = Clock()
    node = gelsight_node(fake, clock, background=str(REAL / "background.png"))
    node.start(clock())
    assert tick(node, clock) is not None
    fake.stall(device)
    camera = node.camera
    assert isinstance(camera, GelSightMini)
    assert not camera.grab_once()  # a stalled camera's read fails at once on the fake: a lost camera
    fake.resume(device)
    assert tick(node, clock) is None  # lost: looked for again a retry interval after the last scan
    frames = [tick(node, clock) for _ in range(17)]
    assert frames[-1] is not None and node.camera.details()["camera.opens"] == 2
    # A stall where the reads just do not return (blocked in the driver): nothing is grabbed.
    last = tick(node, clock)
    assert last is not None
    for _ in range(6):  # 0.4 s: within the timeout it is a wait, not a problem
        assert tick(node, clock, grab=False) is None
    assert node.health_state() is ServiceState.READY and node.problem is None
    for _ in range(3):
        assert tick(node, clock, grab=False) is None
    problem = node.health_details()["problem"]
    assert isinstance(problem, str) and problem.startswith("stalled: no frame for 0.")
    assert node.health_state() is ServiceState.DEGRADED
    stalled_reports = sum(e.startswith("stalled") for e in node.errors)
    for _ in range(5):  # the age grows; it is reported once
        tick(node, clock, grab=False)
    assert sum(e.startswith("stalled") for e in node.errors) == stalled_reports == 1
    assert "stalled: no frame for 1.0 s" in str(node.health_details()["problem"])
    # A frame grabbed now, but handed out only once it is read: the stall ends.
    frame = tick(node, clock)
    assert frame is not None and frame.header.stamp_ns > last.header.stamp_ns
    assert node.health_state() is ServiceState.READY and node.problem is None
    node.close()


def test_a_frame_older_than_the_stall_timeout_is_never_handed_out() -> None:
    fake = FakeVideoDevices()
    fake.add(MINI, EDGES)
    clock = Clock()
    cam = mini(fake, clock)
    cam.connect()
    assert cam.grab_once()
    clock.advance(0.6)  # beyond stall_timeout_s 0.5 before anyone read it
    assert cam.read(clock()) is None and str(cam.problem()).startswith("stalled")


def test_the_capture_thread_survives_unplug_and_stall_in_real_time() -> None:
    fake = FakeVideoDevices(realtime=True, read_timeout_s=0.1)
    device = fake.add(MINI, numbered(4), fps=50.0)
    cam = GelSightMini(
        stream=SMALL,
        background=np.zeros((H, W, 3), np.uint8),
        stall_timeout_s=0.3,
        retry_interval_s=0.05,
        list_devices=fake.list,
        open_capture=fake.open,
    )

    def wait_for(condition: Any, what: str, timeout_s: float = 30.0) -> None:  # generous: load delays
        deadline = time.monotonic() + timeout_s
        while not condition():
            assert time.monotonic() < deadline, f"{what}: {cam.problem()}"
            time.sleep(0.01)

    def streaming() -> bool:
        return cam.problem() is None and cam.read(time.time_ns()) is not None

    cam.connect()
    try:
        wait_for(streaming, "first frames")
        fake.unplug(device)
        wait_for(lambda: "not found" in str(cam.problem()), "unplug noticed")
        assert cam.read(time.time_ns()) is None
        fake.plug(device)
        wait_for(streaming, "back after the plug")
        fake.stall(device)
        wait_for(lambda: cam.problem() is not None, "stall noticed")
        fake.resume(device)
        wait_for(streaming, "back after the stall")
        assert cam.details()["camera.opens"] >= 2
    finally:
        cam.disconnect()


def test_device_layer_failures_are_reported_never_raised() -> None:
    clock = Clock()

    def broken_listing() -> list:
        raise PermissionError("/sys/class/video4linux: permission denied")

    cam = GelSightMini(stream=SMALL, list_devices=broken_listing, clock=clock, threaded=False)
    cam.connect()
    assert "listing the video devices failed: PermissionError" in str(cam.problem())
    fake = FakeVideoDevices()
    fake.add(MINI, EDGES)

    def exploding_open(device: Any) -> Any:
        raise RuntimeError("VIDIOC_S_FMT: Device or resource busy")

    cam = GelSightMini(
        stream=SMALL, list_devices=fake.list, open_capture=exploding_open, clock=clock, threaded=False
    )
    cam.connect()
    assert "found but not opened" in str(cam.problem()) and "resource busy" in str(cam.problem())
    node = gelsight_node(FakeVideoDevices(), clock)
    node.start(clock())  # no camera at all: the service starts, degraded, and says why
    assert node.health_state() is ServiceState.DEGRADED and node.on_timer(clock()) == []


# --- background, depth ------------------------------------------------------------------------------


def test_the_background_is_captured_from_the_first_frames_and_not_published() -> None:
    fake = FakeVideoDevices()
    frames = numbered(6)
    fake.add(MINI, frames)
    clock = Clock()
    cam = mini(fake, clock, background_frames=3)
    cam.connect()
    assert cam.background is None and cam.problem() is None
    for _ in range(3):
        assert cam.grab_once()
        assert cam.read(clock()) is None  # background frames are not handed out
    # The mean of frames 0, 1, 2 (red 0, 10, 20): 10.
    assert cam.background is not None and red(cam.background) == 10
    assert cam.details()["camera.background"] == "captured at start-up (mean of 3 frames)"
    assert cam.grab_once() and red(cam.read(clock()).rgb) == 30


def test_the_gelsight_frame_carries_depth_from_rgb_and_saves_its_background(tmp_path: Path) -> None:
    fake = FakeVideoDevices()
    fake.add(MINI, [BACKGROUND_BGR] * 2 + EDGES)
    clock = Clock()
    recording = tmp_path / "run"
    config = SensorConfig(
        source="gelsight:GelSight Mini R0B",
        gelsight=GelSightConfig(
            width=640, height=480, border_fraction=0.0, background_frames=2, save_background=True
        ),
    )
    devices = dict(list_devices=fake.list, open_capture=fake.open, clock=clock, threaded=False)
    node = build_sensor(config, None, 0, 1, recording_dir=recording, gelsight_devices=devices)
    node.start(clock())
    assert tick(node, clock) is None and node.health_state() is ServiceState.STARTING  # background 1 of 2
    assert tick(node, clock) is None  # background 2 of 2: captured, saved
    saved = cv2.imread(str(recording / SAVED_BACKGROUND))
    assert saved is not None and np.abs(saved.astype(int) - BACKGROUND_BGR.astype(int)).mean() < 1.0
    frame = tick(node, clock)  # edge_25: a pressed cube edge
    assert frame is not None and frame.depth_m is not None and frame.depth_m.shape == (H, W)
    assert frame.depth_m.dtype == np.float32 and frame.depth_m.max() == pytest.approx(Z_REST)
    assert Z_REST - frame.depth_m.min() > 5e-5  # pressed somewhere by more than 0.05 mm
    assert node.health_details()["depth_from_rgb"] is True and node.health_state() is ServiceState.READY
    node.close()


def test_a_background_file_is_loaded_and_checked(tmp_path: Path) -> None:
    fake = FakeVideoDevices()
    fake.add(MINI, EDGES)
    clock = Clock()
    node = gelsight_node(fake, clock, background=str(REAL / "background.png"))
    camera = node.camera
    assert isinstance(camera, GelSightMini) and camera.background_source == f"file {REAL / 'background.png'}"
    np.testing.assert_array_equal(camera.background, BACKGROUND_BGR[..., ::-1])
    node.start(clock())
    assert tick(node, clock) is not None  # the first frame is published: nothing to capture
    with pytest.raises(ValueError, match=r"sensor.gelsight.background: .*missing.png is not a readable"):
        gelsight_node(fake, clock, background=str(tmp_path / "missing.png"))
    cv2.imwrite(str(tmp_path / "small.png"), np.zeros((10, 20, 3), np.uint8))
    with pytest.raises(ValueError, match="is 20 x 10 px, not the sensor's 320 x 240"):
        gelsight_node(fake, clock, background=str(tmp_path / "small.png"))


def test_a_missing_colour_model_is_a_clear_error(tmp_path: Path) -> None:
    config = SensorConfig(source=f"folder:{REAL}", colour_model=str(tmp_path / "model.npz"))
    with pytest.raises(ValueError, match=r"sensor.colour_model: .*model.npz: no such file"):
        build_sensor(config, None, 0, 1)
    (tmp_path / "model.npz").write_bytes(b"not a model")
    with pytest.raises(ValueError, match=r"sensor\.colour_model: cannot load"):
        build_sensor(config, None, 0, 1)


def test_a_folder_with_background_png_gives_depth_and_never_the_background_as_a_frame() -> None:
    node = build_sensor(SensorConfig(source=f"folder:{REAL}", loop=False), None, 0, 1)
    node.start(0)
    assert isinstance(node.camera, FolderCamera)
    frames = [e.message for t in range(1, 8) for e in node.on_timer(t * NS)]
    assert [f.source for f in frames] == [f"edge_{a}_unlabeled.png" for a in (25, 30, 35, 40, 45)]
    assert all(f.depth_m is not None and Z_REST - f.depth_m.min() > 5e-5 for f in frames)
    details = node.health_details()
    assert details["background"] == "background.png" and details["depth_from_rgb"] is True
    # Depth from RGB off: the frames go without (the segmenter makes its own).
    off = build_sensor(SensorConfig(source=f"folder:{REAL}", depth_from_rgb=False), None, 0, 1)
    off.start(0)
    assert off.on_timer(NS)[0].message.depth_m is None


# --- configuration and the command line ------------------------------------------------------------


@pytest.mark.parametrize(
    ("source", "parsed"),
    [("gelsight", ("gelsight", "")), ("GelSight:GelSight Mini R0B", ("gelsight", "GelSight Mini R0B"))],
)
def test_gelsight_sources(source: str, parsed: tuple[str, str]) -> None:
    assert parse_source(source) == parsed and SensorConfig(source=source).source == source


@pytest.mark.parametrize("source", ["gelsight:", "gelsight:  ", "gelsightmini"])
def test_bad_gelsight_sources(source: str) -> None:
    with pytest.raises(ValidationError, match="'gelsight', 'gelsight:NAME'"):
        SensorConfig(source=source)


@pytest.mark.parametrize(
    ("fields", "message"),
    [
        ({"fourcc": "MJPEG"}, "four ASCII characters"),
        ({"border_fraction": 0.5}, "less than 0.5"),
        ({"border_px": 300, "width": 640, "height": 480}, "leaves nothing"),
        ({"stall_timeout_s": 0}, "greater than 0"),
        ({"nmae": "GelSight"}, "Extra inputs are not permitted"),
        ({"name": ""}, "at least 1 character"),
    ],
)
def test_bad_gelsight_configs_are_clear_errors(fields: dict, message: str) -> None:
    with pytest.raises(ValidationError, match=message):
        SensorConfig(source="gelsight", gelsight=fields)


def test_the_gelsight_table_of_a_graph_file(tmp_path: Path) -> None:
    text = DEFAULT_GRAPH.read_text().replace('source = "sim" ', 'source = "gelsight"')
    text += '\n[sensor.gelsight]\nname = "GelSight Mini R0B"\nfps = 15.0\nborder_px = 200\n'
    path = tmp_path / "real.toml"
    path.write_text(text)
    graph = load_graph(path)
    assert graph.sensor.source == "gelsight"
    assert (graph.sensor.gelsight.name, graph.sensor.gelsight.fps, graph.sensor.gelsight.border_px) == (
        "GelSight Mini R0B",
        15.0,
        200,
    )
    path.write_text(text.replace("fps = 15.0", "fps = -1"))
    with pytest.raises(ValueError, match=r"sensor.gelsight.fps"):
        load_graph(path)


def test_source_changes_reach_the_sensor_config() -> None:
    graph = load_graph(DEFAULT_GRAPH)
    changed = graph.with_changes(source=f"folder:{REAL}")
    assert changed.sensor.source == f"folder:{REAL}" and graph.sensor.source == "sim"
    assert GraphConfig.model_validate_json(changed.to_json()).sensor.source == f"folder:{REAL}"
    with pytest.raises(ValueError, match=r"sensor\.source"):
        graph.with_changes(source="camera:0")


def test_command_line_sources_are_checked_and_made_absolute() -> None:
    assert (
        command_line_source("folder:tests/data/gelsight-mini-real")
        == f"folder:{Path.cwd() / 'tests/data/gelsight-mini-real'}"
    )
    assert command_line_source("gelsight:GelSight Mini R0B") == "gelsight:GelSight Mini R0B"
    with pytest.raises(ValueError, match=r"^--source: 'sim', 'folder:DIR'"):
        command_line_source("webcam")


def up(argv: list[str], monkeypatch: pytest.MonkeyPatch) -> tuple[int, list[GraphConfig]]:
    """`vbt up ARGS` with the supervisor's run replaced: the graph it would have run."""
    seen: list[GraphConfig] = []

    def run(self: supervisor.Supervisor) -> int:
        seen.append(self.graph)
        return 0

    monkeypatch.setattr(supervisor.Supervisor, "run", run)
    args = build_parser().parse_args(["up", *argv])
    return args.func(args), seen


def test_vbt_up_source_overrides_the_graphs_sensor(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.chdir(REAL.parent.parent.parent)  # the repository: a relative folder
    code, seen = up(["--source", "folder:tests/data/gelsight-mini-real", "--out", str(tmp_path)], monkeypatch)
    assert code == 0 and seen[0].sensor.source == f"folder:{REAL.resolve()}"
    node = build_sensor(seen[0].sensor, None, 0, 1)
    assert isinstance(node.camera, FolderCamera) and node.camera.folder == REAL.resolve()
    code, seen = up(["--source", "gelsight:GelSight Mini R0B", "--out", str(tmp_path)], monkeypatch)
    assert code == 0 and seen[0].sensor.source == "gelsight:GelSight Mini R0B"
    code, seen = up(["--out", str(tmp_path)], monkeypatch)
    assert code == 0 and seen[0].sensor.source == "sim"  # without it, the graph's
    for argv, says in (
        (["--source", "webcam"], "vbt up: --source: 'sim', 'folder:DIR'"),
        (["--source", f"folder:{REAL}", "--config", str(FEATURE_GRAPH)], "this graph has no sensor service"),
    ):
        capsys.readouterr()
        code, seen = up([*argv, "--out", str(tmp_path)], monkeypatch)
        assert code == 2 and not seen and says in capsys.readouterr().err
    with pytest.raises(SystemExit):
        build_parser().parse_args(["up", "--help"])
    assert "--source" in capsys.readouterr().out
