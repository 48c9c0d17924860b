"""Logger speed: `vbt service logger` (views on) fed over Zenoh at the pipeline's rates and multiples.

The logger runs as its own process, as `vbt up` starts it (the shipped image-level graph's logger
settings, its ``nice`` included, pointed at a router this script opens on a free port, with a
robot name of its own). This script publishes, from the router's own session, what the pipeline
publishes at its nominal rates: 15 Hz tactile frames of a GelSight Mini's size (320 x 240 RGB and a
float32 depth map, smooth with the sensor's noise, so they compress about as real ones do), 15 Hz
measurements, 50 Hz estimates, twists and safety states, 125 Hz joint states; first for
``--nominal-s`` at 1x, then for ``--step-s`` each at increasing multiples of every rate (2, 3, 5, 7,
10 by default), each message numbered per stream and stamped with the wall clock.

After each step it waits until the logger's health counts every message sent so far (the backlog,
if any, is reported), and once all steps are done it stops the logger with SIGTERM and reads the
recording back: a message is dropped when its stream's sequence number is missing from its raw
channel. The views are checked too: every raw message of a viewed stream has its view.

- ``sustained_rate_x``: the highest multiple at which, and at every multiple below which, no message
  was dropped (0 if even 1x dropped one);
- ``cpu_share``: the logger's CPU time (utime + stime of /proc/PID/stat, every thread) over the 1x
  step's wall time, as a share of one core;
- ``dropped``: messages missing from the recording, over every step.

Targets: 10x without a drop; at most 10 % of a core at 1x. A step where this script could not
publish at the asked rate (it shares the machine's cores) says so (``achieved_x``). Ends with one
line of JSON.
"""

from __future__ import annotations

import argparse
import contextlib
import heapq
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from mcap.reader import make_reader  # noqa: E402

from services.graph import DEFAULT_GRAPH, load_graph  # noqa: E402
from shared.bus import STREAM_QOS, alive_services, data_key, open_session, query_health  # noqa: E402
from shared.messages import (  # noqa: E402
    ContourMeasurement,
    FeatureEstimate,
    Header,
    JointState,
    Message,
    SafetyStatus,
    TactileFrame,
    TwistCommand,
)
from shared.pipeline.config import BusConfig  # noqa: E402
from shared.pipeline.node import StreamKind  # noqa: E402
from shared.safety import SafetyMode  # noqa: E402

MULTIPLES = (1, 2, 3, 5, 7, 10)
TARGET_X = 10
TARGET_CPU = 0.10
CATCH_UP_S = 20.0  # how long the logger may take to record what it was sent, after a step


def gelsight_frames(n: int = 8, seed: int = 0) -> list[TactileFrame]:
    """Frames of a GelSight Mini's size: a smooth shaded background, a press that moves, the
    sensor's noise (3 grey levels; a noise-free frame would compress unrealistically well)."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:240, 0:320]
    frames = []
    for k in range(n):
        shade = 120 + 40 * np.sin((xx + 9 * k) / 50.0)[..., None] + np.array([12.0, 0.0, -12.0])
        press = np.exp(-((xx - 150 - 4 * k) ** 2 + (yy - 120) ** 2) / 900.0)
        rgb = np.clip(shade + 30 * press[..., None] + rng.normal(0, 3, (240, 320, 3)), 0, 255).astype(
            np.uint8
        )
        depth = (0.022 - 0.0008 * press + rng.normal(0, 2e-6, press.shape)).astype(np.float32)
        frames.append(TactileFrame(header=Header(stamp_ns=0), rgb=rgb, depth_m=depth, source="bench"))
    return frames


def samples() -> dict[str, tuple[float, StreamKind, list[Message]]]:
    """Each stream: its nominal rate, its kind, the messages it sends in turn."""
    h = Header(stamp_ns=0)
    measurement = ContourMeasurement(
        header=h,
        contact=True,
        s1=np.array([80.0, 118.0, 0.0201]),
        s2=np.array([240.0, 123.0, 0.0199]),
        xi=np.array([1e-4, 0.02, 0.01, 0.02]),
        covariance=np.diag(np.arange(1.0, 7.0)),
        processing_time_s=0.012,
        method="nnalf",
    )
    estimate = FeatureEstimate(
        header=h, initialized=True, x=np.linspace(0.0, 0.1, 10), P=np.eye(10) * 1e-4, missing_frames=0
    )
    twist = TwistCommand(header=h, twist=np.array([0.01, 0.0, 0.0005, 0.0, 0.0, 0.05]), solve_time_s=0.003)
    safety = SafetyStatus(header=h, mode=SafetyMode.RUNNING, since_ns=1)
    states = [
        JointState(
            header=h, q=np.array([0.0, 0.26, 3.14, -2.27, 0.0, 0.96, 1.57]) + 0.01 * k, q_dot=np.zeros(7)
        )
        for k in range(5)
    ]
    return {
        "sensor/frame": (15.0, StreamKind.FRAME, list(gelsight_frames())),
        "segmenter/measurement": (15.0, StreamKind.STATE, [measurement]),
        "estimator/estimate": (50.0, StreamKind.STATE, [estimate]),
        "controller/twist": (50.0, StreamKind.COMMAND, [twist]),
        "controller/safety": (50.0, StreamKind.STATE, [safety]),
        "bridge/joint_state": (125.0, StreamKind.STATE, list(states)),
    }


@dataclass
class Feed:
    """One stream's publisher: its messages as dicts (the header replaced at each put), packed by
    one reused packer (so that this script spends little of the cores it shares)."""

    stream: str
    rate_hz: float
    bodies: list[dict[str, Any]]
    publisher: Any
    seq: int = 0
    sent_by_step: dict[int, tuple[int, int]] = field(default_factory=dict)  # step -> (first, end)

    def put(self, packer: msgpack.Packer) -> None:
        body = self.bodies[self.seq % len(self.bodies)]
        body["header"] = {"stamp_ns": time.time_ns(), "seq": self.seq, "frame_id": ""}
        self.publisher.put(packer.pack(body))
        self.seq += 1


@dataclass
class Step:
    multiple: float
    duration_s: float
    sent: int = 0
    achieved_x: float = 0.0
    cpu_share: float = 0.0
    catch_up_s: float = 0.0
    dropped: int = 0
    missing_views: int = 0
    by_thread: dict[str, float] = field(default_factory=dict)  # CPU share by thread name


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def thread_cpu_seconds(pid: int) -> dict[str, float]:
    """CPU time by thread name (Zenoh names its threads; Python's main thread is the process's)."""
    out: dict[str, float] = defaultdict(float)
    for task in Path(f"/proc/{pid}/task").iterdir():
        with contextlib.suppress(OSError):
            text = (task / "stat").read_text()
            name = text[text.index("(") + 1 : text.rindex(")")]
            fields = text.rsplit(")", 1)[1].split()
            out[name.rstrip("0123456789-")] += (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    return out


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def publish(feeds: list[Feed], multiple: float, duration_s: float, step: int) -> int:
    """Every feed at ``multiple`` times its rate for ``duration_s``, on a grid (a late put is made
    at once, not skipped); the messages sent."""
    packer = msgpack.Packer(use_bin_type=True)
    start = time.monotonic()
    due = [(start, i) for i in range(len(feeds))]
    counts = [0] * len(feeds)
    firsts = [f.seq for f in feeds]
    heapq.heapify(due)
    while due:
        t, i = heapq.heappop(due)
        if t - start >= duration_s:
            continue
        delay = t - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        feeds[i].put(packer)
        counts[i] += 1
        heapq.heappush(due, (start + counts[i] / (feeds[i].rate_hz * multiple), i))
    for feed, first in zip(feeds, firsts, strict=True):
        feed.sent_by_step[step] = (first, feed.seq)
    return sum(counts)


def recorded(path_dir: Path, robot: str) -> tuple[dict[str, list[int]], dict[str, int]]:
    """Sequence numbers per raw stream, and message counts per view topic, of every file."""
    raw: dict[str, list[int]] = defaultdict(list)
    views: dict[str, int] = defaultdict(int)
    prefix = f"vbt/{robot}/"
    for path in sorted(path_dir.glob("*.mcap"), key=lambda p: int(p.stem.rsplit("-", 1)[1])):
        with path.open("rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            if summary is None:
                raise SystemExit(f"{path}: not closed properly (no summary)")
            counts = summary.statistics.channel_message_counts if summary.statistics else {}
            for channel in summary.channels.values():
                if not channel.topic.startswith(prefix):
                    views[channel.topic] += counts.get(channel.id, 0)
            raw_topics = [c.topic for c in summary.channels.values() if c.topic.startswith(prefix)]
            for _, channel, message in reader.iter_messages(topics=raw_topics):
                raw[channel.topic.removeprefix(prefix)].append(message.sequence)
    return raw, views


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--nominal-s", type=float, default=10.0, help="the 1x step's length [s]")
    parser.add_argument("--step-s", type=float, default=4.0, help="each higher step's length [s]")
    parser.add_argument("--multiples", type=float, nargs="+", default=list(MULTIPLES))
    parser.add_argument("--no-views", action="store_true", help="the logger with views = false (to compare)")
    parser.add_argument(
        "--keep", type=Path, default=None, help="keep the recording and the logger's log here"
    )
    parser.add_argument(
        "--profile", type=Path, default=None, help="run the logger under cProfile, its stats to this file"
    )
    args = parser.parse_args()
    multiples = sorted(set(args.multiples))

    work = Path(tempfile.mkdtemp(prefix="logger-speed-"))
    robot = f"bench{os.getpid()}"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    data = load_graph(DEFAULT_GRAPH).model_dump(mode="json")
    data["robot"] = robot
    data["bus"] = {"mode": "client", "connect": [endpoint], "connect_timeout_s": 10.0}
    # Every frame and its view (frames_hz, frame_views_hz unset): the heaviest load, and each raw
    # message has its view.
    data["logger"] |= {
        "out_dir": str(work / "rec"),
        "views": not args.no_views,
        "frames_hz": None,
        "frame_views_hz": None,
    }
    graph_path = work / "graph.json"
    graph_path.write_text(json.dumps(data))
    load_graph(graph_path)
    steps: list[Step] = []
    log_path = work / "logger.log"
    returncode: int | None = None
    peak_rss_mb: float | None = None
    try:
        with open_session(BusConfig(router_listen=[endpoint]), "router") as session:
            feeds = []
            for stream, (rate, kind, messages) in samples().items():
                priority, congestion = STREAM_QOS[kind]
                publisher = session.declare_publisher(
                    data_key(robot, *stream.split("/")), priority=priority, congestion_control=congestion
                )
                feeds.append(Feed(stream, rate, [m.model_dump(mode="python") for m in messages], publisher))
            with log_path.open("wb") as log:
                profile = (
                    [] if args.profile is None else ["-m", "cProfile", "-o", str(args.profile.resolve())]
                )
                proc = subprocess.Popen(
                    [
                        sys.executable,
                        *profile,
                        "-m",
                        "services.cli",
                        "service",
                        "logger",
                        "--config",
                        str(graph_path),
                    ],
                    cwd=REPO,
                    stdout=log,
                    stderr=subprocess.STDOUT,
                )
                try:
                    deadline = time.monotonic() + 60.0
                    while "logger" not in alive_services(session, robot, 0.5):
                        if proc.poll() is not None or time.monotonic() > deadline:
                            raise SystemExit(f"the logger did not start:\n{log_path.read_text()}")
                    deadline = time.monotonic() + 10.0
                    while not all(f.publisher.matching_status.matching for f in feeds):
                        if time.monotonic() > deadline:
                            raise SystemExit("the logger's subscriber never matched")
                        time.sleep(0.05)
                    total = 0
                    for k, multiple in enumerate(multiples):
                        duration = args.nominal_s if multiple == 1 else args.step_s
                        step = Step(multiple, duration)
                        cpu, wall = cpu_seconds(proc.pid), time.monotonic()
                        threads = thread_cpu_seconds(proc.pid)
                        step.sent = publish(feeds, multiple, duration, k)
                        elapsed = time.monotonic() - wall
                        step.cpu_share = (cpu_seconds(proc.pid) - cpu) / elapsed
                        after = thread_cpu_seconds(proc.pid)
                        step.by_thread = {
                            name: round((after[name] - threads.get(name, 0.0)) / elapsed, 4)
                            for name in sorted(after, key=lambda n: threads.get(n, 0.0) - after[n])
                            if after[name] - threads.get(name, 0.0) > 0
                        }
                        nominal_count = sum(f.rate_hz for f in feeds) * duration
                        step.achieved_x = step.sent / nominal_count * (duration / elapsed)
                        total += step.sent
                        caught = time.monotonic()
                        while True:
                            answer = query_health(session, robot, "logger", timeout_s=1.0)
                            got = -1 if answer is None else int(answer.details.get("messages", -1))
                            # Frames may have been dropped on the way: the count then stops short.
                            if got >= total or time.monotonic() - caught > CATCH_UP_S:
                                break
                            time.sleep(0.1)
                        step.catch_up_s = time.monotonic() - caught
                        steps.append(step)
                        print(
                            f"{multiple:g}x: {step.sent} messages in {elapsed:.1f} s "
                            f"(published at {step.achieved_x:.2f}x), "
                            f"logger CPU {step.cpu_share:.1%} of a core, "
                            f"recorded {got} of {total} after {step.catch_up_s:.1f} s",
                            flush=True,
                        )
                finally:
                    with contextlib.suppress(OSError, StopIteration, ValueError):
                        status = Path(f"/proc/{proc.pid}/status").read_text().splitlines()
                        peak_rss_mb = (
                            int(next(line for line in status if line.startswith("VmHWM")).split()[1]) / 1024
                        )
                    if proc.poll() is None:
                        proc.send_signal(signal.SIGTERM)
                    try:
                        returncode = proc.wait(20)
                    except subprocess.TimeoutExpired:
                        proc.kill()
                        returncode = proc.wait(10)
        raw, views = recorded(work / "rec", robot)
        viewed = {
            "sensor/frame": ["/sensor/frame/rgb", "/sensor/frame/depth"],
            "segmenter/measurement": ["/segmenter/measurement"],
            "estimator/estimate": ["/estimator/estimate"],
            "controller/twist": ["/controller/twist"],
            "controller/safety": ["/controller/safety"],
            "bridge/joint_state": ["/bridge/joint_state"],
        }
        for k, step in enumerate(steps):
            for feed in feeds:
                first, end = feed.sent_by_step[k]
                got = {s for s in raw.get(feed.stream, []) if first <= s < end}
                step.dropped += (end - first) - len(got)
        if not args.no_views:
            for stream, topics in viewed.items():
                for topic in topics:
                    missing = len(raw.get(stream, [])) - views.get(topic, 0)
                    steps[-1].missing_views += max(missing, 0)  # not by step: counted once, overall
    finally:
        if args.keep is not None:
            args.keep.mkdir(parents=True, exist_ok=True)
            for item in work.iterdir():
                shutil.move(str(item), args.keep / item.name)
        shutil.rmtree(work, ignore_errors=True)

    sustained = 0.0
    for step in steps:
        if step.dropped:
            break
        sustained = step.multiple
    nominal = next((s for s in steps if s.multiple == 1), None)
    for step in steps:
        print(
            f"  {step.multiple:g}x: dropped {step.dropped}, logger CPU {step.cpu_share:.1%}, "
            f"published at {step.achieved_x:.2f}x, caught up in {step.catch_up_s:.1f} s"
        )
    result = {
        "sustained_rate_x": sustained,
        "cpu_share": None if nominal is None else round(nominal.cpu_share, 4),
        "dropped": sum(s.dropped for s in steps),
        "views": not args.no_views,
        "missing_views": sum(s.missing_views for s in steps),
        "cpu_share_by_x": {f"{s.multiple:g}": round(s.cpu_share, 4) for s in steps},
        "cpu_share_by_thread_1x": None if nominal is None else nominal.by_thread,
        "achieved_x": {f"{s.multiple:g}": round(s.achieved_x, 3) for s in steps},
        "logger_exit": returncode,
        "logger_peak_rss_mb": None if peak_rss_mb is None else round(peak_rss_mb),
        "target_met": sustained >= TARGET_X and nominal is not None and nominal.cpu_share <= TARGET_CPU,
    }
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    with contextlib.suppress(KeyboardInterrupt):
        sys.exit(main())
