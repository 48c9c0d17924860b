"""A compose run ends by itself: each process stops after the referee's report (services/run_end.py),
and each container's healthcheck reads a heartbeat file with the shell alone."""

from __future__ import annotations

import os
import subprocess
import threading
import time
from contextlib import ExitStack
from pathlib import Path

import pytest
import zenoh

from services import run_end
from services.run_end import ReportWatch, router_end, verdict_code, watch_for_end
from shared.bus import Publisher, RawSample, data_key
from shared.bus import logs as bus_logs
from shared.messages import Header, TrialReport, encode
from shared.pipeline.config import BusConfig
from shared.pipeline.heartbeat import Heartbeat
from tests.helpers import wait_until

ROOT = Path(__file__).resolve().parents[1]
HEALTHCHECK = ROOT / "deploy" / "healthcheck.sh"


def report(end_reason: str = "completed") -> TrialReport:
    return TrialReport(header=Header(stamp_ns=time.time_ns(), seq=1), end_reason=end_reason, metrics={"x": 1})


def test_the_verdict_is_zero_only_for_a_completed_contour() -> None:
    assert verdict_code("completed") == 0
    for other in ("contact lost", "time limit", "safety stop: no_contact"):
        assert verdict_code(other) == 1


def test_the_first_valid_report_stops_once_and_bad_bytes_do_not() -> None:
    stopped = threading.Event()
    calls = []
    watch = ReportWatch("sim", 0.0, lambda: (calls.append(1), stopped.set()))
    key = data_key("sim", "referee", "report")
    watch.on_sample(
        RawSample(data_key("sim", "controller", "report"), encode(report()), 0)
    )  # not the referee's
    watch.on_sample(RawSample(key, b"\x93not a report", 0))
    watch.on_sample(RawSample(key, encode(Header(stamp_ns=1, seq=1)), 0))  # another message
    assert watch.rejected == 2 and watch.exit_code() is None and not stopped.is_set()
    watch.on_sample(RawSample(key, encode(report("time limit")), 0))
    watch.on_sample(RawSample(key, encode(report("completed")), 0))  # a second one changes nothing
    assert stopped.wait(5.0)
    time.sleep(0.05)
    assert calls == [1] and watch.exit_code() == 1


def test_over_zenoh_the_report_stops_the_service_and_the_router(
    bus: BusConfig, tool: zenoh.Session, robot: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    stopped = threading.Event()
    monkeypatch.setattr(run_end, "signal_self", stopped.set)  # not SIGTERM to the test runner
    router_stop = threading.Event()
    with ExitStack() as stack:
        watch = watch_for_end(stack, bus, robot, "referee")
        close = router_end(tool, robot, router_stop)
        try:
            token = tool.liveliness().declare_token(f"vbt/{robot}/alive/bridge")
            publisher = Publisher(tool, data_key(robot, "referee", "report"), TrialReport)
            time.sleep(0.3)  # the subscribers reach the router
            publisher.put(report("completed"))
            assert stopped.wait(10.0), "the service did not stop after the report"
            assert watch.exit_code() == 0
            time.sleep(0.3)
            assert not router_stop.is_set(), "the router stopped while a service was alive"
            token.undeclare()
            assert router_stop.wait(10.0), "the router did not stop once the services left"
            publisher.close()
        finally:
            close()


def healthcheck(path: Path, *args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "VBT_HEARTBEAT_FILE": str(path)}
    return subprocess.run(
        ["sh", str(HEALTHCHECK), *args], env=env, capture_output=True, text=True, timeout=30
    )


def test_the_healthcheck_reads_the_heartbeat_age_and_state(tmp_path: Path) -> None:
    path = tmp_path / "heartbeat"
    assert healthcheck(path).returncode == 1  # none yet
    beat = Heartbeat(path, "bridge")
    beat.write("starting", time.monotonic())
    assert path.read_text() == "starting bridge\n"
    assert healthcheck(path).returncode == 1
    beat.write("ready", time.monotonic())
    assert healthcheck(path).returncode == 0
    beat.write("degraded", time.monotonic())
    assert healthcheck(path).returncode == 0
    old = time.time() - 30
    os.utime(path, (old, old))  # a loop that stopped rewriting it
    result = healthcheck(path, "5")
    assert result.returncode == 1 and "old" in result.stdout
    assert healthcheck(path, "60").returncode == 0
    beat.write("stopped", time.monotonic())
    assert healthcheck(path).returncode == 1
    assert not list(tmp_path.glob(".*.tmp")), "the temporary file is renamed into place"


def test_a_heartbeat_is_rewritten_once_a_period_and_not_without_a_file(tmp_path: Path) -> None:
    beat = Heartbeat(tmp_path / "hb", "x", period_s=1.0)
    beat.beat("ready", 10.0)
    beat.beat("ready", 10.5)
    beat.beat("ready", 11.0)
    assert beat.writes == 2
    none = Heartbeat(None, "x")
    none.beat("ready", 0.0)
    assert none.writes == 0 and not none.due(0.0)
    failing = Heartbeat(tmp_path / "missing-dir" / "hb", "x")
    failing.write("ready", 0.0)  # logged once, no exception: the service runs on
    assert failing.writes == 0


def test_a_service_writes_its_heartbeat_while_it_runs(
    tmp_path: Path, bus: BusConfig, robot: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    from shared.pipeline.node import Node
    from tests.helpers import running

    path = tmp_path / "hb"
    monkeypatch.setenv("VBT_HEARTBEAT_FILE", str(path))

    class Idle(Node):
        service = "bridge"

    with running([Idle(rate_hz=10.0)], robot, bus, ["bridge"]):
        assert wait_until(lambda: path.exists() and path.read_text().startswith("ready"), 20.0)
    assert path.read_text() == "stopped bridge\n"


def test_the_referees_verdict_survives_the_exit_watchdog(monkeypatch: pytest.MonkeyPatch) -> None:
    statuses = []
    monkeypatch.setattr(run_end, "signal_self", lambda: statuses.append(bus_logs._exit_status))
    monkeypatch.setattr(bus_logs, "_exit_status", 0)
    with ExitStack() as stack:
        monkeypatch.setattr(run_end, "open_session", lambda bus, role, **options: _NullSession())
        monkeypatch.setattr(run_end, "subscribe_robot", lambda *a, **k: _NullSubscriber())
        watch = watch_for_end(stack, BusConfig(), "sim", "referee")
        watch.delay_s = 0.0
        watch.on_sample(RawSample(data_key("sim", "referee", "report"), encode(report("time limit")), 0))
        assert wait_until(lambda: statuses == [1], 5.0)


class _NullSession:
    def __enter__(self) -> _NullSession:
        return self

    def __exit__(self, *exc: object) -> None:
        return None


class _NullSubscriber:
    def close(self) -> None:
        return None
