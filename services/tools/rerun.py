"""`vbt replay FILE --rerun SERVICES`: the segmenter and the estimator re-run offline on a recording.

The named services' nodes are built from a graph (the recording's, or ``--config``) and run by
the in-process executor (:class:`shared.pipeline.sim_executor.SimExecutor`: a simulated clock,
deliveries before timers at one instant, one policy for a handler that raises), as fast as the
CPU allows, with two nodes of this module beside them:

- the recording (:class:`_RecordedInputs`), which publishes each recorded input of the re-run
  nodes (frames and joint states; the recorded measurements for an estimator without its
  segmenter) at its recorded log time: on a timer, each tick the inputs of the next
  ``INPUT_WINDOW_S`` with the delay to their log time, so that only that window is in memory;
- the arrival (:class:`_Arrival`), between a re-run node and the re-run nodes that read it: a
  new measurement reaches the estimator when the recorded one of the same frame did (else after
  the recorded median capture-to-arrival latency).

The ports of the re-run nodes that read the recording or another re-run node are wired to these
two instead. The executor's clock starts on the grid of the recorded estimates (an estimate is
stamped at its tick), at the tick at or before the first input, so the estimator ticks when the
recorded one did. The comparison with the recorded outputs is services/tools/rerun_compare.py.
"""

from __future__ import annotations

import math
import time
from collections import Counter
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np
from tqdm import tqdm

from services.graph import GraphConfig, build_node
from services.tools.replay_recording import ReplayError, bus_topics, recorded_streams
from shared.messages import Message, MessageError, decode
from shared.pipeline.node import NS, Emit, Emits, Input, Node, Output
from shared.pipeline.sim_executor import SimExecutor
from shared.recording import RecordedMessage, RecordingError, RecordingIndex
from shared.tactile_model import TactileModel

RERUNNABLE = ("segmenter", "estimator")
INPUT_WINDOW_S = 0.1  # how far ahead the recording's inputs are read and queued
RECORDING_NODE = "recording"  # the service names of this module's two nodes (no real service's)
ARRIVAL_NODE = "arrival"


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
    faults: list[str] = field(default_factory=list)  # handlers that raised (the executor's policy)


@dataclass(frozen=True)
class _Feed:
    """A re-run node's port that reads a recorded stream."""

    stream: str  # service/stream, as recorded
    node: Node
    port: str
    message: type[Message]


class _RecordedInputs(Node):
    """Publishes the recorded inputs at their log times (see the module docstring): feed ``i`` on
    its output ``in<i>``. The per-run subclass made by :func:`_recorded_inputs` declares them."""

    service: ClassVar[str] = RECORDING_NODE

    def __init__(
        self,
        messages: Iterator[RecordedMessage],  # in log-time order, the first already taken
        first: RecordedMessage,
        feeds: Mapping[str, list[tuple[int, _Feed]]],  # data key -> (output index, feed)
        streams: Mapping[str, str],  # data key -> service/stream
        progress: Callable[[int], None] | None,
    ) -> None:
        super().__init__(rate_hz=1.0 / INPUT_WINDOW_S)
        self._messages = messages
        self._next: RecordedMessage | None = first
        self._feeds = feeds
        self._streams = streams
        self._progress = progress
        self.inputs_fed: Counter[str] = Counter()
        self.rejected: Counter[str] = Counter()
        self.frames = 0
        self.first_ns = first.log_time
        self.last_ns = first.log_time
        self.done = False  # every recorded input is queued
        self.error: RecordingError | None = None  # the file could not be read on

    def on_timer(self, now_ns: int) -> Emits:
        horizon = now_ns + round(INPUT_WINDOW_S * NS)
        emits: Emits = []
        while self._next is not None and self._next.log_time < horizon:
            message = self._next
            emits += self._emits(message, now_ns)
            self.last_ns = message.log_time
            if self._progress is not None:
                self._progress(1)
            try:
                self._next = next(self._messages, None)
            except RecordingError as error:  # said after the run, as bad input: not a handler's fault
                self.error, self._next = error, None
        self.done = self._next is None
        return emits

    def _emits(self, message: RecordedMessage, now_ns: int) -> Emits:
        stream = self._streams[message.topic]
        delay_s = (message.log_time - now_ns) / NS
        emits = []
        for index, feed in self._feeds[message.topic]:
            try:
                decoded = decode(feed.message, message.data)
            except MessageError:  # as over Zenoh: counted, never delivered
                self.rejected[stream] += 1
                break
            self.inputs_fed[stream] += 1
            self.frames += int(feed.port == "frame")
            emits.append(Emit(f"in{index}", decoded, delay_s))
        return emits


def _recorded_inputs(
    feeds: Sequence[_Feed],
    topics: Mapping[str, str],  # service/stream -> data key
    messages: Iterator[RecordedMessage],
    first: RecordedMessage,
    progress: Callable[[int], None] | None,
) -> _RecordedInputs:
    """The recording's node for these feeds (a node's ports are its class's: a class a run)."""
    declared = {f"in{i}": Output(feed.message) for i, feed in enumerate(feeds)}

    class RecordedInputs(_RecordedInputs):
        outputs: ClassVar[Mapping[str, Output]] = declared

    by_topic: dict[str, list[tuple[int, _Feed]]] = {}
    for i, feed in enumerate(feeds):
        by_topic.setdefault(topics[feed.stream], []).append((i, feed))
    streams = {topics[feed.stream]: feed.stream for feed in feeds}
    return RecordedInputs(messages, first, by_topic, streams, progress)


class _Arrival(Node):
    """Passes each message of re-run stream ``i`` (port ``in<i>``) on as ``out<i>`` when the
    recorded one of the same stamp arrived (else after the recorded median latency), never before
    it was published. The per-run subclass made by :func:`_arrival` declares the ports."""

    service: ClassVar[str] = ARRIVAL_NODE

    def __init__(
        self,
        sources: Mapping[str, str],
        arrival: Mapping[str, Mapping[int, int]],  # stream -> stamp -> recorded log time
        latency_ns: Mapping[str, int],  # stream -> recorded median capture-to-arrival
    ) -> None:
        super().__init__(None, sources)
        self._arrival = arrival
        self._latency_ns = latency_ns

    def on_input(self, port: str, message: Message, now_ns: int) -> Emits:
        stream = self.sources[port]
        stamp = message.header.stamp_ns
        at = self._arrival.get(stream, {}).get(stamp)
        if at is None and stream in self._latency_ns:
            at = stamp + self._latency_ns[stream]
        delay_s = max(0, at - now_ns) / NS if at is not None else 0.0
        # A copy: the executor numbers and signs what each node publishes in its header.
        copy = message.model_copy(update={"header": message.header.model_copy()})
        return [Emit(f"out{port.removeprefix('in')}", copy, delay_s)]


def _arrival(
    streams: Mapping[str, type[Message]],  # service/stream -> its message type
    arrival: Mapping[str, Mapping[int, int]],
    latency_ns: Mapping[str, int],
) -> _Arrival:
    """The arrival node for these re-run streams: stream ``i`` in on ``in<i>``, out on ``out<i>``."""
    names = list(streams)
    declared_inputs = {f"in{i}": Input(streams[s], s) for i, s in enumerate(names)}
    declared_outputs = {f"out{i}": Output(streams[s]) for i, s in enumerate(names)}

    class Arrival(_Arrival):
        inputs: ClassVar[Mapping[str, Input]] = declared_inputs
        outputs: ClassVar[Mapping[str, Output]] = declared_outputs

    return Arrival({f"in{i}": s for i, s in enumerate(names)}, arrival, latency_ns)


class _RerunGraph:
    """The named nodes, wired to the recording and to each other through this module's nodes."""

    def __init__(self, recording: RecordingIndex, graph: GraphConfig, services: Sequence[str]) -> None:
        self.recording = recording
        self.topics = bus_topics(recording)
        self.streams = recorded_streams(self.topics)  # service/stream -> data key
        model = TactileModel()
        self.nodes: list[Node] = []
        for name in services:
            try:
                self.nodes.append(build_node(name, graph, model))
            except Exception as error:  # the graph's settings (weights that do not load): its input
                self.close()
                raise ReplayError(
                    f"--rerun: cannot build the {name}: {type(error).__name__}: {error}"
                ) from None
        self.names = [n.service for n in self.nodes]
        # Where each port's messages come from: a re-run node's output, or the recording.
        self.internal: dict[str, list[tuple[Node, str]]] = {}
        self.feeds: list[_Feed] = []
        for node in self.nodes:
            for port, source in node.sources.items():
                spec = node.inputs[port]
                if source.split("/")[0] in self.names:
                    self.internal.setdefault(source, []).append((node, port))
                elif source in self.streams:
                    self.feeds.append(_Feed(source, node, port, spec.message))
                elif spec.required:
                    self.close()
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

    def close(self) -> None:
        for node in self.nodes:
            node.close()

    @property
    def fed_streams(self) -> list[str]:
        return sorted({feed.stream for feed in self.feeds})

    def read_recorded_outputs(self) -> None:
        topics = {self.streams[s]: s for s in self.output_types if s in self.streams}
        for message in self.recording.messages(list(topics)):
            stream = topics[message.topic]
            try:
                decoded = decode(self.output_types[stream], message.data)
            except MessageError:
                continue  # a recorded output that does not decode has nothing to compare with
            self.recorded[stream].append((message.log_time, decoded))
        for stream, items in self.recorded.items():
            self.arrival[stream] = {m.header.stamp_ns: t for t, m in items}
            lags = [t - m.header.stamp_ns for t, m in items]
            if lags:
                self.latency_ns[stream] = int(np.median(lags))

    def clock_start_ns(self, first_ns: int) -> int:
        """Where the simulated clock starts: the tick of the recorded estimates' grid at or before
        the first input (the executor's timers tick from its epoch), else the first input."""
        for node in self.nodes:
            if node.rate_hz is None:
                continue
            stamps = [
                m.header.stamp_ns
                for stream in node.outputs
                for _, m in self.recorded.get(f"{node.service}/{stream}", ())
            ]
            if not stamps:
                return first_ns
            anchor, period_ns = min(stamps), NS / node.rate_hz
            epoch = anchor + round(math.floor((first_ns - anchor) / period_ns + 1e-9) * period_ns)
            # A recording logged within a period of 1970 (a synthetic one): no grid before it.
            return epoch if epoch >= 0 else first_ns
        return first_ns

    def run(self, progress: Callable[[int], None] | None = None) -> RerunResult:
        topics = sorted({self.streams[s] for s in self.fed_streams})
        if not topics:
            self.close()
            raise ReplayError(f"--rerun {','.join(self.names)}: the recording holds none of their inputs")
        messages = self.recording.messages(topics)
        start = time.perf_counter()
        try:
            first = next(messages, None)
        except RecordingError:
            self.close()
            raise
        if first is None:  # channels without messages: nothing to re-run
            self.close()
            return self._result(Counter(), Counter(), 0, time.perf_counter() - start, 0.0, [])
        source = _recorded_inputs(self.feeds, self.streams, messages, first, progress)
        for i, feed in enumerate(self.feeds):
            feed.node.sources[feed.port] = f"{RECORDING_NODE}/in{i}"
        relays: list[Node] = []
        if self.internal:
            arrival = _arrival(
                {s: self.output_types[s] for s in self.internal}, self.arrival, self.latency_ns
            )
            for i, stream in enumerate(arrival.sources.values()):
                for node, port in self.internal[stream]:
                    node.sources[port] = f"{ARRIVAL_NODE}/out{i}"
            relays.append(arrival)
        epoch = self.clock_start_ns(first.log_time)
        executor = SimExecutor([source, *self.nodes, *relays], epoch_ns=epoch)
        executor.tap(self._collect)
        try:
            # Until the recording's inputs are all queued, then up to the last one's log time.
            executor.run((self.recording.end_ns - epoch) / NS, stop=lambda: source.done)
            executor.run((source.last_ns - epoch) / NS)
        finally:
            executor.close()
        if source.error is not None:
            raise source.error
        return self._result(
            source.inputs_fed,
            source.rejected,
            source.frames,
            time.perf_counter() - start,
            (source.last_ns - source.first_ns) / NS,
            executor.faults,
        )

    def _collect(self, stream: str, message: Message, t_ns: int) -> None:
        if stream in self.outputs:
            self.outputs[stream].append(message)

    def _result(
        self,
        inputs: Counter[str],
        rejected: Counter[str],
        frames: int,
        wall_time_s: float,
        sim_span_s: float,
        faults: list[str],
    ) -> RerunResult:
        return RerunResult(
            services=self.names,
            inputs=inputs,
            rejected=rejected,
            outputs=self.outputs,
            recorded=self.recorded,
            frames=frames,
            wall_time_s=wall_time_s,
            sim_span_s=sim_span_s,
            faults=list(faults),
        )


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
    recording: RecordingIndex,
    graph: GraphConfig,
    services: Sequence[str],
    show_progress: bool = False,
) -> RerunResult:
    """Re-run ``services`` on the recording (see the module docstring)."""
    engine = _RerunGraph(recording, graph, services)
    try:
        engine.read_recorded_outputs()
    except RecordingError:
        engine.close()
        raise
    counts = recording.counts()
    total = sum(counts.get(engine.streams[s], 0) for s in engine.fed_streams)
    with tqdm(total=total, desc="re-running", disable=not show_progress, mininterval=0.5, unit="msg") as bar:
        return engine.run(bar.update)
