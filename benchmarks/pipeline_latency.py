"""Latency and rates of the pipeline as `vbt up` runs it: one process per service over Zenoh.

Runs `vbt up` on this machine with the image-level graph (config/sim.toml: the router, bridge,
sensor, segmenter, estimator, controller, logger and the referee, the simulated Gen3 and GelSight;
default scenario straight-edge at 1 cm/s) on a free port of its own and a robot name of its own
(so that it meets no other run on the machine), and watches the bus from its own subscriber
session (not niced, unlike the logger and the referee). It measures, over the motion (from the
referee's first status, every service up, to its report or the stop):

- capture_to_twist_ms: for each measurement, from its capture stamp to the arrival here of the
  first twist built on it (a twist whose ``measurement_stamp_ns`` is newer than any before): the
  whole loop, the twist's trip to the bridge included. (summary.json's figure ends at the twist's
  stamp, taken when the controller step starts; it is reported beside, as ``supervisor_...``.)
- breakdown_ms: where that time goes, per traced measurement: the capture to the frame's arrival
  (the simulated camera renders the frame meanwhile), the segmenter's processing time, the rest
  until the measurement arrives (decode, encode, the hop), the wait for the estimator's 50 Hz
  tick, the tick to the controller step's start (the EKF, the estimate's hop), the controller's
  step (MPC), the twist's way out (safety, encode, hop). They add up to capture_to_twist.
- hop_ms: one Zenoh hop, publisher to subscriber through the router: arrival here minus the
  header stamp for the streams stamped as they are made (twists, estimates, joint states, safety
  states). A stamp is taken when the handler starts, so each includes that handler's own time
  before its publish (the twist's and the safety state's: the MPC step; see hop_ms_by_stream).
- rates_hz: each service's main stream, counted here over the motion (summary.json's beside).
- cpu_share: each process's CPU time (utime + stime of /proc/PID/stat) over the motion divided by
  the motion's wall time, as a share of one core, by service (and the router, the supervisor,
  this benchmark), sampled at the start and every half second up to the report.
- target: p99 capture to twist at most 50 ms and each service at its nominal rate (bridge 125,
  sensor 15, segmenter 15, estimator 50, controller 50 Hz, within 5 %); ``target_met`` says.

It takes the services' start-up (torch, the renderer, the MPC's build: 10 to 40 s on 2 cores),
the motion (straight-edge at 1 cm/s: about 15 s; ``--duration S`` stops it with SIGINT after S s
of motion) and the stop (a few seconds). Ctrl-C forwards SIGINT to `vbt up`, waits for it to stop
its services and reports what was measured. The run's folder (``--out``) holds the graph, `vbt
up`'s log (up.log), summary.json and the logger's MCAP recording. Ends with one line of JSON.

Load: ``--load N`` starts N busy processes of its own (each a Python loop that never sleeps, at
the services' normal priority) beside the pipeline for the whole run, and stops them at the end:
the pipeline then competes for the cores as it would on a busier machine. The figures add
``load`` (N, the load average before and after, the CPU model and cores), the hogs' CPU share
(``cpu_share.load``), the safety stops, the run's RMSE, and what the services did about it: the
controller's corner holds and speed factor, the logger's shed view frames (their health at the
end of the motion); ``machine`` is where it ran (``services/tools/provenance.py``). ``--port``
puts the run on a port of one's choosing (default: a free one).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import msgpack
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from services.access import with_run_credentials  # noqa: E402
from services.graph import DEFAULT_GRAPH, GraphConfig, load_graph  # noqa: E402
from services.supervisor import MAIN_STREAM  # noqa: E402
from services.tools.provenance import machine_info  # noqa: E402
from shared.bus import (  # noqa: E402
    BusError,
    OpenCancelledError,
    RawSample,
    RawSubscriber,
    open_session,
    parse_data_key,
    query_health,
    subscribe_robot,
)
from shared.messages import ContourMeasurement, MessageError, TwistCommand, decode  # noqa: E402

DEFAULT_SCENARIO = "straight-edge"
DEFAULT_VMAX = 0.01  # [m/s]
TARGET_P99_MS = 50.0
NOMINAL_HZ = {"bridge": 125.0, "sensor": 15.0, "segmenter": 15.0, "estimator": 50.0, "controller": 50.0}
RATE_TOLERANCE = 0.05  # a measured rate this far below nominal still meets it
HOP_STREAMS = ("controller/twist", "controller/safety", "estimator/estimate", "bridge/joint_state")
FRAMES = "sensor/frame"
REFEREE_STATUS, REFEREE_REPORT = "referee/status", "referee/report"
WATCHED = (
    *HOP_STREAMS,
    FRAMES,
    "segmenter/measurement",
    REFEREE_STATUS,
    REFEREE_REPORT,
)
CPU_PERIOD_S = 0.5
PID_PERIOD_S = 2.0
STOP_TERM_S = 60.0  # after the SIGINT: then SIGTERM
STOP_KILL_S = 90.0  # then SIGKILL to every process group of the run
CLK_TCK = os.sysconf("SC_CLK_TCK")


def _say(text: str) -> None:
    print(f"[pipeline_latency] {text}", file=sys.stderr, flush=True)


# --- the run's graph -----------------------------------------------------------------------------


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def bench_graph(
    base: GraphConfig, scenario: str, vmax: float, out: Path, port: int, robot: str
) -> GraphConfig:
    """The base graph on its own port and robot name, with the scenario and the speed."""
    candidate = Path(scenario).expanduser()
    if candidate.suffix.lower() in (".toml", ".csv") and candidate.is_file():
        scenario = str(candidate.resolve())  # the graph JSON resolves no relative paths
    graph = base.with_changes(scenario=scenario, vmax_mps=vmax, out_dir=str(out))
    data = graph.model_dump(mode="json")
    endpoint = f"tcp/127.0.0.1:{port}"
    data["bus"] = {**data["bus"], "mode": "client", "connect": [endpoint], "router_listen": [endpoint]}
    data["robot"] = robot
    return GraphConfig.model_validate(data)


# --- what this session sees on the bus ----------------------------------------------------------------


def header_of(payload: bytes) -> tuple[int, int] | None:
    """(stamp_ns, seq) of a message's header, read without decoding the rest (a frame is 0.5 MB)."""
    try:
        unpacker = msgpack.Unpacker(raw=False)
        unpacker.feed(payload)
        if unpacker.read_map_header() > 0 and unpacker.unpack() == "header":
            header = unpacker.unpack()
            return int(header["stamp_ns"]), int(header["seq"])
    except Exception:  # not one of ours
        pass
    return None


class Recorder:
    """Arrival times and payloads of the watched streams, filled on Zenoh's threads and analysed
    after the run (nothing but a copy and an append on those threads)."""

    def __init__(self, wake: threading.Condition) -> None:
        self.wake = wake  # notified at the report: the CPU is sampled before the services stop
        self.lock = threading.Lock()
        self.samples: dict[str, list[tuple[int, bytes]]] = {s: [] for s in WATCHED if s != FRAMES}
        self.frames: list[tuple[int, int]] = []  # (arrival, capture stamp): only the header is kept
        self.run_start_ns: int | None = None
        self.started = threading.Event()
        self.reported = threading.Event()

    def on_sample(self, sample: RawSample) -> None:
        parsed = parse_data_key(sample.key)
        if parsed is None:
            return
        stream = f"{parsed[1]}/{parsed[2]}"
        if stream == FRAMES:
            header = header_of(sample.payload)
            if header is not None:
                with self.lock:
                    self.frames.append((sample.received_ns, header[0]))
            return
        with self.lock:
            if stream in self.samples:
                self.samples[stream].append((sample.received_ns, sample.payload))
            if stream == REFEREE_STATUS and self.run_start_ns is None:
                self.run_start_ns = sample.received_ns
                self.started.set()
        if stream == REFEREE_REPORT:
            self.reported.set()
            with self.wake:
                self.wake.notify_all()


# --- CPU time --------------------------------------------------------------------------------------


def cpu_seconds(pid: int) -> float | None:
    """utime + stime of a process [s]; None once it is gone."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = text.rsplit(")", 1)[1].split()  # the name, in parentheses, may hold spaces
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


@dataclass
class CpuMeter:
    """CPU time of each named process over the motion: first and last sample per pid (a service
    that restarts has several)."""

    pids: dict[int, str] = field(default_factory=dict)
    first: dict[int, tuple[float, float]] = field(default_factory=dict)  # pid -> (cpu s, wall s)
    last: dict[int, tuple[float, float]] = field(default_factory=dict)
    start_wall: float | None = None
    end_wall: float | None = None

    def add(self, name: str, pid: int) -> None:
        self.pids.setdefault(pid, name)

    def sample(self) -> None:
        now = time.monotonic()
        if self.start_wall is None:
            self.start_wall = now
        for pid in self.pids:
            cpu = cpu_seconds(pid)
            if cpu is None:
                continue
            self.first.setdefault(pid, (cpu, now))
            self.last[pid] = (cpu, now)
        self.end_wall = now

    def shares(self) -> dict[str, float]:
        if self.start_wall is None or self.end_wall is None or self.end_wall <= self.start_wall:
            return {}
        wall = self.end_wall - self.start_wall
        shares: dict[str, float] = {}
        for pid, name in self.pids.items():
            if pid in self.first:
                used = self.last[pid][0] - self.first[pid][0]
                shares[name] = shares.get(name, 0.0) + used / wall
        out = {name: round(v, 3) for name, v in sorted(shares.items(), key=lambda kv: -kv[1])}
        out["total"] = round(sum(shares.values()), 3)
        return out


def refresh_pids(session: Any, robot: str, meter: CpuMeter) -> None:
    """Every service's pid (and the router's), from the supervisor's health answer."""
    try:
        health = query_health(session, robot, "supervisor", 1.0)
    except (BusError, MessageError) as error:
        _say(f"no pids from the supervisor: {error}")
        return
    if health is None:
        return
    for key, value in health.details.items():
        if key.startswith("pid.") and isinstance(value, int):
            meter.add(key[4:], value)


# --- the load beside it and the machine ------------------------------------------------------------


# One busy core's worth of a process that never sleeps, and ends when its parent does (this
# benchmark killed outright leaves no hog behind). The parent's pid is given, not read at its
# start: a parent killed while the hog's Python still starts would be pid 1 by then.
HOG = (
    "import os, sys\nparent = int(sys.argv[1])\n"
    "while os.getppid() == parent:\n    for _ in range(1_000_000): pass\n"
)


def start_load(n: int) -> list[subprocess.Popen[bytes]]:
    """N busy processes, each in its own process group (stopped by ``stop_load``)."""
    return [
        subprocess.Popen(
            [sys.executable, "-c", HOG, str(os.getpid())], stdin=subprocess.DEVNULL, start_new_session=True
        )
        for _ in range(n)
    ]


def stop_load(hogs: list[subprocess.Popen[bytes]]) -> None:
    for hog in hogs:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(hog.pid, signal.SIGKILL)
    for hog in hogs:
        with contextlib.suppress(subprocess.TimeoutExpired):
            hog.wait(timeout=5.0)


def load_average() -> list[float]:
    return [round(v, 2) for v in os.getloadavg()]


# The services' health details that say how they coped (the latest answer during the motion).
COPING = {
    "controller": ("corner_holds", "corner_held_steps", "speed_factor", "latency_s", "priority.nice"),
    "logger": ("view_frames_shed", "shed_episodes", "record_lag_max_s", "messages", "priority.nice"),
    "segmenter": ("priority.nice",),
    "sensor": ("priority.nice",),
    "estimator": ("priority.nice",),
    "bridge": ("priority.nice",),
}


def refresh_coping(session: Any, robot: str, into: dict[str, dict[str, Any]], timeout_s: float = 1.0) -> None:
    for service, keys in COPING.items():
        try:
            health = query_health(session, robot, service, timeout_s)
        except (BusError, MessageError):
            continue
        if health is not None:
            into[service] = {k: health.details.get(k) for k in keys if k in health.details}


# --- running vbt up --------------------------------------------------------------------------------


def _pump(stream: IO[bytes], log: IO[str], wake: threading.Condition) -> None:
    """`vbt up`'s output to up.log; the supervisor's own lines to stderr as progress."""
    for raw in iter(stream.readline, b""):
        line = raw.decode("utf-8", errors="replace")
        log.write(line)
        if line.startswith("[supervisor]"):
            sys.stderr.write(line)
            sys.stderr.flush()
    log.flush()
    with wake:
        wake.notify_all()  # the process is ending: a wait for the router gives up


@dataclass
class Run:
    """What one `vbt up` run left: the recorder, the CPU meter, the window, summary.json."""

    recorder: Recorder
    cpu: CpuMeter
    launch_ns: int
    end_ns: int | None = None  # the report's arrival, the SIGINT, or the process's exit
    stopped_by: str | None = None  # "duration" or the signal's name
    exit_code: int | None = None
    summary: dict[str, Any] | None = None
    coping: dict[str, dict[str, Any]] = field(default_factory=dict)  # COPING's details, per service


def run_pipeline(graph: GraphConfig, out: Path, duration_s: float | None, hogs: Iterable[int] = ()) -> Run:
    out.mkdir(parents=True, exist_ok=True)
    config = out / "bench-graph.json"
    graph = with_run_credentials(graph, out)  # access control: this script reads as the logger
    config.write_text(graph.to_json())
    (out / "summary.json").unlink(missing_ok=True)  # a stale one must not pass for this run's
    argv = [sys.executable, "-m", "services.cli", "up", "--config", str(config), "--out", str(out)]
    wake = threading.Condition()
    signalled: list[str] = []

    def on_signal(signum: int, frame: Any) -> None:
        if not signalled:
            signalled.append(signal.Signals(signum).name)
        with wake:
            wake.notify_all()

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    recorder, cpu = Recorder(wake), CpuMeter()
    run = Run(recorder, cpu, time.time_ns())
    log = (out / "up.log").open("w", encoding="utf-8")
    # Its own session: a Ctrl-C reaches it once, forwarded, not also from the terminal.
    proc = subprocess.Popen(
        argv,
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        stdin=subprocess.DEVNULL,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
        start_new_session=True,
    )
    assert proc.stdout is not None
    pump = threading.Thread(target=_pump, args=(proc.stdout, log, wake), daemon=True)
    pump.start()
    cpu.add("supervisor", proc.pid)
    cpu.add("benchmark", os.getpid())
    for pid in hogs:
        cpu.add("load", pid)
    _say(f"vbt up (pid {proc.pid}) on {graph.bus.connect[0]}, robot {graph.robot!r}; log {out / 'up.log'}")
    forwarded_at: float | None = None
    escalated = 0

    def stop(reason: str) -> None:
        nonlocal forwarded_at
        if forwarded_at is None:
            if recorder.started.is_set():
                cpu.sample()  # just before the services stop
            run.end_ns = run.end_ns or time.time_ns()
            run.stopped_by = reason
            _say(f"{reason}: SIGINT to vbt up")
            with contextlib.suppress(ProcessLookupError):
                os.kill(proc.pid, signal.SIGINT)
            forwarded_at = time.monotonic()

    try:
        with open_session(
            graph.bus,
            "tool",
            wake=wake,
            cancelled=lambda: bool(signalled) or proc.poll() is not None,
            user="logger",  # it may read every stream, frames included, and command nothing
        ) as session:
            subscribers: list[RawSubscriber] = [
                subscribe_robot(session, graph.robot, recorder.on_sample, pattern=s) for s in WATCHED
            ]
            try:
                last_cpu = last_pids = 0.0
                while proc.poll() is None:
                    now = time.monotonic()
                    if signalled:
                        stop(signalled[0])
                    if recorder.started.is_set() and run.end_ns is None:
                        if not cpu.first:
                            refresh_pids(session, graph.robot, cpu)
                            cpu.sample()
                            last_cpu = last_pids = now
                            startup = (recorder.run_start_ns or run.launch_ns) - run.launch_ns
                            _say(f"the run started {startup / 1e9:.1f} s after the launch")
                        if now - last_pids >= PID_PERIOD_S:
                            refresh_pids(session, graph.robot, cpu)  # a restarted service's new pid
                            refresh_coping(session, graph.robot, run.coping)
                            last_pids = now
                        if now - last_cpu >= CPU_PERIOD_S:
                            cpu.sample()
                            last_cpu = now
                        if recorder.reported.is_set():
                            cpu.sample()
                            run.end_ns = time.time_ns()
                            # The last word, with time to answer: the logger runs behind the others.
                            refresh_coping(session, graph.robot, run.coping, timeout_s=3.0)
                        elif duration_s is not None and recorder.run_start_ns is not None:
                            if time.time_ns() - recorder.run_start_ns >= duration_s * 1e9:
                                stop("duration")
                    if forwarded_at is not None:
                        waited = now - forwarded_at
                        if escalated == 0 and waited > STOP_TERM_S:
                            escalated = 1
                            _say("vbt up has not stopped: SIGTERM")
                            with contextlib.suppress(ProcessLookupError):
                                os.kill(proc.pid, signal.SIGTERM)
                        elif escalated == 1 and waited > STOP_KILL_S:
                            escalated = 2
                            _say("vbt up has not stopped: killing the run's process groups")
                            for pid in [proc.pid, *cpu.pids]:
                                if pid != os.getpid():
                                    with contextlib.suppress(ProcessLookupError, PermissionError):
                                        os.killpg(pid, signal.SIGKILL)
                    with wake:
                        wake.wait(0.1)
            finally:
                for subscriber in subscribers:
                    subscriber.close()
    except OpenCancelledError:
        pass
    except BusError as error:
        _say(f"cannot watch the bus: {error}")
        stop("no bus")
    finally:
        while proc.poll() is None:  # a failed session: still let vbt up finish (or forward a stop)
            if signalled:
                stop(signalled[0])
            with wake:
                wake.wait(0.2)
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        pump.join(timeout=5.0)
        log.close()
    run.exit_code = proc.returncode
    run.end_ns = run.end_ns or time.time_ns()
    summary = out / "summary.json"
    if summary.is_file():
        with contextlib.suppress(OSError, json.JSONDecodeError):
            run.summary = json.loads(summary.read_text())
    return run


# --- the figures -----------------------------------------------------------------------------------


def percentiles(values: Iterable[float]) -> dict[str, float | None]:
    a = np.asarray(list(values), dtype=float)
    if a.size == 0:
        return {"median": None, "p99": None}
    return {"median": round(float(np.median(a)), 2), "p99": round(float(np.percentile(a, 99)), 2)}


def analyse(run: Run) -> dict[str, Any]:
    rec = run.recorder
    start, end = rec.run_start_ns, run.end_ns
    with rec.lock:
        samples = {k: list(v) for k, v in rec.samples.items()}
        frames = list(rec.frames)
    if start is None or end is None or end <= start:
        return {"motion_s": 0.0}

    def within(t_ns: int) -> bool:
        return start <= t_ns <= end

    motion_s = (end - start) / 1e9

    # One hop: arrival minus the header stamp.
    hops: dict[str, list[float]] = {}
    for stream in HOP_STREAMS:
        hops[stream] = []
        for received, payload in samples[stream]:
            header = header_of(payload)
            if header is not None and within(received):
                hops[stream].append((received - header[0]) / 1e6)

    # The measurements by capture stamp: their arrival and the segmenter's processing time.
    measurements: dict[int, tuple[int, float]] = {}
    for received, payload in samples["segmenter/measurement"]:
        with contextlib.suppress(MessageError):
            m = decode(ContourMeasurement, payload)
            measurements[m.header.stamp_ns] = (received, m.processing_time_s * 1e3)
    frame_arrival = {stamp: received for received, stamp in frames}

    # Capture to twist: the first twist built on each measurement (its arrival here).
    latencies: list[float] = []
    parts: dict[str, list[float]] = {
        k: []
        for k in (
            "capture_to_frame_received",
            "segmenter_processing",
            "frame_to_measurement_received",
            "estimator_tick_wait",
            "tick_to_controller_step",
            "controller_step",
            "twist_out",
        )
    }
    newest: int | None = None
    for received, payload in samples["controller/twist"]:
        try:
            twist = decode(TwistCommand, payload)
        except MessageError:
            continue
        capture = twist.measurement_stamp_ns
        if capture is None or (newest is not None and capture <= newest):
            continue
        newest = capture
        if not (within(capture) and received <= end):
            continue
        latencies.append((received - capture) / 1e6)
        solve_ms = twist.solve_time_s * 1e3
        parts["controller_step"].append(solve_ms)
        parts["twist_out"].append((received - twist.header.stamp_ns) / 1e6 - solve_ms)
        tick = twist.estimate_stamp_ns
        if tick is not None:
            parts["tick_to_controller_step"].append((twist.header.stamp_ns - tick) / 1e6)
        measured = measurements.get(capture)
        if measured is None:
            continue
        m_received, processing_ms = measured
        if tick is not None:
            parts["estimator_tick_wait"].append((tick - m_received) / 1e6)
        parts["segmenter_processing"].append(processing_ms)
        f_received = frame_arrival.get(capture)
        if f_received is not None:
            parts["capture_to_frame_received"].append((f_received - capture) / 1e6)
            parts["frame_to_measurement_received"].append((m_received - f_received) / 1e6 - processing_ms)

    # Rates: each service's main stream, counted over the motion.
    counts = {stream: sum(within(t) for t, _ in values) for stream, values in samples.items()}
    counts[FRAMES] = sum(within(t) for t, _ in frames)
    rates: dict[str, float | None] = {}
    summary_services = (run.summary or {}).get("services", {})
    for service, stream in MAIN_STREAM.items():
        key = f"{service}/{stream}"
        if key in counts:
            rates[service] = round(counts[key] / motion_s, 2)
        elif service in summary_services:
            rates[service] = summary_services[service].get("rate_hz")

    return {
        "motion_s": round(motion_s, 2),
        "latencies": latencies,
        "parts": parts,
        "hops": hops,
        "rates": rates,
    }


def figures_of(run: Run, graph: GraphConfig, args: argparse.Namespace) -> dict[str, Any]:
    a = analyse(run)
    latencies: list[float] = a.get("latencies", [])
    hops: dict[str, list[float]] = a.get("hops", {})
    pooled = [h for values in hops.values() for h in values]
    rates: dict[str, float | None] = a.get("rates", {})
    capture = percentiles(latencies)
    summary = run.summary or {}
    services = summary.get("services", {})
    trial = (summary.get("trials") or [{}])[0]
    rates_ok = {
        s: rates.get(s) is not None and rates[s] >= (1.0 - RATE_TOLERANCE) * hz  # type: ignore[operator]
        for s, hz in NOMINAL_HZ.items()
    }
    latency_ok = capture["p99"] is not None and capture["p99"] <= TARGET_P99_MS
    return {
        "capture_to_twist_ms": capture,
        "hop_ms": percentiles(pooled),
        "rates_hz": rates,
        "cpu_share": run.cpu.shares(),
        "breakdown_ms": {k: percentiles(v) for k, v in a.get("parts", {}).items()},
        "hop_ms_by_stream": {k: percentiles(v) for k, v in hops.items()},
        "supervisor_capture_to_twist_ms": {
            k: None if v is None else round(v, 2)
            for k, v in (summary.get("latency_ms", {}).get("capture_to_twist") or {}).items()
        },
        "supervisor_rates_hz": {s: v.get("rate_hz") for s, v in services.items() if s != "router"},
        "target": {
            "capture_to_twist_p99_ms": TARGET_P99_MS,
            "rates_hz": NOMINAL_HZ,
            "rate_tolerance": RATE_TOLERANCE,
        },
        "target_met": {
            "latency": latency_ok,
            "rates": rates_ok,
            "all": latency_ok and all(rates_ok.values()),
        },
        "samples": {
            "capture_to_twist": len(latencies),
            "hops": len(pooled),
            "frames": len(run.recorder.frames),
        },
        "run": {
            "scenario": summary.get("scenario", args.scenario),
            "vmax": graph.vmax_mps(),
            "controller": graph.controller.name,
            "end_reason": trial.get("end_reason"),
            "completion": trial.get("completion"),
            "stopped_by": run.stopped_by,
            "exit_code": run.exit_code,
            "motion_s": a.get("motion_s", 0.0),
            "startup_s": None
            if run.recorder.run_start_ns is None
            else round((run.recorder.run_start_ns - run.launch_ns) / 1e9, 1),
            "restarts": {s: v.get("restarts") for s, v in services.items() if v.get("restarts")},
            "safety_stops": summary.get("safety_stops", []),
            "stops": len(summary.get("safety_stops", [])),
            "rmse": trial.get("rmse"),
            "out": str(Path(args.out).expanduser().resolve()),
        },
        "coping": run.coping,
    }


def _fmt(p: dict[str, float | None] | None) -> str:
    if not p or p.get("median") is None:
        return "none"
    return f"median {p['median']:.1f} ms, p99 {p['p99']:.1f} ms"


def print_figures(f: dict[str, Any]) -> None:
    run = f["run"]
    print(
        f"{run['scenario']} at {run['vmax'] * 100:g} cm/s, {run['controller']}: {run['end_reason']}, "
        f"{run['motion_s']:.1f} s of motion after {run['startup_s']} s of start-up"
    )
    print(
        f"capture to twist: {_fmt(f['capture_to_twist_ms'])} "
        f"({f['samples']['capture_to_twist']} measurements)"
    )
    for name, p in f["breakdown_ms"].items():
        print(f"  {name:<30} {_fmt(p)}")
    print(f"one hop: {_fmt(f['hop_ms'])}")
    for name, p in f["hop_ms_by_stream"].items():
        print(f"  {name:<30} {_fmt(p)}")
    rates = ", ".join(f"{k} {v}" for k, v in f["rates_hz"].items())
    print(f"rates [Hz]: {rates}")
    print(f"CPU [share of one core]: {', '.join(f'{k} {v}' for k, v in f['cpu_share'].items())}")
    print(f"safety stops: {run['stops']}; rmse {run['rmse']}; completion {run['completion']}")
    for service, details in f["coping"].items():
        print(f"  {service:<11} {', '.join(f'{k} {v}' for k, v in details.items())}")
    load = f.get("load")
    if load is not None:
        print(
            f"load: {load['hogs']} busy processes; load average {load['loadavg_before']} before, "
            f"{load['loadavg_after']} after; {load['cpu']}, {load['cores']} cores"
        )
    met = f["target_met"]
    missed = [s for s, ok in met["rates"].items() if not ok]
    print(
        f"target (p99 <= {TARGET_P99_MS:g} ms, nominal rates): {'met' if met['all'] else 'not met'}"
        + ("" if met["latency"] else "; latency over")
        + (f"; rates below nominal: {', '.join(missed)}" if missed else "")
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--scenario", default=DEFAULT_SCENARIO, help="a scenario name or file")
    parser.add_argument("--vmax", type=float, default=DEFAULT_VMAX, help="maximum forward speed [m/s]")
    parser.add_argument(
        "--duration", type=float, default=None, help="stop after this many seconds of motion [s]"
    )
    parser.add_argument(
        "--config", default=None, help=f"the base graph (default config/{DEFAULT_GRAPH.name})"
    )
    parser.add_argument("--out", default="runs/pipeline-latency", help="the run's folder")
    parser.add_argument(
        "--load", type=int, default=0, metavar="N", help="busy processes of its own beside the pipeline"
    )
    parser.add_argument("--port", type=int, default=None, help="the router's TCP port (default: a free one)")
    args = parser.parse_args(argv)
    if not args.vmax > 0 or (args.duration is not None and not args.duration > 0):
        parser.error("--vmax and --duration must be positive")
    if not 0 <= args.load <= 64:
        parser.error(f"--load is 0 to 64 busy processes, got {args.load}")
    if args.port is not None and not 1 <= args.port <= 65535:
        parser.error(f"--port is 1 to 65535, got {args.port}")
    out = Path(args.out).expanduser().resolve()
    try:
        port = free_port() if args.port is None else args.port
        graph = bench_graph(
            load_graph(args.config), args.scenario, args.vmax, out, port, f"latency-{os.getpid()}"
        )
    except ValueError as error:
        parser.error(str(error))
    if os.nice(0) > 0:
        _say(f"this process is niced ({os.nice(0)}): its arrival times are late by its scheduling")
    machine = machine_info()  # the CPU, its cores, the commit, the packages: before the load starts
    loadavg_before = load_average()
    hogs = start_load(args.load)
    try:
        if hogs:
            _say(
                f"{len(hogs)} busy processes beside the pipeline (pids {', '.join(str(h.pid) for h in hogs)})"
            )
        run = run_pipeline(graph, out, args.duration, [h.pid for h in hogs])
    finally:
        stop_load(hogs)
    figures = figures_of(run, graph, args)
    figures["load"] = {
        "hogs": args.load,
        "loadavg_before": loadavg_before,
        "loadavg_after": load_average(),
        "cpu": machine["cpu"],
        "cores": machine["usable_cores"],
    }
    figures["machine"] = machine
    print_figures(figures)
    print(json.dumps(figures))
    if not figures["samples"]["capture_to_twist"]:
        return 1
    return 130 if run.stopped_by in ("SIGINT", "SIGTERM") else 0


if __name__ == "__main__":
    sys.exit(main())
