"""The simulated camera against the frames it made before its speed-up
(tests/data/render-reference/frames.npz, written by make_reference.py beside it): the same
seeded frames to within a level here and there (float rounding at the 8-bit step), far inside the
camera noise (1.95-3.2 levels), the same gel depth, the touch world's depth maps the same (to a
tenth of a micrometre but at the odd pixel) and the camera's frames from them the same."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from shared.perception.render import TactileRenderer
from shared.tactile_model import TactileModel

REF_DIR = Path(__file__).parent / "data" / "render-reference"


def _reference_module() -> object:
    spec = importlib.util.spec_from_file_location("make_reference", REF_DIR / "make_reference.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def reference() -> dict[str, np.ndarray]:
    with np.load(REF_DIR / "frames.npz") as data:
        return {k: data[k] for k in data.files}


@pytest.fixture(scope="module")
def scenes() -> list:
    return _reference_module().scenes()


def test_the_touch_worlds_depth_maps_are_unchanged(reference: dict, scenes: list) -> None:
    for name, depth_map, _ in scenes:
        old = reference[f"{name}_depth_map"]
        assert np.array_equal(np.isfinite(depth_map), np.isfinite(old)), name
        both = np.isfinite(old)
        err = np.abs(depth_map[both] - old[both])
        # float32 rounding, and where a ray's point lies on the bisector of two segments (their
        # feet a rounding apart): a tenth of a micrometre, far below what changes a frame.
        assert (err > 1e-7).mean() < 1e-4 and err.max() < 1e-6, name


def test_the_simulated_cameras_frames_are_unchanged(reference: dict, scenes: list) -> None:
    # The camera end to end: the touch world's depth map as made now, rendered with the
    # reference's seed (the same camera noise), against the frames made before the speed-up.
    seed = _reference_module().SEED
    model = TactileModel()
    worlds = [name for name, _, crest in scenes if len(crest) == 0]
    assert len(worlds) == 4
    for name, depth_map, _ in scenes:
        if name not in worlds:
            continue
        renderer = TactileRenderer(model.intrinsics, rng=np.random.default_rng(seed), model=model)
        frame = renderer.render(depth_map)
        diff = np.abs(frame.rgb.astype(int) - reference[f"{name}_rgb"].astype(int))
        # A rounding step at most, in under 1 % of the samples: the camera noise is 1.95-3.2 levels.
        assert diff.max() <= 1 and (diff > 0).mean() < 0.01, name
        np.testing.assert_allclose(frame.depth, reference[f"{name}_depth"], rtol=0, atol=1e-6, err_msg=name)


def test_frames_are_unchanged_to_within_a_rounding_step(reference: dict) -> None:
    seed = _reference_module().SEED
    model = TactileModel()
    names = sorted(k.removesuffix("_rgb") for k in reference if k.endswith("_rgb"))
    assert len(names) == 5
    for name in names:
        frame = TactileRenderer(model.intrinsics, rng=np.random.default_rng(seed), model=model).render(
            reference[f"{name}_depth_map"]
        )
        old = reference[f"{name}_rgb"].astype(int)
        diff = np.abs(frame.rgb.astype(int) - old)
        assert diff.max() <= 1, name
        assert (diff > 0).mean() < 0.01, name  # a rounding step in under 1 % of the samples
        np.testing.assert_allclose(frame.depth, reference[f"{name}_depth"], rtol=0, atol=1e-8, err_msg=name)
        # The frames have contact to render: a shaded contour, not a flat background.
        assert old.std() > 5.0, name
