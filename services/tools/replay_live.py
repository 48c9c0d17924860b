"""`vbt replay FILE`, live: a recording published on the bus again (see services/tools/replay.py).

Every recorded message of the chosen keys goes out on its key under the robot, the payload byte
for byte as it travelled, in the recorded order and with the recorded gaps (divided by the rate,
or none), each with its kind's priority and congestion control (``shared.bus.STREAM_QOS``).
``--restamp`` shifts every stamp by one offset per pass (:func:`restamp`) and signs what the
replay stands in for as its own session (:func:`resign`, the services that are not alive); the
command keys only on request, and never beside a live bridge (services/tools/replay_guard.py).
Ctrl-C and SIGTERM end it within a second.
"""

from __future__ import annotations

import contextlib
import math
import signal
import sys
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Collection, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import msgpack
import zenoh

from services.graph import SERVICES, GraphConfig, node_class
from services.tools.replay_guard import command_topics, refuse_beside_bridge
from services.tools.replay_recording import ReplayError, bus_topics, skipped_topics
from shared.access import REPLAY_USER
from shared.bus import (
    KEY_ROOT,
    STREAM_QOS,
    AliveWatcher,
    alive_services,
    data_key,
    describe_session,
    open_session,
    parse_data_key,
    robot_prefix,
    session_key,
)
from shared.pipeline.node import NS, StreamKind
from shared.recording import RecordedMessage, RecordingIndex


def stream_kinds() -> dict[str, StreamKind]:
    """Message model name -> how its streams travel (the pipeline's own outputs say)."""
    kinds: dict[str, StreamKind] = {}
    for name in SERVICES:
        for output in node_class(name).outputs.values():
            kinds.setdefault(output.message.__name__, output.kind)
    return kinds


def zenoh_text(error: Exception) -> str:
    return str(error).split(" at /", 1)[0]  # Zenoh's messages end with its Rust source's path


def key_patterns(patterns: Sequence[str], robot: str) -> list[zenoh.KeyExpr]:
    """``--keys``: a full key expression ``vbt/...``, or one under ``vbt/<robot>/``."""
    out = []
    for pattern in patterns:
        text = pattern.strip().strip("/") if pattern.strip() != "/" else ""
        full = text if text.split("/")[0] == KEY_ROOT else f"{robot_prefix(robot)}/{text}"
        try:
            out.append(zenoh.KeyExpr(full))
        except zenoh.ZError as error:
            raise ReplayError(f"--keys {pattern!r} is no key expression: {zenoh_text(error)}") from None
    return out


def replay_key(topic: str, robot: str) -> str:
    """The key a recorded message goes out on: its service and stream, under ``robot``."""
    parsed = parse_data_key(topic)
    assert parsed is not None  # only data keys are read
    return data_key(robot, parsed[1], parsed[2])


def restamp(payload: bytes, offset_ns: int) -> bytes:
    """The payload with its header's stamp and every top-level ``*_ns`` number shifted by
    ``offset_ns``; everything else packed again as it was (msgpack packs a value one way)."""
    try:
        data = msgpack.unpackb(payload, raw=False)
    except Exception:  # not msgpack: nothing to shift
        return payload
    if not isinstance(data, dict):
        return payload
    header = data.get("header")
    if isinstance(header, dict) and _is_int(header.get("stamp_ns")):
        header["stamp_ns"] = max(0, header["stamp_ns"] + offset_ns)
    for name, value in data.items():
        if isinstance(name, str) and name.endswith("_ns") and _is_int(value):
            data[name] = max(0, value + offset_ns)
    return msgpack.packb(data, use_bin_type=True)


def resign(payload: bytes, sender: str, epoch: int, seq: int) -> bytes:
    """The payload with its header naming the replay's session as its sender (``sender``,
    ``epoch``) and numbered ``seq``: the services that take the stream trust the replay as they
    would the recorded service (a recording's own senders are sessions long gone, refused)."""
    try:
        data = msgpack.unpackb(payload, raw=False)
    except Exception:
        return payload
    if not isinstance(data, dict) or not isinstance(data.get("header"), dict):
        return payload
    data["header"].update(sender=sender, epoch=epoch, seq=seq)
    return msgpack.packb(data, use_bin_type=True)


def _is_int(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


@dataclass
class ReplayStats:
    published: Counter[str] = field(default_factory=Counter)  # per key
    bytes: int = 0
    passes: int = 0
    elapsed_s: float = 0.0
    # put time - due time of the latest messages (paced replay; bounded: a loop may run for days)
    lateness_s: deque[float] = field(default_factory=lambda: deque(maxlen=100_000))
    interrupted: bool = False

    @property
    def messages(self) -> int:
        return sum(self.published.values())


class _Stop:
    """Ctrl-C and SIGTERM set an event that every wait watches, and wake a wait for the router
    (handlers in the main thread only: Python's rule)."""

    def __init__(self, event: threading.Event | None) -> None:
        self.event = event if event is not None else threading.Event()
        self.wake = threading.Condition()
        self._previous: dict[int, Any] = {}

    def _on_signal(self, signum: int, frame: object) -> None:
        self.event.set()
        with self.wake:
            self.wake.notify_all()

    def __enter__(self) -> _Stop:
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._previous[sig] = signal.signal(sig, self._on_signal)
        return self

    def __exit__(self, *exc: object) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)


def replay_live(
    recording: RecordingIndex,
    graph: GraphConfig,
    robot: str,
    keys: Sequence[str] | None = None,
    rate: float | None = 1.0,
    loop: bool = False,
    shift_stamps: bool = False,
    stop: threading.Event | None = None,
    say: Callable[[str], None] | None = None,
    allow_commands: bool = False,
) -> ReplayStats:
    """Publish the recording on the bus (see the module docstring); ``rate`` None: ``--max``.
    The command keys (services/tools/replay_guard.py) only with ``allow_commands``, and never
    while a bridge of ``robot`` is alive (CommandReplayError). BusError when the bus cannot be
    joined."""
    say = say or (lambda text: print(text, file=sys.stderr, flush=True))
    if rate is not None and not (math.isfinite(rate) and rate > 0):
        raise ReplayError(f"--rate must be a positive number, got {rate:g}")
    if shift_stamps and rate != 1.0:
        raise ReplayError("--restamp needs --rate 1: at another rate the stamps would leave the clock behind")
    topics = bus_topics(recording)
    if not topics:
        raise ReplayError(
            f"{recording.path}: the recording holds no bus traffic (no msgpack channel of a data key)"
        )
    out_keys = {topic: replay_key(topic, robot) for topic in topics}
    if keys:
        patterns = key_patterns(keys, robot)
        unmatched = [
            k
            for k, p in zip(keys, patterns, strict=True)
            if not any(p.includes(v) for v in out_keys.values())
        ]
        if unmatched:
            raise ReplayError(
                f"--keys {' '.join(unmatched)} matches no recorded key; the recording's: "
                f"{', '.join(sorted(out_keys.values()))}"
            )
        out_keys = {t: k for t, k in out_keys.items() if any(p.includes(k) for p in patterns)}
    commands = command_topics(topics) & set(out_keys)
    if commands and not allow_commands:
        listed = ", ".join(sorted(out_keys[t] for t in commands))
        if keys:
            raise ReplayError(
                f"--keys selects command keys ({listed}): they move the arm; --allow-commands replays "
                "them (never beside a live bridge)"
            )
        say(f"command keys left out (--allow-commands replays them): {listed}")
        out_keys = {t: k for t, k in out_keys.items() if t not in commands}
        commands = set()
        if not out_keys:
            raise ReplayError(f"{recording.path}: the recording holds only command keys")
    kinds = stream_kinds()
    stats = ReplayStats()
    say(f"joining the bus as a {describe_session(graph.bus, 'tool')}")
    with (
        _Stop(stop) as guard,
        open_session(
            graph.bus, "tool", wake=guard.wake, cancelled=guard.event.is_set, user=REPLAY_USER
        ) as session,
    ):
        stopped = guard.event
        publishers: dict[str, zenoh.Publisher] = {}
        for topic, key in sorted(out_keys.items()):
            priority, congestion = STREAM_QOS[kinds.get(topics[topic], StreamKind.STATE)]
            publishers[topic] = session.declare_publisher(
                key, priority=priority, congestion_control=congestion
            )
        # A live service publishes its own streams: replaying them beside it doubles them.
        live = alive_services(session, robot, 0.5)
        if commands:
            refuse_beside_bridge(live, robot)
        watcher = AliveWatcher(session, robot) if commands else None
        doubled = sorted(k for k in out_keys.values() if (p := parse_data_key(k)) and p[1] in live)
        skipped = skipped_topics(recording)
        if skipped:
            say(f"not bus traffic, left out: {', '.join(skipped)}")
        if doubled:
            keys_text = ", ".join(doubled)
            say(
                f"warning: services alive on the bus publish {keys_text} too (--keys leaves out keys); "
                "their subscribers take neither while both are there"
            )
        # Restamped, the replay stands in for each recorded service that is not alive: its
        # session token, and its session named in the headers of what it plays (see resign).
        # Otherwise the bytes are the recorded ones, senders included: long gone, refused by all.
        sender, epoch = str(session.zid()), time.time_ns()
        standing_in = sorted(
            {p[1] for k in out_keys.values() if (p := parse_data_key(k)) and p[1] not in live}
            if shift_stamps
            else ()
        )
        tokens = [
            session.liveliness().declare_token(session_key(robot, service, sender, epoch))
            for service in standing_in
        ]
        signer = _Signer(
            sender, epoch, {t for t, k in out_keys.items() if parse_data_key(k)[1] in standing_in}
        )
        counts = recording.counts()
        say(
            f"replaying {sum(counts[t] for t in out_keys)} messages on {len(out_keys)} keys "
            f"({recording.span_s:.2f} s recorded) as robot {robot!r}, "
            + ("as fast as possible" if rate is None else f"at rate {rate:g}")
            + (", again and again (Ctrl-C stops)" if loop else "")
        )
        start = time.monotonic()
        try:
            while not stopped.is_set():
                # Closed at once when stopped early: the file is not held open until collected.
                with contextlib.closing(recording.messages(list(out_keys))) as recorded:
                    _replay_pass(
                        recorded,
                        publishers,
                        rate,
                        shift_stamps,
                        stats,
                        stopped,
                        signer,
                        commands,
                        watcher,
                        robot,
                    )
                stats.passes += 1
                if not loop:
                    break
        finally:
            if watcher is not None:
                watcher.close()
            stats.elapsed_s = time.monotonic() - start
            stats.interrupted = stopped.is_set()
            for closable in [*publishers.values(), *tokens]:
                try:
                    closable.undeclare()
                except zenoh.ZError:
                    pass  # closing the session ends it anyway
    return stats


@dataclass
class _Signer:
    """Signs the topics the replay stands in for, numbering each on across passes."""

    sender: str
    epoch: int
    topics: set[str]
    seq: Counter[str] = field(default_factory=Counter)

    def __call__(self, topic: str, payload: bytes) -> bytes:
        if topic not in self.topics:
            return payload
        self.seq[topic] += 1
        return resign(payload, self.sender, self.epoch, self.seq[topic])


def _replay_pass(
    messages: Iterator[RecordedMessage],
    publishers: dict[str, zenoh.Publisher],
    rate: float | None,
    shift_stamps: bool,
    stats: ReplayStats,
    stopped: threading.Event,
    signer: _Signer | None = None,
    commands: Collection[str] = (),
    watcher: AliveWatcher | None = None,
    robot: str = "",
) -> None:
    start = time.monotonic()
    first_log: int | None = None
    offset = 0
    for message in messages:
        if stopped.is_set():
            return
        if first_log is None:
            first_log = message.log_time
            offset = time.time_ns() - first_log  # the first message is stamped at its replay
        due = None
        if rate is not None:
            due = start + (message.log_time - first_log) / NS / rate
            remaining = due - time.monotonic()
            if remaining > 0 and stopped.wait(remaining):
                return
        payload = restamp(message.data, offset) if shift_stamps else message.data
        if watcher is not None and message.topic in commands:
            refuse_beside_bridge(watcher.alive, robot)  # a bridge that came up since: stop here
        if signer is not None:
            payload = signer(message.topic, payload)
        publishers[message.topic].put(payload)
        if due is not None:
            stats.lateness_s.append(time.monotonic() - due)
        stats.published[message.topic] += 1
        stats.bytes += len(payload)
