"""Scenario files, their models and the contour CSV loader."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError

from shared.sim.scenarios import (
    SCENARIO_DIR,
    MeasurementConfig,
    PushConfig,
    Scenario,
    StartPerturbation,
    list_scenarios,
    load_scenario,
    read_contour_csv,
)
from shared.sim.touch_world import TouchWorld
from shared.tactile_model import TactileModel

SHIPPED = [
    "banana",
    "corner",
    "hexagon",
    "l-shape",
    "plate",
    "rectangle",
    "s-shape",
    "seam",
    "shoe-last",
    "square",
    "straight-edge",
    "zipper",
]
SPEEDS = {
    "straight-edge": 0.005,
    "s-shape": 0.01,
    "hexagon": 0.004,
    "corner": 0.004,
    "square": 0.005,
    "shoe-last": 0.005,
    "banana": 0.005,
    "plate": 0.005,
    "zipper": 0.002,
    "seam": 0.002,
    "rectangle": 0.005,
    "l-shape": 0.005,
}
XI_D = np.array([0.0, 0.0, 0.0, 0.020])


@pytest.fixture(scope="module")
def model() -> TactileModel:
    return TactileModel()


def test_list_scenarios() -> None:
    assert list_scenarios() == SHIPPED
    assert SCENARIO_DIR == Path(__file__).resolve().parents[1] / "config" / "scenarios"


@pytest.mark.parametrize("name", SHIPPED)
def test_every_shipped_scenario_loads_builds_and_starts_in_contact(name: str, model: TactileModel) -> None:
    scenario = load_scenario(name)
    assert scenario.name == name
    assert scenario.description
    assert scenario.vmax_mps == pytest.approx(SPEEDS[name])
    obj = scenario.build_object()
    run_time = obj.contour.length / scenario.vmax_mps
    assert 10.0 <= run_time <= 60.0  # the corner tuning trial is the shortest
    assert scenario.max_duration_s > run_time
    world = TouchWorld(obj, model)
    rng = np.random.default_rng(0)
    for _ in range(scenario.trials):
        arc, offset = scenario.start.sample(rng)
        xi = XI_D + offset
        reading = world.sense(world.sensor_pose_for_features(arc, xi))
        assert reading.contact, f"{name} does not start in contact"
        np.testing.assert_allclose(reading.xi, xi, atol=1e-6)
    assert load_scenario(SCENARIO_DIR / f"{name}.toml").name == name  # by path too


def test_scenario_specifics() -> None:
    s = load_scenario("s-shape")
    assert s.trials == 5 and s.push is not None and s.push.trial == 3
    np.testing.assert_allclose(s.push.velocity_at(3, s.push.time_s + 0.1), s.push.velocity_mps)
    np.testing.assert_allclose(s.push.velocity_at(2, s.push.time_s + 0.1), 0.0)
    np.testing.assert_allclose(s.push.velocity_at(3, s.push.time_s + s.push.duration_s), 0.0)
    length = s.build_object().contour.length
    assert 0.15 <= length <= 0.21
    for name in ("zipper", "seam"):
        obj = load_scenario(name).build_object()
        assert obj.compliance > 0.0 and obj.texture_amplitude > 0.0
    hexagon = load_scenario("hexagon").build_object()
    assert hexagon.contour.closed and hexagon.contour.length == pytest.approx(0.18)
    straight = load_scenario("straight-edge")
    assert straight.trials == 1
    assert straight.measurement == MeasurementConfig()


def test_measurement_defaults_are_the_papers() -> None:
    m = MeasurementConfig()
    assert (m.rate_hz, m.position_noise_px, m.orientation_noise_rad) == (15.0, 10.4, 0.034)
    assert (m.depth_noise_m, m.latency_s, m.drop_probability) == (5e-5, (0.040, 0.070), 0.05)


@pytest.mark.parametrize(
    "bad",
    [
        {"rate_hz": 0.0},
        {"position_noise_px": -1.0},
        {"latency_s": (0.07, 0.04)},
        {"latency_s": (-0.01, 0.04)},
        {"drop_probability": 1.0},
        {"unknown": 1},
    ],
)
def test_measurement_config_validation(bad: dict) -> None:
    with pytest.raises(ValidationError):
        MeasurementConfig(**bad)


def test_start_perturbation_sampling_and_validation() -> None:
    start = StartPerturbation(r_m=(-0.001, 0.001), beta_rad=(0.1, 0.2), arc_m=(0.01, 0.02))
    rng = np.random.default_rng(3)
    draws = [start.sample(rng) for _ in range(200)]
    arcs = np.array([a for a, _ in draws])
    offsets = np.array([o for _, o in draws])
    assert np.all((arcs >= 0.01) & (arcs <= 0.02))
    assert np.all(np.abs(offsets[:, 0]) <= 0.001) and np.all((offsets[:, 1] >= 0.1) & (offsets[:, 1] <= 0.2))
    np.testing.assert_allclose(offsets[:, 2:], 0.0)
    with pytest.raises(ValidationError):
        StartPerturbation(r_m=(0.001, -0.001))
    with pytest.raises(ValidationError):
        StartPerturbation(beta_rad=(0.0, 2.0))


def test_push_and_scenario_validation() -> None:
    with pytest.raises(ValidationError):
        PushConfig(trial=0, time_s=1.0, duration_s=0.1, velocity_mps=(0.0, 0.0, 0.0))
    every = PushConfig(time_s=1.0, duration_s=0.5, velocity_mps=(0.0, 0.01, 0.0))
    assert every.applies_to(1) and every.applies_to(7)
    base = {"name": "x", "object": {"kind": "straight"}, "vmax_mps": 0.005, "max_duration_s": 30.0}
    Scenario.model_validate(base)
    with pytest.raises(ValidationError):
        Scenario.model_validate({**base, "extra_key": 1})
    with pytest.raises(ValidationError):
        Scenario.model_validate({**base, "object": {"kind": "dodecahedron"}})
    with pytest.raises(ValidationError):
        Scenario.model_validate({**base, "object": {"kind": "straight", "radius_m": 0.1}})
    push = {"trial": 4, "time_s": 1.0, "duration_s": 0.1, "velocity_mps": [0, 0, 0]}
    with pytest.raises(ValidationError, match="beyond trials"):
        Scenario.model_validate({**base, "trials": 3, "push": push})


def test_every_object_kind_builds(tmp_path: Path) -> None:
    kinds = {
        "straight": {"length_m": 0.1},
        "s-shape": {"radius_m": 0.04},
        "hexagon": {"side_m": 0.02},
        "circle": {"radius_m": 0.02},
        "polyline": {"points_m": [[0, 0], [0.05, 0.0], [0.05, 0.05, 0.01]]},
        "shoe-last": {},
        "banana": {},
        "plate": {"sweep_deg": 360.0},
        "zipper": {},
        "seam": {},
    }
    for kind, params in kinds.items():
        s = Scenario.model_validate(
            {
                "name": kind,
                "object": {"kind": kind, "origin_m": [0.5, 0.1, 0.0], "yaw_rad": 1.0, **params},
                "vmax_mps": 0.005,
                "max_duration_s": 30.0,
            }
        )
        contour = s.build_object().contour
        np.testing.assert_allclose(contour.points[0], [0.5, 0.1, 0.0], atol=1e-12)
        start = contour.tangent_at(0.0)
        assert math.atan2(start[1], start[0]) == pytest.approx(1.0, abs=0.03)


# --- CSV -----------------------------------------------------------------------------------------


def write(tmp_path: Path, name: str, text: str) -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def test_csv_open_with_header(tmp_path: Path) -> None:
    path = write(tmp_path, "line.csv", "x,y\n0,0\n0.05,0\n\n# a comment\n0.1,0.01\n")
    points, closed = read_contour_csv(path)
    assert not closed and points.shape == (3, 3)
    np.testing.assert_allclose(points[:, 2], 0.0)
    s = load_scenario(str(path))
    assert s.name == "line" and s.vmax_mps == pytest.approx(0.005)
    contour = s.build_object().contour
    assert not contour.closed
    assert contour.length == pytest.approx(0.05 + math.hypot(0.05, 0.01))
    assert s.max_duration_s > contour.length / s.vmax_mps
    assert s.start.arc_m == (0.01, 0.01)


def test_csv_closed_and_three_columns(tmp_path: Path) -> None:
    path = write(tmp_path, "sq.csv", "0,0,0.01\n0.02,0,0.01\n0.02,0.02,0.012\n0,0.02,0.012\n0,0,0.01\n")
    points, closed = read_contour_csv(path)
    assert closed and points.shape == (4, 3)
    contour = load_scenario(path).build_object().contour
    assert contour.closed
    assert contour.length == pytest.approx(0.02 + math.hypot(0.02, 0.002) * 2 + 0.02)
    np.testing.assert_allclose(contour.points[0], [0.40, 0.0, 0.06])  # placed at the default origin


@pytest.mark.parametrize(
    ("text", "line", "what"),
    [
        ("x,y\n0,0\n0.01,abc\n", 3, "not a number"),
        ("0,0\n0.01,0\n0.02\n", 3, "2 or 3 columns"),
        ("0,0\n0.01,0,0\n", 2, "columns like the first row"),
        ("0,0\n0.01,nan\n", 2, "finite"),
        ("0,0\n1,2\n3,4,5,6\n", 3, "2 or 3 columns"),
    ],
)
def test_csv_malformed_names_the_line(tmp_path: Path, text: str, line: int, what: str) -> None:
    path = write(tmp_path, "bad.csv", text)
    with pytest.raises(ValueError, match=f"line {line}") as info:
        load_scenario(str(path))
    assert what in str(info.value) and "bad.csv" in str(info.value)


def test_csv_degenerate(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="at least 2 points"):
        load_scenario(write(tmp_path, "one.csv", "x,y\n0,0\n"))
    with pytest.raises(ValueError, match="coincide"):
        load_scenario(write(tmp_path, "same.csv", "0,0\n0,0\n"))
    with pytest.raises(ValueError, match="metres"):
        load_scenario(write(tmp_path, "mm.csv", "0,0\n150,0\n"))
    with pytest.raises(ValueError, match="no such"):
        load_scenario(tmp_path / "missing.csv")


def test_example_csv_ships_and_loads() -> None:
    path = SCENARIO_DIR.parent / "contours" / "example-wave.csv"
    contour = load_scenario(str(path)).build_object().contour
    assert 0.1 < contour.length < 0.3


# --- TOML errors ---------------------------------------------------------------------------------


def test_toml_with_a_csv_object_resolves_relative_paths(tmp_path: Path) -> None:
    (tmp_path / "shapes").mkdir()
    write(tmp_path / "shapes", "v.csv", "0,0\n0.05,0.01\n0.1,0\n")
    toml = 'vmax_mps = 0.005\nmax_duration_s = 40\n[object]\nkind = "csv"\npath = "shapes/v.csv"\n'
    s = load_scenario(write(tmp_path, "mine.toml", toml))
    assert s.name == "mine" and s.build_object().contour.length > 0.1


def test_toml_errors_name_the_file_and_line(tmp_path: Path) -> None:
    bad_value = (
        'name = "x"\nvmax_mps = 0.005\nmax_duration_s = 40\n[object]\nkind = "hexagon"\nside_m = -0.03\n'
    )
    with pytest.raises(ValueError, match=r"bad1\.toml, line 6: object\.hexagon\.side_m"):
        load_scenario(write(tmp_path, "bad1.toml", bad_value))
    unknown = 'vmax_mps = 0.005\nmax_duration_s = 40\nspeed = 3\n[object]\nkind = "straight"\n'
    with pytest.raises(ValueError, match=r"bad2\.toml, line 3: speed: Extra inputs"):
        load_scenario(write(tmp_path, "bad2.toml", unknown))
    syntax = "vmax_mps = 0.005\nmax_duration_s = \n"
    with pytest.raises(ValueError, match=r"bad3\.toml: invalid TOML: .*line 2"):
        load_scenario(write(tmp_path, "bad3.toml", syntax))
    kind = 'vmax_mps = 0.005\nmax_duration_s = 40\n[object]\nkind = "cube"\n'
    with pytest.raises(ValueError, match=r"bad4\.toml, line 4: object\.kind"):
        load_scenario(write(tmp_path, "bad4.toml", kind))
    missing = 'max_duration_s = 40\n[object]\nkind = "straight"\n'
    with pytest.raises(ValueError, match=r"bad5\.toml, line \?: vmax_mps: Field required"):
        load_scenario(write(tmp_path, "bad5.toml", missing))
    push = (
        'vmax_mps = 0.005\nmax_duration_s = 40\n[object]\nkind = "straight"\n'
        "[push]\ntime_s = 1\nduration_s = 0.1\nvelocity_mps = [0, 0]\n"
    )
    with pytest.raises(ValueError, match=r"bad6\.toml, line 8: push\.velocity_mps"):
        load_scenario(write(tmp_path, "bad6.toml", push))
    arc = 'vmax_mps = 0.005\nmax_duration_s = 40\n[object]\nkind = "straight"\nlength_m = 0.05\n'
    arc += "[start]\narc_m = [0.01, 0.08]\n"
    with pytest.raises(ValueError, match=r"bad7\.toml, line 7: start\.arc_m"):
        load_scenario(write(tmp_path, "bad7.toml", arc))
    csv = 'vmax_mps = 0.005\nmax_duration_s = 40\n[object]\nkind = "csv"\npath = "nope.csv"\n'
    with pytest.raises(ValueError, match=r"bad8\.toml: the object cannot be built: .*nope\.csv"):
        load_scenario(write(tmp_path, "bad8.toml", csv))


def test_unknown_scenario_name() -> None:
    with pytest.raises(ValueError, match="known ones are"):
        load_scenario("no-such-scenario")
    with pytest.raises(ValueError, match="no such scenario file"):
        load_scenario("/nonexistent/x.toml")
