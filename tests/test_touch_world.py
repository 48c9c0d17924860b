"""The simulated touch world: contours, ground-truth features, the inverse pose, builders."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from shared.sim import touch_world as tw
from shared.sim.scenarios import read_contour_csv
from shared.sim.touch_world import Contour, TouchObject, TouchReading, TouchWorld
from shared.tactile_model import TactileModel
from vbt_config import CONFIG_DIR

XI_D = np.array([0.0, 0.0, 0.0, 0.020])


@pytest.fixture(scope="module")
def model() -> TactileModel:
    return TactileModel()


def world(contour: Contour, model: TactileModel, **kw: float) -> TouchWorld:
    return TouchWorld(TouchObject("test", contour, **kw), model)


def down_pose(position: np.ndarray, yaw: float = 0.0, pitch: float = 0.0) -> np.ndarray:
    """Camera looking straight down (z = -z_B), x along yaw, then pitched about its own y."""
    c, s = math.cos(yaw), math.sin(yaw)
    x = np.array([c, s, 0.0])
    z = np.array([0.0, 0.0, -1.0])
    R0 = np.column_stack([x, np.cross(z, x), z])
    cp, sp = math.cos(pitch), math.sin(pitch)
    Ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    T = np.eye(4)
    T[:3, :3] = R0 @ Ry
    T[:3, 3] = position
    return T


# --- Contour -------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("points", "closed", "message"),
    [
        ([[0.0, 0.0, 0.0]], False, "at least 2"),
        ([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]], False, "at least 2"),
        ([[0.0, 0.0, 0.0], [np.nan, 0.0, 0.0]], False, "finite"),
        ([[0.0, 0.0], [1.0, 0.0]], False, "shape"),
        ([[0.0, 0.0, 0.0], [0.01, 0.0, 0.0]], True, "at least 3"),
    ],
)
def test_contour_rejects_bad_points(points: list, closed: bool, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        Contour(points, closed)


def test_contour_rejects_bad_normals() -> None:
    pts = [[0.0, 0.0, 0.0], [0.01, 0.0, 0.0]]
    with pytest.raises(ValueError, match="shape"):
        Contour(pts, normals=[[0.0, 0.0, 1.0]])
    with pytest.raises(ValueError, match="parallel"):
        Contour(pts, normals=[[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    with pytest.raises(ValueError, match="non-zero"):
        Contour(pts, normals=[[0.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


def test_resampling_keeps_corners_and_length() -> None:
    c = tw.hexagon(0.03)
    assert c.closed and c.length == pytest.approx(0.18, abs=1e-12)
    seg = np.linalg.norm(np.diff(np.vstack([c.points, c.points[:1]]), axis=0), axis=1)
    assert seg.max() <= tw.DEFAULT_SPACING + 1e-12
    corner = np.array([0.015, 0.0, 0.0])
    assert np.min(np.linalg.norm(c.points - corner, axis=1)) < 1e-12  # the corner is a vertex
    np.testing.assert_allclose(np.linalg.norm(c.normals, axis=1), 1.0)
    # A closed contour given with its first point repeated is the same contour.
    square = [[0, 0, 0], [0.01, 0, 0], [0.01, 0.01, 0], [0, 0.01, 0], [0, 0, 0]]
    assert Contour(square, closed=True).length == pytest.approx(0.04)


def test_arc_parametrisation_wraps_and_clips() -> None:
    c = tw.circle(0.03)
    for a in (0.0, 0.01, 0.1):
        np.testing.assert_allclose(c.point_at(a + c.length), c.point_at(a), atol=1e-12)
        np.testing.assert_allclose(c.point_at(a - 2 * c.length), c.point_at(a), atol=1e-12)
    np.testing.assert_allclose(c.point_at(0.0), [0.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(c.tangent_at(0.0), [1.0, 0.0, 0.0], atol=1e-3)
    np.testing.assert_allclose(c.normal_at(0.3), [0.0, 0.0, 1.0], atol=1e-12)
    quarter = c.length / 4  # counter-clockwise around (0, R): at the quarter, heading +y
    np.testing.assert_allclose(c.point_at(quarter), [0.03, 0.03, 0.0], atol=1e-6)
    np.testing.assert_allclose(c.tangent_at(quarter), [0.0, 1.0, 0.0], atol=1e-3)
    s = tw.straight_edge(0.1)
    np.testing.assert_allclose(s.point_at(-1.0), [0.0, 0.0, 0.0])
    np.testing.assert_allclose(s.point_at(5.0), [0.1, 0.0, 0.0])
    pts = s.point_at(np.array([0.01, 0.02]))
    assert pts.shape == (2, 3)
    with pytest.raises(ValueError, match="finite"):
        s.point_at(math.nan)


def test_nearest_is_exact_and_vectorised() -> None:
    rng = np.random.default_rng(1)
    for c in (tw.s_shape(), tw.hexagon(), tw.banana(), tw.plate(sweep=2 * math.pi)):
        q = c.points[rng.integers(0, len(c), 50)] + rng.normal(0.0, 0.01, (50, 3))
        arcs, dists, points = c.nearest(q)
        A = np.vstack([c.points, c.points[:1]]) if c.closed else c.points
        D = np.diff(A, axis=0)
        A = A[:-1]
        for k, p in enumerate(q):
            f = np.clip(np.sum((p - A) * D, axis=1) / np.sum(D * D, axis=1), 0.0, 1.0)
            brute = np.min(np.linalg.norm(p - (A + f[:, None] * D), axis=1))
            assert dists[k] == pytest.approx(brute, abs=1e-12)
            np.testing.assert_allclose(c.point_at(arcs[k]), points[k], atol=1e-12)
        assert np.all((arcs >= 0.0) & (arcs < c.length + 1e-12))
    arc, dist, _ = tw.straight_edge(0.1).nearest([0.03, 0.002, 0.0])
    assert arc == pytest.approx(0.03) and dist == pytest.approx(0.002)
    with pytest.raises(ValueError):
        tw.straight_edge(0.1).nearest([0.0, 0.0])


def test_progress_wraps_on_closed_contours() -> None:
    c = tw.hexagon(0.03)  # length 0.18
    assert c.progress(0.17, 0.01) == pytest.approx(0.02)
    assert c.progress(0.01, 0.17) == pytest.approx(-0.02)
    assert c.progress(0.05, 0.07) == pytest.approx(0.02)
    s = tw.straight_edge(0.1)
    assert s.progress(0.09, 0.01) == pytest.approx(-0.08)


def _window_brute_force(c: Contour, p: np.ndarray, arc: float, reach: float) -> tuple[float, float]:
    """(arc, distance) of the nearest point among 2 um samples of the window: the reference."""
    if c.closed:
        arcs = np.mod(np.linspace(arc - reach, arc + reach, int(2 * reach / 2e-6) + 1), c.length)
    else:
        arcs = np.linspace(max(arc - reach, 0.0), min(arc + reach, c.length), int(2 * reach / 2e-6) + 1)
    d = np.linalg.norm(c.point_at(arcs) - p, axis=1)
    k = int(np.argmin(d))
    return float(arcs[k]), float(d[k])


def test_nearest_within_is_exact_in_its_window() -> None:
    rng = np.random.default_rng(3)
    for c in (tw.s_shape(), tw.hexagon(), tw.circle(0.02)):
        for _ in range(20):
            # Windows round the start of closed contours too, where they wrap.
            near_start = rng.random() < 0.5
            arc = float(rng.uniform(-0.01, 0.01) % c.length if near_start else rng.uniform(0, c.length))
            reach = float(rng.uniform(0.001, 0.02))
            p = c.point_at(float(rng.uniform(0.0, c.length))) + rng.normal(0.0, 0.01, 3)
            got_arc, got_dist, got_point = c.nearest_within(p, arc, reach)
            _, ref_dist = _window_brute_force(c, p, arc, reach)
            assert got_dist == pytest.approx(ref_dist, abs=1e-8)
            assert got_dist <= ref_dist + 1e-12  # exact: never worse than the samples
            assert abs(c.progress(arc, got_arc)) <= reach + 1e-12
            np.testing.assert_allclose(c.point_at(got_arc), got_point, atol=1e-12)
            assert 0.0 <= got_arc < c.length if c.closed else 0.0 <= got_arc <= c.length
    # A window wider than a closed contour is the whole contour: the global nearest.
    c = tw.circle(0.01)
    p = np.array([0.003, 0.015, 0.001])
    assert c.nearest_within(p, 0.0, c.length)[1] == pytest.approx(c.nearest(p)[1], abs=1e-15)
    # On an open contour the window is clipped at the ends; the nearest point may be its edge.
    s = tw.straight_edge(0.1)
    assert s.nearest_within([0.08, 0.001, 0.0], 0.01, 0.005)[0] == pytest.approx(0.015)
    assert s.nearest_within([0.08, 0.001, 0.0], 0.09, 0.05)[0] == pytest.approx(0.08)
    for bad in ((np.zeros(2), 0.0, 0.01), (np.zeros(3), math.nan, 0.01), (np.zeros(3), 0.0, -1.0)):
        with pytest.raises(ValueError, match="nearest_within"):
            s.nearest_within(*bad)


def lemniscate(a: float = 0.05) -> Contour:
    """Gerono's figure-8 x = a sin t, y = a sin t cos t, from its right tip: it crosses itself at 0."""
    t = np.linspace(0.5 * math.pi, 2.5 * math.pi, 4000, endpoint=False)
    return tw.polyline(np.column_stack([a * np.sin(t), a * np.sin(t) * np.cos(t)]), closed=True)


def shipped_figure_eight() -> Contour:
    points, closed = read_contour_csv(CONFIG_DIR / "contours" / "figure-eight.csv")
    assert closed
    return tw.polyline(points, closed)


@pytest.mark.parametrize("make", [lemniscate, shipped_figure_eight])
def test_arc_runs_on_through_a_self_crossing(model: TactileModel, make: object) -> None:
    c = make()  # type: ignore[operator]
    w = world(c, model)
    # Off the crest by 0.5 mm: near the crossing the other branch is then nearer than this one.
    xi = np.array([0.0005, 0.0, 0.0, 0.020])
    step = 0.001  # [m] between readings
    arcs = np.arange(0.0, c.length, step)
    previous: TouchReading | None = None
    tracked, global_arcs = [], []
    for arc in arcs:
        T = w.sensor_pose_for_features(float(arc), xi, refine=False)
        previous = w.sense(T, previous)
        tracked.append(previous.arc)
        global_arcs.append(w.sense(T).arc)
    tracked, global_arcs = np.array(tracked), np.array(global_arcs)
    steps = np.array([w.progress(a, b) for a, b in itertools.pairwise(tracked)])
    assert np.all(steps > 0.0) and np.max(steps) < 2 * step  # monotonic through the crossing
    np.testing.assert_allclose(tracked, arcs, atol=1e-3)
    total = float(np.sum(steps)) + w.progress(tracked[-1], tracked[0])  # the closing step back to 0
    assert total == pytest.approx(c.length, abs=1e-9)
    # The global nearest point jumps to the other branch at the crossing: that broke the progress.
    jumps = [abs(w.progress(a, b)) for a, b in itertools.pairwise(global_arcs)]
    assert max(jumps) > 0.25 * c.length
    # Without a previous arc, or with a lost one (NaN), the reading falls back to the global nearest.
    T = w.sensor_pose_for_features(0.02, xi, refine=False)
    lost = TouchReading(False, arc=math.nan)
    assert w.sense(T, lost).arc == pytest.approx(w.sense(T).arc, abs=1e-15)
    with pytest.raises(ValueError, match="max_step_m"):
        w.sense(T, previous, max_step_m=-0.001)


def test_sense_keeps_the_arc_within_its_window(model: TactileModel) -> None:
    w = world(tw.straight_edge(0.2), model)
    first = w.sense(down_pose(np.array([0.05, 0.0, 0.02])))
    jumped = down_pose(np.array([0.07, 0.0, 0.02]))  # 2 cm further: more than a step allows
    assert w.sense(jumped, first).arc == pytest.approx(0.05 + tw.MAX_STEP_M + tw.ARC_MARGIN_M)
    assert w.sense(jumped, first, max_step_m=0.05).arc == pytest.approx(0.07)
    # Farther still, the window's nearest point is off the gel: the contour is found anywhere again.
    teleported = w.sense(down_pose(np.array([0.15, 0.0, 0.02])), first)
    assert teleported.arc == pytest.approx(0.15) and teleported.path_error == pytest.approx(0.0, abs=1e-9)
    # Off the gel altogether, the arc is unknown, as without a previous reading.
    assert math.isnan(w.sense(down_pose(np.array([0.15, 0.05, 0.02])), first).arc)


def test_a_start_hint_settles_a_start_on_the_crossing(model: TactileModel) -> None:
    c = lemniscate()
    w = world(c, model)
    half = c.length / 2  # Gerono's figure-8 from its right tip crosses itself at L/4 and 3L/4
    for crossing in (0.25 * c.length, 0.75 * c.length):
        other = crossing + half
        T = w.sensor_pose_for_features(crossing, XI_D, refine=False)
        for hint in (crossing, other):
            reading = w.sense(T, TouchReading(False, arc=hint % c.length))
            assert abs(w.progress(hint, reading.arc)) < 1e-3


# --- sensing -------------------------------------------------------------------------------------


def test_features_over_a_straight_edge_match_the_analytic_values(model: TactileModel) -> None:
    w = world(tw.straight_edge(0.2), model)
    # Level camera at height h, offset y0 across the edge, yawed by psi: r = y0, beta = psi.
    for h, y0, psi in [(0.020, 0.0, 0.0), (0.0195, 0.001, 0.2), (0.021, -0.0015, -0.3)]:
        reading = w.sense(down_pose(np.array([0.1, y0, h]), yaw=psi))
        assert reading.contact
        np.testing.assert_allclose(reading.xi, [y0, psi, 0.0, h], atol=1e-12)
        np.testing.assert_allclose(reading.s1[0], 80.0)
        np.testing.assert_allclose(reading.s2[0], 240.0)
        assert reading.path_error == pytest.approx(math.hypot(y0, h - reading.xi[3]), abs=1e-9)
        assert reading.arc == pytest.approx(0.1, abs=1e-3)
    # Pitched by theta about the camera's y: alpha = theta, delta = h c / (c^2 - k^2 s^2).
    h, theta = 0.0198, 0.08
    k = 80.0 / 347.0
    reading = w.sense(down_pose(np.array([0.1, 0.0, h]), pitch=theta))
    c, s = math.cos(theta), math.sin(theta)
    np.testing.assert_allclose(reading.xi, [0.0, 0.0, theta, h * c / (c * c - k * k * s * s)], atol=1e-12)


def test_moving_along_a_straight_edge_keeps_the_features(model: TactileModel) -> None:
    w = world(tw.straight_edge(0.2), model)
    xi = np.array([0.0008, -0.15, 0.04, 0.0193])
    T = w.sensor_pose_for_features(0.05, xi)
    reference = w.sense(T)
    for dx in (0.01, 0.037, 0.09):
        moved = T.copy()
        moved[0, 3] += dx  # the edge runs along x_B
        reading = w.sense(moved)
        np.testing.assert_allclose(reading.xi, reference.xi, atol=1e-12)
        assert reading.arc == pytest.approx(reference.arc + dx, abs=1e-9)


def test_fast_contour_operator_matches_the_model(model: TactileModel) -> None:
    rng = np.random.default_rng(2)
    k = model.intrinsics
    for _ in range(50):
        s1 = np.array([rng.uniform(0, 320), rng.uniform(0, 240), rng.uniform(0.017, 0.022)])
        s2 = np.array([rng.uniform(0, 320), rng.uniform(0, 240), rng.uniform(0.017, 0.022)])
        fast = tw.scalar_contour_features(s1, s2, k.f, k.cx, k.cy)
        np.testing.assert_allclose(fast, model.contour_features(s1, s2), atol=1e-12)


def test_sensor_pose_for_features_round_trip_on_a_straight_edge(model: TactileModel) -> None:
    w = world(tw.straight_edge(0.15).placed((0.4, -0.05, 0.03), 0.7), model)
    for xi in ([0.0, 0.0, 0.0, 0.020], [0.0015, 0.3, -0.1, 0.0188], [-0.002, -0.4, 0.04, 0.0212]):
        xi = np.array(xi)
        for refine in (False, True):
            reading = w.sensor_pose_for_features(0.07, xi, refine=refine)
            got = w.sense(reading)
            assert got.contact
            np.testing.assert_allclose(got.xi, xi, atol=1e-6)
            np.testing.assert_allclose(got.xi, xi, atol=1e-10)
    T = w.sensor_pose_for_features(0.07, XI_D)
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(T[:3, 2], [0.0, 0.0, -1.0], atol=1e-12)  # looking down at the table
    np.testing.assert_allclose(T[:3, 0], [math.cos(0.7), math.sin(0.7), 0.0], atol=1e-12)
    with pytest.raises(ValueError):
        w.sensor_pose_for_features(0.07, np.array([0.0, 2.0, 0.0, 0.02]))


@pytest.mark.parametrize("builder", [tw.s_shape, tw.circle, tw.banana, tw.shoe_last, tw.plate, tw.seam])
def test_sensor_pose_for_features_on_curves(model: TactileModel, builder: object) -> None:
    c = builder()  # type: ignore[operator]
    w = world(c, model)
    xi = np.array([0.0005, 0.1, -0.05, 0.0195])
    for arc in np.linspace(0.01, c.length - 0.01, 5):
        raw = w.sense(w.sensor_pose_for_features(arc, xi, refine=False))
        assert raw.contact
        # Without refinement r is off by about the chord's sagitta c^2 / 2 R (under 0.5 mm here).
        assert abs(raw.xi[0] - xi[0]) < 5e-4 and abs(raw.xi[1] - xi[1]) < 0.02
        refined = w.sense(w.sensor_pose_for_features(arc, xi))
        np.testing.assert_allclose(refined.xi, xi, atol=1e-6)
        assert abs(w.progress(arc, refined.arc)) < 2e-3


def test_compliance_lowers_the_crests_penetration(model: TactileModel) -> None:
    contour = tw.straight_edge(0.1)
    rigid = world(contour, model)
    soft = world(contour, model, compliance=0.5)
    T = down_pose(np.array([0.05, 0.0005, 0.019]))
    a, b = rigid.sense(T), soft.sense(T)
    z_rest = model.intrinsics.z_rest
    assert a.contact and b.contact
    assert z_rest - b.xi[3] == pytest.approx(0.5 * (z_rest - a.xi[3]), rel=1e-9)
    assert b.xi[3] > a.xi[3]
    # The inverse accounts for the compliance: the soft crest needs a deeper press.
    xi = np.array([0.0, 0.0, 0.05, 0.0195])
    Ts = soft.sensor_pose_for_features(0.05, xi, refine=False)
    np.testing.assert_allclose(soft.sense(Ts).xi, xi, atol=1e-10)
    Tr = rigid.sensor_pose_for_features(0.05, xi, refine=False)
    assert Ts[2, 3] < Tr[2, 3]


def test_no_contact_when_lifted(model: TactileModel) -> None:
    w = world(tw.straight_edge(0.1), model)
    reading = w.sense(down_pose(np.array([0.05, 0.0, 0.025])))
    assert not reading.contact
    assert np.all(np.isnan(reading.s1)) and np.all(np.isnan(reading.s2)) and np.all(np.isnan(reading.xi))
    np.testing.assert_allclose(reading.contact_point, [0.05, 0.0, 0.025 - 0.022])
    assert reading.path_error == pytest.approx(0.003)
    assert reading.arc == pytest.approx(0.05)
    far = w.sense(down_pose(np.array([0.05, 0.1, 0.02])))
    assert not far.contact and math.isnan(far.arc) and far.path_error == pytest.approx(0.1, abs=1e-3)
    # Only one column on the contour (the sensor over its end): no contact either.
    end = w.sense(down_pose(np.array([0.1, 0.0, 0.02])))
    assert not end.contact


def test_texture_modulates_the_depth_along_the_contour(model: TactileModel) -> None:
    contour = tw.straight_edge(0.1)
    w = world(contour, model, texture_amplitude=2e-4, texture_period=3e-3)
    depths = [w.sense(down_pose(np.array([x, 0.0, 0.02]))).xi[3] for x in np.linspace(0.03, 0.033, 13)]
    assert np.ptp(depths) > 1e-4


def hairpin() -> Contour:
    # Arm 1 along y_B = 0 to a tip at x = 0.01, arm 2 back to (-0.03, -0.008): a sharp corner.
    return tw.polyline([[-0.03, 0.0], [0.01, 0.0], [-0.03, -0.008]])


def test_tie_break_prefers_the_previous_then_the_centre_row(model: TactileModel) -> None:
    w = world(hairpin(), model)
    T = down_pose(np.array([-0.01, -0.0015, 0.02]))
    c1, c2 = w.column_crossings(T)
    assert len(c1) == 2 and len(c2) == 2
    first = w.sense(T)  # no previous: the crossing nearest the centre row
    assert abs(first.s1[1] - 120.0) == pytest.approx(np.min(np.abs(c1[:, 1] - 120.0)))
    assert abs(first.s2[1] - 120.0) == pytest.approx(np.min(np.abs(c2[:, 1] - 120.0)))
    far1, far2 = c1[np.argmax(np.abs(c1[:, 1] - 120.0))], c2[np.argmax(np.abs(c2[:, 1] - 120.0))]
    nudge = np.array([0.0, 2.0, 0.0])
    previous = TouchReading(True, far1 + nudge, far2 - nudge)
    follow = w.sense(T, previous)
    np.testing.assert_allclose(follow.s1, far1)
    np.testing.assert_allclose(follow.s2, far2)


def test_corner_tie_break_keeps_continuity(model: TactileModel) -> None:
    w = world(hairpin(), model)
    # Start centred on arm 2 and slide toward arm 1: both arms stay in view.
    ys = np.arange(-0.0040, -0.0000, 0.00005)
    tracked, centred = [], []
    previous = None
    doubled = 0
    for y in ys:
        T = down_pose(np.array([-0.01, y, 0.02]))
        doubled += min(len(c) for c in w.column_crossings(T)) == 2
        previous = w.sense(T, previous)
        tracked.append(previous.s1[1])
        centred.append(w.sense(T).s1[1])
    assert doubled == len(ys)
    assert np.max(np.abs(np.diff(tracked))) < 1.5  # about 0.87 px per step: it stays on arm 2
    assert np.max(np.abs(np.diff(centred))) > 30.0  # the centre rule alone jumps to arm 1


def test_hexagon_corner_keeps_contact_on_the_chord(model: TactileModel) -> None:
    # A sensor following the chord across a corner (yawed half-way) sees both edges.
    c = tw.hexagon(0.03)
    w = world(c, model)
    above = c.point_at(0.015) + np.array([0.0, 0.0, 0.02])
    for yaw in np.linspace(math.pi / 18, math.pi / 3 - math.pi / 18, 5):
        reading = w.sense(down_pose(above, yaw=yaw))
        assert reading.contact
    # Aligned with either edge, the other one leaves the image before reaching its column: that
    # column's point is the edge's own, extended past the corner (docs/design.md, "Curves and corners").
    aligned = w.sense(down_pose(above, yaw=0.0))
    assert aligned.contact and aligned.extrapolated and abs(aligned.xi[1]) < 1e-9
    assert aligned.corner is not None and aligned.corner.turn_rad == pytest.approx(-math.pi / 3)
    assert len(w.column_crossings(down_pose(above, yaw=0.0))[1]) == 0  # the column ahead: no crest
    T = down_pose(above, yaw=math.pi / 6)
    reading = w.sense(T)
    assert abs(reading.xi[1]) < 1e-9  # the chord is symmetric about the bisector ...
    k = 80.0 / 347.0
    assert reading.xi[0] == pytest.approx(
        -k * 0.02 * math.tan(math.pi / 6), rel=1e-6
    )  # ... inside the corner


def test_touch_object_validation() -> None:
    c = tw.straight_edge(0.05)
    with pytest.raises(ValueError, match="compliance"):
        TouchObject("x", c, compliance=1.0)
    with pytest.raises(ValueError, match="ridge_height"):
        TouchObject("x", c, ridge_height=0.0)
    with pytest.raises(ValueError, match="texture_amplitude"):
        TouchObject("x", c, texture_amplitude=-1e-4)
    with pytest.raises(ValueError, match="Contour"):
        TouchObject("x", "not a contour")  # type: ignore[arg-type]


def test_sense_rejects_a_bad_pose(model: TactileModel) -> None:
    w = world(tw.straight_edge(0.05), model)
    with pytest.raises(ValueError, match="4 x 4"):
        w.sense(np.eye(3))
    bad = np.eye(4)
    bad[0, 3] = math.nan
    with pytest.raises(ValueError):
        w.sense(bad)


# --- builders ------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("builder", "closed", "length"),
    [
        (tw.straight_edge, False, (0.10, 0.30)),
        (tw.s_shape, False, (0.15, 0.20)),
        (tw.hexagon, True, (0.17, 0.19)),
        (tw.circle, True, (0.10, 0.30)),
        (tw.plate, False, (0.10, 0.30)),
        (tw.shoe_last, False, (0.10, 0.30)),
        (tw.banana, False, (0.10, 0.30)),
        (tw.zipper, False, (0.04, 0.12)),
        (tw.seam, False, (0.04, 0.12)),
    ],
)
def test_builders(builder: object, closed: bool, length: tuple[float, float]) -> None:
    c = builder()  # type: ignore[operator]
    assert c.closed == closed
    assert length[0] < c.length < length[1]
    np.testing.assert_allclose(c.points[0], 0.0, atol=1e-12)  # starts at the origin ...
    np.testing.assert_allclose(c.tangents[0][:2] / np.linalg.norm(c.tangents[0][:2]), [1.0, 0.0], atol=2e-2)
    np.testing.assert_allclose(np.linalg.norm(c.normals, axis=1), 1.0, atol=1e-12)
    assert np.max(np.abs(np.sum(c.normals * c.tangents, axis=1))) < 1e-9
    assert np.all(c.normals[:, 2] > 0.5)  # facing up, toward the sensor
    seg = np.linalg.norm(np.diff(c.points, axis=0), axis=1)
    assert seg.max() <= tw.DEFAULT_SPACING + 1e-9


def test_3d_builders_change_height_and_normal() -> None:
    for c in (tw.shoe_last(), tw.banana()):
        assert np.ptp(c.points[:, 2]) > 0.01
        assert np.degrees(np.arccos(np.clip(c.normals[:, 2].min(), -1, 1))) > 10.0
    plate = tw.plate(sweep=2 * math.pi)
    assert plate.closed and plate.length == pytest.approx(2 * math.pi * 0.1, rel=1e-4)
