"""Rendering speed of the simulated tactile camera on one core.

Prints one JSON line: ``camera_fps`` (what the simulated sensor does each frame: the touch world's
object at a sensor pose along a scenario's contour, its depth map (``WorldRenderer.depth_map``)
and the rendered frame with its ground truth, ``WorldRenderer.render``), ``world_depth_fps`` (the
depth map alone), ``render_fps`` (the gel, shading, blur and noise of a frame from a given object
depth map, ``TactileRenderer.render``), ``geometry_fps`` (a straight ridge's depth map,
:func:`ridge_depth_map`) and ``total_fps`` (those two), with ``machine`` (CPU, cores, load,
versions). Each rate is calls per second of the best of five runs (robust to a busy machine).
``--write`` also writes them into docs/perception.md ("render-speed" section). Run:
``.venv/bin/python benchmarks/render_speed.py [--scenario hexagon] [--write]``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import torch

from services.tools.provenance import machine_info, write_section
from shared.perception.render import RidgeProfile, TactileRenderer, ridge_depth_map
from shared.sim.scenarios import load_scenario
from shared.sim.touch_world import TouchWorld
from shared.sim.world_render import WorldRenderer
from shared.tactile_model import SensorIntrinsics, TactileModel

DOC = Path(__file__).resolve().parents[1] / "docs" / "perception.md"


def _rate(fn: Callable[[], object], n: int, repeats: int = 5) -> float:
    """Calls per second, the best of ``repeats`` runs of ``n`` calls (robust to a busy machine)."""
    fn()  # warm up
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        best = min(best, time.perf_counter() - t0)
    return n / best


def camera_rates(scenario: str, n_poses: int = 20) -> tuple[float, float]:
    """(frames/s, depth maps/s) of the simulated camera at poses along ``scenario``'s contour,
    near the desired features (a little offset and yawed, pressed 1.5 mm)."""
    model = TactileModel()
    world = TouchWorld(load_scenario(scenario).build_object(), model)
    tactile = TactileRenderer(model.intrinsics, rng=np.random.default_rng(0), model=model)
    renderer = WorldRenderer(world, tactile)
    length = world.obj.contour.length
    poses = [
        world.sensor_pose_for_features(arc, np.array([0.0005, 0.05, 0.0, 0.0205]))
        for arc in np.linspace(0.1 * length, 0.9 * length, n_poses)
    ]
    state = {"i": 0}

    def next_pose() -> np.ndarray:
        state["i"] = (state["i"] + 1) % len(poses)
        return poses[state["i"]]

    frames = _rate(lambda: renderer.render(next_pose()), n_poses)
    depth = _rate(lambda: renderer.depth_map(next_pose()), n_poses)
    return frames, depth


def _command() -> str:
    """The command line that ran, as the docs' header names it."""
    return " ".join(["python", f"benchmarks/{Path(__file__).name}", *sys.argv[1:]])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="hexagon", help="the scenario whose contour the poses follow")
    parser.add_argument("--write", action="store_true", help=f"write the figures into {DOC}")
    args = parser.parse_args()
    cv2.setNumThreads(1)
    torch.set_num_threads(1)
    k = SensorIntrinsics()
    renderer = TactileRenderer(k, rng=np.random.default_rng(0))
    crest = np.array([[-0.008, 0.0005, 0.0205], [0.008, -0.0005, 0.0203]])
    profile = RidgeProfile(height=0.002, width=0.004, shape="rounded")
    depth_map = ridge_depth_map([crest], profile, k, plane_depth=0.0235)
    render_fps = _rate(lambda: renderer.render(depth_map, target_contour_C=crest), 40)
    geometry_fps = _rate(lambda: ridge_depth_map([crest], profile, k, plane_depth=0.0235), 20)
    total_fps = 1.0 / (1.0 / render_fps + 1.0 / geometry_fps)
    camera_fps, world_depth_fps = camera_rates(args.scenario)
    report = {
        "camera_fps": round(camera_fps, 1),
        "world_depth_fps": round(world_depth_fps, 1),
        "render_fps": round(render_fps, 1),
        "geometry_fps": round(geometry_fps, 1),
        "total_fps": round(total_fps, 1),
        "scenario": args.scenario,
        "threads": 1,
        "machine": machine_info(),
    }
    print(json.dumps(report))
    if args.write:
        body = (
            f"| simulated camera ({args.scenario}: depth map and frame) | its depth map alone "
            "| frame from a given depth map | straight ridge's depth map |\n|---|---|---|---|\n"
            f"| {camera_fps:.0f} frames/s | {world_depth_fps:.0f} /s | {render_fps:.0f} /s "
            f"| {geometry_fps:.0f} /s |"
        )
        write_section(DOC, "render-speed", body, _command())


if __name__ == "__main__":
    main()
