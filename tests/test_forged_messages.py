"""The forged-message trials, rerun: a plain Zenoh client on the router tries each one; every one
ends refused, counted by reason, with the arm still.

The real bridge (on the simulated Gen3), controller, estimator and referee of the feature-level
graph run under ``run_node`` in threads of this process, each a client of a router on a free
port; a stand-in controller (``StandInController``) is the session the bridge binds to. The tool session
plays the attacker: first as a stranger (its own session id), then copying the controller's
session id and epoch exactly (what access control keeps off the keys: here the bridge's own
checks of stamp and sequence must still refuse it).
"""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np
import zenoh

from services.graph import FEATURE_GRAPH, GraphConfig, build_node, load_graph
from services.resume import request_resume
from services.supervisor import MAX_SUMMARY_STOPS, BusWatch
from shared.bus import (
    RawSample,
    data_key,
    query_health,
    request,
    session_pattern,
    subscribe_robot,
)
from shared.messages import (
    MAX_STAMP_NS,
    AppliedTwist,
    FeatureEstimate,
    Header,
    Health,
    JointState,
    SafetyStatus,
    TrialReport,
    TwistCommand,
    decode,
    encode,
)
from shared.pipeline.config import BusConfig
from shared.pipeline.node import NS
from shared.safety import SafetyMode, StopReason
from shared.sim.stand_ins import FORWARD as CREEP
from shared.sim.stand_ins import StandInController
from tests.helpers import Impersonation, running, wait_until

FORWARD = np.array([0.2, 0.0, 0.0, 0.0, 0.0, 0.0])  # 0.2 m/s: what the attacker asked for


def graph(robot: str, resume: str = "auto") -> GraphConfig:
    data = load_graph(FEATURE_GRAPH).with_changes(scenario="straight-edge").model_dump(mode="json")
    data["robot"] = robot
    data["controller"]["safety"]["resume"] = resume
    return GraphConfig.model_validate(data)


STILL = (0.0,) * 6  # a stand-in controller that commands standing still


class Applied:
    """The bridge's applied twists as they come (from Zenoh's threads)."""

    def __init__(self, tool: zenoh.Session, robot: str) -> None:
        self.items: list[tuple[float, AppliedTwist]] = []
        self._sub = subscribe_robot(tool, robot, self._on, pattern="bridge/applied_twist")

    def _on(self, sample: RawSample) -> None:
        self.items.append((time.monotonic(), decode(AppliedTwist, sample.payload)))

    def moving(self, after: float = 0.0) -> list[AppliedTwist]:
        return [m for t, m in list(self.items) if t >= after and np.any(m.twist)]

    def close(self) -> None:
        self._sub.close()


def health(tool: zenoh.Session, robot: str, service: str) -> Health:
    answer = query_health(tool, robot, service, timeout_s=2.0)
    assert answer is not None, f"no health from {service}"
    return answer


def flood(
    tool: zenoh.Session, key: str, payloads: list[bytes], seconds: float, rate_hz: float = 100.0
) -> None:
    end = time.monotonic() + seconds
    k = 0
    while time.monotonic() < end:
        tool.put(key, payloads[k % len(payloads)])
        k += 1
        time.sleep(1.0 / rate_hz)


def rejected(h: Health, port: str) -> dict[str, int]:
    prefix = f"executor.rejected.{port}."
    return {k.removeprefix(prefix): v for k, v in h.details.items() if k.startswith(prefix)}


def controller_session(tool: zenoh.Session, robot: str) -> tuple[str, int]:
    """The live controller's session id and epoch, read off its session token."""
    for reply in tool.liveliness().get(session_pattern(robot), timeout=2.0):
        if reply.ok is not None:
            service, zid, epoch = str(reply.ok.key_expr).rsplit("/", 3)[-3:]
            if service == "controller":
                return zid, int(epoch)
    raise AssertionError("no controller session token")


def test_a_strangers_running_status_and_twists_move_nothing(
    bus: BusConfig, tool: zenoh.Session, robot: str
) -> None:
    g = graph(robot)
    bridge = build_node("bridge", g)
    applied = Applied(tool, robot)
    with running([bridge, StandInController(STILL)], robot, bus, ["bridge", "controller"], tool=tool):
        assert wait_until(lambda: health(tool, robot, "bridge").details.get("bound") is not None, 10.0)
        t0 = time.monotonic()
        stamp = time.time_ns()
        forged = [
            encode(
                SafetyStatus(
                    header=Header(stamp_ns=stamp, seq=10**6), mode=SafetyMode.RUNNING, since_ns=stamp
                )
            ),
            encode(TwistCommand(header=Header(stamp_ns=stamp, seq=10**6 + 1), twist=FORWARD)),
        ]
        threading.Thread(
            target=flood, args=(tool, data_key(robot, "controller", "safety"), forged[:1], 1.0), daemon=True
        ).start()
        flood(tool, data_key(robot, "controller", "twist"), forged[1:], 1.0)
        time.sleep(0.2)
        h = health(tool, robot, "bridge")
    applied.close()
    assert applied.moving(t0) == []
    assert rejected(h, "twist").get("sender", 0) >= 10 and rejected(h, "safety").get("sender", 0) >= 10, (
        h.details
    )
    assert h.details["executor.handler_errors"] == 0 and h.details["moving"] is False


def test_the_controllers_own_id_with_bad_stamps_or_numbers_moves_nothing(
    bus: BusConfig, tool: zenoh.Session, robot: str
) -> None:
    bridge = build_node("bridge", graph(robot))
    applied = Applied(tool, robot)
    key = data_key(robot, "controller", "twist")
    with running([bridge, StandInController(STILL)], robot, bus, ["bridge", "controller"], tool=tool):
        assert wait_until(lambda: health(tool, robot, "bridge").details.get("bound") is not None, 10.0)
        zid, epoch = controller_session(tool, robot)
        # The real controller past its first numbers, so that number 0 is a replay (on a busy
        # machine the bridge may bind before the stand-in's first twist).
        assert wait_until(lambda: any(m.command_seq >= 3 for _, m in list(applied.items)), 30.0)
        t0 = time.monotonic()

        def twist(stamp: int, seq: int, sender: str = zid, e: int = epoch) -> bytes:
            return encode(
                TwistCommand(header=Header(stamp_ns=stamp, seq=seq, sender=sender, epoch=e), twist=FORWARD)
            )

        now = time.time_ns()
        payloads = [
            twist(now, 0),  # replayed: the controller is far past its first number
            twist(now, 1),
            twist(now, 2),  # backward
            twist(now, 10**12, e=epoch - 1),  # an earlier epoch
            twist(MAX_STAMP_NS, 10**12 + 1),  # the far future
            twist(0, 10**12 + 2),  # the far past: the last, it passes the numbers and the bridge refuses it
        ]
        for payload in payloads:
            for _ in range(20):  # a replay, many times over (paced: the port keeps 4 at most)
                tool.put(key, payload)
                time.sleep(0.005)
        time.sleep(0.3)
        h = health(tool, robot, "bridge")
    applied.close()
    assert applied.moving(t0) == []
    by_executor = rejected(h, "twist")
    assert by_executor.get("sequence", 0) >= 10 and by_executor.get("epoch", 0) >= 5, h.details
    assert by_executor.get("future_stamp", 0) >= 5, h.details
    assert h.details.get("rejected.stale", 0) >= 1, h.details  # the bridge's own gate: stamped 0
    assert h.details["executor.handler_errors"] == 0


def test_forged_estimates_never_make_a_twist(bus: BusConfig, tool: zenoh.Session, robot: str) -> None:
    controller = build_node("controller", graph(robot))
    twists: list[TwistCommand] = []
    sub = subscribe_robot(
        tool, robot, lambda s: twists.append(decode(TwistCommand, s.payload)), pattern="controller/twist"
    )
    x = np.array([100.0, 120.0, 0.02, 220.0, 120.0, 0.02, 0.0, 0.0, 0.0, 0.02])

    def estimate(header: Header, contact_ns: int) -> bytes:
        return encode(
            FeatureEstimate(
                header=header,
                initialized=True,
                x=x,
                P=np.eye(10) * 1e-6,
                last_contact_stamp_ns=contact_ns,
                last_measurement_stamp_ns=contact_ns,
            )
        )

    key = data_key(robot, "estimator", "estimate")
    with running([controller], robot, bus, ["controller"], tool=tool):
        future = time.time_ns() + 10 * NS
        # A stranger's estimates, with a capture in the future (the age check would never fire).
        for k in range(100):
            tool.put(key, estimate(Header(stamp_ns=time.time_ns(), seq=k), future))
            time.sleep(0.01)
        # The same from a session standing in for the estimator: refused by the controller itself.
        estimator = Impersonation(tool, robot, "estimator")
        time.sleep(0.3)
        for _ in range(100):
            tool.put(key, estimate(estimator.header(), future))
            time.sleep(0.01)
        assert wait_until(lambda: health(tool, robot, "controller").details["future_estimates"] >= 50, 5.0)
        h = health(tool, robot, "controller")
        estimator.close()
    sub.close()
    assert [t for t in twists if np.any(t.twist)] == []
    assert rejected(h, "estimate").get("sender", 0) + rejected(h, "estimate").get("no_session", 0) >= 50
    assert h.details["executor.handler_errors"] == 0


def test_forged_joint_states_are_taken_by_nobody(bus: BusConfig, tool: zenoh.Session, robot: str) -> None:
    g = graph(robot)
    nodes = [build_node("estimator", g), build_node("referee", g)]
    key = data_key(robot, "bridge", "joint_state")
    with running(nodes, robot, bus, ["estimator", "referee"], tool=tool):
        for k in range(100):
            state = JointState(
                header=Header(stamp_ns=time.time_ns(), seq=k), q=np.full(7, 0.3), q_dot=np.zeros(7)
            )
            tool.put(key, encode(state))
            time.sleep(0.005)

        def refused(service: str) -> int:  # refused, or pushed out unread by a newer forgery
            h = health(tool, robot, service)
            return sum(rejected(h, "joint_state").values()) + h.details["executor.dropped.joint_state"]

        both = ("estimator", "referee")
        assert wait_until(lambda: all(refused(s) >= 100 for s in both), 5.0), {
            s: health(tool, robot, s).details for s in both
        }
        answers = {s: health(tool, robot, s) for s in ("estimator", "referee")}
    for service, h in answers.items():
        assert h.details["executor.handler_errors"] == 0, (service, h.errors)
    assert answers["estimator"].state.value == "starting"  # no joint state taken: not ready


def test_a_restarted_controller_moves_the_arm_only_after_a_resume(
    bus: BusConfig, tool: zenoh.Session, robot: str
) -> None:
    bridge = build_node("bridge", graph(robot, resume="on_request"))
    applied = Applied(tool, robot)
    services = ["bridge", "controller"]
    with running([bridge], robot, bus, services):
        with running([StandInController(CREEP)], robot, bus, services, tool=tool):
            assert wait_until(lambda: applied.moving() != [], 10.0), (
                "the first controller never moved the arm"
            )
        assert wait_until(
            lambda: health(tool, robot, "bridge").details.get("latch_reason") == "controller_lost", 5.0
        )
        with running([StandInController(CREEP)], robot, bus, services, tool=tool):
            assert wait_until(lambda: health(tool, robot, "bridge").details.get("bound") is not None, 10.0)
            t_back = time.monotonic()
            time.sleep(1.0)  # a second of RUNNING and forward twists from the new controller
            assert applied.moving(t_back) == [], "a restarted controller moved the arm by itself"
            assert health(tool, robot, "bridge").details["latched"] is True
            answer = request_resume(lambda service, name: request(tool, robot, service, name, 2.0))
            assert answer["resumes"] is True and answer["blocked_by"] is None, answer
            t_resume = time.monotonic()
            assert wait_until(lambda: applied.moving(t_resume) != [], 10.0), "no motion after the resume"
            h = health(tool, robot, "bridge")
    applied.close()
    assert h.details["latched"] is False and h.details["latches"] == 1


def test_the_supervisor_takes_the_first_valid_report_of_the_referee_only() -> None:
    watch = BusWatch()

    class Sessions:
        def sessions(self, service: str) -> dict[str, int]:
            return {"referee-zid": 7} if service == "referee" else {}

    watch.sessions = Sessions()  # type: ignore[assignment]
    key = "vbt/r/referee/report"
    rmse = {"r": 0.001, "beta": 0.01, "alpha": 0.01, "delta": 0.0001}

    def report(sender: str, metrics: dict[str, Any], seq: int) -> RawSample:
        header = Header(stamp_ns=time.time_ns(), seq=seq, sender=sender, epoch=7)
        payload = encode(TrialReport(header=header, end_reason="completed", metrics=metrics))
        return RawSample(key, payload, time.time_ns())

    watch.on_sample(report("intruder", {"completion": 1.0, "rmse": rmse}, 1))  # a stranger's
    assert watch.report is None
    watch.on_sample(report("referee-zid", {"completion": 0.5}, 2))  # no rmse: an error, no crash
    assert watch.report is None
    watch.on_sample(report("referee-zid", {"completion": 0.4, "rmse": rmse}, 3))
    watch.on_sample(report("referee-zid", {"completion": 1.0, "rmse": rmse}, 4))  # a second one
    assert watch.report is not None and watch.report.metrics["completion"] == 0.4
    text = "\n".join(watch.errors)
    assert "sender" in text and "invalid_report" in text and "a second report" in text


def test_the_supervisor_times_every_stop_without_a_referee_and_keeps_a_bounded_list() -> None:
    """A real robot's graph has no referee: each stop is timed from when the watch began, and a
    run that stops and resumes for hours keeps the first stops listed and counts them all."""
    watch = BusWatch()

    class Sessions:
        def sessions(self, service: str) -> dict[str, int]:
            return {"controller-zid": 3} if service == "controller" else {}

    watch.sessions = Sessions()  # type: ignore[assignment]
    n = MAX_SUMMARY_STOPS + 50
    for seq in range(2 * n):
        now = time.time_ns()
        stopped = seq % 2 == 0
        status = SafetyStatus(
            header=Header(stamp_ns=now, seq=seq, sender="controller-zid", epoch=3),
            mode=SafetyMode.STOPPED if stopped else SafetyMode.RUNNING,
            reason=StopReason.NO_CONTACT if stopped else None,
            since_ns=now,
        )
        watch.on_sample(RawSample("vbt/r/controller/safety", encode(status), now))
    assert watch.stop_count == n and len(watch.stops) == MAX_SUMMARY_STOPS
    times = [s["t"] for s in watch.stops]
    assert all(t is not None and t >= 0.0 for t in times) and times == sorted(times)
    assert {s["reason"] for s in watch.stops} == {StopReason.NO_CONTACT.value}
