"""Corners (issue 10, "sharp corners"; docs/design.md, "Curves and corners"): the corner feature as
the touch world, the simulated features and a rendered frame give it, the controllers' corner
handling, and a 90-degree corner followed at 0.5 cm/s by each controller."""

from __future__ import annotations

import math
from pathlib import Path

import msgpack
import numpy as np
import pytest

from services.graph import FEATURE_GRAPH, load_graph
from services.tools.run import run_trial, trial_graph
from shared.controllers import CONTROLLERS, make_controller
from shared.controllers.corner import (
    CornerConfig,
    CornerObservation,
    CornerTracker,
    TrackedCorner,
    chord_features,
    chord_guidance,
)
from shared.messages import ContourMeasurement, FeatureEstimate, Header, decode, encode
from shared.perception.lines import corner_to_features, find_corner
from shared.perception.render import TactileRenderer
from shared.sim.corner_sim import CornerNoise, measure_corner
from shared.sim.scenarios import load_scenario
from shared.sim.touch_world import TouchWorld
from shared.sim.world_render import WorldRenderer
from shared.tactile_model import TactileModel

EDGE_1 = 0.015  # [m] the short corner's first edge, then a 90-degree left turn and 2 cm more
SHORT_CORNER = f"""name = "short-corner"
description = "1.5 cm of edge, a 90 degree left turn, 2 cm more (tests/test_corners.py)"
vmax_mps = 0.005
max_duration_s = 20.0

[object]
kind = "polyline"
points_m = [[0.0, 0.0], [{EDGE_1}, 0.0], [{EDGE_1}, 0.02]]

[start]
r_m = [0.0005, 0.0005]
beta_rad = [0.05, 0.05]
delta_m = [0.0005, 0.0005]
arc_m = [0.007, 0.007]
"""


@pytest.fixture(scope="module")
def model() -> TactileModel:
    return TactileModel()


@pytest.fixture(scope="module")
def scenario_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("corners") / "short-corner.toml"
    path.write_text(SHORT_CORNER)
    return path


@pytest.fixture(scope="module")
def world(scenario_file: Path, model: TactileModel) -> TouchWorld:
    return TouchWorld(load_scenario(str(scenario_file)).build_object(), model)


def pose_before_vertex(world: TouchWorld, ahead_m: float, yaw_rad: float = 0.0) -> np.ndarray:
    """A pose on the first edge (beta 0.05, r 0.3 mm) whose gel centre is ahead_m before the vertex,
    turned by yaw_rad about its optical axis."""
    T = world.sensor_pose_for_features(EDGE_1 - 0.004, np.array([0.0003, 0.05, 0.0, 0.020]))
    T[:3, 3] += T[:3, 0] * (0.004 - ahead_m)
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    T[:3, :3] = T[:3, :3] @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return T


def vertex_in_camera(world: TouchWorld, T: np.ndarray) -> tuple[np.ndarray, float, float]:
    """The vertex's pixel, and the two edges' directions in C (incoming travel, outgoing)."""
    k = world.model.intrinsics
    R, t = T[:3, :3], T[:3, 3]
    V = (world.contour.point_at(EDGE_1) - t) @ R
    uv = np.array([k.f * V[0] / V[2] + k.cx, k.f * V[1] / V[2] + k.cy])
    d_in = world.contour.tangent_at(EDGE_1 - 0.002) @ R
    d_out = world.contour.tangent_at(EDGE_1 + 0.002) @ R
    return uv, math.atan2(d_in[1], d_in[0]), math.atan2(d_out[1], d_out[0])


def wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def test_the_touch_world_measures_the_corner_and_extends_the_edge(world: TouchWorld) -> None:
    T = pose_before_vertex(world, 0.002)  # the vertex between the centre and the column ahead
    reading = world.sense(T)
    assert reading.contact and reading.extrapolated and reading.corner is not None
    uv, h_in, h_out = vertex_in_camera(world, T)
    np.testing.assert_allclose(reading.corner.uv_px, uv, atol=0.05)
    assert reading.corner.turn_rad == pytest.approx(wrap(h_out - h_in), abs=1e-3)
    assert reading.corner.turn_rad == pytest.approx(-math.pi / 2, abs=1e-3)  # a left turn: toward -v
    assert reading.corner.heading_rad == pytest.approx(h_out, abs=1e-3)
    # The column ahead crosses no contour: its point is the first edge's, extended, so the features
    # are the edge's (as 2 mm earlier, where both columns cross it).
    earlier = world.sense(pose_before_vertex(world, 0.008))  # both columns on the first edge
    assert earlier.contact and not earlier.extrapolated and earlier.corner.uv_px[0] > 240.0  # type: ignore[union-attr]
    assert world.sense(pose_before_vertex(world, 0.012)).corner is None  # beyond the image
    np.testing.assert_allclose(reading.xi[1:], earlier.xi[1:], atol=1e-6)  # the same straight edge
    assert reading.xi[0] - earlier.xi[0] == pytest.approx(0.006 * math.sin(0.05), abs=1e-5)  # 6 mm on


def test_the_simulated_corner_measurement_is_the_geometry_with_its_noise(world: TouchWorld) -> None:
    truth = world.sense(pose_before_vertex(world, 0.002)).corner
    rng = np.random.default_rng(0)
    noise = CornerNoise()
    samples = np.array([measure_corner(truth, rng, noise) for _ in range(2000)])
    assert measure_corner(None, rng) is None
    exact = truth.as_array()  # type: ignore[union-attr]
    assert np.all(np.abs(samples.mean(axis=0) - exact) <= [0.2, 0.2, 5e-6, 3e-3, 3e-3])  # unbiased
    np.testing.assert_allclose(
        samples.std(axis=0),
        [noise.position_px, noise.position_px, noise.depth_m, noise.angle_rad, noise.angle_rad],
        rtol=0.1,
    )


@pytest.mark.parametrize(("ahead_m", "yaw_deg"), [(0.003, 0.0), (0.0, 0.0), (0.0, -45.0)])
def test_a_rendered_frame_gives_the_corner_and_the_edge(
    world: TouchWorld, model: TactileModel, ahead_m: float, yaw_deg: float
) -> None:
    renderer = WorldRenderer(
        world, TactileRenderer(model.intrinsics, rng=np.random.default_rng(1), model=model)
    )
    T = pose_before_vertex(world, ahead_m, math.radians(yaw_deg))
    truth = world.sense(T)
    frame = renderer.render(T)
    corner = find_corner(frame.depth, model)
    assert corner is not None and truth.corner is not None
    np.testing.assert_allclose(corner.vertex_px, truth.corner.uv_px, atol=3.0)
    assert corner.turn_rad == pytest.approx(truth.corner.turn_rad, abs=0.05)
    assert corner.heading_rad == pytest.approx(truth.corner.heading_rad, abs=0.05)
    assert corner.depth_m == pytest.approx(truth.corner.depth_m, abs=1e-4)
    found = corner_to_features(corner, frame.depth, model)
    assert found is not None
    s1, s2, xi, extrapolated = found
    assert extrapolated == truth.extrapolated
    assert abs(s1[1] - truth.s1[1]) < 4.0 and abs(s2[1] - truth.s2[1]) < 4.0
    assert xi[1] == pytest.approx(truth.xi[1], abs=0.05)


# A sharp corner whose two edges leave the image on one side once the sensor is on its vertex:
# a 132-degree left turn (a thin triangle's), 2 cm of edge before and after.
SHARP_V = """name = "sharp-v"
description = "2 cm of edge, a 132 degree left turn, 2 cm more (tests/test_corners.py)"
vmax_mps = 0.005
max_duration_s = 20.0

[object]
kind = "polyline"
points_m = [[0.013383, 0.014863], [0.0, 0.0], [0.02, 0.0]]
"""


@pytest.mark.parametrize("past_m", [0.0, 0.003, 0.006])
def test_on_and_past_a_sharp_vertex_the_frame_gives_the_outgoing_edge(
    tmp_path: Path, model: TactileModel, past_m: float
) -> None:
    """A trial may start on a corner, and the sensor leaves every corner it turned at from its
    vertex: the V opens ahead, its vertex at one end of the crest (found all the same), and a
    column ahead of the vertex crosses both edges, where the touch world keeps to the outgoing
    one (the edge the sensor is on), not the chord across to the incoming one."""
    path = tmp_path / "sharp-v.toml"
    path.write_text(SHARP_V)
    world = TouchWorld(load_scenario(str(path)).build_object(), model)
    T = world.sensor_pose_for_features(0.02 + past_m, np.array([0.0, 0.0, 0.0, 0.020]))
    truth = world.sense(T)
    frame = WorldRenderer(
        world, TactileRenderer(model.intrinsics, rng=np.random.default_rng(3), model=model)
    ).render(T)
    corner = find_corner(frame.depth, model)
    assert corner is not None and truth.corner is not None
    np.testing.assert_allclose(corner.vertex_px, truth.corner.uv_px, atol=3.0)
    assert corner.turn_rad == pytest.approx(truth.corner.turn_rad, abs=0.05)
    assert corner.heading_rad == pytest.approx(truth.corner.heading_rad, abs=0.05)
    found = corner_to_features(corner, frame.depth, model)
    assert found is not None
    s1, s2, xi, extrapolated = found
    assert extrapolated == truth.extrapolated
    assert abs(s1[1] - truth.s1[1]) < 4.0 and abs(s2[1] - truth.s2[1]) < 4.0
    assert xi[0] == pytest.approx(truth.xi[0], abs=3e-4) and xi[1] == pytest.approx(truth.xi[1], abs=0.05)


@pytest.mark.parametrize("name", ["straight-edge", "s-shape"])
def test_a_straight_edge_or_a_curve_shows_no_corner(model: TactileModel, name: str) -> None:
    # The s-shape's 3 cm radius turns 0.6 rad across the image: split in two it looks like a corner
    # but for its bowed arms.
    world = TouchWorld(load_scenario(name).build_object(), model)
    T = world.sensor_pose_for_features(0.05, np.array([0.0, 0.1, 0.0, 0.020]))
    renderer = WorldRenderer(
        world, TactileRenderer(model.intrinsics, rng=np.random.default_rng(2), model=model)
    )
    assert world.sense(T).corner is None
    assert find_corner(renderer.render(T).depth, model) is None


def test_the_controllers_slow_down_before_a_corner_and_turn_in_place_at_it(model: TactileModel) -> None:
    x = model.state_from_points(*model.points_on_columns(np.array([0.0, 0.0, 0.0, 0.020])))
    k = model.intrinsics
    for name in CONTROLLERS:
        controller = make_controller(name, model, vmax=0.005)
        free = controller.step(0.0, x)
        # The vertex 1 mm ahead, the contour turning left (toward -v) by 90 degrees.
        ahead = CornerObservation(
            np.array([k.cx + 1e-3 * k.f / 0.02, k.cy, 0.02, -math.pi / 2, -math.pi / 2]), 0.02
        )
        slow = controller.step(0.02, x, corner=ahead)
        assert free.forward_speed_desired == pytest.approx(0.005, rel=0.02)
        assert slow.forward_speed_desired == pytest.approx(1.5e-3, rel=0.05), name
        at_vertex = CornerObservation(np.array([k.cx, k.cy, 0.02, -math.pi / 2, -math.pi / 2]), 0.04)
        turn = controller.step(0.04, x, corner=at_vertex)
        assert controller.turning and turn.ok
        assert abs(turn.twist[0]) < 1e-4 and turn.twist[5] == pytest.approx(-0.8)  # about its axis, left
        done = CornerObservation(np.array([k.cx, k.cy, 0.02, -math.pi / 2, 0.01]), 0.06)
        after = controller.step(0.06, x, corner=done)
        assert not controller.turning and after.forward_speed_desired == pytest.approx(0.005, rel=0.02)
        off = make_controller(name, model, vmax=0.005, corners={"enabled": False})
        assert off.step(0.0, x, corner=at_vertex).twist[0] > 1e-3  # the paper's law runs past it


def test_corner_fields_default_so_old_messages_decode() -> None:
    nan = np.full(3, np.nan)
    m = ContourMeasurement(
        header=Header(stamp_ns=1), contact=False, s1=nan, s2=nan, xi=np.full(4, np.nan),
        covariance=np.full((6, 6), np.nan),
    )  # fmt: skip
    old = msgpack.unpackb(encode(m))
    del old["corner"], old["extrapolated"]
    decoded = decode(ContourMeasurement, msgpack.packb(old, use_bin_type=True))
    assert decoded.corner is None and not decoded.extrapolated
    e = FeatureEstimate(
        header=Header(stamp_ns=1), initialized=False, x=np.full(10, np.nan), P=np.full((10, 10), np.nan)
    )
    old = msgpack.unpackb(encode(e))
    del old["corner"], old["corner_stamp_ns"]
    assert decode(FeatureEstimate, msgpack.packb(old, use_bin_type=True)).corner is None
    with pytest.raises(ValueError, match="stamp"):
        FeatureEstimate(**{**e.model_dump(), "corner": np.array([1.0, 2.0, 0.02, 0.0, 0.0])})


def turned_in_place(twist: np.ndarray) -> bool:
    """Whether the sensor stood (|v_x| < 1 mm/s) and turned left (w_z < -0.5 rad/s) for 1 s."""
    turning = (np.abs(twist[:, 0]) < 1e-3) & (twist[:, 5] < -0.5)
    return int(turning.sum()) >= 50  # the referee's 50 Hz rows


@pytest.mark.parametrize("controller", sorted(CONTROLLERS))
def test_a_90_degree_corner_is_followed_at_half_a_cm_per_s(scenario_file: Path, controller: str) -> None:
    g = trial_graph(load_graph(FEATURE_GRAPH), str(scenario_file), controller, trial=1, seed=0, vmax=0.005)
    result = run_trial(g)
    m = result.metrics
    assert result.end_reason == "completed" and m.completed and not m.contact_lost
    assert m.path_error_rms_m < 1.5e-3  # the gel's centre stayed near the contour, round the corner


def test_it_turns_in_place_and_without_corner_handling_the_corner_is_lost(tmp_path: Path) -> None:
    # With the paper's white measurement noise, which does not bend the measured line around the
    # corner as the measured errors of a line extractor do.
    white = tmp_path / "short-corner-white.toml"
    white.write_text(SHORT_CORNER + '\n[measurement]\nmodel = "white"\n')
    runs = {}
    for enabled in (True, False):
        g = trial_graph(
            load_graph(FEATURE_GRAPH),
            str(white),
            "vbt-mpc",
            trial=1,
            seed=0,
            vmax=0.005,
            controller_overrides={"corners": {"enabled": enabled}},
        )
        runs[enabled] = run_trial(g)
    assert runs[True].metrics.completed and runs[True].metrics.path_error_rms_m < 0.5e-3
    assert turned_in_place(runs[True].series["twist"])
    assert not runs[False].metrics.completed


def tracked_from_reading(world: TouchWorld, corner: object) -> TrackedCorner:
    """A measured corner (the touch world's, exact) as the controllers track it, in C."""
    k = world.model.intrinsics
    u, v, Z, turn, heading = corner.as_array()  # type: ignore[attr-defined]
    return TrackedCorner((u - k.cx) * Z / k.f, (v - k.cy) * Z / k.f, Z, turn, heading)


@pytest.mark.parametrize("yaw_deg", [0.0, -20.0])
def test_the_corner_model_gives_the_chord_the_columns_see(model: TactileModel, yaw_deg: float) -> None:
    """At the hexagon's first corner (arc 15 mm, a 60-degree left turn), from the vertex ahead of
    the column ahead to past the column behind: the corner model's r and beta are the true
    features (the chord between the two crossings), and its rows the true points' rows, wherever
    both crossings lie inside the image."""
    world = TouchWorld(load_scenario("hexagon").build_object(), model)
    k = model.intrinsics
    base = world.sensor_pose_for_features(0.008, np.array([0.0003, 0.05, 0.0, 0.020]))
    c, s_ = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    base[:3, :3] = base[:3, :3] @ np.array([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]])
    seen = 0
    for ahead in np.linspace(0.0065, -0.0035, 21):  # the vertex's distance ahead of the gel centre
        T = base.copy()
        T[:3, 3] += base[:3, 0] * (0.007 - ahead)
        reading = world.sense(T)
        if reading.corner is None or not reading.contact or reading.extrapolated:
            continue  # (extrapolated: the outgoing edge crosses the column ahead outside the image)
        tracked = tracked_from_reading(world, reading.corner)
        columns_x = tuple((u - k.cx) * tracked.Z / k.f for u in k.columns)
        y1, y2, r, beta = chord_features(tracked, columns_x)  # type: ignore[misc]
        assert beta == pytest.approx(reading.xi[1], abs=5e-3), ahead
        assert r == pytest.approx(reading.xi[0], abs=3e-5), ahead
        assert k.f * y1 / reading.s1[2] + k.cy == pytest.approx(reading.s1[1], abs=1.0)
        assert k.f * y2 / reading.s2[2] + k.cy == pytest.approx(reading.s2[1], abs=1.0)
        seen += 1
    assert seen >= 10


def test_a_gentle_corner_caps_the_speed_and_turns_the_sensor_ahead_of_the_chord(model: TactileModel) -> None:
    """The vertex of a 60-degree left turn just inside the column ahead: the chord turns fastest
    there (0.19 rad/mm), so v_xd is capped to about chord_rate / 0.19 rad/mm; the chord it will
    see is an equivalent curvature of the turn's sign (dbeta/dt = v_x kappa < 0); every
    controller turns left (w_z < 0) before the estimate shows any beta error, and none does
    with the gentle corners off."""
    x = model.state_from_points(*model.points_on_columns(np.array([0.0, 0.0, 0.0, 0.020])))
    k = model.intrinsics
    turn = -math.pi / 3
    cc = CornerConfig()
    columns_x = tuple((u - k.cx) * 0.02 / k.f for u in k.columns)
    weight, kappa, cap = chord_guidance(TrackedCorner(4.3e-3, 0.0, 0.02, turn, turn), columns_x, 0.01, cc)  # type: ignore[misc]
    assert weight == 1.0 and kappa < -100.0 and cap == pytest.approx(cc.chord_rate / 0.19e3, rel=0.1)
    far = chord_guidance(TrackedCorner(9e-3, 0.0, 0.02, turn, turn), columns_x, 0.01, cc)
    assert far == (0.0, 0.0, math.inf)  # nothing turns within reach: the law alone
    vertex_u = k.cx + 4.3e-3 * k.f / 0.02
    for name in CONTROLLERS:
        for gentle in (True, False):
            controller = make_controller(name, model, vmax=0.01, corners={"gentle": gentle})
            controller.step(0.0, x)
            out = controller.step(
                0.02, x, corner=CornerObservation(np.array([vertex_u, k.cy, 0.02, turn, turn]), 0.02)
            )
            assert out.ok, name
            if gentle:
                assert out.forward_speed_desired == pytest.approx(cap, rel=0.05), name
                assert out.twist[5] < -0.05, name
            else:
                assert out.forward_speed_desired == pytest.approx(0.01, rel=0.02), name
                assert abs(out.twist[5]) < 0.02, name


def test_the_hexagon_corner_at_1_cm_per_s_within_the_papers_beta_rmse(tmp_path: Path) -> None:
    """One hexagon corner (the `corner` scenario) at 1 cm/s with VBT-MPC: within the paper's beta
    RMSE (0.046 rad) with the gentle corners' handling, well outside it without."""
    rmse = {}
    for gentle in (True, False):
        g = trial_graph(
            load_graph(FEATURE_GRAPH),
            "corner",
            "vbt-mpc",
            trial=1,
            seed=0,
            vmax=0.01,
            controller_overrides={"corners": {"gentle": gentle}},
        )
        result = run_trial(g)
        assert result.metrics.completed
        rmse[gentle] = result.metrics.rmse
    assert rmse[True]["beta"] < 0.035 and rmse[True]["r"] < 0.3e-3
    assert rmse[False]["beta"] > 0.046


def test_a_corner_turning_by_about_the_threshold_keeps_its_class() -> None:
    """Its turn measured a little above and below min_turn_rad by turns (a 71.5-degree corner
    against 1.25 rad), a corner is stopped at, or passed, throughout, by the class it was first
    seen with; its averaged turn far enough past the threshold the other way changes the class."""
    cc = CornerConfig()
    threshold = cc.min_turn_rad

    def tracker() -> CornerTracker:
        return CornerTracker(300.0, 160.0, 120.0, 1.0, cc.observation_gain, threshold, cc.hysteresis_rad)

    def classes(turns: list[float]) -> list[bool | None]:
        corners = tracker()
        seen = []
        for i, turn in enumerate(turns):
            observation = CornerObservation(np.array([200.0, 120.0, 0.02, turn, 0.5]), capture_t=0.02 * i)
            tracked = corners.update(0.02 * i, observation, np.zeros(6))
            assert tracked is not None
            seen.append(tracked.sharp)
        return seen

    flicker = [threshold + 0.015 * (-1) ** i for i in range(40)]  # above, below, above, ...
    assert classes(flicker) == [True] * 40
    assert classes([threshold - 0.015 * (-1) ** i for i in range(40)]) == [False] * 40
    # Seen sharp at first (at the image's border, say), then steadily 0.2 rad less: gentle.
    assert classes([threshold + 0.02] + [threshold - 0.2] * 20)[-1] is False
    assert classes([threshold - 0.02] + [threshold + 0.2] * 20)[-1] is True
    with pytest.raises(ValueError, match="hysteresis_rad"):
        CornerConfig(hysteresis_rad=1.0)
