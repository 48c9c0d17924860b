"""What an operator controls from the Foxglove live view (`vbt up --foxglove`): Stop and Resume as
services (Foxglove's Service Call panel), and the graph's parameters, read-only (its Parameters
panel).

- ``/<robot>/stop`` and ``/<robot>/resume``: a request is JSON (``{}``), the response JSON
  ``{"success": bool, "message": str}``, the same answer `vbt resume` prints. Each call goes
  through :func:`services.tools.operator.operator_request` on a session of the live view's own,
  opened as `vbt resume` opens one (as the ``operator`` user), so that the router's
  access control applies to it as to `vbt resume`. A call that cannot reach the controller fails
  with the reason, and the arm is left as it is (stopped, if it was).
- Parameters: every value of the graph file, flattened to ``section.key`` (``controller.rate_hz``),
  as the graph that runs has them. A client's change is refused: the answer is the unchanged value
  (a parameter that changed under a running pipeline would differ from the recording's metadata).
"""

from __future__ import annotations

import json
import threading
from collections.abc import Callable
from typing import Any

import foxglove
from foxglove.websocket import (
    Capability,
    Client,
    MessageSchema,
    Parameter,
    ServerListener,
    Service,
    ServiceRequest,
    ServiceSchema,
)

from services.tools.operator import operator_request
from shared.access import OPERATOR_USER
from shared.bus import open_session
from shared.pipeline.config import BusConfig

ENCODING = "json"
MAX_REQUEST_BYTES = 1024
REQUEST_SCHEMA = {"type": "object", "properties": {}, "additionalProperties": False}
RESPONSE_SCHEMA = {
    "type": "object",
    "properties": {"success": {"type": "boolean"}, "message": {"type": "string"}},
    "required": ["success", "message"],
}
Operator = Callable[[str], Any]  # "stop" | "resume" -> services.tools.operator.OperatorAnswer


def flatten(data: Any, prefix: str = "") -> dict[str, Any]:
    """``{"a": {"b": 1}}`` -> ``{"a.b": 1}``; lists of plain values stay lists, other lists are JSON."""
    out: dict[str, Any] = {}
    if isinstance(data, dict):
        for key, value in data.items():
            out.update(flatten(value, f"{prefix}.{key}" if prefix else str(key)))
    elif isinstance(data, list):
        plain = all(isinstance(v, int | float) and not isinstance(v, bool) for v in data)
        out[prefix] = [float(v) for v in data] if plain and data else json.dumps(data)
    elif data is None:
        out[prefix] = "none"  # a parameter value cannot be empty in every client
    else:
        out[prefix] = data
    return out


class SessionOperator:
    """Stop and resume over a session of its own, opened at the first call and kept."""

    def __init__(self, bus: BusConfig, robot: str, timeout_s: float = 2.0) -> None:
        self.bus, self.robot, self.timeout_s = bus, robot, timeout_s
        self._lock = threading.Lock()
        self._session: Any = None
        self._context: Any = None

    def __call__(self, name: str) -> Any:
        with self._lock:  # one call at a time: the controller answers them in turn anyway
            if self._session is None:
                self._context = open_session(self.bus, "tool", user=OPERATOR_USER)  # as vbt resume
                self._session = self._context.__enter__()
            return operator_request(self._session, self.robot, name, self.timeout_s)

    def close(self) -> None:
        with self._lock:
            if self._context is not None:
                self._context.__exit__(None, None, None)
            self._session = self._context = None


class LiveControl(ServerListener):
    """The live view's services and parameters (see the module docstring)."""

    def __init__(self, robot: str, graph_data: dict[str, Any], operator: Operator) -> None:
        super().__init__()
        self.robot = robot
        self.operator = operator
        self.values = flatten(graph_data)
        self.calls = {"stop": 0, "resume": 0}
        self.refused_changes = 0
        schema = ServiceSchema(
            "std_srvs/srv/Trigger",
            request=MessageSchema(encoding=ENCODING, schema=_schema("vbt.TriggerRequest", REQUEST_SCHEMA)),
            response=MessageSchema(encoding=ENCODING, schema=_schema("vbt.TriggerResponse", RESPONSE_SCHEMA)),
        )
        self.services = [
            Service(f"/{robot}/{name}", schema=schema, handler=lambda request, n=name: self._call(n, request))
            for name in ("stop", "resume")
        ]

    capabilities = (Capability.Services, Capability.Parameters)

    def _call(self, name: str, request: ServiceRequest) -> bytes:
        """Foxglove's thread: the operator's request; an exception is the client's error text."""
        self.calls[name] += 1
        payload = bytes(request.payload)
        if len(payload) > MAX_REQUEST_BYTES:
            raise ValueError(f"a request is at most {MAX_REQUEST_BYTES} bytes")
        if payload.strip():
            try:
                body = json.loads(payload)
            except ValueError:
                body = None
            if not isinstance(body, dict) and name != "stop":  # a stop stops whatever its bytes
                raise ValueError("the request is a JSON object ({})")
        result = self.operator(name)  # TimeoutError, BusError: their text goes to the client
        return json.dumps({"success": bool(result.success), "message": str(result.message)}).encode()

    def on_get_parameters(
        self, client: Client, param_names: list[str], request_id: str | None = None
    ) -> list[Parameter]:
        names = param_names or list(self.values)
        return [Parameter(n, value=self.values[n]) for n in names if n in self.values]

    def on_set_parameters(
        self, client: Client, parameters: list[Parameter], request_id: str | None = None
    ) -> list[Parameter]:
        self.refused_changes += len(parameters)  # read-only: every value stays as the graph has it
        return [Parameter(p.name, value=self.values[p.name]) for p in parameters if p.name in self.values]

    def close(self) -> None:
        close = getattr(self.operator, "close", None)
        if close is not None:
            close()


def _schema(name: str, schema: dict[str, Any]) -> foxglove.Schema:
    return foxglove.Schema(name=name, encoding="jsonschema", data=json.dumps(schema).encode())
