"""The Foxglove live view's Stop and Resume (Foxglove's service calls) and its read-only
parameters, over Foxglove's WebSocket protocol, against a controller on the bus."""

from __future__ import annotations

import json
import os
import struct
import time
from typing import Any

import zenoh

from services.graph import FEATURE_GRAPH, GraphConfig, build_node, load_graph
from services.live_control import flatten
from services.logger import build as build_logger
from shared.bus import query_health
from shared.pipeline.config import BusConfig
from tests.helpers import running
from tests.test_views import WebSocket


def send_binary(ws: WebSocket, data: bytes) -> None:
    mask = os.urandom(4)
    n = len(data)
    head = bytes([0x82]) + (bytes([0x80 | n]) if n < 126 else struct.pack(">BH", 0x80 | 126, n))
    ws.sock.sendall(head + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(data)))


def next_op(ws: WebSocket, op: str | int, timeout_s: float = 20.0) -> Any:
    """The next text message of ``op`` (a JSON object), or binary of opcode ``op`` (its bytes)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        kind, data = ws.receive()
        if kind == 1 and isinstance(op, str):
            message = json.loads(data)
            if message.get("op") == op:
                return message
        if kind == 2 and data and data[0] == op:
            return data
    raise AssertionError(f"no {op!r} from the server")


def call(ws: WebSocket, service_id: int, call_id: int, body: bytes) -> tuple[int, dict[str, Any]]:
    encoding = b"json"
    send_binary(ws, struct.pack("<BIII", 2, service_id, call_id, len(encoding)) + encoding + body)
    deadline = time.monotonic() + 20.0
    while time.monotonic() < deadline:
        kind, data = ws.receive()
        if kind == 2 and data[0] == 3:
            sid, cid, n = struct.unpack_from("<III", data, 1)
            assert (sid, cid) == (service_id, call_id)
            return 0, json.loads(data[13 + n :])
        if kind == 1 and json.loads(data).get("op") == "serviceCallFailure":
            return 1, json.loads(data)
    raise AssertionError("no answer to the service call")


def test_stop_and_resume_from_the_live_view(
    robot: str, bus: BusConfig, tool: zenoh.Session, tmp_path: Any
) -> None:
    data = (
        load_graph(FEATURE_GRAPH)
        .with_changes(scenario="straight-edge", out_dir=str(tmp_path))
        .model_dump(mode="json")
    )
    data.update(robot=robot, bus=bus.model_dump(mode="json"), nodes=[*data["nodes"], "logger"])
    data["logger"].update(foxglove_port=0, views=True)
    graph = GraphConfig.model_validate(data)
    bridge, controller, logger = (
        build_node("bridge", graph),
        build_node("controller", graph),
        build_logger(graph),
    )
    services = ["bridge", "controller", "logger"]
    with running([bridge, controller, logger], robot, bus, services, tool=tool):
        ws = WebSocket(logger.live_port)
        try:
            info = next_op(ws, "serverInfo")
            assert {"services", "parameters"} <= set(info["capabilities"])
            advertised = next_op(ws, "advertiseServices")
            ids = {s["name"]: s["id"] for s in advertised["services"]}
            assert set(ids) == {f"/{robot}/stop", f"/{robot}/resume"}
            kind, answer = call(ws, ids[f"/{robot}/stop"], 1, b"{}")
            assert kind == 0 and answer["success"], answer
            health = query_health(tool, robot, "controller", timeout_s=2.0)
            assert health is not None and health.details["safety"] == "stopped"
            assert health.details["reason"] == "operator"
            assert bridge.latch.latched  # the arm stopped at once
            # A resume: the controller says what blocks it (no contact since the stop), as vbt resume.
            kind, answer = call(ws, ids[f"/{robot}/resume"], 2, b"{}")
            assert kind == 0 and not answer["success"] and "not resumed" in answer["message"], answer
            kind, failure = call(ws, ids[f"/{robot}/resume"], 3, b"[not json")
            assert kind == 1 and "JSON" in failure["message"]
            # Parameters: the graph's, read-only.
            ws.send_text(json.dumps({"op": "getParameters", "parameterNames": [], "id": "a"}))
            values = {p["name"]: p["value"] for p in next_op(ws, "parameterValues")["parameters"]}
            expected = flatten(graph.model_dump(mode="json"))
            assert values["controller.rate_hz"] == expected["controller.rate_hz"] == 50.0
            assert values["robot"] == robot and len(values) == len(expected)
            ws.send_text(
                json.dumps(
                    {
                        "op": "setParameters",
                        "parameters": [{"name": "controller.rate_hz", "value": 5.0}],
                        "id": "b",
                    }
                )
            )
            changed = {p["name"]: p["value"] for p in next_op(ws, "parameterValues")["parameters"]}
            assert changed == {"controller.rate_hz": 50.0}
        finally:
            ws.close()
    assert controller.safety.mode.value == "stopped"
    assert logger._control is not None and logger._control.calls == {"stop": 1, "resume": 2}
