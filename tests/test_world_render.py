"""The touch world rendered (shared/sim/world_render.py): pieces in view, the surface against the
renderer's ridge_depth_map, the frames' ground truth against TouchWorld.sense, NNaLF on them."""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterator

import numpy as np
import pytest
import torch

from shared.perception.nnalf_extractor import NnalfExtractor, make_nnalf_extractor
from shared.perception.render import RidgeProfile, TactileRenderer, ridge_depth_map
from shared.sim import touch_world as tw
from shared.sim.scenarios import load_scenario
from shared.sim.touch_world import TouchObject, TouchWorld
from shared.sim.world_render import WorldRenderer, crest_depth_map
from shared.tactile_model import TactileModel

# Poses along each scenario's contour (arc [m], xi): straight, curved, a corner, a textured
# compliant zipper; features around the desired ones, offset, yawed, pitched, pressed.
XI_POSES = (
    np.array([0.0, 0.0, 0.0, 0.0205]),
    np.array([0.0012, 0.15, 0.04, 0.0200]),
    np.array([-0.0010, -0.2, -0.03, 0.0210]),
)
ARCS = {
    "straight-edge": (0.02, 0.09),
    "s-shape": (0.04, 0.09, 0.15),
    "hexagon": (0.015, 0.045, 0.06),  # corners at 0.015 and 0.045 (mid-edge start, 3 cm sides)
    "zipper": (0.015, 0.05),
}


@pytest.fixture(scope="module")
def model() -> TactileModel:
    return TactileModel()


@pytest.fixture(scope="module", autouse=True)
def _one_thread() -> Iterator[None]:
    previous = torch.get_num_threads()
    yield
    torch.set_num_threads(previous)


def world_renderer(obj: TouchObject, model: TactileModel, seed: int = 0) -> WorldRenderer:
    world = TouchWorld(obj, model)
    return WorldRenderer(
        world, TactileRenderer(model.intrinsics, rng=np.random.default_rng(seed), model=model)
    )


@pytest.fixture(scope="module")
def renderers(model: TactileModel) -> dict[str, WorldRenderer]:
    return {name: world_renderer(load_scenario(name).build_object(), model) for name in ARCS}


@pytest.fixture(scope="module")
def nnalf() -> NnalfExtractor:
    return make_nnalf_extractor(threads=1)


def poses(wr: WorldRenderer, name: str) -> Iterator[tuple[float, np.ndarray, np.ndarray]]:
    for arc in ARCS[name]:
        for xi in XI_POSES:
            yield arc, xi, wr.world.sensor_pose_for_features(arc, xi)


def z_sampling_bound(profile: RidgeProfile, Z: float, f: float, beta: float) -> float:
    """The largest depth error [m] of reading a rounded crest bilinearly between two pixel rows:
    the crest depth rises as c x^2 over x rows off the crest, so the chord between the rows
    around it lies at most c / 4 below it (half-way between them)."""
    lateral_per_row = Z / f * math.cos(beta)  # [m] the distance from the crest a row away
    c = profile.height * math.pi**2 / 4.0 * (lateral_per_row / (0.5 * profile.width)) ** 2
    return c / 4.0


# --- ground truth ---------------------------------------------------------------------------------


@pytest.mark.parametrize("name", list(ARCS))
def test_frame_truth_agrees_with_the_touch_world(name: str, renderers: dict[str, WorldRenderer]) -> None:
    wr = renderers[name]
    k = wr.intrinsics
    worst_v, worst_z = 0.0, 0.0
    for arc, xi, T in poses(wr, name):
        reading = wr.world.sense(T)
        frame = wr.render(T)
        assert reading.contact and frame.has_line, (arc, xi)
        bound = z_sampling_bound(wr.profile, float(xi[3]), k.f, float(xi[1])) + 1e-6
        for s_frame, s_true in ((frame.s1, reading.s1), (frame.s2, reading.s2)):
            assert s_frame[0] == s_true[0]
            # v: the same crossing of the same crest; Z: read from the rendered gel's depth.
            assert abs(s_frame[1] - s_true[1]) < 0.05, (arc, xi, s_frame, s_true)
            assert abs(s_frame[2] - s_true[2]) < bound, (arc, xi, s_frame, s_true, bound)
            worst_v = max(worst_v, abs(s_frame[1] - s_true[1]))
            worst_z = max(worst_z, abs(s_frame[2] - s_true[2]))
        np.testing.assert_allclose(frame.xi[[1, 2]], reading.xi[[1, 2]], atol=1e-3)
        assert abs(frame.xi[0] - reading.xi[0]) < 5e-6 and abs(frame.xi[3] - reading.xi[3]) < bound
        # The gel is pressed where the crest is: the truth's pixels lie in the contact mask.
        assert len(frame.contour_px) > 100
        u, v = np.rint(frame.contour_px).astype(int).T
        assert frame.contact_mask[v, u].mean() > 0.99
    print(f"{name}: worst |dv| {worst_v:.2e} px, worst |dZ| {1e6 * worst_z:.2f} um")


def test_no_contact_when_lifted(renderers: dict[str, WorldRenderer]) -> None:
    wr = renderers["straight-edge"]
    T = wr.world.sensor_pose_for_features(0.05, np.array([0.0, 0.0, 0.0, 0.0205]))
    T[:3, 3] += T[:3, 2] * -0.004  # 4 mm back along the optical axis: the crest at 24.5 mm
    assert not wr.world.sense(T).contact
    frame = wr.render(T)
    assert not frame.has_line and not frame.contact_mask.any()
    assert np.all(frame.depth == np.float32(wr.intrinsics.z_rest))
    far = np.eye(4)
    far[:3, 3] = (5.0, 5.0, 5.0)  # nowhere near the object
    assert wr.crest_pieces(far) == [] and np.isinf(wr.depth_map(far)).all()


def test_compliance_sinks_the_crest_as_the_touch_world_does(model: TactileModel) -> None:
    contour = tw.straight_edge(0.08)
    rigid = world_renderer(TouchObject("rigid", contour, 0.002, 0.004), model)
    soft = world_renderer(TouchObject("soft", contour, 0.002, 0.004, compliance=0.5), model)
    T = rigid.world.sensor_pose_for_features(0.04, np.array([0.0, 0.0, 0.0, 0.0200]), refine=False)
    z_rest = model.intrinsics.z_rest
    for wr, seen in ((rigid, 0.0200), (soft, z_rest - 0.5 * (z_rest - 0.0200))):
        (piece,) = wr.crest_pieces(T)
        middle = piece[np.argmin(np.abs(piece[:, 0]))]
        assert middle[2] == pytest.approx(seen, abs=1e-9)
        frame = wr.render(T)
        assert frame.s1[2] == pytest.approx(wr.world.sense(T).s1[2], abs=2e-6)


def test_texture_is_rendered(model: TactileModel) -> None:
    # Teeth along the crest: the rendered crest's depth follows them (0.3 mm at a 3 mm period).
    obj = TouchObject("teeth", tw.straight_edge(0.08), 0.002, 0.004, texture_amplitude=0.0003)
    wr = world_renderer(obj, model)
    T = wr.world.sensor_pose_for_features(0.04, np.array([0.0, 0.0, 0.0, 0.0200]), refine=False)
    depth = wr.depth_map(T)
    crest = depth.min(axis=0)[20:-20]  # along the image's columns
    assert crest.max() - crest.min() > 0.0004  # 2 x 0.3 mm, less what the period's sampling misses


# --- pieces and the surface -------------------------------------------------------------------------


def test_a_hairpin_enters_the_view_twice(model: TactileModel) -> None:
    # A narrow U whose bend lies outside the image: two pieces, each a contiguous run.
    gap = 0.004
    points = [[0.0, 0.0, 0.0], [0.06, 0.0, 0.0], [0.06, gap, 0.0], [0.0, gap, 0.0]]
    obj = TouchObject("hairpin", tw.polyline(points), 0.002, 0.002)
    wr = world_renderer(obj, model)
    T = wr.world.sensor_pose_for_features(0.02, np.array([0.0, 0.0, 0.0, 0.0205]), refine=False)
    T[:3, 3] -= T[:3, 1] * gap / 2  # between the two arms (C's y is B's -y here), both in view
    pieces = wr.crest_pieces(T)
    assert len(pieces) == 2
    for piece in pieces:
        steps = np.linalg.norm(np.diff(piece, axis=0), axis=1)
        assert steps.max() < 0.26e-3  # consecutive crest points: nothing joins the two arms
    reading = wr.world.sense(T)
    frame = wr.render(T)
    assert reading.contact and frame.has_line
    assert frame.s1[1] == pytest.approx(reading.s1[1], abs=0.05)
    assert frame.s2[1] == pytest.approx(reading.s2[1], abs=0.05)
    # Both arms are pressed into the gel, one above and one below the centre row.
    rows = np.flatnonzero(frame.contact_mask[:, int(model.intrinsics.cx)])
    assert rows.min() < model.intrinsics.cy - 20 and rows.max() > model.intrinsics.cy + 20


def test_a_closed_contour_over_its_start_is_one_piece(model: TactileModel) -> None:
    wr = world_renderer(TouchObject("hexagon", tw.hexagon(0.03), 0.002, 0.002), model)
    T = wr.world.sensor_pose_for_features(0.0, np.array([0.0, 0.0, 0.0, 0.0205]))
    (piece,) = wr.crest_pieces(T)
    assert np.linalg.norm(np.diff(piece, axis=0), axis=1).max() < 0.26e-3
    assert piece[0, 0] < -0.01 and piece[-1, 0] > 0.01  # across the whole image, through arc 0
    # A loop small enough to lie in the view entirely is closed on itself.
    tiny = world_renderer(TouchObject("ring", tw.circle(0.002), 0.001, 0.001), model)
    T = tiny.world.sensor_pose_for_features(0.0, np.array([0.0, 0.0, 0.0, 0.0205]), refine=False)
    T[:3, 3] -= T[:3, 1] * 0.002  # over the ring's centre (C's y is B's -y here)
    (ring,) = tiny.crest_pieces(T)
    assert len(ring) == len(tiny.world.contour) + 1 and np.allclose(ring[0], ring[-1])


@pytest.mark.parametrize("name", ["straight-edge", "s-shape", "hexagon", "zipper"])
def test_the_surface_is_ridge_depth_maps(name: str, renderers: dict[str, WorldRenderer]) -> None:
    wr = renderers[name]
    for arc in ARCS[name][:2]:
        T = wr.world.sensor_pose_for_features(arc, XI_POSES[1])
        pieces = wr.crest_pieces(T)
        fast = crest_depth_map(pieces, wr.profile, wr.intrinsics)
        reference = ridge_depth_map(pieces, wr.profile, wr.intrinsics)
        both = np.isfinite(fast) & np.isfinite(reference)
        assert both.sum() > 2000
        assert (np.isfinite(fast) != np.isfinite(reference)).mean() < 1e-3  # at most at the ridge's base
        assert np.abs(fast[both] - reference[both]).max() < 1e-6


def test_the_surface_of_asymmetric_ridges(model: TactileModel) -> None:
    k = model.intrinsics
    # A bent crest (a corner), an asymmetric triangular ridge: the side of each pixel matters.
    crest = np.array([[-0.012, -0.002, 0.0205], [0.0, 0.001, 0.0200], [0.012, -0.003, 0.0210]])
    dense = np.concatenate([np.linspace(a, b, 40, endpoint=False) for a, b in itertools.pairwise(crest)])
    dense = np.vstack([dense, crest[-1:]])
    for profile in (RidgeProfile(0.002, 0.004, "triangular", asymmetry=0.4), RidgeProfile(0.0015, 0.003)):
        fast = crest_depth_map([dense], profile, k)
        reference = ridge_depth_map([dense], profile, k)
        both = np.isfinite(fast) & np.isfinite(reference)
        assert (np.isfinite(fast) != np.isfinite(reference)).mean() < 1e-3
        # Exact but near the corner's bisector, where the chamfer distance may pick the other arm.
        err = np.abs(fast[both] - reference[both])
        assert np.quantile(err, 0.999) < 1e-6 and err.max() < 3e-5


def test_bad_input_raises(renderers: dict[str, WorldRenderer], model: TactileModel) -> None:
    wr = renderers["straight-edge"]
    with pytest.raises(ValueError, match="4 x 4"):
        wr.render(np.eye(3))
    with pytest.raises(ValueError, match="4 x 4"):
        wr.render(np.full((4, 4), np.nan))
    with pytest.raises(ValueError, match="round"):
        crest_depth_map([], RidgeProfile(0.001, 0.002, end_caps="flat"), model.intrinsics)
    with pytest.raises(ValueError, match="Z > 0"):
        crest_depth_map([np.array([[0.0, 0.0, -0.01], [0.01, 0.0, 0.02]])], wr.profile, model.intrinsics)
    with pytest.raises(ValueError, match="intrinsics"):
        from shared.tactile_model import SensorIntrinsics

        WorldRenderer(wr.world, TactileRenderer(SensorIntrinsics(f=300.0)))
    # A pose inside the object (the crest behind the camera): nothing in view, as the touch world says.
    T = wr.world.sensor_pose_for_features(0.05, np.array([0.0, 0.0, 0.0, 0.0205]))
    T[:3, 3] += T[:3, 2] * 0.0215  # the camera pushed 21.5 mm into the ridge
    assert not wr.world.sense(T).contact and not wr.render(T).has_line


def test_seeded_frames_repeat(model: TactileModel) -> None:
    obj = load_scenario("s-shape").build_object()
    a, b = world_renderer(obj, model, seed=5), world_renderer(obj, model, seed=5)
    T = a.world.sensor_pose_for_features(0.05, XI_POSES[0])
    assert np.array_equal(a.render(T).rgb, b.render(T).rgb)
    assert not np.array_equal(a.render(T).rgb, world_renderer(obj, model, seed=6).render(T).rgb)


# --- a segmenter on the frames ---------------------------------------------------------------------


@pytest.mark.parametrize("name", list(ARCS))
def test_nnalf_finds_the_rendered_contour(
    name: str, renderers: dict[str, WorldRenderer], nnalf: NnalfExtractor, model: TactileModel
) -> None:
    wr = renderers[name]
    for arc in ARCS[name][:2]:
        for xi in XI_POSES:
            T = wr.world.sensor_pose_for_features(arc, xi)
            frame = wr.render(T)
            found = nnalf.features(frame.rgb, frame.depth, model)
            assert found is not None, (name, arc, xi)
            s1, s2, xi_nn = found
            # Within the paper's NNaLF position error (10.4 px RMSE); on a curve or across a corner
            # the fitted line is a chord, off the crest at the columns by a few pixels.
            assert abs(s1[1] - frame.s1[1]) < 10.0 and abs(s2[1] - frame.s2[1]) < 10.0, (name, arc, s1, s2)
            assert abs(xi_nn[1] - frame.xi[1]) < 0.06, (name, arc, xi_nn, frame.xi)
            assert abs(xi_nn[3] - frame.xi[3]) < 2e-4, (name, arc, xi_nn, frame.xi)
