"""`vbt replay`: a recording back on the bus, live, or its perception and estimation re-run offline.

Live (``vbt replay FILE [--config GRAPH] [--rate R | --max] [--keys PATTERN ...] [--loop]
[--robot NAME] [--restamp]``): joins the bus as a tool of the graph (``config/sim.toml`` by
default: its ``[bus]``) and publishes every recorded message on its key
``vbt/<robot>/<service>/<stream>`` (the robot of the recording's graph, or ``--robot``), the
payload byte for byte as it travelled, in the recorded order (log time, the logger's receive time)
and with the recorded gaps between log times, divided by ``--rate`` (``--max``: no gaps). Frames
go with DROP congestion as the sensor sends them (a subscriber that cannot keep up loses some),
everything else as its kind travels (``shared.bus.STREAM_QOS`` by the message type: twists at
real-time priority, states at data-high, neither dropped). ``--keys`` keeps only the keys matching
one of the patterns (Zenoh's ``*`` and ``**``; a full key ``vbt/...`` or, shorter,
``service/stream`` under the robot: ``sensor/frame``, ``bridge/*``); ``--loop`` starts again from
the beginning; Ctrl-C or SIGTERM ends it within a second.

The rest of the pipeline runs on the replay live, for example:

    vbt up --only router,segmenter,estimator,controller &
    vbt replay runs/up-s-shape-vbt-mpc/sim-0.mcap --keys sensor/frame bridge/joint_state \\
        bridge/applied_twist --restamp

Commands: the keys that move an arm (the controller's twist and safety, a resume) are left out
unless ``--allow-commands``, and even then the replay refuses to start, or stops, while a bridge
of the robot is alive on the bus (services/tools/replay_guard.py).

Replay only the streams of services that do not run (the live ones publish their own; the
command warns when a replayed key belongs to a service that is alive). Stamps: a payload keeps its
recorded stamps, which the segmenter carries through as they are; but the estimator and the
controller compare stamps with their own clock and ignore a joint state of a past run.
``--restamp`` (at ``--rate 1`` only) shifts every stamp of every message (the header's and the
``*_ns`` fields) by one offset per pass, so that the first message is stamped when it is replayed
and each keeps its recorded age; the payloads then differ from the recorded ones in those numbers
only, and in their header's sender: the replay stands in for each recorded service that is not
alive (its session token, its session named as the sender, numbered on across passes), so that
live services take what it plays as they would the service's; without ``--restamp`` the bytes are
the recorded ones, whose senders are long gone, and no live service takes them. Within one burst
of messages (the same log time, or ``--max``) Zenoh's priorities may let a twist overtake a state
sent just before it; each key's order is always the recorded one.

Offline (``vbt replay FILE --rerun segmenter,estimator --out DIR [--config GRAPH]``): builds
the named services (the segmenter, the estimator or both) from the recording's graph (or
``--config``: another segmenter method, NNaLF weights, EKF noise) and runs them the in-process
executor's way, as fast as the CPU allows: on a simulated clock, each recorded input (frames and
joint states; the recorded measurements for an estimator re-run without its segmenter) delivered
at its recorded log time, deliveries before timers at one instant, the estimator's timer on the
recorded estimates' grid. A new measurement reaches the estimator when the recorded one of the
same frame did (else after the recorded median capture-to-arrival latency). Writes
``DIR/summary.json`` and ``DIR/diff.csv``: per output stream, how the new outputs differ from the
recorded ones, matched by capture stamp (measurements) or stamp (estimates): counts, contact
agreement, median, p95 and max of the absolute differences of s1, s2, xi (and the estimate's xi).

The recording is read in one place (:func:`read_recording`, the ``mcap`` package directly).
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import heapq
import json
import math
import signal
import struct
import sys
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Collection, Generator, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import msgpack
import numpy as np

from shared.access import REPLAY_USER

if TYPE_CHECKING:
    import zenoh

    from services.graph import GraphConfig
    from shared.bus import AliveWatcher
    from shared.messages import ContourMeasurement, FeatureEstimate, Message
    from shared.pipeline.node import Emit, Node, StreamKind

NS = 1_000_000_000
MESSAGE_ENCODING = "msgpack"  # the logger's: the bytes as they travelled
RERUNNABLE = ("segmenter", "estimator")
BAD_INPUT = 2
MCAP_MAGIC = b"\x89MCAP0\r\n"
UNFINISHED = (
    "its writer did not finish it (a logger killed?); `vbt recover FILE -o OUT` restores what it holds"
)


class ReplayError(ValueError):
    """Bad input: a file, an option or a graph that cannot be replayed (exit status 2)."""


# --- reading the recording -------------------------------------------------------------------------


@dataclass(frozen=True)
class Recorded:
    """One recorded message: its key, its model's name and the logger's times."""

    topic: str  # vbt/<robot>/<service>/<stream>
    schema: str  # the message model's name (the channel's schema)
    log_time_ns: int  # when the logger received it
    publish_time_ns: int  # its header's stamp
    sequence: int
    data: bytes  # the payload as it travelled


# Reads a recording's messages (those of the given data keys, or all), lazily, in log-time order.
MessageReader = Callable[[Collection[str] | None], Generator[Recorded, None, None]]


@dataclass(frozen=True)
class RecordingInfo:
    path: Path
    metadata: dict[str, str]
    topics: dict[str, str]  # data key -> schema name (bus traffic: msgpack channels of data keys)
    counts: dict[str, int]  # data key -> messages
    skipped_topics: list[str]  # channels that are not bus traffic (another encoding, another key)
    start_ns: int
    end_ns: int

    @property
    def span_s(self) -> float:
        return (self.end_ns - self.start_ns) / NS

    def streams(self) -> dict[str, str]:
        """``service/stream`` -> data key."""
        return {topic.split("/", 2)[2]: topic for topic in self.topics}


def read_recording(
    path: str | Path,
) -> tuple[RecordingInfo, MessageReader]:
    """The recording's summary, and a function that reads its messages (those of the given data
    keys, or all) lazily in log-time order, recorded order within one log time. ReplayError
    for a file that is missing, not an MCAP, or not finished. The one place that reads MCAP."""
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    from shared.bus import parse_data_key
    from shared.frame_codec import FRAME_ENCODING, FrameCodecError
    from shared.frame_codec import unpack as unpack_frame

    p = Path(path).expanduser()
    if not p.exists():
        raise ReplayError(f"{p}: no such file")
    if not p.is_file():
        raise ReplayError(f"{p}: not a file")
    try:
        with p.open("rb") as f:
            head = f.read(len(MCAP_MAGIC))
            f.seek(max(0, p.stat().st_size - len(MCAP_MAGIC)))
            tail = f.read(len(MCAP_MAGIC))
            if head != MCAP_MAGIC:
                raise ReplayError(f"{p}: not an MCAP file (it does not start with MCAP's magic bytes)")
            if tail != MCAP_MAGIC or p.stat().st_size < 2 * len(MCAP_MAGIC):
                raise ReplayError(f"{p}: the MCAP file ends before its footer: {UNFINISHED}")
            f.seek(0)
            reader = make_reader(f)
            summary = reader.get_summary()
            if summary is None:
                raise ReplayError(f"{p}: the MCAP file has no summary: {UNFINISHED}")
            # The logger writes each item as a record of its own: {"value": text}.
            metadata = {m.name: m.metadata.get("value", "") for m in reader.iter_metadata()}
    except ReplayError:
        raise
    except (McapError, OSError, EOFError, ValueError, KeyError, IndexError, struct.error) as error:
        # The mcap package raises several types for bytes that are not an MCAP file.
        raise ReplayError(f"{p}: not a readable MCAP file ({type(error).__name__}: {error})") from None
    stats = summary.statistics
    counts_by_id = dict(stats.channel_message_counts) if stats is not None else {}
    topics: dict[str, str] = {}
    counts: dict[str, int] = {}
    skipped = []
    for channel_id, channel in summary.channels.items():
        schema = summary.schemas.get(channel.schema_id)
        if (
            channel.message_encoding not in (MESSAGE_ENCODING, FRAME_ENCODING)
            or parse_data_key(channel.topic) is None
        ):
            skipped.append(channel.topic)
            continue
        topics[channel.topic] = schema.name if schema is not None else ""
        counts[channel.topic] = counts.get(channel.topic, 0) + counts_by_id.get(channel_id, 0)
    start = stats.message_start_time if stats is not None and stats.message_count else 0
    end = stats.message_end_time if stats is not None and stats.message_count else 0
    info = RecordingInfo(p, metadata, topics, counts, sorted(skipped), start, end)

    def messages(keys: Collection[str] | None = None) -> Generator[Recorded, None, None]:
        wanted = sorted(topics) if keys is None else sorted(set(keys) & set(topics))
        if not wanted:
            return
        try:
            with p.open("rb") as f:
                for schema, channel, message in make_reader(f).iter_messages(
                    topics=wanted, log_time_order=True
                ):
                    data = bytes(message.data)
                    if channel.message_encoding == FRAME_ENCODING:
                        try:
                            data = unpack_frame(data)  # the bytes that travelled, exactly
                        except FrameCodecError as error:
                            raise ReplayError(
                                f"{p}: a packed frame at {message.log_time} ns: {error}"
                            ) from None
                    yield Recorded(
                        channel.topic,
                        "" if schema is None else schema.name,
                        message.log_time,
                        message.publish_time,
                        message.sequence,
                        data,
                    )
        except (McapError, OSError, EOFError, ValueError) as error:
            raise ReplayError(f"{p}: cannot read its messages ({type(error).__name__}: {error})") from None

    return info, messages


def recording_graph(info: RecordingInfo) -> GraphConfig:
    """The graph the recording was made with (its metadata)."""
    from pydantic import ValidationError

    from services.graph import GraphConfig

    text = info.metadata.get("graph")
    if not text:
        raise ReplayError(f"{info.path}: the recording holds no graph; give one with --config")
    try:
        return GraphConfig.model_validate(json.loads(text))
    except (json.JSONDecodeError, ValidationError) as error:
        first = " ".join(str(error).splitlines()[:3])
        raise ReplayError(
            f"{info.path}: the recording's graph does not validate here ({first}); give one with --config"
        ) from None


def recorded_robot(info: RecordingInfo) -> str | None:
    """The robot of the recording's graph, else of its keys."""
    graph_text = info.metadata.get("graph")
    if graph_text:
        try:
            robot = json.loads(graph_text).get("robot")
            if isinstance(robot, str):
                return robot
        except (json.JSONDecodeError, AttributeError):
            pass
    robots = {topic.split("/")[1] for topic in info.topics}
    return robots.pop() if len(robots) == 1 else None


# --- live replay -----------------------------------------------------------------------------------


def stream_kinds() -> dict[str, StreamKind]:
    """Message model name -> how its streams travel (the pipeline's own outputs say)."""
    from services.graph import SERVICES, node_class

    kinds: dict[str, StreamKind] = {}
    for name in SERVICES:
        for output in node_class(name).outputs.values():
            kinds.setdefault(output.message.__name__, output.kind)
    return kinds


def _zenoh_text(error: Exception) -> str:
    return str(error).split(" at /", 1)[0]  # Zenoh's messages end with its Rust source's path


def key_patterns(patterns: Sequence[str], robot: str) -> list[zenoh.KeyExpr]:
    """``--keys``: a full key expression ``vbt/...``, or one under ``vbt/<robot>/``."""
    import zenoh

    from shared.bus import KEY_ROOT, robot_prefix

    out = []
    for pattern in patterns:
        text = pattern.strip().strip("/") if pattern.strip() != "/" else ""
        full = text if text.split("/")[0] == KEY_ROOT else f"{robot_prefix(robot)}/{text}"
        try:
            out.append(zenoh.KeyExpr(full))
        except zenoh.ZError as error:
            raise ReplayError(f"--keys {pattern!r} is no key expression: {_zenoh_text(error)}") from None
    return out


def replay_key(topic: str, robot: str) -> str:
    """The key a recorded message goes out on: its service and stream, under ``robot``."""
    from shared.bus import data_key, parse_data_key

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
    info: RecordingInfo,
    messages: MessageReader,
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
    import zenoh

    from services.tools.replay_guard import command_topics, refuse_beside_bridge
    from shared.bus import (
        STREAM_QOS,
        AliveWatcher,
        alive_services,
        describe_session,
        open_session,
        parse_data_key,
        session_key,
    )
    from shared.pipeline.node import StreamKind

    say = say or (lambda text: print(text, file=sys.stderr, flush=True))
    if rate is not None and not (math.isfinite(rate) and rate > 0):
        raise ReplayError(f"--rate must be a positive number, got {rate:g}")
    if shift_stamps and rate != 1.0:
        raise ReplayError("--restamp needs --rate 1: at another rate the stamps would leave the clock behind")
    if not info.topics:
        raise ReplayError(
            f"{info.path}: the recording holds no bus traffic (no msgpack channel of a data key)"
        )
    out_keys = {topic: replay_key(topic, robot) for topic in info.topics}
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
    commands = command_topics(info.topics) & set(out_keys)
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
            raise ReplayError(f"{info.path}: the recording holds only command keys")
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
            priority, congestion = STREAM_QOS[kinds.get(info.topics[topic], StreamKind.STATE)]
            publishers[topic] = session.declare_publisher(
                key, priority=priority, congestion_control=congestion
            )
        # A live service publishes its own streams: replaying them beside it doubles them.
        live = alive_services(session, robot, 0.5)
        if commands:
            refuse_beside_bridge(live, robot)
        watcher = AliveWatcher(session, robot) if commands else None
        doubled = sorted(k for k in out_keys.values() if (p := parse_data_key(k)) and p[1] in live)
        if info.skipped_topics:
            say(f"not bus traffic, left out: {', '.join(info.skipped_topics)}")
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
        say(
            f"replaying {sum(info.counts[t] for t in out_keys)} messages on {len(out_keys)} keys "
            f"({info.span_s:.2f} s recorded) as robot {robot!r}, "
            + ("as fast as possible" if rate is None else f"at rate {rate:g}")
            + (", again and again (Ctrl-C stops)" if loop else "")
        )
        start = time.monotonic()
        try:
            while not stopped.is_set():
                # Closed at once when stopped early: the file is not held open until collected.
                with contextlib.closing(messages(list(out_keys))) as recorded:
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
    messages: Iterator[Recorded],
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
    from services.tools.replay_guard import refuse_beside_bridge

    start = time.monotonic()
    first_log: int | None = None
    offset = 0
    for message in messages:
        if stopped.is_set():
            return
        if first_log is None:
            first_log = message.log_time_ns
            offset = time.time_ns() - first_log  # the first message is stamped at its replay
        due = None
        if rate is not None:
            due = start + (message.log_time_ns - first_log) / NS / rate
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


# --- offline re-run --------------------------------------------------------------------------------

_DELIVERY, _TIMER = 0, 1


@dataclass
class RerunResult:
    services: list[str]
    inputs: Counter[str]  # recorded inputs fed, per stream
    rejected: Counter[str]  # recorded inputs that failed to decode, per stream
    outputs: dict[str, list[Message]]  # the new outputs, per stream
    recorded: dict[str, list[tuple[int, Message]]]  # the recorded outputs (log time, message)
    frames: int
    wall_time_s: float
    sim_span_s: float


class _Rerun:
    """The named nodes on a simulated clock, fed the recording (see the module docstring)."""

    def __init__(self, info: RecordingInfo, graph: GraphConfig, services: Sequence[str]) -> None:
        from services.graph import build_node
        from shared.tactile_model import TactileModel

        self.info = info
        self.streams = info.streams()
        model = TactileModel()
        self.nodes: list[Node] = []
        for name in services:
            try:
                self.nodes.append(build_node(name, graph, model))
            except Exception as error:  # the graph's settings (weights that do not load): its input
                for node in self.nodes:
                    node.close()
                raise ReplayError(
                    f"--rerun: cannot build the {name}: {type(error).__name__}: {error}"
                ) from None
        self.names = [n.service for n in self.nodes]
        # Where each port's messages come from: a re-run node's output, or the recording.
        self.internal: dict[str, list[tuple[Node, str]]] = {}
        self.feeds: dict[str, list[tuple[Node, str, type[Message]]]] = {}
        for node in self.nodes:
            for port, source in node.sources.items():
                spec = node.inputs[port]
                if source.split("/")[0] in self.names:
                    self.internal.setdefault(source, []).append((node, port))
                elif source in self.streams:
                    self.feeds.setdefault(source, []).append((node, port, spec.message))
                elif spec.required:
                    recorded = ", ".join(sorted(self.streams)) or "none"
                    raise ReplayError(
                        f"--rerun {node.service}: its input {port!r} reads {source}, which the recording "
                        f"does not hold (its streams: {recorded})"
                    )
        self.output_types = {
            f"{n.service}/{s}": spec.message for n in self.nodes for s, spec in n.outputs.items()
        }
        self.outputs: dict[str, list[Message]] = {stream: [] for stream in self.output_types}
        self.recorded: dict[str, list[tuple[int, Message]]] = {stream: [] for stream in self.output_types}
        self.arrival: dict[str, dict[int, int]] = {}  # stream -> stamp -> recorded log time
        self.latency_ns: dict[str, int] = {}  # stream -> median recorded capture-to-arrival
        self._queue: list[tuple[int, int, int, int, Callable[[], None]]] = []
        self._order = 0
        self._seq: Counter[str] = Counter()
        self.now_ns = 0

    # --- the recorded outputs ---------------------------------------------------------------------

    def read_recorded_outputs(self, messages: MessageReader) -> None:
        from shared.messages import MessageError, decode

        topics = {self.streams[s]: s for s in self.output_types if s in self.streams}
        for message in messages(list(topics)):
            stream = topics[message.topic]
            try:
                decoded = decode(self.output_types[stream], message.data)
            except MessageError:
                continue  # a recorded output that does not decode has nothing to compare with
            self.recorded[stream].append((message.log_time_ns, decoded))
        for stream, items in self.recorded.items():
            self.arrival[stream] = {m.header.stamp_ns: t for t, m in items}
            lags = [t - m.header.stamp_ns for t, m in items]
            if lags:
                self.latency_ns[stream] = int(np.median(lags))

    # --- the event loop ---------------------------------------------------------------------------

    def _push(self, t_ns: int, rank: int, action: Callable[[], None]) -> None:
        self._order += 1
        heapq.heappush(self._queue, (t_ns, rank, 0, self._order, action))

    def _run_until(self, t_ns: int, inclusive: bool) -> None:
        while self._queue and (self._queue[0][0] < t_ns or (inclusive and self._queue[0][0] == t_ns)):
            t, _, _, _, action = heapq.heappop(self._queue)
            self.now_ns = t
            action()

    def _first_tick(self, node: Node, t0: int) -> tuple[int, int]:
        """(anchor, first tick number) of the node's timer: the grid of its recorded outputs (an
        estimate is stamped at its tick), else from the first input; the first tick at ``t0`` or
        after."""
        assert node.rate_hz is not None
        stamps = [
            m.header.stamp_ns
            for stream in node.outputs
            for _, m in self.recorded.get(f"{node.service}/{stream}", ())
        ]
        anchor = min(stamps) if stamps else t0
        return anchor, math.ceil((t0 - anchor) * node.rate_hz / NS - 1e-9)

    def _schedule_timer(self, node: Node, anchor: int, tick: int) -> None:
        assert node.rate_hz is not None
        t_ns = anchor + round(tick * NS / node.rate_hz)

        def fire() -> None:
            self._publish(node, node.on_timer(self.now_ns))
            self._schedule_timer(node, anchor, tick + 1)

        self._push(t_ns, _TIMER, fire)

    def _publish(self, node: Node, emits: Sequence[Emit]) -> None:
        for emit in emits:
            stream = f"{node.service}/{emit.stream}"
            message = emit.message
            message.header.seq = self._seq[stream]  # as the executors do: the publisher numbers
            self._seq[stream] += 1
            self.outputs[stream].append(message)
            t_ns = self.now_ns + round(emit.delay_s * NS)
            subscribers = self.internal.get(stream, ())
            if subscribers:
                # When the recorded pipeline's subscribers got this frame's output, else after its
                # typical latency: the estimator then sees the new measurement when it saw the old.
                stamp = message.header.stamp_ns
                recorded_at = self.arrival.get(stream, {}).get(stamp)
                if recorded_at is None and stream in self.latency_ns:
                    recorded_at = stamp + self.latency_ns[stream]
                if recorded_at is not None:
                    t_ns = max(t_ns, recorded_at)
            for subscriber, port in subscribers:
                self._push(t_ns, _DELIVERY, self._delivery(subscriber, port, message))

    def _delivery(self, node: Node, port: str, message: Message) -> Callable[[], None]:
        def deliver() -> None:
            self._publish(node, node.on_input(port, message, self.now_ns))

        return deliver

    def run(
        self,
        messages: MessageReader,
        progress: Callable[[int], None] | None = None,
    ) -> RerunResult:
        from shared.messages import MessageError, decode

        topics = {self.streams[s]: s for s in self.feeds}
        if not topics:
            raise ReplayError(f"--rerun {','.join(self.names)}: the recording holds none of their inputs")
        inputs: Counter[str] = Counter()
        rejected: Counter[str] = Counter()
        frames = 0
        first: int | None = None
        last = 0
        start = time.perf_counter()
        try:
            for message in messages(list(topics)):
                t = message.log_time_ns
                if first is None:
                    first = self.now_ns = t
                    self._start(t)
                # Everything before this instant first; at this instant every recorded delivery
                # is queued before any event runs (deliveries before timers, as in the executor).
                self._run_until(t, inclusive=False)
                self.now_ns = last = t
                stream = topics[message.topic]
                for node, port, model in self.feeds[stream]:
                    try:
                        decoded = decode(model, message.data)
                    except MessageError:  # as over Zenoh: counted, never delivered
                        rejected[stream] += 1
                        break
                    inputs[stream] += 1
                    frames += int(port == "frame")
                    self._push(t, _DELIVERY, self._delivery(node, port, decoded))
                if progress is not None:
                    progress(1)
            self._run_until(last, inclusive=True)
        finally:
            for node in self.nodes:
                node.close()
        return RerunResult(
            services=self.names,
            inputs=inputs,
            rejected=rejected,
            outputs=self.outputs,
            recorded=self.recorded,
            frames=frames,
            wall_time_s=time.perf_counter() - start,
            sim_span_s=0.0 if first is None else (last - first) / NS,
        )

    def _start(self, t_ns: int) -> None:
        """As the executor starts a graph: every start, then every graph-ready, then the timers."""
        for node in self.nodes:
            self._publish(node, node.start(t_ns))
        for node in self.nodes:
            self._publish(node, node.on_graph_ready(t_ns))
        for node in self.nodes:
            if node.rate_hz is not None:
                self._schedule_timer(node, *self._first_tick(node, t_ns))


def parse_rerun(text: str) -> list[str]:
    names = [n.strip() for n in text.split(",") if n.strip()]
    if not names:
        raise ReplayError(f"--rerun: name the services to re-run: {', '.join(RERUNNABLE)}")
    unknown = [n for n in names if n not in RERUNNABLE]
    if unknown:
        raise ReplayError(
            f"--rerun: {', '.join(repr(n) for n in unknown)} cannot be re-run offline; "
            f"the services that can: {', '.join(RERUNNABLE)}"
        )
    return [n for n in RERUNNABLE if n in names]  # graph order, each once


def rerun(
    info: RecordingInfo,
    messages: MessageReader,
    graph: GraphConfig,
    services: Sequence[str],
    show_progress: bool = False,
) -> RerunResult:
    """Re-run ``services`` on the recording (see the module docstring)."""
    from tqdm import tqdm

    engine = _Rerun(info, graph, services)
    engine.read_recorded_outputs(messages)
    total = sum(info.counts.get(info.streams()[s], 0) for s in engine.feeds)
    with tqdm(total=total, desc="re-running", disable=not show_progress, mininterval=0.5, unit="msg") as bar:
        return engine.run(messages, bar.update)


# --- how the new outputs differ ---------------------------------------------------------------------

POINT_FIELDS = (("u", "px"), ("v", "px"), ("Z", "m"))
XI_FIELDS = (("r", "m"), ("beta", "rad"), ("alpha", "rad"), ("delta", "m"))


def _stats(values: list[float], unit: str) -> dict[str, Any]:
    a = np.asarray([v for v in values if math.isfinite(v)], dtype=float)
    if a.size == 0:
        return {"unit": unit, "n": 0, "median": None, "p95": None, "max": None}
    return {
        "unit": unit,
        "n": int(a.size),
        "median": float(np.median(a)),
        "p95": float(np.percentile(a, 95)),
        "max": float(a.max()),
    }


def _xi_diffs(a: np.ndarray, b: np.ndarray) -> list[float]:
    d = np.abs(np.asarray(a, float) - np.asarray(b, float))
    for i in (1, 2):  # beta and alpha are angles: the short way round
        d[i] = abs((float(a[i]) - float(b[i]) + math.pi) % (2 * math.pi) - math.pi)
    return [float(x) for x in d]


def _agreement(recorded: bool, rerun: bool) -> str:
    if recorded and rerun:
        return "both"
    if recorded or rerun:
        return "recorded_only" if recorded else "rerun_only"
    return "neither"


def compare_measurements(
    recorded: Sequence[ContourMeasurement], new: Sequence[ContourMeasurement]
) -> dict[str, Any]:
    """Matched by capture stamp (each frame's measurement)."""
    old = {m.header.stamp_ns: m for m in recorded}
    fresh = {m.header.stamp_ns: m for m in new}
    matched = sorted(set(old) & set(fresh))
    contact: Counter[str] = Counter()
    diffs: dict[str, list[float]] = {}
    for stamp in matched:
        a, b = old[stamp], fresh[stamp]
        contact[_agreement(a.contact, b.contact)] += 1
        if not (a.contact and b.contact):
            continue
        for point in ("s1", "s2"):
            for i, (name, _) in enumerate(POINT_FIELDS):
                diffs.setdefault(f"{point}_{name}", []).append(
                    abs(float(getattr(a, point)[i] - getattr(b, point)[i]))
                )
        for (name, _), d in zip(XI_FIELDS, _xi_diffs(a.xi, b.xi), strict=True):
            diffs.setdefault(f"xi_{name}", []).append(d)
    units = {f"{p}_{n}": u for p in ("s1", "s2") for n, u in POINT_FIELDS} | {
        f"xi_{n}": u for n, u in XI_FIELDS
    }
    agree = contact["both"] + contact["neither"]
    return {
        "match": "capture stamp",
        "recorded": len(recorded),
        "rerun": len(new),
        "matched": len(matched),
        "only_recorded": len(set(old) - set(fresh)),
        "only_rerun": len(set(fresh) - set(old)),
        "contact": {
            "agreement": agree / len(matched) if matched else None,
            "both": contact["both"],
            "neither": contact["neither"],
            "recorded_only": contact["recorded_only"],
            "rerun_only": contact["rerun_only"],
            "recorded_in_contact": sum(m.contact for m in recorded),
            "rerun_in_contact": sum(m.contact for m in new),
        },
        "abs_diff": {name: _stats(diffs.get(name, []), unit) for name, unit in units.items()},
        "processing_time_ms": {
            "recorded_median": _median_ms([m.processing_time_s for m in recorded]),
            "rerun_median": _median_ms([m.processing_time_s for m in new]),
        },
        "methods": {
            "recorded": sorted({m.method for m in recorded}),
            "rerun": sorted({m.method for m in new}),
        },
    }


def _median_ms(values: list[float]) -> float | None:
    return float(np.median(values) * 1e3) if values else None


def compare_estimates(
    recorded: Sequence[FeatureEstimate], new: Sequence[FeatureEstimate], rate_hz: float | None
) -> dict[str, Any]:
    """Matched by stamp: the nearest recorded estimate within half a period (an estimate is
    stamped at its tick; over Zenoh the ticks jitter)."""
    from shared.tactile_model import XI

    tolerance = round(NS / rate_hz / 2) if rate_hz else 0
    old = sorted(recorded, key=lambda m: m.header.stamp_ns)
    stamps = np.array([m.header.stamp_ns for m in old], dtype=np.int64)
    pairs: list[tuple[FeatureEstimate, FeatureEstimate]] = []
    used: set[int] = set()
    for b in new:
        if stamps.size == 0:
            break
        s = b.header.stamp_ns
        i = int(np.searchsorted(stamps, s))
        best = min((j for j in (i - 1, i) if 0 <= j < stamps.size), key=lambda j: abs(int(stamps[j]) - s))
        if abs(int(stamps[best]) - s) <= tolerance and best not in used:
            used.add(best)
            pairs.append((old[best], b))
    initialized: Counter[str] = Counter()
    diffs: dict[str, list[float]] = {}
    for a, b in pairs:
        initialized[_agreement(a.initialized, b.initialized)] += 1
        if a.initialized and b.initialized:
            for (name, _), d in zip(XI_FIELDS, _xi_diffs(a.x[XI], b.x[XI]), strict=True):
                diffs.setdefault(f"xi_{name}", []).append(d)
    agree = initialized["both"] + initialized["neither"]
    return {
        "match": f"stamp (within {tolerance / 1e6:g} ms)",
        "recorded": len(recorded),
        "rerun": len(new),
        "matched": len(pairs),
        "only_recorded": len(recorded) - len(pairs),
        "only_rerun": len(new) - len(pairs),
        "initialized": {
            "agreement": agree / len(pairs) if pairs else None,
            "both": initialized["both"],
            "neither": initialized["neither"],
            "recorded_only": initialized["recorded_only"],
            "rerun_only": initialized["rerun_only"],
        },
        "abs_diff": {f"xi_{name}": _stats(diffs.get(f"xi_{name}", []), unit) for name, unit in XI_FIELDS},
    }


def rerun_summary(
    result: RerunResult, info: RecordingInfo, graph: GraphConfig, graph_source: str
) -> dict[str, Any]:
    streams: dict[str, Any] = {}
    for stream, new in result.outputs.items():
        recorded = [m for _, m in result.recorded.get(stream, [])]
        if stream == "segmenter/measurement":
            streams[stream] = compare_measurements(recorded, new)  # type: ignore[arg-type]
        elif stream == "estimator/estimate":
            streams[stream] = compare_estimates(recorded, new, graph.estimator.rate_hz)  # type: ignore[arg-type]
    wall = max(result.wall_time_s, 1e-9)
    seg = graph.segmenter
    return {
        "recording": str(info.path),
        "graph": graph_source,
        "services": result.services,
        "segmenter": {"method": seg.method, "weights": seg.weights, "device": seg.device}
        if "segmenter" in result.services
        else None,
        "estimator": {
            "rate_hz": graph.estimator.rate_hz,
            "delayed_update": graph.estimator.delayed_update,
            "ekf": graph.estimator.ekf,
        }
        if "estimator" in result.services
        else None,
        "inputs": dict(result.inputs),
        "rejected_inputs": dict(result.rejected),
        "recording_span_s": result.sim_span_s,
        "wall_time_s": result.wall_time_s,
        "speed_x": result.sim_span_s / wall,
        "frames": result.frames,
        "frames_per_second": result.frames / wall if result.frames else None,
        "streams": streams,
    }


def write_diff_csv(summary: dict[str, Any], path: Path) -> None:
    """One row per output stream and field: the absolute differences' statistics."""
    with path.open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["stream", "field", "unit", "n", "median", "p95", "max"])
        for stream, report in summary["streams"].items():
            for name, s in report["abs_diff"].items():
                writer.writerow(
                    [
                        stream,
                        name,
                        s["unit"],
                        s["n"],
                        *("" if s[k] is None else f"{s[k]:.6g}" for k in ("median", "p95", "max")),
                    ]
                )


# --- the command ------------------------------------------------------------------------------------


def add_commands(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "replay",
        help="publish a recording on the bus (the pipeline runs on it live), or re-run the segmenter "
        "and the estimator on it offline",
        # The module's docstring but its first and last paragraphs, in plain quotes.
        description=__doc__.split("\n\n", 1)[1].rsplit("\n\n", 1)[0].replace("``", "'"),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("file", metavar="FILE", help="an MCAP recording (the logger's)")
    p.add_argument(
        "--config",
        default=None,
        help="the graph: live, the bus to join (default config/sim.toml); --rerun, the services' "
        "settings (default: the recording's graph)",
    )
    pace = p.add_mutually_exclusive_group()
    pace.add_argument(
        "--rate", type=float, default=None, help="speed factor: 2 replays twice as fast (default 1)"
    )
    pace.add_argument("--max", action="store_true", help="as fast as possible")
    p.add_argument(
        "--keys",
        nargs="+",
        default=None,
        metavar="PATTERN",
        help="only the keys matching one of these (Zenoh's * and **; 'vbt/...', or 'service/stream' "
        "under the robot)",
    )
    p.add_argument("--loop", action="store_true", help="start again from the beginning at the end")
    p.add_argument("--robot", default=None, help="the robot to publish as (default: the recording's)")
    p.add_argument(
        "--restamp",
        action="store_true",
        help="shift the stamps so the first message is stamped now (for a live estimator or controller)",
    )
    p.add_argument(
        "--allow-commands",
        action="store_true",
        help="replay the command keys (twist, safety, resume) too; refused while a bridge is alive",
    )
    p.add_argument(
        "--rerun",
        default=None,
        metavar="SERVICES",
        help="offline: re-run these (segmenter, estimator, comma-separated) on the recorded inputs",
    )
    p.add_argument("--out", default=None, help="--rerun: where summary.json and diff.csv go")
    p.set_defaults(func=cmd_replay)


def _say(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def cmd_replay(args: argparse.Namespace) -> int:
    from services.graph import load_graph
    from shared.bus import BusError, OpenCancelledError
    from shared.pipeline.config import check_robot_name

    try:
        live_options = [
            name
            for name, given in (
                ("--rate", args.rate is not None),
                ("--max", args.max),
                ("--keys", args.keys is not None),
                ("--loop", args.loop),
                ("--robot", args.robot is not None),
                ("--restamp", args.restamp),
                ("--allow-commands", args.allow_commands),
            )
            if given
        ]
        if args.rerun is not None:
            if live_options:
                raise ReplayError(
                    f"--rerun runs offline: {', '.join(live_options)} belong to the live replay"
                )
            if args.out is None:
                raise ReplayError("--rerun needs --out DIR (where summary.json and diff.csv go)")
            return _cmd_rerun(args)
        if args.out is not None:
            raise ReplayError("--out is for --rerun; the live replay writes nothing")
        rate = None if args.max else (1.0 if args.rate is None else args.rate)
        if rate is not None and not (math.isfinite(rate) and rate > 0):
            raise ReplayError(f"--rate must be a positive number, got {args.rate:g}")
        info, messages = read_recording(args.file)
        graph = load_graph(args.config)
        robot = check_robot_name(args.robot or recorded_robot(info) or graph.robot)
        stats = replay_live(
            info,
            messages,
            graph,
            robot,
            args.keys,
            rate,
            args.loop,
            args.restamp,
            say=_say,
            allow_commands=args.allow_commands,
        )
    except ValueError as error:  # ReplayError, a bad graph, a bad robot name
        _say(f"vbt replay: {error}")
        return BAD_INPUT
    except OpenCancelledError:
        _say("vbt replay: interrupted while joining the bus")
        return 0
    except BusError as error:
        _say(f"vbt replay: {_zenoh_text(error)}")
        return 1
    late = (
        f"; late by median {1e3 * float(np.median(stats.lateness_s)):.2f} ms, "
        f"p99 {1e3 * float(np.percentile(stats.lateness_s, 99)):.2f} ms"
        if stats.lateness_s
        else ""
    )
    _say(
        f"{'interrupted: ' if stats.interrupted else ''}replayed {stats.messages} messages "
        f"({stats.bytes / 1e6:.2f} MB) on {len(stats.published)} keys in {stats.elapsed_s:.2f} s"
        f"{f', {stats.passes} passes' if stats.passes > 1 else ''}{late}"
    )
    return 0


def _cmd_rerun(args: argparse.Namespace) -> int:
    from services.graph import load_graph

    services = parse_rerun(args.rerun)
    info, messages = read_recording(args.file)
    if args.config is not None:
        graph, source = load_graph(args.config), str(Path(args.config))
    else:
        graph, source = recording_graph(info), "the recording's"
    out = Path(args.out)
    result = rerun(info, messages, graph, services, show_progress=sys.stderr.isatty())
    summary = rerun_summary(result, info, graph, source)
    out.mkdir(parents=True, exist_ok=True)
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    write_diff_csv(summary, out / "diff.csv")
    fps = summary["frames_per_second"]
    _say(
        f"re-ran {', '.join(services)} on {summary['recording_span_s']:.2f} s of recording in "
        f"{result.wall_time_s:.2f} s ({summary['speed_x']:.1f} x real time"
        + (f", {fps:.1f} frames/s" if fps else "")
        + ")"
    )
    for stream, report in summary["streams"].items():
        _say(f"  {stream}: {_report_line(report)}")
    _say(f"results in {out}/summary.json and {out}/diff.csv")
    return 0


def _report_line(report: dict[str, Any]) -> str:
    """One stream's comparison in a line: counts, agreement, the median differences of xi."""
    agreement_of = "contact" if "contact" in report else "initialized"
    agreement = report[agreement_of]["agreement"]
    text = f"{report['rerun']} new, {report['recorded']} recorded, {report['matched']} matched"
    if agreement is not None:
        text += f", {agreement_of} agrees on {100 * agreement:.1f} %"
    scale = {"m": (1e3, "mm"), "rad": (1e3, "mrad"), "px": (1.0, "px")}
    medians = [
        f"{name} {s['median'] * scale[s['unit']][0]:.3g} {scale[s['unit']][1]}"
        for name, s in report["abs_diff"].items()
        if name.startswith("xi_") and s["n"]
    ]
    return text + (f"; median |difference|: {', '.join(medians)}" if medians else "")
