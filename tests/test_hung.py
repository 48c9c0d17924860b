"""A hung service under `vbt up`: SIGSTOP one, and `vbt status` says "hung" (its liveliness token
is up, its health silent), then the supervisor, its health silent past ``--hung-after``, kills and
restarts it, counting the hang in the summary. Feature level (no torch): six processes."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

from services.graph import FEATURE_GRAPH, GraphConfig, load_graph
from services.supervisor import STARTUP_HUNG_S, Child, main_thread_sched, process_stopped
from services.tools.status import collect_status
from tests.helpers import free_port, wait_until
from tests.test_up import ALL_UP, Setup, Up, assert_nothing_left, read_summary, write_scenario

HUNG_AFTER_S = 4.0


def feature_setup(tmp_path: Path, length_m: float) -> Setup:
    scenario = write_scenario(tmp_path / "edge.toml", length_m)
    data = load_graph(FEATURE_GRAPH).with_changes(scenario=str(scenario)).model_dump(mode="json")
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    data["bus"]["connect"] = [endpoint]
    data["bus"]["router_listen"] = [endpoint]
    data["robot"] = robot = f"hung-{uuid.uuid4().hex[:10]}"
    data["referee"]["max_stop_s"] = 60.0  # the test ends the run itself
    graph = GraphConfig.model_validate(data)
    path = tmp_path / "graph.json"
    path.write_text(graph.to_json())
    return Setup(path, scenario, tmp_path / "out", port, robot, tuple(graph.nodes))


def test_a_stopped_service_is_said_hung_and_restarted(tmp_path: Path) -> None:
    setup = feature_setup(tmp_path, length_m=0.5)
    up = Up(setup.up_args("--hung-after", str(HUNG_AFTER_S)), setup.written)
    try:
        up.wait_for(ALL_UP, timeout_s=90.0)
        graph = load_graph(setup.written)
        stopped = up.started()["controller"][-1]
        mark = len(up.lines)
        os.kill(stopped, signal.SIGSTOP)
        t_stop = time.monotonic()
        seen_hung = False
        while not seen_hung and time.monotonic() - t_stop < 30.0:
            entry = collect_status(graph, 0.5)["services"]["controller"]
            seen_hung = entry["hung"] is True and entry["health"] is None
            with up.cond:
                killed = any("controller exited" in line for line in up.lines[mark:])
            if killed and not seen_hung:
                break
        assert seen_hung, f"status never said hung:\n{up.tail()}"
        i, _ = up.wait_for("[supervisor] controller (pid", timeout_s=30.0, start=mark)
        assert "is hung" in up.lines[i] and str(stopped) in up.lines[i]
        hung_after = time.monotonic() - t_stop
        assert hung_after >= HUNG_AFTER_S - 1.0, hung_after  # not before its health was silent that long
        up.wait_for(f"controller exited (signal {signal.SIGKILL.value})", timeout_s=10.0, start=mark)
        up.wait_for("[supervisor] started controller (pid", timeout_s=30.0, start=mark)
        up.wait_for("[controller] ready", timeout_s=60.0, start=mark)
        entry = collect_status(graph, 1.0)["services"]["controller"]
        assert entry["alive"] and not entry["hung"] and entry["pid"] != stopped and entry["restarts"] == 1
        up.process.send_signal(signal.SIGTERM)
        up.finish(timeout_s=60.0)
    finally:
        up.cleanup()
    assert_nothing_left(up, setup.port)
    services = read_summary(setup)["services"]
    assert services["controller"]["hangs"] == 1 and services["controller"]["restarts"] == 1
    assert all(s["hangs"] == 0 for n, s in services.items() if n != "controller"), services


def test_a_service_stopped_before_its_first_answer_is_hung_after_hung_after_not_startup() -> None:
    """A restarted service stopped (SIGSTOP) before its health first answers: hung once seen
    stopped for ``hung_after_s``, not only after ``STARTUP_HUNG_S`` (a slow start it cannot be);
    one that is merely slow to answer still has ``STARTUP_HUNG_S``, and SIGCONT starts the count
    again."""
    child = Child("controller", [sys.executable, "-c", "import time; time.sleep(120)"], dict(os.environ))
    child.start()
    try:
        assert child.pid is not None
        t0 = time.monotonic()
        assert not child.is_hung(t0 + HUNG_AFTER_S + 1.0, HUNG_AFTER_S)  # silent, running: a slow start
        os.kill(child.pid, signal.SIGSTOP)
        assert wait_until(lambda: process_stopped(child.pid), 5.0)
        assert not child.is_hung(t0, HUNG_AFTER_S)  # first seen stopped now
        assert not child.is_hung(t0 + HUNG_AFTER_S - 0.5, HUNG_AFTER_S)
        assert child.is_hung(t0 + HUNG_AFTER_S + 0.5, HUNG_AFTER_S)
        os.kill(child.pid, signal.SIGCONT)
        assert wait_until(lambda: not process_stopped(child.pid), 5.0)
        assert not child.is_hung(t0 + HUNG_AFTER_S + 1.0, HUNG_AFTER_S)  # running again: not stopped
        assert child.stopped_since is None
        assert child.is_hung(t0 + STARTUP_HUNG_S + 1.0, HUNG_AFTER_S)  # yet silent past the start limit
    finally:
        child.stop(wait_s=2.0)


def test_a_process_gone_or_running_is_not_stopped() -> None:
    assert not process_stopped(os.getpid())
    assert not process_stopped(2**22 + 12345)  # above Linux's largest pid: no such process


SPIN = "while True: pass"


def test_a_service_silent_for_want_of_a_cpu_is_slow_not_hung() -> None:
    """A service at the lowest priority on a CPU that two busy processes hold answers late or not
    at all: its main thread waits in the run queue, which a hung one (blocked, deadlocked) does
    not. It is not killed for it; one asleep is."""
    cpu = min(os.sched_getaffinity(0))
    hogs = [subprocess.Popen([sys.executable, "-c", SPIN]) for _ in range(2)]
    starved = Child("logger", [sys.executable, "-c", f"import os\nos.nice(19)\n{SPIN}"], dict(os.environ))
    asleep = Child("controller", [sys.executable, "-c", "import time; time.sleep(120)"], dict(os.environ))
    try:
        starved.start()
        asleep.start()
        for pid in [h.pid for h in hogs] + [starved.pid]:
            os.sched_setaffinity(pid, {cpu})
        assert starved.pid is not None and main_thread_sched(starved.pid) is not None
        assert main_thread_sched(2**22 + 12345) is None  # no such process
        t0 = time.monotonic()
        starved.answered(t0)
        asleep.answered(t0)
        time.sleep(2.0)
        now = time.monotonic()
        assert starved.is_starved(now), (main_thread_sched(starved.pid), starved.sched_at_answer)
        assert not starved.is_hung(now, 1.0) and starved.starved_episodes == 1
        assert not starved.is_hung(now + 0.1, 1.0) and starved.starved_episodes == 1  # one episode
        assert not asleep.is_starved(now) and asleep.is_hung(now, 1.0)
        starved.answered(now)  # it answered: the episode is over
        assert starved.starved_since is None
    finally:
        for hog in hogs:
            hog.kill()
            hog.wait()
        starved.stop(wait_s=2.0)
        asleep.stop(wait_s=2.0)
