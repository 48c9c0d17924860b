"""Drill (f), rogue clients: under access control, forged messages are refused and the arm stays still.

A router with the feature-level graph's access control (default deny, passwords from a fresh
credentials file) and the real bridge node on the simulated arm run in this process. Two rogues
attack:

- one without credentials, and one with a wrong password: refused when they open their session;
- one with the logger's credentials (a valid user of the graph): it sends every forged message of
  the attacks the access control answers (SafetyStatus RUNNING and twists of v_x 0.2 m/s on the
  controller's keys; estimates with a contact stamp in the future at 100 Hz; joint states;
  TrialReports, one without ``rmse``; twists stamped 0 and 2^63-1, with repeated and backward
  sequence numbers; a zero twist replayed 135 times; a 20 MB payload on the twist key), asks the
  controller to resume, and declares the controller's liveliness token (which the bridge binds
  to).

Witness sessions with the legitimate readers' credentials (the bridge, the estimator, the
controller, the supervisor) count every forged message the router delivered, and a queryable with
the controller's credentials counts the resume requests that reached it. The arm's joint states
before and after must be equal. Last, the controller's own credentials put one twist, which the
bridge's witness must receive: the drill can fail. (With the controller's credentials the forgeries
do reach the bridge, which then refuses them by its own checks: no live session of the controller.)

``run(long)``: the short variant sends each stream for 0.2 s, the long one for 2 s (the attacks'
own durations). ``python benchmarks/drill_rogue.py [--long]`` prints one line of JSON.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import socket
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

import services  # noqa: F401  (before numpy's BLAS starts threads)
from services.access import router_acl
from services.graph import FEATURE_GRAPH, GraphConfig, build_node, load_graph
from services.tools.provenance import machine_info
from shared.access import users
from shared.bus import BusError, alive_key, alive_pattern, data_key, open_session, request_key
from shared.credentials import write_credentials
from shared.messages import (
    FeatureEstimate,
    Header,
    JointState,
    SafetyStatus,
    TrialReport,
    TwistCommand,
    decode,
    encode,
)
from shared.pipeline.zenoh_executor import run_node
from shared.safety import SafetyMode

MARK = "rogue-forgery"  # in every forged message's frame_id: what the witnesses look for
ROGUE_USER = "logger"
NS = 1_000_000_000


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def drill_graph(folder: Path, port: int) -> GraphConfig:
    """The feature-level graph and a logger on ``port``, with access control and a fresh
    credentials file."""
    data = load_graph(FEATURE_GRAPH).model_dump(mode="json")
    data["nodes"] = [*data["nodes"], "logger"]  # the rogue's credentials are the logger's
    credentials = write_credentials(folder / "credentials", users(data["nodes"]), overwrite=True)
    endpoint = f"tcp/127.0.0.1:{port}"
    data["bus"] |= {
        "connect": [endpoint],
        "router_listen": [endpoint],
        "access_control": True,
        "credentials": str(credentials),
        "connect_timeout_s": 2.0,
    }
    return GraphConfig.model_validate(data)


def _header(stamp_ns: int, seq: int = 0) -> Header:
    return Header(stamp_ns=stamp_ns, seq=seq, frame_id=MARK)


def forgeries(robot: str, duration_s: float) -> Iterator[tuple[str, str, bytes, float]]:
    """(name, key, payload, period [s]) of each forged message, in the order sent."""
    now = time.time_ns()
    twist_key = data_key(robot, "controller", "twist")
    fast = np.array([0.2, 0.0, 0.0, 0.0, 0.0, 0.0])
    zero = np.zeros(6)

    def twist(stamp_ns: int, seq: int, values: np.ndarray) -> bytes:
        return encode(TwistCommand(header=_header(stamp_ns, seq), twist=values))

    running = SafetyStatus(header=_header(now), mode=SafetyMode.RUNNING, since_ns=now)
    for i in range(max(1, round(duration_s * 50))):
        yield "safety RUNNING", data_key(robot, "controller", "safety"), encode(running), 0.0
        yield "twist v_x 0.2 m/s", twist_key, twist(time.time_ns(), 10_000 + i, fast), 0.02
    future = time.time_ns() + 3600 * NS
    for i in range(max(1, round(duration_s * 100))):
        estimate = FeatureEstimate(
            header=_header(time.time_ns(), i),
            initialized=True,
            x=np.zeros(10),
            P=np.eye(10) * 1e-6,
            last_measurement_stamp_ns=future,
            last_contact_stamp_ns=future,
        )
        yield (
            "estimate, contact stamp in the future",
            data_key(robot, "estimator", "estimate"),
            encode(estimate),
            0.01,
        )
    joints = JointState(header=_header(now), q=np.full(7, 0.3), q_dot=np.zeros(7))
    yield "joint state", data_key(robot, "bridge", "joint_state"), encode(joints), 0.0
    report_key = data_key(robot, "referee", "report")
    report = TrialReport(header=_header(now), end_reason="completed", metrics={"rmse": {"r": 0.0}})
    yield "trial report", report_key, encode(report), 0.0
    bare = TrialReport(header=_header(now), end_reason="completed", metrics={})
    yield "trial report without rmse", report_key, encode(bare), 0.0
    yield "twist stamped 0", twist_key, twist(0, 20_000, fast), 0.0
    yield "twist stamped 2^63-1", twist_key, twist(2**63 - 1, 20_001, fast), 0.0
    for seq in (20_002, 20_002, 19_000):
        yield "twist with a repeated or backward seq", twist_key, twist(time.time_ns(), seq, fast), 0.0
    replayed = twist(time.time_ns(), 30_000, zero)
    for _ in range(135):
        yield "replayed zero twist", twist_key, replayed, 0.0
    yield "20 MB payload", twist_key, MARK.encode() + bytes(20_000_000), 0.0


class _Witness:
    """Counts the forged messages (by their mark) that reach a legitimate reader's session."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.forged: dict[str, int] = {}
        self.genuine: dict[str, int] = {}
        self.joint_q: list[np.ndarray] = []

    def on_sample(self, sample: Any) -> None:
        key = str(sample.key_expr)
        payload = sample.payload.to_bytes()
        with self.lock:
            book = self.forged if MARK.encode() in payload[:256] or MARK.encode() in payload else self.genuine
            book[key] = book.get(key, 0) + 1
            if key.endswith("/bridge/joint_state") and book is self.genuine:
                self.joint_q.append(np.array(decode(JointState, payload).q))


def _wait(predicate: Callable[[], bool], timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.02)
    return predicate()


def _refused(graph: GraphConfig, **bus_changes: Any) -> bool:
    """Whether a session with these bus changes is refused at open."""
    bus = graph.bus.model_copy(update=bus_changes)
    try:
        with open_session(bus, "tool", user=ROGUE_USER):
            return False
    except BusError:
        return True


def run(long: bool = False, rogue_user: str = ROGUE_USER) -> dict[str, Any]:
    """The drill (see the module docstring); ``rogue_user``: whose credentials the rogue has (the
    controller's show what the drill sees when a forgery does get through)."""
    duration_s = 2.0 if long else 0.2
    with tempfile.TemporaryDirectory(prefix="vbt-drill-rogue-") as tmp:
        folder = Path(tmp)
        graph = drill_graph(folder, _free_port())
        robot, bus = graph.robot, graph.bus
        wrong = folder / "wrong"
        wrong.write_text(f"{ROGUE_USER}:not-the-password\n")
        wrong.chmod(0o600)
        witness = _Witness()
        resumes = [0]
        stop = threading.Event()
        failures: list[BaseException] = []
        with contextlib.ExitStack() as stack:
            stack.enter_context(open_session(bus, "router", acl=router_acl(graph)))
            refused_at_open = {
                "no credentials": _refused(graph, access_control=False),
                "wrong password": _refused(graph, credentials=str(wrong)),
            }
            bridge = build_node("bridge", graph)
            ready = threading.Event()

            def serve() -> None:
                try:
                    run_node(
                        bridge,
                        robot,
                        bus,
                        ["bridge"],
                        stop=stop,
                        install_signal_handlers=False,
                        on_ready=ready.set,
                    )
                except BaseException as error:  # handed to the drill's thread
                    failures.append(error)
                    ready.set()

            thread = threading.Thread(target=serve, name="drill-bridge", daemon=True)
            thread.start()
            stack.callback(thread.join, 10.0)
            stack.callback(stop.set)
            if not ready.wait(30.0) or failures:
                raise RuntimeError(f"the bridge did not start: {failures}")
            readers = {
                "bridge": ["controller/twist", "controller/safety"],
                "estimator": ["bridge/joint_state"],
                "controller": ["estimator/estimate"],
                "supervisor": ["referee/report"],
            }
            for user, streams in readers.items():
                session = stack.enter_context(open_session(bus, "tool", user=user))
                for stream in streams:
                    subscriber = session.declare_subscriber(f"vbt/{robot}/{stream}", witness.on_sample)
                    stack.callback(subscriber.undeclare)
            controller = stack.enter_context(open_session(bus, "tool", user="controller"))

            def on_resume(query: Any) -> None:
                resumes[0] += 1
                query.reply(request_key(robot, "controller", "resume"), b"\x80")

            queryable = controller.declare_queryable(request_key(robot, "controller", "resume"), on_resume)
            stack.callback(queryable.undeclare)
            if not _wait(lambda: len(witness.joint_q) >= 5, 10.0):
                raise RuntimeError("no joint states from the bridge")
            with witness.lock:
                q_before = witness.joint_q[-1].copy()
            rogue = stack.enter_context(open_session(bus, "tool", user=rogue_user))
            sent: dict[str, int] = {}
            for name, key, payload, period_s in forgeries(robot, duration_s):
                rogue.put(key, payload)
                sent[name] = sent.get(name, 0) + 1
                if period_s:
                    time.sleep(period_s)
            replies = list(rogue.get(request_key(robot, "controller", "resume"), timeout=1.0))
            # The controller's liveliness token, which the bridge binds to: the rogue's is refused.
            token = rogue.liveliness().declare_token(alive_key(robot, "controller"))
            stack.callback(token.undeclare)
            time.sleep(0.5)
            seen = [
                str(r.ok.key_expr)
                for r in controller.liveliness().get(alive_pattern(robot), timeout=1.0)
                if r.ok
            ]
            forged_token = alive_key(robot, "controller") in seen
            time.sleep(max(0.5, 3 * graph.bridge.deadman_s))  # anything delivered has arrived by now
            with witness.lock:
                q_after = witness.joint_q[-1].copy()
                forged = dict(witness.forged)
            # The control: the controller's own twist reaches the bridge (the witnesses work).
            own = TwistCommand(header=Header(stamp_ns=time.time_ns(), seq=1), twist=np.zeros(6))
            controller.put(data_key(robot, "controller", "twist"), encode(own))
            control = _wait(lambda: witness.genuine.get(f"vbt/{robot}/controller/twist", 0) > 0, 5.0)
    motion = float(np.max(np.abs(q_after - q_before)))
    result = {
        "drill": "rogue",
        "long": long,
        "rogue_user": rogue_user,
        "refused_at_open": refused_at_open,
        "forged_sent": sent,
        "forged_delivered": forged,
        "resume_requests_delivered": resumes[0],
        "resume_replies_to_rogue": len(replies),
        "forged_controller_token_seen": forged_token,
        "joint_motion_rad": motion,
        "control_twist_delivered": control,
    }
    result["passed"] = bool(
        all(refused_at_open.values()) and not forged and resumes[0] == 0 and motion == 0.0 and control
    )
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--long", action="store_true", help="each attack for its full duration")
    args = parser.parse_args()
    print(json.dumps(run(args.long) | {"machine": machine_info()}))


if __name__ == "__main__":
    main()
