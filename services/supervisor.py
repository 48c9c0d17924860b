"""`vbt up`: the pipeline as one process per service, supervised.

It writes the resolved graph to ``DIR/graph.json``, starts the router and every service of the
graph (or those named with ``--only``) as ``vbt service NAME --config DIR/graph.json`` children,
each in its own process group, prefixes each one's log lines with its name, and restarts one that
dies (after 0.5 s, doubling up to 8 s; a service that stayed up 30 s starts again from 0.5 s),
counting the restarts. It watches the bus as a client of the router: the referee's progress and
report (in simulation the run ends by itself when the contour is done), the controller's safety
states and twists (the stops, the capture-to-twist latency), every service's health (rates).

On Ctrl-C or SIGTERM it stops the services in reverse graph order (the logger, which closes the
recording, after the others; the router last), waiting a few seconds for each before killing its
process group, and still writes ``DIR/summary.json``: the referee's trial metrics (those of
`vbt run`), plus ``services`` (each one's pid, restarts and measured rate), the capture-to-twist
latency and the safety stops. The logger's recording is ``DIR/*.mcap``; the run ends with its report
(`vbt report`'s figures, summary and page) in ``DIR/report/``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np

from services.access import register_live_run, unregister_live_run, with_run_credentials
from services.commands import add_command
from services.graph import DEFAULT_GRAPH, SERVICES, GraphConfig, load_graph
from services.safety_limits import waived as unsafe_waived
from services.sensor import command_line_source
from services.tools.report import write_run_report
from shared.access import SUPERVISOR_USER
from shared.bus import (
    EXIT_DEADLINE_S,
    BusError,
    OpenCancelledError,
    RawSample,
    SessionWatcher,
    health_key,
    open_session,
    parse_data_key,
    query_all_health,
    request,
    subscribe_robot,
)
from shared.messages import (
    Header,
    Health,
    Message,
    MessageError,
    RefereeStatus,
    SafetyStatus,
    ServiceState,
    TrialReport,
    TwistCommand,
    decode,
    encode,
)
from shared.pipeline.config import with_port
from shared.pipeline.trust import input_problem
from shared.safety import SafetyMode

BACKOFF_START_S = 0.5
BACKOFF_MAX_S = 8.0
HEALTHY_AFTER_S = 30.0  # a child up this long has its back-off reset
# SIGTERM, then this long, then SIGKILL: past a service's own exit watchdog (a session whose
# closing hangs ends the process itself after EXIT_DEADLINE_S, and says so in its log).
STOP_WAIT_S = EXIT_DEADLINE_S + 1.0
HUNG_AFTER_S = 3.0  # a running service whose health has not answered this long is hung: restarted
STARTUP_HUNG_S = 60.0  # one that never answered since its start (imports, a network to load)
# A silent service whose main thread waited for a CPU this share of the silence or more is starved
# by a loaded machine, not hung: killing it would cost the machine a restart and the run its data.
STARVED_SHARE = 0.25
HEALTH_POLL_S = 1.0  # how often every service's health is asked
ROUTER = "router"
FOXGLOVE_PORT = 8765  # the Foxglove app's usual port
CONFIG_ERROR = 2  # the exit code of a service whose graph section cannot be built
SUPERVISOR = "supervisor"  # its health queryable (restarts, pids) for `vbt status`
# Each service's main stream: its rate is the service's rate in the summary.
MAIN_STREAM = {
    "bridge": "joint_state",
    "sensor": "frame",
    "segmenter": "measurement",
    "features": "measurement",
    "estimator": "estimate",
    "controller": "twist",
    "referee": "status",
}


def _log(text: str) -> None:
    print(f"[supervisor] {text}", flush=True)


# --- children --------------------------------------------------------------------------------------


@dataclass
class Child:
    """One supervised process: a service (or the router), restarted when it dies."""

    name: str
    argv: list[str]
    env: dict[str, str]
    process: subprocess.Popen[bytes] | None = None
    restarts: int = 0
    pids: list[int] = field(default_factory=list)
    started_at: float = 0.0
    restart_at: float | None = None
    backoff_s: float = BACKOFF_START_S
    exits: list[int] = field(default_factory=list)
    failed: bool = False  # it cannot run as configured: not restarted
    last_answer: float | None = None  # when its health last answered (monotonic), since its start
    hangs: int = 0  # times it was found hung and killed (each then restarted)
    hung: bool = False  # found hung, killed, not yet restarted
    stopped_since: float | None = None  # when it was first seen stopped by a signal (monotonic)
    # Its main thread's (CPU time, time waiting for a CPU) [ns] at the last answer (since its start).
    sched_at_answer: tuple[int, int] = (0, 0)
    starved_since: float | None = None  # silent but waiting for a CPU, since (monotonic)
    starved_episodes: int = 0
    starved_logged: int = 0  # of the episodes, those said in the log
    _reader: threading.Thread | None = None

    def start(self) -> None:
        self.process = subprocess.Popen(
            self.argv,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            env=self.env,
            start_new_session=True,  # its own process group: a signal to us is not one to it
        )
        self.pids.append(self.process.pid)
        self.started_at = time.monotonic()
        self.restart_at = None
        self.last_answer, self.hung, self.stopped_since = None, False, None
        self.sched_at_answer, self.starved_since = (0, 0), None
        assert self.process.stdout is not None
        self._reader = threading.Thread(
            target=_prefix_lines, args=(self.name, self.process.stdout), name=f"log-{self.name}", daemon=True
        )
        self._reader.start()

    @property
    def pid(self) -> int | None:
        return None if self.process is None else self.process.pid

    def alive(self) -> bool:
        return self.process is not None and self.process.poll() is None

    def check(self, now: float, stopping: bool) -> None:
        """Notice an exit and schedule (or perform) the restart."""
        p = self.process
        if p is None:
            if self.restart_at is not None and now >= self.restart_at and not stopping:
                self.restarts += 1
                self.start()
                # The same words as a first start, so that every pid it ever started is in the log.
                _log(f"started {self.name} (pid {self.pid}; restart {self.restarts})")
            return
        code = p.poll()
        if code is None:
            if now - self.started_at > HEALTHY_AFTER_S:
                self.backoff_s = BACKOFF_START_S
            return
        self.exits.append(code)
        self.process = None
        if stopping:
            return
        if code == CONFIG_ERROR:
            # `vbt service` exits 2 for a graph it cannot build: starting it again cannot help.
            _log(f"{self.name} exited with code {code}: its configuration is invalid (see its log)")
            self.failed = True
            return
        how = f"signal {-code}" if code < 0 else f"code {code}"
        _log(f"{self.name} exited ({how}); restarting in {self.backoff_s:.1f} s")
        self.restart_at = now + self.backoff_s
        self.backoff_s = min(2.0 * self.backoff_s, BACKOFF_MAX_S)

    def unanswered_s(self, now: float) -> float:
        """How long its health has been silent: since the last answer, else since its start."""
        return now - (self.started_at if self.last_answer is None else self.last_answer)

    def answered(self, now: float) -> None:
        """Its health answered at ``now``."""
        self.last_answer = now
        self.starved_since = None
        sched = None if self.process is None else main_thread_sched(self.process.pid)
        if sched is not None:
            self.sched_at_answer = sched

    def is_starved(self, now: float) -> bool:
        """Silent because the machine gives it no CPU: its main thread waited in the run queue for
        ``STARVED_SHARE`` of the silence or more (Linux's ``/proc/PID/schedstat``). Deadlocked or
        blocked, it waits for no CPU; in a loop on a machine with CPUs to spare, hardly."""
        sched = None if self.process is None else main_thread_sched(self.process.pid)
        silent_ns = self.unanswered_s(now) * 1e9
        if sched is None or silent_ns <= 0.0:
            return False
        return sched[1] - self.sched_at_answer[1] >= STARVED_SHARE * silent_ns

    def is_hung(self, now: float, hung_after_s: float) -> bool:
        """Running, yet its health silent for ``hung_after_s`` (``STARTUP_HUNG_S`` before a first
        answer): stopped (SIGSTOP), deadlocked, or stuck in a handler; not when it is starved of
        CPU (:meth:`is_starved`: a loaded machine's lowest priorities). One seen stopped by a signal
        for ``hung_after_s`` is hung even before its first answer: that cannot be a slow start."""
        if not self.alive() or self.hung:
            return False
        stopped = self.process is not None and process_stopped(self.process.pid)
        if not stopped:
            self.stopped_since = None
        elif self.stopped_since is None:
            self.stopped_since = now
        if self.stopped_since is not None and now - self.stopped_since > hung_after_s:
            return True
        limit = hung_after_s if self.last_answer is not None else max(hung_after_s, STARTUP_HUNG_S)
        if self.unanswered_s(now) <= limit:
            return False
        if not stopped and self.is_starved(now):
            if self.starved_since is None:
                self.starved_since = now
                self.starved_episodes += 1
            return False
        return True

    def kill_hung(self) -> None:
        """SIGKILL its group (a stopped process takes no SIGTERM); :meth:`check` then sees the exit
        and restarts it as it would any that died."""
        p = self.process
        if p is None:
            return
        self.hangs += 1
        self.hung = True
        _signal_group(p.pid, signal.SIGKILL)

    def stop(self, wait_s: float = STOP_WAIT_S) -> None:
        """SIGTERM, wait, then SIGKILL the whole process group."""
        self.restart_at = None
        p = self.process
        if p is None:
            return
        if p.poll() is None:
            _signal_group(p.pid, signal.SIGTERM)
            try:
                p.wait(timeout=wait_s)
            except subprocess.TimeoutExpired:
                _log(f"{self.name} did not stop in {wait_s:.0f} s: killing it")
        _signal_group(p.pid, signal.SIGKILL)  # anything its group left behind
        try:
            p.wait(timeout=wait_s)
        except subprocess.TimeoutExpired:
            _log(f"{self.name} (pid {p.pid}) survived SIGKILL")
        if self._reader is not None:
            self._reader.join(timeout=1.0)
        self.exits.append(p.returncode)
        self.process = None


def process_stopped(pid: int) -> bool:
    """Whether the process is stopped by a signal (SIGSTOP, SIGTSTP) or a tracer, as Linux's
    ``/proc/PID/stat`` says; False where there is no such file (another OS, a process gone)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    # "pid (comm) state ...": comm may hold spaces and parentheses, the state follows the last ")".
    return stat[stat.rfind(")") + 2 : stat.rfind(")") + 3] in ("T", "t")


def main_thread_sched(pid: int) -> tuple[int, int] | None:
    """(CPU time, time waiting for a CPU) [ns] of the process's main thread, as Linux's
    ``/proc/PID/schedstat`` says; None where there is none (another OS, a process gone)."""
    try:
        fields = Path(f"/proc/{pid}/schedstat").read_text().split()
        return int(fields[0]), int(fields[1])
    except (OSError, ValueError, IndexError):
        return None


def _signal_group(pid: int, sig: signal.Signals) -> None:
    try:
        os.killpg(pid, sig)
    except (ProcessLookupError, PermissionError):
        pass


def _prefix_lines(name: str, stream: IO[bytes]) -> None:
    prefix = f"[{name}] "
    for raw in iter(stream.readline, b""):
        line = raw.decode("utf-8", errors="replace").rstrip("\n")
        sys.stdout.write(prefix + line + "\n")
        sys.stdout.flush()
    stream.close()


def service_argv(name: str, config: Path) -> list[str]:
    # --parent-pid: a supervisor killed outright (SIGKILL) leaves no service behind.
    command = ["router"] if name == ROUTER else ["service", name]
    return [
        sys.executable,
        "-m",
        "services.cli",
        *command,
        "--config",
        str(config),
        "--parent-pid",
        str(os.getpid()),
    ]


def _endpoint_accepts(endpoint: str, timeout_s: float = 0.2) -> bool:
    """Whether something listens on a tcp/HOST:PORT endpoint."""
    if not endpoint.startswith("tcp/"):
        return False
    host, _, port = endpoint[4:].rpartition(":")
    host = host.strip("[]") or "127.0.0.1"
    if host in ("0.0.0.0", "::"):
        host = "127.0.0.1"
    try:
        with socket.create_connection((host, int(port)), timeout=timeout_s):
            return True
    except (OSError, ValueError):
        return False


# --- watching the bus ---------------------------------------------------------------------------------


class BusWatch:
    """What the supervisor sees on the bus (filled from Zenoh's threads, read under ``lock``)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.report: TrialReport | None = None
        self.status: RefereeStatus | None = None
        self.run_start_ns: int | None = None
        # Without a referee (a real robot's graph) times count from when the watch began.
        self.watch_start_ns = time.time_ns()
        self.latencies_ms: list[float] = []
        self.stops: list[dict[str, Any]] = []  # the first MAX_SUMMARY_STOPS; all are counted
        self.stop_count = 0
        self.safety: SafetyStatus | None = None
        self._newest_measurement_ns: int | None = None
        self.rejected = 0
        # Whom to trust: the sessions of the services (set once the supervisor's session is open;
        # until then nothing is taken). Rejections and invalid reports go in the summary.
        self.sessions: SessionWatcher | None = None
        self.errors: list[str] = []

    def on_sample(self, sample: RawSample) -> None:
        parsed = parse_data_key(sample.key)
        if parsed is None:
            return
        _, service, stream = parsed
        model = WATCHED.get((service, stream))
        if model is None:
            return
        try:
            message = decode(model, sample.payload)
        except MessageError as error:
            with self.lock:
                self.rejected += 1
                self._error(f"{service}/{stream}: {error}")
            return
        live = {} if self.sessions is None else self.sessions.sessions(service)
        why = input_problem(service, live, message.header, time.time_ns())
        if why is None and isinstance(message, TrialReport):
            why = report_problem(message)
        if why is not None:
            with self.lock:
                self.rejected += 1
                self._error(f"{service}/{stream} rejected ({why[0]}): {why[1]}")
            return
        with self.lock:
            if isinstance(message, TwistCommand):
                stamp = message.measurement_stamp_ns
                newest = self._newest_measurement_ns
                if stamp is not None and (newest is None or stamp > newest):
                    self._newest_measurement_ns = stamp  # the first twist built on this frame
                    self.latencies_ms.append((message.header.stamp_ns - stamp) / 1e6)
            elif isinstance(message, SafetyStatus):
                previous = self.safety
                self.safety = message
                if message.mode is SafetyMode.STOPPED and (
                    previous is None or previous.mode is not SafetyMode.STOPPED
                ):
                    self.stop_count += 1
                    if len(self.stops) < MAX_SUMMARY_STOPS:
                        self.stops.append({"t": self._t(message.since_ns), "reason": message.reason.value})
            elif isinstance(message, RefereeStatus):
                if self.run_start_ns is None:
                    self.run_start_ns = message.header.stamp_ns - round(message.t_s * 1e9)
                self.status = message
            elif isinstance(message, TrialReport):
                if self.report is None:  # the first valid one: a later one never overwrites it
                    self.report = message
                else:
                    self._error("referee/report: a second report, ignored")

    def _error(self, text: str) -> None:
        """Kept for the summary (under the lock); the first few only."""
        if len(self.errors) < MAX_SUMMARY_ERRORS:
            self.errors.append(text[:300])

    def _t(self, stamp_ns: int) -> float:
        start = self.watch_start_ns if self.run_start_ns is None else self.run_start_ns
        return round((stamp_ns - start) / 1e9, 3)


MAX_SUMMARY_ERRORS = 32
MAX_SUMMARY_STOPS = 256
REPORT_RMSE = ("r", "beta", "alpha", "delta")


def report_problem(report: TrialReport) -> tuple[str, str] | None:
    """What makes a referee's report unusable for the summary, or None: its completion and RMSE."""
    metrics = report.metrics
    completion = metrics.get("completion")
    if not isinstance(completion, int | float) or not 0.0 <= completion <= 1.0:
        return "invalid_report", f"completion {completion!r} is not a share in [0, 1]"
    rmse = metrics.get("rmse")
    if not isinstance(rmse, dict) or set(rmse) != set(REPORT_RMSE):
        return "invalid_report", f"rmse must hold {list(REPORT_RMSE)}, got {rmse!r}"[:200]
    if not all(isinstance(v, int | float) and math.isfinite(v) and v >= 0 for v in rmse.values()):
        return "invalid_report", f"rmse values must be finite and >= 0, got {rmse!r}"[:200]
    return None


WATCHED: dict[tuple[str, str], type[Message]] = {
    ("controller", "twist"): TwistCommand,
    ("controller", "safety"): SafetyStatus,
    ("referee", "status"): RefereeStatus,
    ("referee", "report"): TrialReport,
}


class _RouterDownError(Exception):
    """The router did not start listening (or a signal came while it was starting)."""


class Supervisor:
    """Runs the graph's services as children and watches them (see the module docstring)."""

    def __init__(
        self, graph: GraphConfig, out: Path, names: Sequence[str], hung_after_s: float = HUNG_AFTER_S
    ) -> None:
        self.graph = graph
        self.hung_after_s = hung_after_s
        self.out = out
        self.names = list(names)
        self.watch = BusWatch()
        self.children: dict[str, Child] = {}
        self.rates: dict[str, list[float]] = {n: [] for n in graph.nodes}
        self.stop_signal: str | None = None
        self.t_start = time.monotonic()
        self._wake = threading.Condition()  # a signal wakes a wait for the bus with it

    # --- the run ------------------------------------------------------------------------------------

    def run(self) -> int:
        self.out.mkdir(parents=True, exist_ok=True)
        earlier = set(self.out.glob("*.mcap"))  # an earlier run's recording is not this run's report
        config = self.out / "graph.json"
        self.graph = with_run_credentials(self.graph, self.out)  # before graph.json, which names it
        config.write_text(self.graph.to_json())
        live = register_live_run(self.graph)  # `vbt status` in another terminal finds this run
        for text in unsafe_waived(self.graph):
            _log(f"warning: unsafe_override: {text}")
        previous = {sig: signal.signal(sig, self._on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        code = 0
        try:
            if ROUTER in self.names:
                if any(_endpoint_accepts(e) for e in self.graph.bus.router_listen):
                    _log(f"a router already listens on {', '.join(self.graph.bus.router_listen)}: using it")
                else:
                    self._start(ROUTER, config, env)
                    if not self._wait_for_router(10.0):
                        # Not a return: the finally below stops the router, and the summary is still written.
                        raise _RouterDownError
            # wake: _on_signal notifies it, so a signal ends the wait for the bus at once.
            with open_session(
                self.graph.bus,
                "tool",
                wake=self._wake,
                cancelled=lambda: self.stop_signal is not None,
                user=SUPERVISOR_USER,
            ) as session:
                self.watch.sessions = SessionWatcher(session, self.graph.robot)
                # Only the streams it reads (not the frames: 8 MB/s it has no use for).
                subscribers = [
                    subscribe_robot(session, self.graph.robot, self.watch.on_sample, pattern=f"{s}/{t}")
                    for s, t in WATCHED
                ]
                queryable = session.declare_queryable(
                    health_key(self.graph.robot, SUPERVISOR), self._answer_health
                )
                try:
                    for name in self.graph.nodes:
                        if name in self.names:
                            self._start(name, config, env)
                    code = self._supervise(session)
                    if self.stop_signal is not None:
                        self._ask_for_report(session)
                    self._poll_health(session)
                finally:
                    self._stop_all()
                    queryable.undeclare()
                    for subscriber in subscribers:
                        subscriber.close()
                    self.watch.sessions.close()
        except _RouterDownError:
            if self.stop_signal is None:  # a signal during the wait is a stop, not a router failure
                _log("the router did not come up: stopping")
            code = 1
        except OpenCancelledError:
            code = 130
        except BusError as error:
            _log(f"cannot join the bus: {error}")
            code = 1
        finally:
            self._stop_all(include_router=True)
            unregister_live_run(live)
            for sig, handler in previous.items():
                signal.signal(sig, handler)
        summary = self.summary()
        (self.out / "summary.json").write_text(json.dumps(summary, indent=2))
        self._print_summary(summary)
        self._write_report(sorted(set(self.out.glob("*.mcap")) - earlier))
        return 130 if self.stop_signal is not None else code

    def _write_report(self, files: list[Path]) -> None:
        """DIR/report/ from this run's recording, as `vbt run` writes its own: after the summary,
        which nothing here can undo (a failure is logged; the exit status stays the run's)."""
        if "logger" not in self.names:
            _log("no logger in this run: no recording, no report")
            return
        try:
            write_run_report(files, self.out / "report", log=_log)
        except KeyboardInterrupt:  # a second Ctrl-C: the signal handlers are the default ones again
            _log("the report was interrupted")

    def _on_signal(self, signum: int, frame: Any) -> None:
        if self.stop_signal is None:
            self.stop_signal = signal.Signals(signum).name
            # A print the signal interrupted (a full pipe) makes this one a reentrant call: no matter.
            with contextlib.suppress(RuntimeError):
                _log(f"{self.stop_signal}: stopping the services")
            with self._wake:
                self._wake.notify_all()

    def _start(self, name: str, config: Path, env: dict[str, str]) -> None:
        child = Child(name, service_argv(name, config), env)
        child.start()
        self.children[name] = child
        _log(f"started {name} (pid {child.pid})")

    def _wait_for_router(self, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        router = self.children[ROUTER]
        while time.monotonic() < deadline and self.stop_signal is None:
            if any(_endpoint_accepts(e) for e in self.graph.bus.router_listen):
                return True
            router.check(time.monotonic(), stopping=False)
            time.sleep(0.05)
        return False

    def _supervise(self, session: Any) -> int:
        """Until the referee's report, a signal, or (with no referee) forever."""
        last_health = last_progress = time.monotonic()
        all_alive_logged = False
        while self.stop_signal is None:
            now = time.monotonic()
            for child in self.children.values():
                child.check(now, stopping=False)
            failed = [c.name for c in self.children.values() if c.failed]
            if failed:
                _log(f"stopping: {', '.join(failed)} cannot run with this graph")
                return CONFIG_ERROR
            with self.watch.lock:
                report = self.watch.report
                status = self.watch.status
            if report is not None:
                _log(f"the referee says: {report.end_reason}")
                return 0
            if now - last_health >= HEALTH_POLL_S:
                last_health = now
                alive = self._poll_health(session)
                self._restart_hung(time.monotonic())
                if not all_alive_logged and set(self.graph.nodes) <= alive:
                    all_alive_logged = True
                    _log(f"every service is up after {now - self.t_start:.1f} s: the run starts")
            if status is not None and now - last_progress >= 5.0:
                last_progress = now
                share = status.progress_m / status.length_m if status.length_m > 0 else 0.0
                mode = "?" if self.watch.safety is None else self.watch.safety.mode.value
                _log(f"t {status.t_s:.1f} s: {share:.0%} of {status.length_m * 1e3:.0f} mm, safety {mode}")
            time.sleep(0.05)
        return 130

    def _poll_health(self, session: Any) -> set[str]:
        """Every service's health now: its main stream's measured rate goes into the summary. The
        services that are up: answering, and past ``starting`` (a service loading its network
        already answers health, as starting)."""
        try:
            answers = query_all_health(session, self.graph.robot, 1.0)
        except Exception as error:  # the bus is going away: keep what was measured
            _log(f"health query failed: {type(error).__name__}: {error}")
            return set()
        now = time.monotonic()
        for name in answers:
            child = self.children.get(name)
            if child is not None and child.alive():
                child.answered(now)
        with self.watch.lock:
            running = self.watch.run_start_ns is not None and self.watch.report is None
        for name, health in answers.items():
            stream = MAIN_STREAM.get(name)
            if running and stream is not None and stream in health.rates_hz and name in self.rates:
                self.rates[name].append(health.rates_hz[stream])
        return {name for name, health in answers.items() if health.state != ServiceState.STARTING}

    def _restart_hung(self, now: float) -> None:
        for child in self.children.values():
            if child.name != ROUTER and child.is_hung(now, self.hung_after_s):
                stopped = (
                    "" if child.stopped_since is None else f", stopped for {now - child.stopped_since:.1f} s"
                )
                _log(
                    f"{child.name} (pid {child.pid}) is hung: its health has not answered for "
                    f"{child.unanswered_s(now):.1f} s{stopped}; killing it"
                )
                child.kill_hung()
            elif child.starved_episodes > child.starved_logged:
                child.starved_logged = child.starved_episodes
                _log(
                    f"{child.name} (pid {child.pid}) is slow, not hung: its health has not answered for "
                    f"{child.unanswered_s(now):.1f} s while it waited for a CPU (a loaded machine); "
                    "not restarted"
                )

    def _ask_for_report(self, session: Any) -> None:
        """Interrupted: the referee's metrics of the run so far."""
        if "referee" not in self.graph.nodes:
            return
        try:
            answer = request(session, self.graph.robot, "referee", "metrics", 2.0)
        except (TimeoutError, BusError) as error:
            _log(f"no report from the referee: {error}")
            return
        if "metrics" in answer:
            try:
                report = TrialReport(
                    header=Header(stamp_ns=time.time_ns()),
                    end_reason=answer["end_reason"],
                    metrics=answer["metrics"],
                )
            except (KeyError, ValueError, TypeError) as error:
                report, why = None, ("invalid_report", f"{type(error).__name__}: {error}")
            else:
                why = report_problem(report)
            with self.watch.lock:
                if why is not None:
                    self.watch._error(f"referee/metrics rejected ({why[0]}): {why[1]}")
                elif self.watch.report is None:
                    self.watch.report = report

    def _answer_health(self, query: Any) -> None:
        # On a Zenoh thread: nothing may escape.
        try:
            details: dict[str, float | int | str | bool | None] = {}
            now = time.monotonic()
            for name, child in list(self.children.items()):
                details[f"restarts.{name}"] = child.restarts
                details[f"pid.{name}"] = child.pid
                details[f"hangs.{name}"] = child.hangs
                details[f"starved.{name}"] = child.starved_episodes
                details[f"hung.{name}"] = child.hung or child.is_hung(now, self.hung_after_s)
            health = Health(
                header=Header(stamp_ns=time.time_ns()),
                service=SUPERVISOR,
                pid=os.getpid(),
                state=ServiceState.READY,
                uptime_s=time.monotonic() - self.t_start,
                details=details,
            )
            query.reply(health_key(self.graph.robot, SUPERVISOR), encode(health))
        except BaseException as error:
            with contextlib.suppress(BaseException):
                _log(f"health answer failed: {type(error).__name__}: {error}")

    def _stop_all(self, include_router: bool = False) -> None:
        order = [n for n in reversed(self.graph.nodes) if n != "logger"] + ["logger"]
        if include_router:
            order.append(ROUTER)
        for name in order:
            child = self.children.get(name)
            if child is not None and (child.process is not None or child.restart_at is not None):
                child.stop()
                _log(f"stopped {name}")

    # --- the summary ------------------------------------------------------------------------------

    def summary(self) -> dict[str, Any]:
        graph = self.graph
        scenario = graph.scenario()
        with self.watch.lock:
            report = self.watch.report
            latencies = list(self.watch.latencies_ms)
            stops = list(self.watch.stops)
            stop_count = self.watch.stop_count
            errors = list(self.watch.errors)
        trials = []
        if report is not None:
            metrics = dict(report.metrics)
            metrics.pop("safety_stops", None)
            trial = graph.simulation.trial if graph.simulation is not None else 1
            trials.append({"trial": trial, "end_reason": report.end_reason, **metrics})
        services = {}
        for name in self.names:
            child = self.children.get(name)
            rates = self.rates.get(name) or []
            services[name] = {
                "pid": None if child is None else (child.pids[-1] if child.pids else None),
                "pids": [] if child is None else child.pids,
                "restarts": 0 if child is None else child.restarts,
                "hangs": 0 if child is None else child.hangs,  # of the restarts, those for a hang
                # Times it fell silent while waiting for a CPU (not restarted for it).
                "starved": 0 if child is None else child.starved_episodes,
                "rate_hz": float(np.median(rates)) if rates else None,
            }
        return {
            "scenario": None if scenario is None else scenario.name,
            "controller": graph.controller.name,
            "vmax": graph.vmax_mps() if scenario is not None or graph.controller.vmax_mps else None,
            "seed": None if graph.simulation is None else graph.simulation.seed,
            "level": "image" if "sensor" in graph.nodes else "feature",
            "interrupted": self.stop_signal,
            "trials": trials,
            "services": services,
            "latency_ms": {"capture_to_twist": percentiles(latencies)},
            "safety_stops": stops,
            "safety_stop_count": stop_count,
            "unsafe_override": unsafe_waived(graph),  # the sane limits the graph waived
            "errors": errors,
            "recording": sorted(str(p) for p in self.out.glob("*.mcap")),
            "wall_time_s": round(time.monotonic() - self.t_start, 2),
        }

    def _print_summary(self, summary: dict[str, Any]) -> None:
        trial = summary["trials"][0] if summary["trials"] else None
        if trial is not None:
            rmse = ", ".join(f"{k} {v:.3g}" for k, v in trial.get("rmse", {}).items())
            _log(f"{trial['end_reason']}, completion {trial['completion']:.0%}, rmse {rmse}")
        latency = summary["latency_ms"]["capture_to_twist"]
        if latency["median"] is not None:
            _log(f"capture to twist: median {latency['median']:.1f} ms, p99 {latency['p99']:.1f} ms")
        restarts = {n: s["restarts"] for n, s in summary["services"].items() if s["restarts"]}
        if restarts:
            _log(f"restarts: {restarts}")
        if summary["safety_stop_count"]:
            reasons = Counter(s["reason"] for s in summary["safety_stops"])
            shown = ", ".join(f"{reason} {n}" for reason, n in reasons.most_common())
            more = summary["safety_stop_count"] - len(summary["safety_stops"])
            _log(f"safety stops: {summary['safety_stop_count']} ({shown}{f', {more} more' if more else ''})")
        _log(f"summary in {self.out / 'summary.json'}; recording {', '.join(summary['recording']) or 'none'}")


def percentiles(values: Sequence[float]) -> dict[str, float | None]:
    if not values:
        return {"median": None, "p99": None}
    a = np.asarray(values, dtype=float)
    return {"median": float(np.median(a)), "p99": float(np.percentile(a, 99))}


def with_live_view(graph: GraphConfig, port: int, host: str) -> GraphConfig:
    """The graph with its logger serving the recording's channels live to the Foxglove app."""
    if "logger" not in graph.nodes:
        raise ValueError("--foxglove: the live view is the logger's, and this graph has no logger")
    if not 0 <= port <= 65535:
        raise ValueError(f"--foxglove: a port is 0 to 65535, got {port}")
    data = graph.model_dump(mode="json")
    data["logger"].update(foxglove_port=port, foxglove_host=host, views=True)
    return GraphConfig.model_validate(data)


def parse_only(text: str | None, graph: GraphConfig) -> list[str]:
    if text is None:
        return [ROUTER, *graph.nodes]
    names = [n.strip() for n in text.split(",") if n.strip()]
    unknown = [n for n in names if n != ROUTER and n not in graph.nodes]
    services = f"{', '.join(graph.nodes)} (and router)"
    if not names:
        raise ValueError(f"--only: name at least one of the graph's services: {services}")
    if unknown:
        raise ValueError(f"--only: {', '.join(unknown)} not in this graph; its services: {services}")
    return names


def add_commands(sub: argparse._SubParsersAction) -> None:
    up = add_command(
        sub,
        "up",
        description="Start the router and every service of the graph (default config/sim.toml: the six "
        "services and the referee on the simulator, images in the loop) as their own processes; restart one "
        "that dies; in simulation end when the contour is done. Ctrl-C stops everything and still writes "
        "DIR/summary.json beside the recording DIR/*.mcap, and the report of the recording in DIR/report/.",
    )
    up.add_argument("--config", default=None, help=f"the graph (default {DEFAULT_GRAPH.name} in config/)")
    up.add_argument("--scenario", default=None, help="a scenario name or file (default: the graph's)")
    up.add_argument("--controller", default=None, choices=("vbt-mpc", "ibvs", "decoupled"))
    up.add_argument("--vmax", type=float, default=None, help="maximum forward speed [m/s]")
    up.add_argument(
        "--trial", type=int, default=None, help="which trial of the scenario (its start, its push)"
    )
    up.add_argument("--seed", type=int, default=None)
    up.add_argument(
        "--source",
        default=None,
        help="the sensor's camera instead of the graph's: folder:DIR, video:FILE, gelsight or gelsight:NAME "
        "(a real GelSight Mini found by its video device's name), sim",
    )
    up.add_argument("--out", default=None, help="output folder (default runs/up-SCENARIO-CONTROLLER)")
    up.add_argument(
        "--only", default=None, help=f"comma-separated services to start (of {', '.join(SERVICES)}, router)"
    )
    up.add_argument(
        "--foxglove",
        type=int,
        nargs="?",
        const=FOXGLOVE_PORT,
        default=None,
        metavar="PORT",
        help=f"serve the live streams to the Foxglove app (WebSocket; port {FOXGLOVE_PORT} by default)",
    )
    up.add_argument(
        "--port",
        type=int,
        default=None,
        help="the router's TCP port, instead of the graph's (7447 in config/sim.toml): where it listens and "
        "where every service connects",
    )
    up.add_argument(
        "--foxglove-host",
        default="127.0.0.1",
        help="where the live view listens (0.0.0.0 for a Foxglove app on another machine)",
    )
    up.add_argument(
        "--hung-after",
        type=float,
        default=HUNG_AFTER_S,
        metavar="S",
        help=f"restart a service whose health has not answered this long (default {HUNG_AFTER_S:g} s)",
    )
    up.set_defaults(func=cmd_up)


def cmd_up(args: argparse.Namespace) -> int:
    try:
        graph = load_graph(args.config)
        if args.vmax is not None and not args.vmax > 0:
            raise ValueError(f"--vmax must be a positive speed [m/s], got {args.vmax}")
        if args.trial is not None and args.trial < 1:
            raise ValueError(f"--trial must be at least 1, got {args.trial}")
        scenario_arg = args.scenario
        if scenario_arg is not None and Path(scenario_arg).suffix.lower() in (".toml", ".csv"):
            # The services read DIR/graph.json, whose relative paths are relative to DIR, not to here.
            scenario_arg = str(Path(scenario_arg).expanduser().resolve())
        graph = graph.with_changes(scenario=scenario_arg, controller=args.controller, vmax_mps=args.vmax)
        if args.source is not None:
            if "sensor" not in graph.nodes:
                raise ValueError("--source: this graph has no sensor service (a feature-level graph?)")
            graph = graph.with_changes(source=command_line_source(args.source))
        graph = graph.with_changes(trial=args.trial, seed=args.seed) if args.trial or args.seed else graph
        scenario = graph.scenario()
        name = "pipeline" if scenario is None else scenario.name
        out = Path(args.out or f"runs/up-{name}-{graph.controller.name}")
        graph = graph.with_changes(out_dir=str(out))
        if args.foxglove is not None:
            graph = with_live_view(graph, args.foxglove, args.foxglove_host)
        if args.port is not None:
            graph = GraphConfig.model_validate(
                {**graph.model_dump(mode="json"), "bus": with_port(graph.bus, args.port)}
            )
        names = parse_only(args.only, graph)
        if not (args.hung_after >= 2 * HEALTH_POLL_S and args.hung_after < 3600):
            raise ValueError(f"--hung-after must be {2 * HEALTH_POLL_S:g} to 3600 s, got {args.hung_after:g}")
    except ValueError as error:
        print(f"vbt up: {error}", file=sys.stderr)
        return 2
    return Supervisor(graph, out, names, args.hung_after).run()
