"""Watchdogs on the monotonic clock, and a deadman that no flood can hold up.

Over Zenoh (one process, a router on a free port): the bridge on the simulated Gen3 and a
stand-in controller that goes silent on request. The wall clock is stepped by +-10 s in the middle
of the run (``time.time_ns`` patched for the whole process): the deadman's stop still comes on
time. A stranger floods the twist key meanwhile in the second test: the stop still comes, and no
forged twist is applied. The stops are read off the bridge's own stamps (its clock), so load can
only lengthen what is measured, never shorten it.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest
import zenoh

from services.graph import FEATURE_GRAPH, GraphConfig, build_node, load_graph
from shared.bus import RawSample, data_key, subscribe_robot
from shared.messages import AppliedReason, AppliedTwist, Header, TwistCommand, decode, encode
from shared.pipeline.config import BusConfig
from shared.pipeline.core import SteadyClock
from shared.pipeline.node import NS
from shared.sim.stand_ins import StandInController
from tests.helpers import running, wait_until

GENEROUS_S = 3.0  # far below the 10 s a wall-clock deadman would be off by


def graph(robot: str) -> GraphConfig:
    data = load_graph(FEATURE_GRAPH).with_changes(scenario="straight-edge").model_dump(mode="json")
    data["robot"] = robot
    return GraphConfig.model_validate(data)


def test_the_steady_clock_ignores_steps_of_the_wall_clock() -> None:
    wall, mono = [1_000 * NS], [5 * NS]
    clock = SteadyClock(lambda: wall[0], lambda: mono[0])
    assert clock.now_ns() == 1_000 * NS
    wall[0] += 10 * NS  # stepped, no time passed
    assert clock.now_ns() == 1_000 * NS
    mono[0] += NS // 10
    wall[0] -= 20 * NS
    assert clock.now_ns() == 1_000 * NS + NS // 10


class Deadman:
    """The bridge's applied twists: the last commanded one before the silence, the deadman's stop."""

    def __init__(self, tool: zenoh.Session, robot: str) -> None:
        self.items: list[AppliedTwist] = []
        self._sub = subscribe_robot(tool, robot, self._on, pattern="bridge/applied_twist")

    def _on(self, sample: RawSample) -> None:
        self.items.append(decode(AppliedTwist, sample.payload))

    def stop(self) -> AppliedTwist | None:
        """The deadman's first stop after the last commanded twist (one may come earlier, when load
        holds the stand-in's twists up past the deadman: stopping then is right, and not measured)."""
        items = list(self.items)
        last = max((i for i, m in enumerate(items) if self._commanded(m)), default=-1)
        return next((m for m in items[last + 1 :] if m.reason is AppliedReason.DEADMAN), None)

    def last_command(self) -> AppliedTwist:
        return [m for m in self.items if self._commanded(m)][-1]

    @staticmethod
    def _commanded(m: AppliedTwist) -> bool:
        return m.command_seq is not None and bool(np.any(m.twist))

    def close(self) -> None:
        self._sub.close()


@pytest.fixture
def rig(
    bus: BusConfig, tool: zenoh.Session, robot: str
) -> Iterator[tuple[StandInController, Deadman, float]]:
    g = graph(robot)
    commander = StandInController()
    deadman = Deadman(tool, robot)
    with running([build_node("bridge", g), commander], robot, bus, ["bridge", "controller"], tool=tool):
        assert wait_until(
            lambda: any(m.command_seq is not None and np.any(m.twist) for m in deadman.items), 10.0
        )
        yield commander, deadman, g.bridge.deadman_s
    deadman.close()


@pytest.mark.parametrize("step_s", [10.0, -10.0])
def test_a_wall_clock_step_mid_run_leaves_the_deadman_on_time(
    rig: tuple[StandInController, Deadman, float], monkeypatch: pytest.MonkeyPatch, step_s: float
) -> None:
    commander, deadman, deadman_s = rig
    real = time.time_ns
    monkeypatch.setattr(time, "time_ns", lambda: real() + round(step_s * NS))
    time.sleep(0.2)  # moving on under the stepped wall clock
    commander.silent.set()
    assert wait_until(lambda: deadman.stop() is not None, GENEROUS_S), "no deadman stop"
    stop, last = deadman.stop(), deadman.last_command()
    waited_s = (stop.header.stamp_ns - last.header.stamp_ns) / NS
    assert deadman_s <= waited_s < GENEROUS_S, waited_s
    assert not np.any(stop.twist)


def test_a_flood_on_the_twist_key_does_not_hold_up_the_deadman(
    rig: tuple[StandInController, Deadman, float], tool: zenoh.Session, robot: str
) -> None:
    commander, deadman, deadman_s = rig
    key = data_key(robot, "controller", "twist")
    forged = encode(TwistCommand(header=Header(stamp_ns=time.time_ns(), seq=10**9), twist=np.full(6, 0.05)))
    done = threading.Event()
    sent = [0]

    def flood() -> None:
        while not done.is_set():
            tool.put(key, forged)
            sent[0] += 1

    flooder = threading.Thread(target=flood, daemon=True)
    flooder.start()
    try:
        time.sleep(0.3)
        commander.silent.set()
        assert wait_until(lambda: deadman.stop() is not None, GENEROUS_S), "no deadman stop under the flood"
    finally:
        done.set()
        flooder.join(5.0)
    stop, last = deadman.stop(), deadman.last_command()
    waited_s = (stop.header.stamp_ns - last.header.stamp_ns) / NS
    print(f"\nflood: {sent[0]} forged twists; deadman stop {waited_s * 1e3:.0f} ms after the last command")
    assert deadman_s <= waited_s < GENEROUS_S
    assert all(np.all(m.twist == [0.001, 0, 0, 0, 0, 0]) or not np.any(m.twist) for m in deadman.items)
