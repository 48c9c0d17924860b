"""Writes frames.npz: the simulated camera's frames (the touch world's scenarios through
WorldRenderer, and a straight ridge through ridge_depth_map) as the renderer made them before its
speed-up, for tests/test_render_reference.py. Seeded: the same code gives the same file.

Run from the repo root: ``.venv/bin/python tests/data/render-reference/make_reference.py``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from shared.perception.render import RidgeProfile, TactileRenderer, ridge_depth_map
from shared.sim.scenarios import load_scenario
from shared.sim.touch_world import TouchWorld
from shared.sim.world_render import WorldRenderer
from shared.tactile_model import TactileModel

OUT = Path(__file__).with_name("frames.npz")
# (scenario, arc [m], xi = r [m], beta, alpha [rad], delta [m]): straight, curved, a corner, zipper.
POSES = (
    ("straight-edge", 0.05, (0.0, 0.0, 0.0, 0.0205)),
    ("s-shape", 0.09, (0.0012, 0.15, 0.04, 0.0200)),
    ("hexagon", 0.045, (-0.0010, -0.2, -0.03, 0.0210)),
    ("zipper", 0.05, (0.0, 0.0, 0.0, 0.0205)),
)
SEED = 5


def scenes() -> list[tuple[str, np.ndarray, np.ndarray]]:
    """(name, object depth map [m], crest or empty) of each reference frame."""
    model = TactileModel()
    out = []
    for name, arc, xi in POSES:
        world = TouchWorld(load_scenario(name).build_object(), model)
        renderer = TactileRenderer(model.intrinsics, rng=np.random.default_rng(SEED), model=model)
        wr = WorldRenderer(world, renderer)
        T = world.sensor_pose_for_features(arc, np.array(xi))
        out.append((name, wr.depth_map(T), np.zeros((0, 3))))
    k = model.intrinsics
    crest = np.array([[-0.008, 0.0005, 0.0205], [0.008, -0.0005, 0.0203]])
    profile = RidgeProfile(height=0.002, width=0.004, shape="rounded")
    out.append(("ridge", ridge_depth_map([crest], profile, k, plane_depth=0.0235), crest))
    return out


def main() -> None:
    model = TactileModel()
    arrays: dict[str, np.ndarray] = {}
    for name, depth_map, _ in scenes():
        renderer = TactileRenderer(model.intrinsics, rng=np.random.default_rng(SEED), model=model)
        frame = renderer.render(depth_map)
        arrays[f"{name}_depth_map"] = depth_map
        arrays[f"{name}_rgb"] = frame.rgb
        arrays[f"{name}_depth"] = frame.depth
    np.savez_compressed(OUT, **arrays)
    print(f"{OUT}: {', '.join(sorted(arrays))}")


if __name__ == "__main__":
    main()
