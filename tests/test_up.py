"""`vbt up` with real processes: the router and one process per service over Zenoh, supervised.

Each test runs its own pipeline on its own free TCP port under its own robot name (a graph JSON
in tmp_path, a short straight edge as the scenario), and leaves nothing running:

- a segmenter killed with SIGKILL mid-run stops the arm (zero twists until the new one measures),
  is restarted with a new pid, and the run still completes the contour (`vbt status` sees it
  gone, then back; the recording gives the numbers: `pytest -s` prints them);
- SIGTERM mid-run: exit 130 within seconds, summary.json with the metrics so far, every process it
  started gone and the port free again (`vbt resume` first answers "nothing to resume");
- SIGINT while the router or the services are still starting: the same;
- Ctrl-C while the supervisor waits for a router that never answers ends the wait at once;
- `vbt status` and `vbt resume` with no router say the pipeline is not up, quickly;
- a relative --scenario path works (the services read DIR/graph.json, not the command line);
- bad input to `vbt up` exits 2 and starts nothing.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader

from services.graph import GraphConfig, load_graph
from shared.access import SUPERVISOR_USER
from shared.bus import RawSample, open_session, subscribe_robot
from shared.messages import ContourMeasurement, RefereeStatus, SafetyStatus, TwistCommand, decode
from shared.safety import SafetyMode
from tests.helpers import free_port

REPO = Path(__file__).resolve().parents[1]
VBT = [sys.executable, "-m", "services.cli"]
# The tools run here (`vbt status` polls) yield the two cores to the pipeline they look at.
NICE = ["nice", "-n", "5"] if shutil.which("nice") else []
STARTED = re.compile(r"^\[supervisor\] started (\S+) \(pid (\d+)[;)]")  # a first start or a restart
ALL_UP = "[supervisor] every service is up"
# What a segmenter gone silent looks like; on two busy cores the estimator may stall first.
STOP_REASONS = {"stale_measurement", "no_contact", "no_estimate"}
STATUS_KEYS = {"alive", "hung", "pid", "restarts", "health"}


# --- set-up ----------------------------------------------------------------------------------------


def write_scenario(path: Path, length_m: float) -> Path:
    path.write_text(
        f'name = "{path.stem}"\n'
        'description = "a short straight edge: a run of seconds"\n'
        "vmax_mps = 0.01\n"
        "max_duration_s = 60.0\n"
        "trials = 1\n"
        "[object]\n"
        'kind = "straight"\n'
        f"length_m = {length_m}\n"
        "[start]\n"
        "arc_m = [0.01, 0.01]\n"
    )
    return path


@dataclass(frozen=True)
class Setup:
    graph: Path  # for --config
    scenario: Path
    out: Path
    port: int
    robot: str
    nodes: tuple[str, ...]

    @property
    def written(self) -> Path:
        """The graph `vbt up` writes, which the services (and the tools here) read."""
        return self.out / "graph.json"

    def up_args(self, *extra: str) -> list[str]:
        return ["--config", str(self.graph), "--scenario", str(self.scenario), "--out", str(self.out), *extra]


def make_setup(tmp_path: Path, length_m: float = 0.06, **referee: Any) -> Setup:
    scenario = write_scenario(tmp_path / "edge.toml", length_m)
    graph = load_graph(REPO / "config" / "sim.toml").with_changes(scenario=str(scenario))
    data = graph.model_dump(mode="json")
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    data["bus"]["connect"] = [endpoint]
    data["bus"]["router_listen"] = [endpoint]
    data["robot"] = robot = f"up-{uuid.uuid4().hex[:10]}"  # no other run's messages reach this one
    data["referee"].update(referee)
    # The supervisor is under test, not the frame rate: 10 frames a second leave a slower 2-core
    # machine (seen: stale-measurement stops from the start at 15) room for the seven processes.
    data["sensor"]["rate_hz"] = 10.0
    graph = GraphConfig.model_validate(data)
    path = tmp_path / "graph.json"
    path.write_text(graph.to_json())
    return Setup(path, scenario, tmp_path / "out", port, robot, tuple(graph.nodes))


def vbt(*args: str, cwd: Path = REPO, timeout_s: float = 120.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*NICE, *VBT, *args], cwd=cwd, capture_output=True, text=True, timeout=timeout_s)


class Up:
    """`vbt up` as a child of the test, its output read line by line on a thread."""

    def __init__(self, args: list[str], marker: Path, cwd: Path = REPO) -> None:
        self.marker = str(marker)  # in every child's command line: tells ours from a reused pid
        self.lines: list[str] = []
        self.eof = False
        self.cond = threading.Condition()
        self.process = subprocess.Popen(
            [*VBT, "up", *args],
            cwd=cwd,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            text=True,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )
        self.reader = threading.Thread(target=self._read, name="vbt-up-output", daemon=True)
        self.reader.start()

    def _read(self) -> None:
        assert self.process.stdout is not None
        for line in self.process.stdout:
            with self.cond:
                self.lines.append(line.rstrip("\n"))
                self.cond.notify_all()
        with self.cond:
            self.eof = True
            self.cond.notify_all()

    def tail(self, n: int = 60) -> str:
        with self.cond:
            return "\n".join(self.lines[-n:])

    def wait_for(self, *patterns: str, timeout_s: float, start: int = 0) -> tuple[int, str]:
        """The first line from ``start`` on holding one of ``patterns``: (its index, the pattern)."""
        deadline = time.monotonic() + timeout_s
        with self.cond:
            while True:
                for i in range(start, len(self.lines)):
                    for pattern in patterns:
                        if pattern in self.lines[i]:
                            return i, pattern
                start = max(start, len(self.lines))
                if self.eof:
                    raise AssertionError(f"vbt up ended before {patterns}:\n{self.tail()}")
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise AssertionError(f"no {patterns} within {timeout_s} s:\n{self.tail()}")
                self.cond.wait(remaining)

    def started(self) -> dict[str, list[int]]:
        """Every pid the supervisor said it started, by name, in order."""
        pids: dict[str, list[int]] = {}
        with self.cond:
            for line in self.lines:
                m = STARTED.match(line)
                if m:
                    pids.setdefault(m.group(1), []).append(int(m.group(2)))
        return pids

    def all_pids(self) -> set[int]:
        return {pid for pids in self.started().values() for pid in pids}

    def finish(self, timeout_s: float) -> int:
        code = self.process.wait(timeout=timeout_s)
        self.reader.join(timeout=5.0)
        return code

    def cleanup(self) -> None:
        """Whatever the test did: nothing of this run left running (only our own processes)."""
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
            try:
                self.process.wait(timeout=20.0)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(timeout=5.0)
        for pid in self.all_pids():
            if running_of_ours(pid, self.marker):
                with contextlib.suppress(ProcessLookupError, PermissionError):
                    os.killpg(pid, signal.SIGKILL)  # each child leads its own process group
        self.reader.join(timeout=5.0)


def running_of_ours(pid: int, marker: str) -> bool:
    """Whether ``pid`` is a live process of this run (its command line names this run's graph);
    a zombie is dead, and a pid reused by something else is not ours."""
    proc = Path(f"/proc/{pid}")
    if not Path("/proc/self").exists():  # no procfs: only whether the pid exists at all
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
        return True
    try:
        state = (proc / "stat").read_text().rpartition(")")[2].split()[0]
        cmdline = (proc / "cmdline").read_bytes()
    except (FileNotFoundError, ProcessLookupError, IndexError):
        return False
    return state != "Z" and marker.encode() in cmdline


def assert_nothing_left(up: Up, port: int) -> None:
    pids = up.all_pids()
    assert pids, "no process was started"
    left = sorted(pid for pid in pids if running_of_ours(pid, up.marker))
    assert not left, f"still running: {left}"
    with socket.socket() as s:  # nothing listens on the router's port any more
        s.settimeout(0.5)
        assert s.connect_ex(("127.0.0.1", port)) != 0, f"something still listens on {port}"
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(("127.0.0.1", port))  # raises while a listener holds it


def read_summary(setup: Setup) -> dict[str, Any]:
    return json.loads((setup.out / "summary.json").read_text())


def assert_summary_pids(summary: dict[str, Any], up: Up) -> None:
    """The summary's pids are the ones the supervisor announced."""
    started = up.started()
    assert set(started) <= set(summary["services"])
    for name, entry in summary["services"].items():
        pids = started.get(name, [])  # none: the signal came before its start
        assert entry["pids"] == pids, name
        assert entry["pid"] == (pids[-1] if pids else None), name


# --- vbt status while it runs ------------------------------------------------------------------------


def status_json(setup: Setup, up: Up, timeout_s: float = 60.0) -> dict[str, Any]:
    """`vbt status --json`, asked again until every service's health has answered (a service at
    a low priority on a loaded machine may miss one status's wait), at most ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while True:
        result = vbt("status", "--json", "--timeout", "3", "--config", str(setup.written))
        assert result.returncode == 0, f"{result.stderr}\n{up.tail()}"
        status = json.loads(result.stdout)
        services = status["services"]
        assert set(setup.nodes) <= set(services)
        for name, entry in services.items():
            assert set(entry) == STATUS_KEYS, (name, entry)
            assert isinstance(entry["alive"], bool)
            assert entry["pid"] is None or isinstance(entry["pid"], int)
            assert entry["restarts"] is None or isinstance(entry["restarts"], int)
            assert entry["health"] is None or entry["health"]["service"] == name
        if all(services[n]["health"] is not None for n in setup.nodes) or time.monotonic() > deadline:
            return status
        time.sleep(0.5)


class Watch:
    """The referee's progress and the controller's safety mode, as they come over the bus (a
    `vbt status` per look would be too slow on a busy machine, and would load it)."""

    def __init__(self) -> None:
        self.cond = threading.Condition()
        self.progress_m = 0.0
        self.mode: SafetyMode | None = None

    def on_sample(self, sample: RawSample) -> None:  # on a Zenoh thread
        stream = sample.key.rsplit("/", 1)[-1]
        with self.cond:
            if stream == "status":
                self.progress_m = decode(RefereeStatus, sample.payload).progress_m
            elif stream == "safety":
                self.mode = decode(SafetyStatus, sample.payload).mode
            self.cond.notify_all()

    def wait_for_motion(self, up: Up, progress_m: float, timeout_s: float) -> float:
        """Until the arm has covered ``progress_m`` and moves (the progress then)."""
        deadline = time.monotonic() + timeout_s
        with self.cond:
            while not (self.progress_m >= progress_m and self.mode is SafetyMode.RUNNING):
                assert up.process.poll() is None, f"vbt up ended early:\n{up.tail()}"
                assert time.monotonic() < deadline, f"no motion within {timeout_s} s:\n{up.tail()}"
                self.cond.wait(0.2)
            return self.progress_m


@contextlib.contextmanager
def watching(setup: Setup) -> Iterator[Watch]:
    watch = Watch()
    # The run's graph names the run's credentials; what it watches is the supervisor's to read.
    with open_session(load_graph(setup.written).bus, "tool", user=SUPERVISOR_USER) as session:
        subscribers = [
            subscribe_robot(session, setup.robot, watch.on_sample, pattern=pattern)
            for pattern in ("referee/status", "controller/safety")
        ]
        try:
            yield watch
        finally:
            for subscriber in subscribers:
                subscriber.close()


def assert_every_service_up(
    status: dict[str, Any], up: Up, nodes: tuple[str, ...], restarts: dict[str, int] | None = None
) -> None:
    started = up.started()
    assert status["supervised"] is True
    for name in nodes:
        entry = status["services"][name]
        assert entry["alive"], name
        assert entry["pid"] == started[name][-1], name
        assert entry["restarts"] == (restarts or {}).get(name, 0), name
        assert entry["health"] is not None, f"{name}'s health never answered"
        assert entry["health"]["state"] in ("ready", "degraded"), (name, entry["health"]["state"])


# --- the recording -----------------------------------------------------------------------------------


def recorded(paths: list[str], robot: str, key: str) -> list[tuple[int, int, bytes]]:
    """(log time, header stamp [ns], payload) of every message on ``service/stream`` in the
    recordings, in the order the logger received them."""
    topic = f"vbt/{robot}/{key}"
    out: list[tuple[int, int, bytes]] = []
    for path in paths:
        with open(path, "rb") as f:
            for _, _, message in make_reader(f).iter_messages(topics=[topic]):
                out.append((message.log_time, message.publish_time, message.data))
    return sorted(out, key=lambda item: item[0])


# --- the tests ---------------------------------------------------------------------------------------


def test_a_killed_segmenter_stops_the_arm_is_restarted_and_the_run_completes(tmp_path: Path) -> None:
    # The referee would end the run after 5 s stopped; a torch start on two busy cores can take
    # about that long, and the run is to show the restart, not the referee's patience.
    setup = make_setup(tmp_path, length_m=0.10, max_stop_s=30.0)
    up = Up(setup.up_args(), setup.written)
    try:
        up.wait_for(ALL_UP, timeout_s=60.0)
        with watching(setup) as watch:
            progress_m = watch.wait_for_motion(up, progress_m=0.015, timeout_s=40.0)
        killed = up.started()["segmenter"][-1]
        mark = len(up.lines)
        t_kill_ns = time.time_ns()
        os.kill(killed, signal.SIGKILL)

        # In the window before the new segmenter is ready, `--require segmenter` fails.
        deadline = time.monotonic() + 30.0
        missing = None
        while missing is None:
            result = vbt("status", "--require", "segmenter", "--config", str(setup.written))
            with up.cond:
                back = any("[segmenter] ready" in line for line in up.lines[mark:])
            if result.returncode == 1 and "not alive: segmenter" in result.stderr:
                missing = result
            assert missing is not None or not back, "status never saw the segmenter gone"
            assert time.monotonic() < deadline, f"status still sees the segmenter: {result.stdout}"
            time.sleep(0.3)
        up.wait_for(f"segmenter exited (signal {signal.SIGKILL.value})", timeout_s=10.0, start=mark)
        up.wait_for("[supervisor] started segmenter (pid", timeout_s=20.0, start=mark)
        up.wait_for("[segmenter] ready", timeout_s=60.0, start=mark)
        restart_s = (time.time_ns() - t_kill_ns) / 1e9
        status = status_json(setup, up)
        assert_every_service_up(status, up, setup.nodes, restarts={"segmenter": 1})
        assert status["services"]["segmenter"]["pid"] != killed
        code = up.finish(timeout_s=90.0)
    finally:
        up.cleanup()
    assert code == 0, up.tail()
    assert_nothing_left(up, setup.port)

    summary = read_summary(setup)
    assert summary["interrupted"] is None
    trial = summary["trials"][0]
    assert trial["end_reason"] == "completed", trial
    assert trial["completion"] == pytest.approx(1.0)
    assert_summary_pids(summary, up)
    services = summary["services"]
    assert services["segmenter"]["restarts"] >= 1
    assert services["segmenter"]["pids"][0] == killed and services["segmenter"]["pid"] != killed
    assert all(s["restarts"] == 0 for n, s in services.items() if n != "segmenter"), services

    # The recording: when the stop came, how long it lasted, and that the arm was still meanwhile.
    paths = summary["recording"]
    assert paths
    first_status = decode(RefereeStatus, recorded(paths, setup.robot, "referee/status")[0][2])
    run_start_ns = first_status.header.stamp_ns - round(first_status.t_s * 1e9)
    safety = [decode(SafetyStatus, p) for _, _, p in recorded(paths, setup.robot, "controller/safety")]
    # The stop the kill brought (or one under way when it came: a busy machine stalls the
    # segmenter too, and a dead segmenter leaves no way out of it).
    after = [s for s in safety if s.header.stamp_ns >= t_kill_ns]
    stop = next(s for s in after if s.mode is SafetyMode.STOPPED)
    assert stop.reason is not None and stop.reason.value in STOP_REASONS, stop
    assert stop.since_ns < t_kill_ns + 2_000_000_000, "no stop within 2 s of the kill"
    resumed = next(s for s in after if s.mode is SafetyMode.RUNNING and s.header.stamp_ns > stop.since_ns)
    t_stop = (stop.since_ns - run_start_ns) / 1e9
    assert any(
        s["reason"] == stop.reason.value and abs(s["t"] - t_stop) < 0.005 for s in summary["safety_stops"]
    ), (summary["safety_stops"], t_stop)
    twists = [decode(TwistCommand, p) for _, _, p in recorded(paths, setup.robot, "controller/twist")]
    held = [t for t in twists if stop.since_ns <= t.header.stamp_ns < resumed.header.stamp_ns]
    assert held and all(np.all(np.asarray(t.twist) == 0.0) for t in held)
    # It moved again only on a frame measured after the stop: the new segmenter's, where the kill
    # brought the stop; where a stop was under way at the kill, maybe one the old segmenter
    # measured between the stop and the kill.
    measured = recorded(paths, setup.robot, "segmenter/measurement")
    last = max(log for log, _, _ in measured if log < t_kill_ns)
    # The new segmenter's: its epoch (its start) is after the kill. (On a busy machine the old
    # one's last measurement, of a frame captured before the kill, can reach the logger after it.)
    first, first_capture = min(
        (log, stamp)
        for log, stamp, data in measured
        if decode(ContourMeasurement, data).header.epoch > t_kill_ns
    )
    assert first_capture > t_kill_ns
    if stop.since_ns >= t_kill_ns:
        assert resumed.header.stamp_ns > first_capture
    else:
        assert any(stop.since_ns < stamp < resumed.header.stamp_ns for _, stamp, _ in measured)
    print(
        f"\nkill at t {(t_kill_ns - run_start_ns) / 1e9:.2f} s ({progress_m * 1e3:.0f} mm); "
        f"stop ({stop.reason.value}) at t {t_stop:.2f} s, "
        f"lasting {(resumed.header.stamp_ns - stop.since_ns) / 1e9:.2f} s; segmenter ready again "
        f"{restart_s:.2f} s after the kill; no measurement for {(first - last) / 1e9:.2f} s; "
        f"stops {summary['safety_stops']}"
    )


def test_sigterm_mid_run_stops_everything_and_still_writes_the_summary(tmp_path: Path) -> None:
    setup = make_setup(tmp_path, length_m=0.15)  # far longer than the test waits: it ends by the signal
    up = Up(setup.up_args(), setup.written)
    try:
        up.wait_for(ALL_UP, timeout_s=60.0)
        assert_every_service_up(status_json(setup, up), up, setup.nodes)
        with watching(setup) as watch:
            watch.wait_for_motion(up, progress_m=0.005, timeout_s=40.0)
        for _ in range(10):
            resume = vbt("resume", "--config", str(setup.written))
            if resume.returncode == 0 and "nothing to resume" in resume.stdout:
                break
            # A stall can stop the arm for a moment on a busy machine: then it answers for the stop
            # ("resumed", or "not resumed" until a fresh frame in contact), or, on a slower machine,
            # misses the 2 s the command waits for an answer.
            assert "resumed" in resume.stdout or "no answer" in resume.stderr, (resume.stdout, resume.stderr)
            time.sleep(0.5)
        else:
            raise AssertionError(f"the controller never answered 'nothing to resume': {resume.stdout}")
        t_signal = time.monotonic()
        up.process.send_signal(signal.SIGTERM)
        code = up.finish(timeout_s=60.0)
        took_s = time.monotonic() - t_signal
    finally:
        up.cleanup()
    assert code == 130, up.tail()
    assert took_s < 45.0, f"{took_s:.1f} s to stop"  # it stops; how fast is load's (finish waits 60 s)
    assert "[supervisor] SIGTERM: stopping the services" in up.lines
    assert_nothing_left(up, setup.port)
    summary = read_summary(setup)
    assert summary["interrupted"] == "SIGTERM"
    trial = summary["trials"][0]
    assert trial["end_reason"] == "interrupted"
    assert 0.0 < trial["completion"] < 1.0
    assert set(trial["rmse"]) == {"r", "beta", "alpha", "delta"}
    assert_summary_pids(summary, up)
    assert set(up.started()) == {"router", *setup.nodes}
    print(f"\nSIGTERM to exit: {took_s:.2f} s")


@pytest.mark.parametrize("after", ["started router", "started logger"])
def test_sigint_while_starting_stops_everything(tmp_path: Path, after: str) -> None:
    # Right after the router's start the supervisor waits for it to listen; after the logger's,
    # the services are still loading (torch in the segmenter).
    setup = make_setup(tmp_path)
    up = Up(setup.up_args(), setup.written)
    try:
        up.wait_for(f"[supervisor] {after} (pid", timeout_s=30.0)
        t_signal = time.monotonic()
        up.process.send_signal(signal.SIGINT)
        code = up.finish(timeout_s=60.0)
        took_s = time.monotonic() - t_signal
    finally:
        up.cleanup()
    assert code == 130, up.tail()
    assert took_s < 45.0, f"{took_s:.1f} s to stop"  # it stops; how fast is load's (finish waits 60 s)
    assert "[supervisor] SIGINT: stopping the services" in up.lines
    assert not any("did not come up" in line for line in up.lines), up.tail()
    assert_nothing_left(up, setup.port)
    summary = read_summary(setup)
    assert summary["interrupted"] == "SIGINT"
    assert all(t["end_reason"] == "interrupted" for t in summary["trials"])
    assert_summary_pids(summary, up)


def test_ctrl_c_ends_the_wait_for_a_router_that_never_answers(tmp_path: Path) -> None:
    setup = make_setup(tmp_path)
    with socket.socket() as mute:  # listens, accepts, never speaks Zenoh: the supervisor waits on it
        mute.bind(("127.0.0.1", setup.port))
        mute.listen(8)
        up = Up(setup.up_args(), setup.written)
        try:
            up.wait_for("a router already listens", timeout_s=30.0)
            time.sleep(0.5)  # into the wait for the bus
            t_signal = time.monotonic()
            up.process.send_signal(signal.SIGINT)
            code = up.finish(timeout_s=60.0)
            took_s = time.monotonic() - t_signal
        finally:
            up.cleanup()
    assert code == 130, up.tail()
    assert took_s < 20.0, f"{took_s:.1f} s to stop (the connect timeout is 30 s)"
    assert read_summary(setup)["interrupted"] == "SIGINT"
    assert up.started() == {}  # neither a router (one seemed to listen) nor a service


def test_status_and_resume_without_a_router_say_it_is_not_up(tmp_path: Path) -> None:
    setup = make_setup(tmp_path)  # nothing listens on its port
    for command in ("status", "resume"):
        # It answers, not hangs (the generous timeout); how soon is load's (21 s seen at a load of 25).
        result = vbt(command, "--config", str(setup.graph), timeout_s=120.0)
        assert result.returncode == 1, (command, result.stdout, result.stderr)
        assert "the pipeline is not up" in result.stderr, result.stderr
        assert f"tcp/127.0.0.1:{setup.port}" in result.stderr


def test_a_relative_scenario_path_reaches_the_services(tmp_path: Path) -> None:
    # The services read DIR/graph.json, whose relative paths are relative to DIR: vbt up must
    # have made the command line's path absolute.
    setup = make_setup(tmp_path)
    args = ["--config", str(setup.graph), "--scenario", setup.scenario.name, "--out", str(setup.out)]
    up = Up([*args, "--only", "router,referee"], setup.written, cwd=tmp_path)
    try:
        _, seen = up.wait_for("[referee] ready", "[supervisor] referee exited", timeout_s=60.0)
        assert seen == "[referee] ready", up.tail()
        up.process.send_signal(signal.SIGTERM)
        code = up.finish(timeout_s=60.0)
    finally:
        up.cleanup()
    assert code == 130, up.tail()
    assert load_graph(setup.written).scenario().name == "edge"
    assert_nothing_left(up, setup.port)


def test_a_killed_supervisor_leaves_no_service_behind(tmp_path: Path) -> None:
    # SIGKILL gives the supervisor no chance to clean up: the services' parent-death signal
    # (vbt service --parent-pid) must stop them by themselves.
    setup = make_setup(tmp_path)
    up = Up(setup.up_args(), setup.written)
    try:
        up.wait_for("[supervisor] started logger (pid", timeout_s=30.0)
        up.wait_for("[logger] ready", timeout_s=60.0)
        up.process.kill()
        up.finish(timeout_s=10.0)
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline and any(running_of_ours(p, up.marker) for p in up.all_pids()):
            time.sleep(0.1)
        left = sorted(p for p in up.all_pids() if running_of_ours(p, up.marker))
        names = {pid: name for name, pids in up.started().items() for pid in pids}
    finally:
        up.cleanup()
    assert not left, f"still running after the supervisor was killed: {[names[p] for p in left]}"


def test_a_service_that_cannot_be_built_is_not_restarted(tmp_path: Path) -> None:
    setup = make_setup(tmp_path)
    data = json.loads(setup.graph.read_text())
    data["sensor"]["source"] = f"folder:{tmp_path / 'no-such-folder'}"
    setup.graph.write_text(json.dumps(data))
    up = Up([*setup.up_args(), "--only", "router,sensor"], setup.written)
    try:
        code = up.finish(timeout_s=60.0)
    finally:
        up.cleanup()
    assert code == 2, up.tail()
    assert any("sensor exited with code 2: its configuration is invalid" in line for line in up.lines), (
        up.tail()
    )
    assert len(up.started().get("sensor", [])) == 1  # started once, never again
    assert "no-such-folder" in up.tail(200)  # the service said why
    assert_nothing_left(up, setup.port)
    assert (setup.out / "summary.json").exists()


@pytest.mark.parametrize(
    ("args", "says"),
    [
        (["--only", "teleporter"], "teleporter not in this graph"),
        (["--vmax", "0"], "--vmax must be a positive speed"),
        (["--config", "{tmp}/missing.toml"], "no such graph file"),
    ],
)
def test_bad_input_exits_2_and_starts_nothing(tmp_path: Path, args: list[str], says: str) -> None:
    setup = make_setup(tmp_path)
    args = [a.replace("{tmp}", str(tmp_path)) for a in args]
    base = ["--config", str(setup.graph), "--out", str(setup.out)]
    result = vbt("up", *base, *args)
    assert result.returncode == 2, (result.stdout, result.stderr)
    assert result.stderr.startswith("vbt up: ") and says in result.stderr, result.stderr
    assert "started" not in result.stdout
    assert not setup.out.exists()
    with socket.socket() as s:
        s.settimeout(0.5)
        assert s.connect_ex(("127.0.0.1", setup.port)) != 0
