"""Everything Zenoh: key names, sessions, logging, typed publishers and subscribers, liveliness,
queries. Its public names are exposed here (``from shared.bus import open_session, data_key``).

- :mod:`shared.bus.keys`: the key scheme (``vbt/<robot>/<service>/<stream>``, ...), built and parsed;
- :mod:`shared.bus.session`: each role's Zenoh configuration, and opening a session;
- :mod:`shared.bus.security`: its credentials, certificates and access control;
- :mod:`shared.bus.logs`: :func:`log` (stderr, and the bus in a service), the exit watchdog;
- :mod:`shared.bus.pubsub`: typed publishers and subscribers, the bounded sample queue;
- :mod:`shared.bus.watch`: liveliness (which services, and which sessions, are up);
- :mod:`shared.bus.query`: a service's health and requests (``vbt resume``).
"""

from __future__ import annotations

from shared.bus.keys import (
    ALIVE,
    HEALTH,
    KEY_ROOT,
    LOG_STREAM,
    alive_key,
    alive_pattern,
    check_name,
    check_service_name,
    check_stream_name,
    data_key,
    health_key,
    parse_data_key,
    request_key,
    robot_pattern,
    robot_prefix,
    session_key,
    session_pattern,
    source_key,
)
from shared.bus.logs import (
    EXIT_DEADLINE_S,
    LogPublisher,
    LogSink,
    OnceLog,
    exit_watchdog,
    install_log_sink,
    log,
    set_watchdog_status,
)
from shared.bus.pubsub import (
    STREAM_QOS,
    Publisher,
    RateMeter,
    RawSample,
    RawSubscriber,
    SampleQueue,
    Subscriber,
    subscribe_robot,
)
from shared.bus.query import pack_answer, query_all_health, query_health, request
from shared.bus.session import (
    RETRY_PERIOD_INIT_MS,
    RETRY_PERIOD_MAX_MS,
    SIGNAL_POLL_S,
    BusError,
    OpenCancelledError,
    Role,
    describe_session,
    open_session,
    zenoh_config,
)
from shared.bus.watch import AliveWatcher, SessionWatcher, alive_services

__all__ = [
    "ALIVE",
    "EXIT_DEADLINE_S",
    "HEALTH",
    "KEY_ROOT",
    "LOG_STREAM",
    "RETRY_PERIOD_INIT_MS",
    "RETRY_PERIOD_MAX_MS",
    "SIGNAL_POLL_S",
    "STREAM_QOS",
    "AliveWatcher",
    "BusError",
    "LogPublisher",
    "LogSink",
    "OnceLog",
    "OpenCancelledError",
    "Publisher",
    "RateMeter",
    "RawSample",
    "RawSubscriber",
    "Role",
    "SampleQueue",
    "SessionWatcher",
    "Subscriber",
    "alive_key",
    "alive_pattern",
    "alive_services",
    "check_name",
    "check_service_name",
    "check_stream_name",
    "data_key",
    "describe_session",
    "exit_watchdog",
    "health_key",
    "install_log_sink",
    "log",
    "open_session",
    "pack_answer",
    "parse_data_key",
    "query_all_health",
    "query_health",
    "request",
    "request_key",
    "robot_pattern",
    "robot_prefix",
    "session_key",
    "session_pattern",
    "set_watchdog_status",
    "source_key",
    "subscribe_robot",
    "zenoh_config",
]
