"""Drill (a): contact losses at random phases of the control cycle, and the time to a stop.

The feature-level graph (config/sim-features.toml, straight edge) in the in-process executor, on
simulated time, with the simulated measurement latency (40-70 ms) and rates (features 15 Hz,
estimator and controller 50 Hz, bridge 125 Hz). Over and over: the object is taken away at a
uniformly random instant (so at a random phase of the 20 ms control cycle and of the 67 ms frame
cycle), until the bridge applies a zero twist; then it is put back and the controller resumes
by itself (``resume = "auto"``), and the next loss comes 0.3 to 0.5 s after the motion is back.
When the edge is done, a new trial (seeded by its number) goes on.

Measured per loss: from the capture stamp of the first frame without a contact to the first zero
twist the bridge applies after it (simulated time, so the figure is the pipeline's own and not
the machine's). The controller stops on the third frame without a contour
(``max_missing_frames``) once it has reached it through the simulated latency, so the bound is
about two frame periods plus the latency plus a control period (``no_drop_bound_ms``, what the
graph's settings give); a frame the simulated link drops (``drop_probability``) adds a frame
period (``over_no_drop_bound`` counts those losses). ``motion_while_lost`` counts non-zero twists
applied after the stop while the object was away (must be 0).

    nice -n 10 .venv/bin/python benchmarks/drill_contact_loss.py [--losses N]
(or through benchmarks/drills.py: 1,000 losses long, 5 short)
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from services.graph import FEATURE_GRAPH, GraphConfig, load_graph  # noqa: E402
from services.tools.run import SimTrial  # noqa: E402
from shared.messages import AppliedTwist, ContourMeasurement, Message, SafetyStatus  # noqa: E402
from shared.pipeline.node import NS  # noqa: E402
from shared.safety import SafetyMode  # noqa: E402
from shared.sim.touch_world import TouchObject, TouchWorld  # noqa: E402

LONG, SHORT = 1000, 5
GAP_S = (0.3, 0.5)  # from the motion's return to the next loss [s]
TIMEOUT_S = 2.0  # a stop or a resume later than this is a failure of the drill


def removed(world: TouchWorld) -> TouchWorld:
    """The same object, 1 m away: no contact anywhere."""
    obj = world.obj
    gone = TouchObject(
        obj.name, obj.contour.placed(origin=(1.0, 1.0, 1.0)), obj.ridge_height, obj.ridge_width
    )
    return TouchWorld(gone, world.model)


@dataclass
class Watch:
    """What the drill looks for in the published messages (a tap of the executor)."""

    loss_ns: int | None = None  # the object was taken away at this instant
    first_miss_ns: int | None = None  # capture stamp of the first frame without contact after it
    stop_ns: int | None = None  # the first zero twist the bridge applied after that capture
    running_ns: int | None = None  # the controller's first RUNNING after the object came back
    restored_ns: int | None = None
    nonzero_after_stop: int = 0
    log: list[str] = field(default_factory=list)

    def __call__(self, stream: str, message: Message, t_ns: int) -> None:
        if self.loss_ns is None:
            return
        if stream == "features/measurement" and isinstance(message, ContourMeasurement):
            stamp = message.header.stamp_ns
            if self.first_miss_ns is None and not message.contact and stamp >= self.loss_ns:
                self.first_miss_ns = stamp
        elif stream == "bridge/applied_twist" and isinstance(message, AppliedTwist):
            zero = not np.any(message.twist)
            if (
                self.first_miss_ns is not None
                and self.stop_ns is None
                and zero
                and t_ns >= self.first_miss_ns
            ):
                self.stop_ns = t_ns
            elif self.stop_ns is not None and self.restored_ns is None and not zero:
                self.nonzero_after_stop += 1  # motion while the object is away: a failure
        elif stream == "controller/safety" and isinstance(message, SafetyStatus):
            if (
                self.restored_ns is not None
                and self.running_ns is None
                and message.mode is SafetyMode.RUNNING
            ):
                self.running_ns = t_ns


def graph(trial: int) -> GraphConfig:
    g = load_graph(FEATURE_GRAPH).with_changes(scenario="straight-edge")
    data = g.model_dump(mode="json")
    data["simulation"]["trial"] = trial
    data["controller"]["safety"]["resume"] = "auto"
    return GraphConfig.model_validate(data)


def bound_ms(g: GraphConfig) -> float:
    """What the settings allow: the missing frames after the first, the worst latency, a control
    period and a bridge period."""
    scenario = g.require_simulation("the drill").load_scenario()
    frame_s = 1.0 / (g.features.rate_hz or scenario.measurement.rate_hz)
    latency_s = scenario.measurement.latency_s[1]
    missing = g.controller.safety.max_missing_frames
    return 1e3 * ((missing - 1) * frame_s + latency_s + 1.0 / g.controller.rate_hz + 1.0 / g.bridge.rate_hz)


def run(long: bool, losses: int | None = None, seed: int = 0) -> dict:
    wanted = losses if losses is not None else (LONG if long else SHORT)
    rng = np.random.default_rng(seed)
    times_ms: list[float] = []
    failures: list[str] = []
    motion_while_lost = 0
    trials = 0
    bound = None
    while len(times_ms) + len(failures) < wanted:
        trials += 1
        g = graph(trials)
        bound = bound_ms(g)
        sim = SimTrial(g)
        try:
            sim.run(until_s=1.0)  # under way
            features = sim.nodes["features"]
            world = features.world
            now_s = sim.executor.now_ns / NS
            current = [Watch()]  # one watch per loss
            sim.executor.tap(lambda *message, current=current: current[0](*message))
            while len(times_ms) + len(failures) < wanted and not sim.referee.done:
                watch = current[0] = Watch()
                sim.run(until_s=now_s + rng.uniform(*GAP_S))
                if sim.referee.done:
                    break
                watch.loss_ns = sim.executor.now_ns
                features.world, features.reading = removed(world), None
                end = watch.loss_ns / NS + TIMEOUT_S
                sim.executor.run(end, stop=lambda w=watch: w.stop_ns is not None)
                if watch.stop_ns is None or watch.first_miss_ns is None:
                    failures.append(f"trial {trials}: no stop within {TIMEOUT_S} s of a loss")
                else:
                    times_ms.append((watch.stop_ns - watch.first_miss_ns) / 1e6)
                # A little longer without contact (nothing may move meanwhile), then back.
                sim.executor.run(sim.executor.now_ns / NS + 0.1)
                motion_while_lost += watch.nonzero_after_stop
                features.world = world
                watch.restored_ns = sim.executor.now_ns
                sim.executor.run(
                    watch.restored_ns / NS + TIMEOUT_S, stop=lambda w=watch: w.running_ns is not None
                )
                if watch.running_ns is None:
                    break  # it did not come back here (the edge's end, a corner): a new trial
                now_s = sim.executor.now_ns / NS
        finally:
            sim.close()
    a = np.asarray(times_ms)
    return {
        "losses": len(times_ms),
        "trials": trials,
        "failures": failures[:10],
        "failed": len(failures),
        "motion_while_lost": motion_while_lost,
        "loss_to_zero_twist_ms": {
            "median": round(float(np.median(a)), 1) if a.size else None,
            "p99": round(float(np.percentile(a, 99)), 1) if a.size else None,
            "worst": round(float(a.max()), 1) if a.size else None,
        },
        "no_drop_bound_ms": None if bound is None else round(bound, 1),
        "over_no_drop_bound": int(np.sum(a > bound + 1e-6)) if a.size and bound is not None else 0,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--losses", type=int, default=LONG)
    args = parser.parse_args()
    print(json.dumps(run(True, args.losses)), flush=True)


if __name__ == "__main__":
    main()
