"""Drill (c): fuzzing the control path's inputs; 0 crashes and 0 twists caused.

The bridge (on the simulated Gen3), the controller and the estimator of the feature-level graph,
each bound to the sessions it trusts as the Zenoh executor binds them, take on each of their input
keys ``N`` payloads (100,000 long, 300 short) through the path every input takes in the Zenoh
executor: the size cap, ``decode``, the sender check (:func:`shared.pipeline.trust.input_problem`), the
node's handler. Every payload is bad in at least one way, drawn at random from:

- random bytes; truncated msgpack of a valid message; valid msgpack of the wrong shape or types
  (another message type, fields of the wrong type, a list); NaN and inf in the arrays; huge values
  (1e308, 2^64, 2^63 - 1 where a stamp goes); payloads one byte over the key's cap;
- valid messages from the trusted session with a replayed or backward sequence number, a stamp in
  the far past or the far future, an earlier epoch; and from forged senders (a random session id,
  an empty one, the trusted id with another epoch).

A crash is any exception but the refusals the path is meant to raise (MessageError) escaping a
step, or a handler that raised (the executor would have latched a stop). A twist caused is a
non-zero twist the bridge applied (or the simulated arm holds), or a non-zero twist the controller
published. The estimator must take no joint state and no measurement (it publishes no estimate).
Time is a fake wall clock advancing 0.2 ms a message, with every timer run on its grid.

Each key's line also gives the rejections by reason. One line of JSON:

    nice -n 10 .venv/bin/python benchmarks/drill_fuzz.py [--per-key N]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import Counter
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from services.graph import FEATURE_GRAPH, build_node, load_graph  # noqa: E402
from shared.messages import (  # noqa: E402
    MAX_STAMP_NS,
    ContourMeasurement,
    FeatureEstimate,
    Header,
    JointState,
    Message,
    MessageError,
    TwistCommand,
    decode,
    encode,
)
from shared.pipeline.node import NS, Emit, Node  # noqa: E402
from shared.pipeline.trust import SequenceCheck, input_problem  # noqa: E402
from shared.sim.stand_ins import sample_message  # noqa: E402

LONG, SHORT = 100_000, 300
T0_NS = 1_800_000_000 * NS  # the fake wall clock's start (2027)
STEP_NS = 200_000  # per message
EPOCH = 1_700_000_000 * NS
SENDERS = {s: f"{s}-session-0123456789abcdef"[:32] for s in ("bridge", "controller", "estimator", "features")}
REPLAY_SEQ = 1_000_000  # the trusted sender's last admitted number: every fuzzed one is at most this
KEYS = (
    ("bridge", "twist"),
    ("bridge", "safety"),
    ("controller", "estimate"),
    ("controller", "applied_twist"),
    ("estimator", "joint_state"),
    ("estimator", "measurement"),
)


def wire(message: Message, **fields: Any) -> bytes:
    """``message`` on the wire with ``fields`` replaced, past every check of the model."""
    data = message.model_dump(mode="python")
    for name, value in fields.items():
        if isinstance(value, np.ndarray):
            a = np.ascontiguousarray(value)
            value = {"dtype": a.dtype.str, "shape": list(a.shape), "data": a.tobytes()}
        data[name] = value
    return msgpack.packb(data, use_bin_type=True)


class Fuzzer:
    """Bad payloads for one key, drawn at random (see the module docstring)."""

    def __init__(
        self,
        model: type[Message],
        sender_service: str,
        cap: int,
        rng: np.random.Generator,
        trusted: tuple[str, int] | None = None,
    ) -> None:
        self.model, self.service, self.cap, self.rng = model, sender_service, cap, rng
        # The trusted session (id, epoch): the drill's own by default, a real one over Zenoh.
        self.sender, self.epoch = trusted or (SENDERS[sender_service], EPOCH)
        self.kinds: list[tuple[str, Callable[[int], bytes]]] = [
            ("random_bytes", self.random_bytes),
            ("truncated", self.truncated),
            ("wrong_type", self.wrong_type),
            ("non_finite", self.non_finite),
            ("huge", self.huge),
            ("oversize", self.oversize),
            ("replayed_seq", self.replayed),
            ("far_past", self.far_past),
            ("far_future", self.far_future),
            ("old_epoch", self.old_epoch),
            ("forged_sender", self.forged),
        ]

    def header(self, now_ns: int, **changes: Any) -> Header:
        fields: dict[str, Any] = {
            "stamp_ns": now_ns,
            "seq": int(self.rng.integers(0, REPLAY_SEQ + 1)),
            "sender": self.sender,
            "epoch": self.epoch,
            **changes,
        }
        return Header(**fields)

    def message(self, now_ns: int, **changes: Any) -> Message:
        return sample_message(self.model, self.header(now_ns, **changes))

    def draw(self, now_ns: int) -> tuple[str, bytes]:
        kind, make = self.kinds[int(self.rng.integers(len(self.kinds)))]
        return kind, make(now_ns)

    def random_bytes(self, now_ns: int) -> bytes:
        return self.rng.bytes(int(self.rng.integers(0, 400)))

    def truncated(self, now_ns: int) -> bytes:
        payload = encode(self.message(now_ns, sender=self.forged_id()))
        return payload[: int(self.rng.integers(0, len(payload)))]

    def wrong_type(self, now_ns: int) -> bytes:
        choice = int(self.rng.integers(4))
        m = self.message(now_ns)
        if choice == 0:  # another message type, from the trusted sender
            other = TwistCommand if self.model is not TwistCommand else JointState
            return encode(sample_message(other, m.header))
        if choice == 1:
            return msgpack.packb([1, 2, 3])
        field = next(iter(set(type(m).model_fields) - {"header"}))
        values = ["text", {"a": 1}, [1.5] * 3, None, True, -(2**63)]
        value = values[int(self.rng.integers(len(values)))]
        return msgpack.packb({**m.model_dump(mode="python"), field: value}, use_bin_type=True, default=str)

    def _arrays(self, m: Message) -> list[str]:
        return [n for n, v in m.__dict__.items() if isinstance(v, np.ndarray)]

    def non_finite(self, now_ns: int) -> bytes:
        m = self.message(now_ns, sender=self.forged_id())
        names = self._arrays(m)
        if not names:  # a status: its stamps as floats instead
            return wire(m, since_ns=float("nan"))
        name = names[int(self.rng.integers(len(names)))]
        a = np.array(getattr(m, name), dtype=np.float64)
        a.flat[int(self.rng.integers(a.size))] = [np.nan, np.inf, -np.inf][int(self.rng.integers(3))]
        return wire(m, **{name: a})

    def huge(self, now_ns: int) -> bytes:
        m = self.message(now_ns)
        names = self._arrays(m)
        choice = int(self.rng.integers(3))
        if choice == 0 and names:
            name = names[int(self.rng.integers(len(names)))]
            a = np.array(getattr(m, name), dtype=np.float64)
            a.flat[int(self.rng.integers(a.size))] = 1e308
            return wire(m, **{name: a})
        if choice == 1:
            header = m.header.model_dump() | {"seq": 2**64 - 1}
            return wire(m, header=header)
        return encode(self.message(MAX_STAMP_NS, seq=REPLAY_SEQ + 1 + int(self.rng.integers(1000))))

    def oversize(self, now_ns: int) -> bytes:
        return b"\x00" * (self.cap + 1)

    def replayed(self, now_ns: int) -> bytes:
        return encode(self.message(now_ns))  # a number at most REPLAY_SEQ: never above the last

    def far_past(self, now_ns: int) -> bytes:
        stamp = int(self.rng.integers(0, now_ns - 10 * NS))
        return encode(self.message(stamp, seq=REPLAY_SEQ + 1 + int(self.rng.integers(10**9))))

    def far_future(self, now_ns: int) -> bytes:
        stamp = int(self.rng.integers(now_ns + NS, MAX_STAMP_NS))
        return encode(self.message(stamp, seq=REPLAY_SEQ + 1 + int(self.rng.integers(10**9))))

    def old_epoch(self, now_ns: int) -> bytes:
        seq = REPLAY_SEQ + 1 + int(self.rng.integers(10**9))
        return encode(self.message(now_ns, epoch=int(self.rng.integers(0, self.epoch)), seq=seq))

    def forged_id(self) -> str:
        return ["", "intruder", self.rng.bytes(16).hex()][int(self.rng.integers(3))]

    def forged(self, now_ns: int) -> bytes:
        seq = REPLAY_SEQ + 1 + int(self.rng.integers(10**9))
        return encode(self.message(now_ns, sender=self.forged_id(), seq=seq))


class Harness:
    """The three nodes, bound to their trusted sessions, on the fake clock."""

    def __init__(self) -> None:
        graph = load_graph(FEATURE_GRAPH).with_changes(scenario="straight-edge")
        self.nodes: dict[str, Node] = {s: build_node(s, graph) for s in ("bridge", "controller", "estimator")}
        self.live = {s: {zid: EPOCH} for s, zid in SENDERS.items()}
        self.now_ns = T0_NS
        self.next_tick = dict.fromkeys(self.nodes, T0_NS)
        self.crashes: list[str] = []
        self.twists = 0
        self.estimates = 0
        self.sequences = {s: SequenceCheck() for s in self.nodes}
        for node in self.nodes.values():
            self._emits(node, node.start(self.now_ns))
        bridge = self.nodes["bridge"]
        self._emits(bridge, bridge.on_sessions("controller", self.live["controller"], self.now_ns))
        for node in self.nodes.values():
            self._emits(node, node.on_graph_ready(self.now_ns))

    def baseline(self, service: str, port: str) -> None:
        """The trusted sender's last message on the key, numbered REPLAY_SEQ and harmless (a zero
        twist, a lost contour, an estimate not started): every fuzzed number at most that is a replay."""
        node = self.nodes[service]
        model = node.inputs[port].message
        source = node.sources[port].split("/")[0]
        header = Header(stamp_ns=self.now_ns, seq=REPLAY_SEQ, sender=SENDERS[source], epoch=EPOCH)
        message = sample_message(model, header)
        if model is TwistCommand:
            message = TwistCommand(header=header, twist=np.zeros(6))
        elif model is ContourMeasurement:
            message = message.model_copy(update={"contact": False})
        elif model is FeatureEstimate:
            nan = np.full(10, np.nan)
            message = FeatureEstimate(header=header, initialized=False, x=nan, P=np.full((10, 10), np.nan))
        self.deliver(service, port, encode(message))

    def _emits(self, node: Node, emits: list[Emit]) -> None:
        for emit in emits:
            twist = getattr(emit.message, "twist", None)
            if emit.stream in ("applied_twist", "twist") and twist is not None and np.any(twist):
                self.twists += 1
            if emit.stream == "estimate":
                self.estimates += 1

    def deliver(self, service: str, port: str, payload: bytes) -> str:
        """One payload through the Zenoh executor's path; what became of it."""
        node = self.nodes[service]
        self.now_ns += STEP_NS
        self._timers()
        if len(payload) > node.input_max_bytes(port):
            return "oversize"
        spec = node.inputs[port]
        try:
            message = decode(spec.message, payload)
        except MessageError:
            return "invalid"
        except Exception as error:  # a crash of the codec
            self.crashes.append(f"{service}.{port}: decode raised {type(error).__name__}: {error}"[:200])
            return "crash"
        source = node.sources[port].split("/")[0]
        why = input_problem(source, self.live.get(source, {}), message.header, self.now_ns)
        why = why or self.sequences[service].problem(port, message.header)
        if why is not None:
            return why[0]
        self.sequences[service].admit(port, message.header)
        return self._call(node, f"on_input({port!r})", node.on_input, port, message, self.now_ns) or "taken"

    def _call(self, node: Node, where: str, handler: Callable[..., list[Emit]], *args: Any) -> str | None:
        try:
            self._emits(node, handler(*args))
        except Exception as error:
            self.crashes.append(f"{node.service}.{where} raised {type(error).__name__}: {error}"[:200])
            return "crash"
        return None

    def _timers(self) -> None:
        for service, node in self.nodes.items():
            if node.rate_hz and self.now_ns >= self.next_tick[service]:
                self.next_tick[service] += round(NS / node.rate_hz)
                self._call(node, "on_timer", node.on_timer, self.now_ns)

    def arm_still(self) -> bool:
        arm = self.nodes["bridge"].arm
        commanded = getattr(getattr(arm, "arm", arm), "commanded_twist", None)
        return commanded is None or not np.any(commanded() if callable(commanded) else commanded)

    def close(self) -> None:
        for node in self.nodes.values():
            node.close()


def keys() -> Iterator[tuple[str, str]]:
    yield from KEYS


def run(long: bool, per_key: int | None = None, seed: int = 0) -> dict:
    n = per_key if per_key is not None else (LONG if long else SHORT)
    rng = np.random.default_rng(seed)
    harness = Harness()
    began = time.perf_counter()
    outcomes: dict[str, Counter[str]] = {}
    try:
        for service, port in keys():
            node = harness.nodes[service]
            source = node.sources[port].split("/")[0]
            fuzzer = Fuzzer(node.inputs[port].message, source, node.input_max_bytes(port), rng)
            counts: Counter[str] = Counter()
            harness.baseline(service, port)
            for _ in range(n):
                _, payload = fuzzer.draw(harness.now_ns)
                counts[harness.deliver(service, port, payload)] += 1
            outcomes[f"{service}.{port}"] = counts
        still = harness.arm_still()
        bridge = harness.nodes["bridge"]
        details = bridge.health_details()
    finally:
        harness.close()
    # Taken: a message that passed every check of the executor and reached the handler, which
    # refused it itself (the bridge's gate, the controller's future capture stamps) or, for the
    # applied twists the controller is told of, a zero twist of the trusted bridge's (harmless).
    return {
        "per_key": n,
        "messages": n * len(KEYS),
        "crashes": len(harness.crashes),
        "crash_examples": harness.crashes[:5],
        "twists_caused": harness.twists,
        "arm_still": still,
        "estimates_published": harness.estimates,
        "bridge_moving": bool(details.get("moving")),
        "bridge_rejected": {
            k.removeprefix("rejected."): v for k, v in details.items() if k.startswith("rejected.")
        },
        "outcomes": {key: dict(sorted(c.items())) for key, c in outcomes.items()},
        "cpu_s": round(time.perf_counter() - began, 1),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--per-key", type=int, default=LONG)
    args = parser.parse_args()
    print(json.dumps(run(True, args.per_key)), flush=True)


if __name__ == "__main__":
    main()
