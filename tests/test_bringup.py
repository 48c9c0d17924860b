"""The bring-up tools (services/tools/bringup.py, shared/calibration.py) against the simulator
and the fakes: the colour model from rendered ball presses, the contact band from a slow press
onto the simulated straight edge through the fake Kortex Gen3, and T_TC from simulated touches."""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from services import cli
from services.tools import bringup
from shared.calibration import (
    analyse_press,
    ball_truth,
    check_press,
    find_ball_press,
    solve_mount,
)
from shared.controllers.base import TwistBounds
from shared.devices.kortex import KortexArm, KortexConfig
from shared.kinematics import DEFAULT_FLANGE_TO_SENSOR, Gen3Kinematics, Gen3Parameters, rotation_vector
from shared.perception.depth_from_rgb import ColourGradientModel
from shared.perception.extractors import make_extractor
from shared.perception.render import TactileRenderer, ball_depth_map
from shared.sim.arm_sim import ArmSimConfig, SimulatedArm, SimulatedGen3
from shared.sim.camera import SimulatedGelSight
from shared.sim.fake_kortex import FakeGen3
from shared.sim.scenarios import load_scenario
from shared.sim.touch_world import TouchWorld
from shared.sim.trial import trial_start
from shared.tactile_model import SensorIntrinsics, TactileModel
from vbt_config import CONFIG_DIR

K = SensorIntrinsics()
BALL_R = 0.003
SHIPPED = Path(__file__).resolve().parents[1] / "shared" / "perception" / "data" / "colour_to_gradient.npz"


class SimClock:
    """Simulated time: sleeping advances it."""

    def __init__(self) -> None:
        self.t = 0.0

    def now(self) -> float:
        return self.t

    def sleep(self, seconds: float) -> None:
        self.t += max(seconds, 0.0)


def _presses(
    renderer: TactileRenderer, rng: np.random.Generator, n: int
) -> list[tuple[np.ndarray, tuple, float]]:
    out = []
    for _ in range(n):
        c = (float(rng.uniform(70, 250)), float(rng.uniform(70, 170)))
        p = float(rng.uniform(0.4e-3, 0.9e-3))
        out.append((renderer.render(ball_depth_map(c, BALL_R, p, K)).rgb, c, p))
    return out


@pytest.fixture(scope="module")
def press_folder(tmp_path_factory: pytest.TempPathFactory) -> Path:
    rng = np.random.default_rng(7)
    renderer = TactileRenderer(rng=rng)
    folder = tmp_path_factory.mktemp("presses")
    cv2.imwrite(str(folder / "background.png"), cv2.cvtColor(renderer.background_image(), cv2.COLOR_RGB2BGR))
    untouched = renderer.render(np.full((K.height, K.width), np.inf, np.float32)).rgb
    cv2.imwrite(str(folder / "a_untouched.png"), cv2.cvtColor(untouched, cv2.COLOR_RGB2BGR))
    for i, (rgb, _, _) in enumerate(_presses(renderer, rng, 6)):
        cv2.imwrite(str(folder / f"press_{i}.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    return folder


def _shape_error(model: ColourGradientModel, rng: np.random.Generator) -> float:
    """Mean RMS error of the indentation's shape in the cap of held-out rendered presses [m]."""
    renderer = TactileRenderer(rng=rng)
    bg = renderer.background_image()
    errors = []
    for rgb, c, p in _presses(renderer, rng, 4):
        depth = np.minimum(ball_depth_map(c, BALL_R, p, K), K.z_rest)
        a_px = math.sqrt(BALL_R**2 - (BALL_R - p) ** 2) * K.f / K.z_rest
        v, u = np.mgrid[0 : K.height, 0 : K.width]
        cap = np.hypot(u - c[0], v - c[1]) < 0.7 * a_px
        errors.append(check_press(model, rgb, bg, (depth, cap, ~cap), K).rms_m)
    return float(np.mean(errors))


def test_calibrate_sensor_from_saved_presses_matches_the_shipped_model(
    press_folder: Path, tmp_path: Path
) -> None:
    out = tmp_path / "cal"
    code = cli.main(
        [
            "calibrate-sensor",
            "--ball-radius-mm",
            "3",
            "--frames",
            str(press_folder),
            "--presses",
            "6",
            "--out",
            str(out),
        ]
    )
    assert code == 0
    fitted = ColourGradientModel.load(out / "colour_model.npz")
    assert sorted(p.name for p in out.glob("press_*.png")) == [f"press_{i:02d}.png" for i in range(1, 7)]
    # The untouched frame was refused (no contact), the six presses taken.
    fitted_error = _shape_error(fitted, np.random.default_rng(21))
    shipped_error = _shape_error(ColourGradientModel.load(SHIPPED), np.random.default_rng(21))
    assert fitted_error < 1.5 * shipped_error + 5e-6, (fitted_error, shipped_error)
    assert fitted_error < 40e-6


def test_calibrate_sensor_from_a_camera_source(
    press_folder: Path, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    # The folder camera (its background.png the background), without prompts, as scripted use runs it.
    out = tmp_path / "cal"
    args = ["calibrate-sensor", "--ball-radius-mm", "3", "--source", f"folder:{press_folder}", "--yes"]
    code = cli.main([*args, "--presses", "3", "--out", str(out)])
    text = capsys.readouterr().out
    assert code == 0, text
    assert "not usable, take it again: no contact found" in text
    assert "colour_model = " in text and (out / "colour_model.npz").is_file()


def test_press_checks_name_the_problem() -> None:
    rng = np.random.default_rng(3)
    renderer = TactileRenderer(rng=rng)
    bg = renderer.background_image()
    deep = renderer.render(ball_depth_map((160.0, 120.0), BALL_R, 0.0015, K)).rgb
    assert any("too large" in p for p in find_ball_press(deep, bg, 0.0015, K).problems)
    edge = renderer.render(ball_depth_map((12.0, 120.0), BALL_R, 0.0008, K)).rgb
    assert any("border" in p for p in find_ball_press(edge, bg, BALL_R, K).problems)
    good = find_ball_press(
        renderer.render(ball_depth_map((150.0, 110.0), BALL_R, 0.0007, K)).rgb, bg, BALL_R, K
    )
    assert good.ok and abs(good.centre_px[0] - 150.0) < 3 and abs(good.centre_px[1] - 110.0) < 3
    depth, cap, far = ball_truth(good, BALL_R, K)
    assert cap.any() and far.any() and not (cap & far).any() and depth.min() < K.z_rest


@pytest.mark.parametrize(
    "args",
    [["--ball-radius-mm", "0"], ["--ball-radius-mm", "3", "--frames", "/nonexistent"]],
)
def test_calibrate_sensor_bad_input_is_one_line(args: list[str], capsys: pytest.CaptureFixture) -> None:
    assert cli.main(["calibrate-sensor", *args]) == 2
    err = capsys.readouterr().err
    assert err.startswith("vbt calibrate-sensor: ") and err.count("\n") == 1


# --- the contact band ------------------------------------------------------------------------


def test_analyse_press_finds_contact_band_and_saturation() -> None:
    s = np.linspace(0.0, 4e-3, 81)
    d = np.where(s < 1e-3, np.nan, 0.022 - (s - 1e-3))
    d = np.where(s > 3e-3, 0.020 - 0.1 * (s - 3e-3), d)  # saturates past 3 mm of travel
    band = analyse_press(s, d)
    assert band.first_contact_travel_m == pytest.approx(1e-3, abs=1e-4)
    assert band.end == "saturated" and band.deepest_usable_travel_m == pytest.approx(3e-3, abs=2e-4)
    assert band.band_m[0] == pytest.approx(0.020, abs=2e-4) and band.band_m[1] == pytest.approx(
        0.022, abs=1e-4
    )
    assert band.slope == pytest.approx(-1.0, abs=0.05) and not band.warnings
    with pytest.raises(ValueError, match="no contact"):
        analyse_press(s, np.full_like(s, np.nan))


def _edge_start(lift_m: float) -> tuple[np.ndarray, float, object]:
    """Joint angles with the gel ``lift_m`` back along its optical axis from the trial's start,
    and the gap [m] then left between the gel and the edge's crest (the start's delta is perturbed)."""
    scenario = load_scenario("straight-edge")
    world = TouchWorld(scenario.build_object(), TactileModel())
    start = trial_start(scenario, world, 1, 0, np.array([0.0, 0.0, 0.0, 0.020]), Gen3Kinematics())
    T = start.T_BC.copy()
    T[:3, 3] -= lift_m * T[:3, 2]  # back along the optical axis: clear of the edge
    q = Gen3Kinematics().inverse_kinematics(T, start.q)
    return q, lift_m - (TactileModel().intrinsics.z_rest - float(start.xi[3])), scenario


def _measurer() -> bringup.Measurer:
    model = TactileModel()
    return bringup.Measurer(make_extractor("ealf"), ColourGradientModel.load(SHIPPED), model)


def _kortex(q0: np.ndarray, clock: SimClock) -> tuple[KortexArm, FakeGen3]:
    fake = FakeGen3.at(q0, np.eye(4), clock=clock.now)
    config = KortexConfig(client="fake", workspace_min_m=(-1.0, -1.0, -1.0), workspace_max_m=(1.0, 1.0, 1.0))
    return KortexArm(config, TwistBounds(), fake.api), fake


def test_identify_contact_band_on_the_fake_gen3() -> None:
    # The gel 3 mm back from the trial's start (about 2 mm pressed): about 1 mm clear of the crest.
    q0, gap, scenario = _edge_start(0.003)
    clock = SimClock()
    arm, fake = _kortex(q0, clock)
    camera = SimulatedGelSight.for_object(scenario.build_object(), np.random.default_rng(1))
    limits = bringup.PressLimits(speed_mps=1e-3, max_press_m=0.003, time_limit_s=10.0)
    record, band = bringup.identify_contact_band(arm, camera, _measurer(), Gen3Kinematics(), limits, clock)
    assert record.stopped_by == "deepest press"
    # The contour shows about when the crest reaches the gel (``gap`` is the crest's at the image
    # columns; tilted, it touches a little earlier elsewhere), and delta then follows the press.
    assert gap - 0.4e-3 <= band.first_contact_travel_m < gap + 0.2e-3
    assert -1.2 < band.slope < -0.75
    assert band.band_m[1] > 0.0215
    assert band.band_m[0] == pytest.approx(K.z_rest - (limits.max_press_m - gap), abs=0.3e-3)
    # Stopped, back at the start, the session closed.
    assert np.allclose(fake.arm.commanded_twist, 0.0)
    T_end, T_start = Gen3Kinematics().sensor_pose(fake.arm.q), Gen3Kinematics().sensor_pose(q0)
    assert np.linalg.norm(T_end[:3, 3] - T_start[:3, 3]) < 0.2e-3
    names = [c.name for c in fake.calls]
    assert names.count("Base.Stop") >= 3 and names.index("SessionManager.CloseSession") > len(names) - 4
    assert max(abs(c.args[1][2]) for c in fake.calls if c.name == "Base.SendTwistCommand") <= 1e-3 + 1e-9


class _FailingCamera:
    """The simulated camera until its n-th read, which raises (a camera failing mid-press)."""

    def __init__(self, camera: SimulatedGelSight, n: int) -> None:
        self.camera, self.n = camera, n

    def __getattr__(self, name: str) -> object:
        return getattr(self.camera, name)

    def read(self, now_ns: int) -> object:
        self.n -= 1
        if self.n <= 0:
            raise RuntimeError("camera gone")
        return self.camera.read(now_ns)


def test_press_stops_the_arm_on_error_and_on_the_time_limit() -> None:
    q0, _, scenario = _edge_start(0.003)
    clock = SimClock()
    arm = SimulatedGen3(SimulatedArm(Gen3Kinematics(), q0, ArmSimConfig()))
    camera = _FailingCamera(
        SimulatedGelSight.for_object(scenario.build_object(), np.random.default_rng(1)), 6
    )
    limits = bringup.PressLimits(speed_mps=1e-3, max_press_m=0.003, time_limit_s=10.0)
    with pytest.raises(RuntimeError, match="camera gone"):
        bringup.identify_contact_band(arm, camera, _measurer(), Gen3Kinematics(), limits, clock)
    assert np.allclose(arm.arm.commanded_twist, 0.0)
    clock = SimClock()
    arm = SimulatedGen3(SimulatedArm(Gen3Kinematics(), q0, ArmSimConfig()))
    camera = SimulatedGelSight.for_object(scenario.build_object(), np.random.default_rng(1))
    short = bringup.PressLimits(speed_mps=1e-3, max_press_m=0.003, time_limit_s=1.0)
    with pytest.raises(ValueError, match="time limit"):
        bringup.identify_contact_band(arm, camera, _measurer(), Gen3Kinematics(), short, clock)
    assert np.allclose(arm.arm.commanded_twist, 0.0)


def test_identify_contact_band_refuses_a_sensor_already_in_contact(capsys: pytest.CaptureFixture) -> None:
    # The simulated graph starts the arm on the edge: the command refuses to press, nothing moves.
    graph = CONFIG_DIR / "sim.toml"
    code = cli.main(
        ["identify-contact-band", "--config", str(graph), "--method", "ealf", "--yes", "--out", "/tmp/x"]
    )
    assert code == 2
    assert "sees a contour already" in capsys.readouterr().err


def test_write_config_sets_the_band_and_keeps_the_old_file(tmp_path: Path) -> None:
    path = tmp_path / "real-robot.toml"
    shutil.copy(CONFIG_DIR / "real-robot.toml", path)
    bringup.write_config(path, [("controller.safety", "contact_band_m", "[0.0185, 0.0215]")])
    from services.graph import load_graph

    assert load_graph(path).controller.safety.contact_band_m == (0.0185, 0.0215)
    assert (tmp_path / "real-robot.toml.bak").read_text() == (CONFIG_DIR / "real-robot.toml").read_text()
    before = path.read_text()
    with pytest.raises(ValueError, match="not changed"):
        bringup.write_config(path, [("controller.safety", "contact_band_m", "[0.0185]")])
    assert path.read_text() == before


# --- the mount -----------------------------------------------------------------------------------


def _perturbed(
    T: np.ndarray, dp_m: tuple[float, float, float], dw_deg: tuple[float, float, float]
) -> np.ndarray:
    from shared.calibration import _exp_so3

    out = np.array(T, dtype=float)
    out[:3, :3] = out[:3, :3] @ _exp_so3(np.radians(dw_deg))
    out[:3, 3] += dp_m
    return out


def _touches(T_TC_true: np.ndarray, poses: list[tuple[float, tuple, float]]) -> list:
    """Touches of the straight edge taken with the true mount: each pose (arc, features, roll
    about the crest), the arm placed there (the user's jog), the touch read by the tool."""
    scenario = load_scenario("straight-edge")
    model = TactileModel()
    world = TouchWorld(scenario.build_object(), model)
    true_kin = Gen3Kinematics(Gen3Parameters(flange_to_sensor=tuple(map(tuple, T_TC_true.tolist()))))
    camera = SimulatedGelSight.for_object(scenario.build_object(), np.random.default_rng(2), model, true_kin)
    camera.connect()
    measurer = _measurer()
    tool = Gen3Kinematics(Gen3Parameters(flange_to_sensor=tuple(map(tuple, np.eye(4).tolist()))))
    q_seed = trial_start(scenario, world, 1, 0, np.array([0.0, 0.0, 0.0, 0.020]), true_kin).q
    touches = []
    for arc, xi, roll in poses:
        T = world.sensor_pose_for_features(arc, np.asarray(xi))
        # Roll about the crest's line through the gel's middle: the touch looks the same, the tool differs.
        axis = world.obj.contour.tangent_at(arc)
        R = _rot(axis, roll)
        pivot = world.obj.contour.point_at(arc)
        T[:3, :3] = R @ T[:3, :3]
        T[:3, 3] = R @ (T[:3, 3] - pivot) + pivot
        q = true_kin.inverse_kinematics(T, q_seed)
        arm = SimulatedGen3(SimulatedArm(true_kin, q, ArmSimConfig()))
        touch = bringup.take_touch(arm, camera, measurer, tool, SimClock())
        assert touch is not None
        touches.append(touch)
    return touches, world


def _rot(axis: np.ndarray, angle: float) -> np.ndarray:
    from shared.calibration import _exp_so3

    return _exp_so3(np.asarray(axis, dtype=float) / np.linalg.norm(axis) * angle)


def test_calibrate_mount_recovers_the_true_transform(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    T_config = np.asarray(DEFAULT_FLANGE_TO_SENSOR, dtype=float)
    T_true = _perturbed(T_config, (0.003, -0.002, 0.0015), (2.0, -1.5, 3.0))
    poses = [
        (0.02, (0.0, 0.0, 0.0, 0.020), 0.0),
        (0.04, (0.0005, 0.3, 0.05, 0.020), 0.15),
        (0.06, (-0.0005, -0.3, -0.05, 0.0195), -0.15),
        (0.08, (0.0, 0.5, 0.08, 0.020), 0.25),
        (0.10, (0.0008, -0.5, 0.0, 0.0205), -0.25),
        (0.05, (-0.0008, 0.15, -0.08, 0.020), 0.3),
    ]
    touches, world = _touches(T_true, poses)
    c = world.obj.contour
    # The edge: the crest's line in B (the straight edge's crest is straight).
    e0, d = c.point_at(0.0), c.tangent_at(0.0)
    fit = solve_mount(touches, e0, d, T_config)
    dp = np.linalg.norm(fit.T_TC[:3, 3] - T_true[:3, 3])
    dw = np.degrees(np.linalg.norm(rotation_vector(T_true[:3, :3].T @ fit.T_TC[:3, :3])))
    assert dp < 0.5e-3 and dw < 0.5, (dp, dw)
    assert not fit.warnings and fit.residual_rms_m < 0.2e-3
    # The same through the command, from the saved touches.
    saved = tmp_path / "touches.json"
    bringup.save_touches(saved, touches)
    graph = tmp_path / "graph.toml"
    shutil.copy(CONFIG_DIR / "real-robot.toml", graph)
    edge = ",".join(f"{x:.9f}" for x in (*e0, *d))
    code = cli.main(
        ["calibrate-mount", "--edge", edge, "--config", str(graph), "--touches-file", str(saved), "--write"]
    )
    assert code == 0, capsys.readouterr().err
    from services.graph import load_graph

    written = load_graph(graph).bridge.kortex.T_TC
    assert np.linalg.norm(written[:3, 3] - T_true[:3, 3]) < 0.5e-3


def test_calibrate_mount_warns_when_the_touches_do_not_constrain_it() -> None:
    T_config = np.asarray(DEFAULT_FLANGE_TO_SENSOR, dtype=float)
    same = [(arc, (0.0, 0.0, 0.0, 0.020), 0.0) for arc in (0.02, 0.05, 0.08)]
    touches, world = _touches(T_config, same)
    c = world.obj.contour
    fit = solve_mount(touches, c.point_at(0.0), c.tangent_at(0.0), T_config)
    assert fit.warnings and "hardly constrain" in fit.warnings[0]


def test_calibrate_mount_bad_edge_is_one_line(capsys: pytest.CaptureFixture) -> None:
    assert cli.main(["calibrate-mount", "--edge", "1,2,3"]) == 2
    assert capsys.readouterr().err.startswith("vbt calibrate-mount: --edge")
