"""Speed of VBT-MPC in a closed-loop `s-shape` run, against IPOPT on the same problems.

Runs trial 1 of the `s-shape` scenario with the default (real-time iteration) MPC and times every
step. At each step the same estimate is also handed to a twin controller that solves the full
nonlinear problem with IPOPT (its own warm start, its own previous twist), so both solve the same
sequence of problems in the same run. Also reports how fast the simulation runs against real
time: the whole closed loop, and the simulator alone (arm, touch world, simulated measurements),
which is what a controller under test is run against.

Prints one line of JSON at the end:
{"mpc_step_ms": {"median", "p99"}, "ipopt_ms": {"median", "p99"}, "speedup_vs_ipopt",
 "realtime_factor", "simulator_realtime_factor", "closed_loop_ms_per_step": {...}}
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from shared.closed_loop import ClosedLoopTrial, TrialSetup
from shared.controllers import ControlOutput, make_controller
from shared.sim.scenarios import load_scenario
from shared.tactile_model import TactileModel


class TimedSections:
    """Wraps the loop's pieces to split the wall time of a run between them."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}

    def wrap(self, name: str, fn):
        def timed(*args, **kwargs):
            start = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - start

        return timed


class IpoptTwin:
    """The loop's controller, plus an IPOPT solve of the same problem at every step."""

    def __init__(self, controller, twin) -> None:
        self.controller = controller
        self.twin = twin
        self.config = controller.config
        self.mpc_ms: list[float] = []
        self.ipopt_ms: list[float] = []

    def step(self, t: float, x: np.ndarray) -> ControlOutput:
        out = self.controller.step(t, x)
        self.mpc_ms.append(out.solve_time_s * 1e3)
        start = time.perf_counter()
        self.twin.step(t, x)
        self.ipopt_ms.append((time.perf_counter() - start) * 1e3)
        return out

    def reset(self) -> None:
        self.controller.reset()
        self.twin.reset()


def stats(values: list[float]) -> dict[str, float]:
    a = np.asarray(values[1:])  # the first step after a reset does extra iterations
    return {"median": round(float(np.median(a)), 3), "p99": round(float(np.percentile(a, 99)), 3)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="s-shape")
    parser.add_argument("--no-ipopt", action="store_true", help="skip the IPOPT twin (quick run)")
    args = parser.parse_args()
    scenario = load_scenario(args.scenario)
    model = TactileModel()
    setup = TrialSetup(scenario, "vbt-mpc", trial=1, seed=0, vmax=scenario.vmax_mps)

    # 1. The closed loop alone, its wall time split by section.
    loop = ClosedLoopTrial(setup, model)
    sections = TimedSections()
    loop.controller.step = sections.wrap("controller", loop.controller.step)
    loop.ekf.predict = sections.wrap("estimator", loop.ekf.predict)
    loop.ekf.update = sections.wrap("estimator", loop.ekf.update)
    loop.arm.step = sections.wrap("arm", loop.arm.step)
    loop.world.sense = sections.wrap("touch", loop.world.sense)
    loop.sensor.capture = sections.wrap("measurement", loop.sensor.capture)
    start = time.perf_counter()
    result = loop.run()
    wall = time.perf_counter() - start
    simulated = result.metrics.duration_s
    steps = len(result.series["t"])
    simulator = sum(sections.seconds.get(k, 0.0) for k in ("arm", "touch", "measurement"))
    mpc_steps = [s * 1e3 for s in result.series["solve_time_s"] if s > 0]

    figures = {
        "mpc_step_ms": stats(mpc_steps),
        "realtime_factor": round(simulated / wall, 2),
        "simulator_realtime_factor": round(simulated / simulator, 2),
        "closed_loop_ms_per_step": {k: round(v / steps * 1e3, 3) for k, v in sections.seconds.items()},
        "trial": {"end": result.end_reason, "simulated_s": round(simulated, 2), "wall_s": round(wall, 2)},
    }

    # 2. The same run with IPOPT solving each step's problem beside the real-time iterations.
    if not args.no_ipopt:
        loop = ClosedLoopTrial(setup, model)
        twin = make_controller("vbt-mpc", model, vmax=scenario.vmax_mps, solver="ipopt")
        wrapper = IpoptTwin(loop.controller, twin)
        loop.controller = wrapper
        loop.run()
        figures["mpc_step_ms_with_twin"] = stats(wrapper.mpc_ms)
        figures["ipopt_ms"] = stats(wrapper.ipopt_ms)
        figures["speedup_vs_ipopt"] = round(
            figures["ipopt_ms"]["median"] / figures["mpc_step_ms"]["median"], 1
        )
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
