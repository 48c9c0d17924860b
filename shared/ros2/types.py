"""The ROS 2 message and service types the pipeline speaks, per distribution, from rosbags.

A :class:`RosTypes` holds one distribution's typestore (``rosbags``' definitions of every
standard message, Kilted's or Jazzy's) with two additions:

- ``vbt_msgs/msg/ContourFeatures``, the project's own message, from ``msg/ContourFeatures.msg``
  beside this module (shipped with the package, for a ROS 2 user to build the same type);
- ``std_srvs/srv/Trigger``'s request and response (rosbags holds messages only), for the
  operator's stop and resume services.

Type hashes are RIHS01 (REP 2011): rosbags' ``hash_rihs01`` for messages. A service's hash is that
of its type description, a struct of ``request_message``, ``response_message`` and
``event_message`` (``<Srv>_Event``: a ``service_msgs/ServiceEventInfo`` and at most one request and
one response), which rosidl builds from the .srv; in that description ServiceEventInfo's
``char[16] client_gid`` is ``uint8[16]`` (rosidl reads a .msg ``char`` as IDL ``uint8``), where
rosbags' own definition keeps ``char``: the service hash uses a copy with the rosidl reading.
"""

from __future__ import annotations

import functools
from importlib import resources
from typing import Any

from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.base import Nodetype

CONTOUR_FEATURES = "vbt_msgs/msg/ContourFeatures"
TRIGGER = "std_srvs/srv/Trigger"
TRIGGER_REQUEST = "std_srvs/srv/Trigger_Request"
TRIGGER_RESPONSE = "std_srvs/srv/Trigger_Response"
_STORES = {"kilted": Stores.ROS2_KILTED, "jazzy": Stores.ROS2_JAZZY}
_SERVICE_EVENT_INFO = "service_msgs/msg/ServiceEventInfo"


def contour_features_msg() -> str:
    """The text of ``ContourFeatures.msg`` as shipped."""
    return resources.files("shared.ros2").joinpath("msg/ContourFeatures.msg").read_text(encoding="utf-8")


def _trigger_types() -> dict[str, Any]:
    base, name, seq = Nodetype.BASE, Nodetype.NAME, Nodetype.SEQUENCE
    return {
        TRIGGER_REQUEST: ([], []),
        TRIGGER_RESPONSE: ([], [("success", (base, ("bool", 0))), ("message", (base, ("string", 0)))]),
    }, {
        "std_srvs/srv/Trigger_Event": (
            [],
            [
                ("info", (name, _SERVICE_EVENT_INFO)),
                ("request", (seq, ((name, TRIGGER_REQUEST), 1))),
                ("response", (seq, ((name, TRIGGER_RESPONSE), 1))),
            ],
        ),
        TRIGGER: (
            [],
            [
                ("request_message", (name, TRIGGER_REQUEST)),
                ("response_message", (name, TRIGGER_RESPONSE)),
                ("event_message", (name, "std_srvs/srv/Trigger_Event")),
            ],
        ),
    }


class RosTypes:
    """One distribution's types (``distro``: "kilted" or "jazzy")."""

    def __init__(self, distro: str) -> None:
        if distro not in _STORES:
            raise ValueError(f"a ROS 2 distribution is one of {', '.join(_STORES)}, got {distro!r}")
        self.distro = distro
        self.store = get_typestore(_STORES[distro])
        messages, service_parts = _trigger_types()
        self.store.register(get_types_from_msg(contour_features_msg(), CONTOUR_FEATURES))
        self.store.register(messages)
        # The service's description, with ServiceEventInfo as rosidl reads it (module docstring).
        self._service_store = get_typestore(_STORES[distro])
        consts, fields = self._service_store.fielddefs[_SERVICE_EVENT_INFO]
        fields = [
            (n, (Nodetype.ARRAY, ((Nodetype.BASE, ("uint8", 0)), d[1][1])) if n == "client_gid" else d)
            for n, d in fields
        ]
        self._service_store.fielddefs[_SERVICE_EVENT_INFO] = (consts, fields)
        self._service_store.register({**messages, **service_parts})

    @functools.cache  # noqa: B019 (a few types, one instance per distribution)
    def type_hash(self, ros_type: str) -> str:
        """The RIHS01 hash of a message or service type: ``RIHS01_<64 hex digits>``."""
        if "/srv/" in ros_type and not ros_type.endswith(("_Request", "_Response")):
            return self._service_store.hash_rihs01(ros_type)
        if ros_type not in self.store.fielddefs:
            raise ValueError(f"{ros_type}: not a type of ROS 2 {self.distro}")
        return self.store.hash_rihs01(ros_type)

    def message(self, ros_type: str, **fields: Any) -> Any:
        """A message object of ``ros_type`` (rosbags' dataclass)."""
        return self.store.types[ros_type](**fields)

    def serialize(self, message: Any, ros_type: str) -> bytes:
        """CDR, little endian, with its 4-byte encapsulation header."""
        return bytes(self.store.serialize_cdr(message, ros_type))

    def deserialize(self, data: bytes | memoryview, ros_type: str) -> Any:
        """The message from CDR; ValueError for bytes that are not one."""
        try:
            return self.store.deserialize_cdr(data, ros_type)
        except Exception as error:  # rosbags raises struct.error, IndexError, its own errors
            raise ValueError(f"not a CDR {ros_type}: {error}") from None


@functools.cache
def ros_types(distro: str = "kilted") -> RosTypes:
    """The types of ``distro``, built once per process."""
    return RosTypes(distro)
