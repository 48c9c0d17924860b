"""The safety drills' short variants (benchmarks/drill_*.py; the long ones: benchmarks/drills.py).

Both run on the in-process path (simulated time, or a fake clock), so their figures are the
pipeline's and not the machine's: they may be asserted.
"""

from __future__ import annotations

import time

import numpy as np
import zenoh

from services.graph import FEATURE_GRAPH, GraphConfig, build_node, load_graph
from shared.bus import RawSample, alive_key, query_health, subscribe_robot
from shared.messages import AppliedTwist, TwistCommand, decode, encode
from shared.pipeline.config import BusConfig
from shared.sim.stand_ins import sample_message
from tests.helpers import Impersonation, load_benchmark, running


def test_drill_a_every_contact_loss_stops_the_arm_and_nothing_moves_meanwhile() -> None:
    drill = load_benchmark("drill_contact_loss")
    result = drill.run(long=False)
    assert result["losses"] == drill.SHORT and result["failed"] == 0, result
    assert result["motion_while_lost"] == 0
    # Simulated time: the settings' bound, plus one frame period per frame the link drops.
    frame_ms = 1e3 / 15.0
    assert result["loss_to_zero_twist_ms"]["worst"] <= result["no_drop_bound_ms"] + 2 * frame_ms, result


def test_drill_c_fuzzing_crashes_nothing_and_moves_nothing() -> None:
    drill = load_benchmark("drill_fuzz")
    result = drill.run(long=False)
    assert result["messages"] == drill.SHORT * len(drill.KEYS)
    assert result["crashes"] == 0, result["crash_examples"]
    assert result["twists_caused"] == 0 and result["arm_still"] and not result["bridge_moving"]
    assert result["estimates_published"] == 0
    for key, outcomes in result["outcomes"].items():
        # Every kind of bad payload was tried on every key, and each was refused for its reason.
        for reason in ("invalid", "oversize", "sender", "epoch", "sequence", "future_stamp"):
            assert outcomes.get(reason, 0) > 0, (key, outcomes)


def test_drill_c_over_zenoh_the_bridge_takes_a_few_hundred_bad_payloads_a_key_and_stays_still(
    bus: BusConfig, tool: zenoh.Session, robot: str
) -> None:
    # The same payloads through the real executor: its queues, size caps and checks, then the bridge.
    drill = load_benchmark("drill_fuzz")
    data = load_graph(FEATURE_GRAPH).with_changes(scenario="straight-edge").model_dump(mode="json")
    data["robot"] = robot
    bridge = build_node("bridge", GraphConfig.model_validate(data))
    controller = Impersonation(tool, robot, "controller")
    alive = tool.liveliness().declare_token(alive_key(robot, "controller"))
    moving: list[AppliedTwist] = []

    def on_applied(sample: RawSample) -> None:
        message = decode(AppliedTwist, sample.payload)
        if np.any(message.twist):
            moving.append(message)

    watcher = subscribe_robot(tool, robot, on_applied, pattern="bridge/applied_twist")
    rng = np.random.default_rng(1)
    with running([bridge], robot, bus, ["bridge", "controller"], tool=tool):
        for port in ("twist", "safety"):
            key = f"vbt/{robot}/controller/{port}"
            model = bridge.inputs[port].message
            baseline = sample_message(model, controller.header(seq=drill.REPLAY_SEQ))
            if model is TwistCommand:
                baseline = TwistCommand(header=baseline.header, twist=np.zeros(6))
            tool.put(key, encode(baseline))
            fuzzer = drill.Fuzzer(
                model, "controller", bridge.input_max_bytes(port), rng, (controller.zid, controller.epoch)
            )
            for _ in range(200):
                tool.put(key, fuzzer.draw(time.time_ns())[1])
                time.sleep(0.002)  # paced: the port's queue keeps 4
        time.sleep(0.5)
        h = query_health(tool, robot, "bridge", timeout_s=2.0)
    watcher.close()
    alive.undeclare()
    controller.close()
    assert h is not None
    assert moving == [], moving[:3]
    assert h.details["executor.handler_errors"] == 0 and h.details["executor.callback_errors"] == 0, h.errors
    assert h.details["moving"] is False
    assert sum(h.rejected.values()) >= 200  # most refused by the executor, the rest by the bridge's gate
