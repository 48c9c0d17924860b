"""The segmenter's errors on rendered frames along closed-loop trajectories, and the model fitted to them.

1. **Trajectories.** Each scenario's trials run closed loop at feature level (`vbt run`'s graph,
   VBT-MPC with its tuned gains, evaluation seed 0, the paper's white measurement noise so that the
   trajectories do not depend on the model being fitted). At every 15 Hz capture instant the
   features node's sensor pose and the touch world's ground truth (s1, s2, xi, the arc) are kept.
2. **Frames.** Each pose is rendered as the simulated GelSight Mini renders it (the touch world's
   object, camera noise seeded per scenario and trial) and segmented as the image-level segmenter
   does: NNaLF (the shipped weights, or ``--weights``), Z from the frame's depth, and where the
   depth map shows a corner the points from the corner's edges
   (``shared.perception.lines.features_with_corner``).
3. **Errors.** Per frame, against the ground truth: the line's perpendicular offset [px] and
   orientation [rad] errors (the components the feature-level simulation corrupts), each point's
   depth error [m], the errors of xi; misses (contact, no line), false detections (a line without
   contact); the signed distance along the contour to the nearest sharp corner (a turn of more
   than ``CORNER_TURN_RAD``) and its angle.
4. **Fit.** ``shared.sim.measurement_sim.fit_error_model``: bias and AR(1) per component, a
   profile of the errors over the distance to a corner per corner angle, the tails as jumps (a
   second mixture component: a distractor line, a far-off fit), misses apart from and near
   corners. With ``--write`` the parameters, the summary statistics the tests compare
   the fitted model against and how they were measured go to ``shared/sim/nnalf_errors.toml``.

    nice -n 10 .venv/bin/python benchmarks/perception_errors.py [--write] [--scenarios ...]
        [--trials N] [--weights CKPT] [--save-frames FILE.npz]

About 3000 frames, about 10 minutes on a busy 2-core machine (less on an idle one); after NNaLF
is retrained, rerun it with --write.
Ends with one line of JSON: the frame counts, the measured statistics and the fitted parameters.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from services.graph import FEATURE_GRAPH, load_graph  # noqa: E402
from services.tools.run import SimTrial, trial_graph  # noqa: E402
from shared.perception.lines import features_with_corner  # noqa: E402
from shared.perception.render import TactileRenderer  # noqa: E402
from shared.sim.measurement_sim import (  # noqa: E402
    CORNER_RANGE_M,
    CORNER_TURN_RAD,
    DEFAULT_ERROR_MODEL_PATH,
    FrameErrors,
    corner_arcs,
    error_statistics,
    fit_error_model,
    frame_errors,
    nearest_corner,
    write_error_model,
)
from shared.sim.touch_world import TouchReading, TouchWorld  # noqa: E402
from shared.sim.world_render import WorldRenderer  # noqa: E402
from shared.tactile_model import TactileModel  # noqa: E402

# Every shipped scenario, with the trials its trajectories come from (s-shape: its push in trial 3).
SCENARIOS: dict[str, int] = {
    "s-shape": 2,
    "hexagon": 1,
    "square": 1,
    "corner": 1,
    "straight-edge": 1,
    "zipper": 1,
    "seam": 1,
    "banana": 1,
    "plate": 1,
    "shoe-last": 1,
}
SEED = 0
MAX_FRAMES = 300  # per trial: the first frames of each (consecutive, for the correlation)


def trajectory(
    scenario: str, trial: int, seed: int
) -> tuple[TouchWorld, list[tuple[np.ndarray, TouchReading]]]:
    """The touch world and (sensor pose T_BC, ground truth) at each capture of one closed-loop trial."""
    base = load_graph(FEATURE_GRAPH)
    graph = trial_graph(base, scenario, "vbt-mpc", trial, seed, None)
    data = graph.model_dump(mode="json")
    data["features"]["measurement_model"] = "white"
    graph = type(graph).model_validate(data)
    sim = SimTrial(graph)
    features = sim.nodes["features"]
    frames: list[tuple[np.ndarray, TouchReading]] = []
    sense = features.world.sense

    def recording_sense(T_BC: np.ndarray, previous: TouchReading | None = None) -> TouchReading:
        reading = sense(T_BC, previous)
        frames.append((np.array(T_BC, dtype=float), reading))
        return reading

    features.world.sense = recording_sense  # type: ignore[method-assign]
    try:
        sim.run()
    finally:
        sim.close()
    return features.world, frames


def measure(
    scenarios: dict[str, int],
    seed: int,
    weights: str | None,
    max_frames: int = MAX_FRAMES,
    progress: bool = True,
) -> tuple[list[FrameErrors], dict[str, int]]:
    """Every frame's errors (the first ``max_frames`` of each trial), in capture order per trial,
    and the frame count per scenario."""
    from shared.perception.nnalf_extractor import make_nnalf_extractor  # torch only here

    model = TactileModel()
    # One thread: on a shared 2-core machine torch's threads fight (seen: 0.5 s a frame with 2).
    nnalf = make_nnalf_extractor(weights=weights, threads=1)
    errors: list[FrameErrors] = []
    counts: dict[str, int] = {}
    for index, (scenario, n_trials) in enumerate(scenarios.items()):
        for trial in range(1, n_trials + 1):
            start = time.perf_counter()
            world, frames = trajectory(scenario, trial, seed)
            frames = frames[:max_frames]
            renderer = WorldRenderer(
                world, TactileRenderer(model.intrinsics, rng=np.random.default_rng([seed, index, trial, 7]))
            )
            corners = corner_arcs(world.contour)
            for k, (T_BC, truth) in enumerate(frames):
                frame = renderer.render(T_BC)
                # What the segmenter delivers: NNaLF's line, or at a corner the corner's edges.
                _, found, _ = features_with_corner(
                    frame.depth, nnalf.features(frame.rgb, frame.depth, model), model
                )
                corner = nearest_corner(truth.arc, corners, world.contour)
                errors.append(frame_errors(model, truth, found, corner, sequence=(index, trial), k=k))
            counts[scenario] = counts.get(scenario, 0) + len(frames)
            if progress:
                print(
                    f"{scenario} trial {trial}: {len(frames)} frames, {len(corners[0])} corners, "
                    f"{time.perf_counter() - start:.0f} s",
                    file=sys.stderr,
                )
    return errors, counts


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenarios", nargs="+", default=list(SCENARIOS), help="scenario names")
    parser.add_argument("--trials", type=int, default=None, help="trials per scenario (default: as listed)")
    parser.add_argument("--seed", type=int, default=SEED)
    parser.add_argument("--max-frames", type=int, default=MAX_FRAMES, help="per trial (its first frames)")
    parser.add_argument("--weights", default=None, help="an NNaLF checkpoint (default: the shipped one)")
    parser.add_argument("--write", action="store_true", help=f"write the fit to {DEFAULT_ERROR_MODEL_PATH}")
    parser.add_argument("--out", type=Path, default=None, help="write the fit here instead")
    parser.add_argument("--save-frames", type=Path, default=None, help="keep the per-frame errors (.npz)")
    args = parser.parse_args(argv)
    if args.trials is not None and args.trials < 1:
        parser.error("--trials: at least 1")
    if args.max_frames < 2:
        parser.error("--max-frames: at least 2")
    chosen = {s: args.trials or SCENARIOS.get(s, 1) for s in args.scenarios}
    start = time.perf_counter()
    try:
        errors, counts = measure(chosen, args.seed, args.weights, args.max_frames)
    except (ValueError, FileNotFoundError) as error:
        print(f"perception_errors: {error}", file=sys.stderr)
        return 2
    stats = error_statistics(errors)
    fitted = fit_error_model(errors)
    command = "nice -n 10 .venv/bin/python benchmarks/perception_errors.py --write"
    if args.scenarios != list(SCENARIOS) or args.trials is not None:
        command += f" --scenarios {' '.join(args.scenarios)}" + (
            f" --trials {args.trials}" if args.trials else ""
        )
    provenance: dict[str, Any] = {
        "command": command,
        "weights": args.weights or "the shipped NNaLF weights",
        "controller": "vbt-mpc, tuned gains, feature level, white measurement noise",
        "seed": args.seed,
        "scenarios": {s: {"trials": n, "frames": counts.get(s, 0)} for s, n in chosen.items()},
        "frames": len(errors),
        "max_frames_per_trial": args.max_frames,
        "corner_turn_rad": CORNER_TURN_RAD,
        "corner_range_m": CORNER_RANGE_M,
        "wall_time_s": round(time.perf_counter() - start, 1),
    }
    if args.save_frames is not None:
        np.savez_compressed(args.save_frames, **FrameErrors.stack(errors))
    target = args.out or (DEFAULT_ERROR_MODEL_PATH if args.write else None)
    if target is not None:
        write_error_model(target, fitted, stats, provenance)
        print(f"wrote {target}", file=sys.stderr)
    line = {"frames": len(errors), "per_scenario": counts, "measured": stats, "fitted": fitted.to_json()}
    print(json.dumps(line, default=lambda x: None if isinstance(x, float) and math.isnan(x) else x))
    return 0


if __name__ == "__main__":
    sys.exit(main())
