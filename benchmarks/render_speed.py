"""Rendering speed of the simulated tactile camera on one core, against the renderer of an
earlier revision in the same run.

Prints one JSON line: ``camera_fps`` (what the simulated sensor does each frame: the touch world's
object at a sensor pose along a scenario's contour, its depth map (``WorldRenderer.depth_map``)
and the rendered frame with its ground truth, ``WorldRenderer.render``), ``world_depth_fps`` (the
depth map alone), ``render_fps`` (the gel, shading, blur and noise of a frame from a given object
depth map, ``TactileRenderer.render``), ``geometry_fps`` (a straight ridge's depth map,
:func:`ridge_depth_map`) and ``total_fps`` (those two), with ``machine`` (CPU, cores, load,
versions). ``baseline``: the first three of the renderer at git revision ``--baseline`` (its
``shared/perception/render.py`` and ``shared/sim/world_render.py``, loaded from git, on the same
poses and depth maps; the default is the renderer before its speed-up) and ``speedup``, this
camera's frames per second over the baseline's. Each rate is calls per CPU second of the process
(one thread), the best of five runs, the runs of all the rates interleaved: robust to a busy
machine, whose other work a wall clock would count. ``--write`` also writes them into docs/perception.md
("render-speed" section). Run on one core:
``taskset -c 0 .venv/bin/python benchmarks/render_speed.py [--scenario hexagon] [--write]``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
import types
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

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "perception.md"
# The renderer before its speed-up (the baseline each run is measured against by default).
BASELINE_REV = "0d951c6d869d"


def _rates(calls: dict[str, tuple[Callable[[], object], int]], repeats: int = 5) -> dict[str, float]:
    """Calls per CPU second of this process (one thread) of each ``name: (fn, n)``, the best of
    ``repeats`` runs of ``n`` calls, the runs of all of them interleaved (a spell of load falls on
    them alike): what a call costs the core it runs on, whatever else shares the machine."""
    best = dict.fromkeys(calls, np.inf)
    for fn, _ in calls.values():
        fn()  # warm up
    for _ in range(repeats):
        for name, (fn, n) in calls.items():
            t0 = time.process_time()
            for _ in range(n):
                fn()
            best[name] = min(best[name], time.process_time() - t0)
    return {name: n / best[name] for name, (_, n) in calls.items()}


def baseline_modules(rev: str) -> tuple[types.ModuleType, types.ModuleType]:
    """The modules render and world_render as they were at git revision ``rev`` (loaded from
    git under other names; world_render imports that render, everything else is today's)."""
    modules = []
    saved = sys.modules.get("shared.perception.render")
    try:
        for path in ("shared/perception/render.py", "shared/sim/world_render.py"):
            shown = subprocess.run(
                ["git", "-C", str(ROOT), "show", f"{rev}:{path}"], capture_output=True, text=True
            )
            if shown.returncode != 0:
                raise SystemExit(
                    f"no baseline: git show {rev}:{path} failed ({shown.stderr.strip()}); "
                    "give --baseline REV of this repository, or --baseline none"
                )
            source = shown.stdout
            module = types.ModuleType(f"baseline_{Path(path).stem}")
            module.__file__ = f"{rev}:{path}"
            sys.modules[module.__name__] = module  # dataclasses look their module up
            exec(compile(source, module.__file__, "exec"), module.__dict__)
            modules.append(module)
            sys.modules["shared.perception.render"] = modules[0]  # what the next one imports
    finally:
        if saved is not None:
            sys.modules["shared.perception.render"] = saved
    return modules[0], modules[1]


def camera_calls(
    scenario: str,
    n_poses: int = 20,
    render_module: types.ModuleType | None = None,
    world_module: types.ModuleType | None = None,
) -> tuple[Callable[[], object], Callable[[], object]]:
    """(a frame, a depth map) of the simulated camera at the next of ``n_poses`` poses along
    ``scenario``'s contour, near the desired features (a little offset and yawed, pressed
    1.5 mm); the renderer's modules given (a baseline's) or today's."""
    renderer_class = TactileRenderer if render_module is None else render_module.TactileRenderer
    world_renderer_class = WorldRenderer if world_module is None else world_module.WorldRenderer
    model = TactileModel()
    world = TouchWorld(load_scenario(scenario).build_object(), model)
    tactile = renderer_class(model.intrinsics, rng=np.random.default_rng(0), model=model)
    renderer = world_renderer_class(world, tactile)
    length = world.obj.contour.length
    poses = [
        world.sensor_pose_for_features(arc, np.array([0.0005, 0.05, 0.0, 0.0205]))
        for arc in np.linspace(0.1 * length, 0.9 * length, n_poses)
    ]
    state = {"i": 0}

    def next_pose() -> np.ndarray:
        state["i"] = (state["i"] + 1) % len(poses)
        return poses[state["i"]]

    return lambda: renderer.render(next_pose()), lambda: renderer.depth_map(next_pose())


def _command() -> str:
    """The command line that ran, as the docs' header names it."""
    return " ".join(["python", f"benchmarks/{Path(__file__).name}", *sys.argv[1:]])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="hexagon", help="the scenario whose contour the poses follow")
    parser.add_argument("--write", action="store_true", help=f"write the figures into {DOC}")
    parser.add_argument(
        "--baseline",
        default=BASELINE_REV,
        help="git revision whose renderer is timed too, in the same run ('none': not; "
        "default: the renderer before its speed-up)",
    )
    args = parser.parse_args()
    cv2.setNumThreads(1)
    torch.set_num_threads(1)
    k = SensorIntrinsics()
    crest = np.array([[-0.008, 0.0005, 0.0205], [0.008, -0.0005, 0.0203]])
    profile = RidgeProfile(height=0.002, width=0.004, shape="rounded")
    depth_map = ridge_depth_map([crest], profile, k, plane_depth=0.0235)
    n_poses = 20

    def calls(
        prefix: str, render_module: types.ModuleType | None, world_module: types.ModuleType | None
    ) -> dict[str, tuple[Callable[[], object], int]]:
        cls = TactileRenderer if render_module is None else render_module.TactileRenderer
        renderer = cls(k, rng=np.random.default_rng(0))
        frame, depth = camera_calls(args.scenario, n_poses, render_module, world_module)
        return {
            f"{prefix}camera_fps": (frame, n_poses),
            f"{prefix}world_depth_fps": (depth, n_poses),
            f"{prefix}render_fps": (lambda: renderer.render(depth_map, target_contour_C=crest), 40),
        }

    todo = {
        **calls("", None, None),
        "geometry_fps": (lambda: ridge_depth_map([crest], profile, k, plane_depth=0.0235), 20),
    }
    if args.baseline != "none":
        todo.update(calls("baseline.", *baseline_modules(args.baseline)))
    rates = {name: round(rate, 1) for name, rate in _rates(todo).items()}
    now = {name: rates[name] for name in ("camera_fps", "world_depth_fps", "render_fps")}
    geometry_fps = rates["geometry_fps"]
    baseline = None
    if args.baseline != "none":
        baseline = {"rev": args.baseline, **{name: rates[f"baseline.{name}"] for name in now}}
    report = {
        **now,
        "geometry_fps": round(geometry_fps, 1),
        "total_fps": round(1.0 / (1.0 / now["render_fps"] + 1.0 / geometry_fps), 1),
        "baseline": baseline,
        "speedup": None if baseline is None else round(now["camera_fps"] / baseline["camera_fps"], 2),
        "scenario": args.scenario,
        "threads": 1,
        "machine": machine_info(),
    }
    print(json.dumps(report))
    if args.write:
        rows = [("now", now)] + ([(f"renderer at {baseline['rev']}", baseline)] if baseline else [])
        body = (
            f"| renderer | simulated camera ({args.scenario}: depth map and frame) | its depth map alone "
            "| frame from a given depth map |\n|---|---|---|---|\n"
            + "\n".join(
                f"| {name} | {r['camera_fps']:.0f} frames/s | {r['world_depth_fps']:.0f} /s "
                f"| {r['render_fps']:.0f} /s |"
                for name, r in rows
            )
            + f"\n\nStraight ridge's depth map (ridge_depth_map): {geometry_fps:.0f} /s."
        )
        write_section(DOC, "render-speed", body, _command())


if __name__ == "__main__":
    main()
