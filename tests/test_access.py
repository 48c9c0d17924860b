"""Access control: the router's default-deny rules from the graph, credentials, mTLS, drill (f)."""

from __future__ import annotations

import importlib.util
import shutil
import stat
import subprocess
import threading
import time
from pathlib import Path
from typing import Any

import pytest

from services.access import graph_wiring, router_acl, with_run_credentials
from services.cli import main as vbt
from services.graph import FEATURE_GRAPH, GraphConfig, load_graph
from shared.access import OPERATOR_USER, REPLAY_USER, STATUS_USER, grants_for, users
from shared.bus import BusError, data_key, open_session, request_key
from shared.bus.security import security_config
from shared.credentials import CredentialsError, password_of, read_credentials, write_credentials
from shared.pipeline.config import BusConfig
from tests.helpers import free_port, wait_until
from vbt_config import CONFIG_DIR

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ("sim.toml", "sim-features.toml", "compose.toml", "real-robot.toml", "ros2.toml")


def _graph(tmp_path: Path, **bus: Any) -> GraphConfig:
    """sim.toml's graph on a free port with access control and a fresh credentials file."""
    data = load_graph(CONFIG_DIR / "sim.toml").model_dump(mode="json")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    credentials = write_credentials(tmp_path / "credentials", users(data["nodes"]))
    data["bus"] |= {
        "connect": [endpoint],
        "router_listen": [endpoint],
        "access_control": True,
        "credentials": str(credentials),
        "connect_timeout_s": 2.0,
    } | bus
    return GraphConfig.model_validate(data)


class Inbox:
    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.payloads: list[bytes] = []

    def __call__(self, sample: Any) -> None:
        with self.lock:
            self.payloads.append(sample.payload.to_bytes())

    def has(self, payload: bytes) -> bool:
        with self.lock:
            return payload in self.payloads


# --- the rules ----------------------------------------------------------------------------------


def test_only_the_controller_puts_commands_and_only_the_operator_resumes() -> None:
    graph = load_graph(CONFIG_DIR / "sim.toml")
    grants = grants_for(graph.robot, graph_wiring(graph))
    assert grants["controller"].put == {"vbt/sim/controller/**"}
    for user, g in grants.items():
        if user not in ("controller", REPLAY_USER):
            assert not any(k.startswith("vbt/sim/controller") or k == "vbt/sim/**" for k in g.put), user
        asks_resume = any(k.endswith("/resume") for k in g.ask)
        assert asks_resume == (user == OPERATOR_USER), user
    assert "vbt/sim/controller/twist" in grants[REPLAY_USER].deny_put
    assert "vbt/sim/controller/safety" in grants[REPLAY_USER].deny_put
    # What the graph wires: the bridge reads the controller's twist, the logger everything.
    assert "vbt/sim/controller/twist" in grants["bridge"].receive
    assert "vbt/sim/**" in grants["logger"].receive
    assert all("vbt/sim/referee/report" in grants[n].receive for n in graph.nodes)  # the run's end
    acl = router_acl(graph)
    assert acl is not None and acl["default_permission"] == "deny"
    assert {s["id"] for s in acl["subjects"]} == set(users(graph.nodes))


def test_only_the_operator_calls_the_ros2_services_and_only_ros2_puts_its_topics() -> None:
    from services.access import ros2_keys

    graph = load_graph(CONFIG_DIR / "ros2.toml")
    keys = ros2_keys(graph)
    assert keys is not None and keys.services and keys.topics
    grants = grants_for(graph.robot, graph_wiring(graph), keys)
    for user, g in grants.items():
        assert bool(g.ask & set(keys.services)) == (user == OPERATOR_USER), user
        assert bool(g.put & set(keys.topics)) == (user == "ros2"), user
        # The ros2 service forwards the operator's requests: it alone beside the operator asks them.
        asks_resume = any(k.endswith("/resume") for k in g.ask)
        assert asks_resume == (user in (OPERATOR_USER, "ros2")), user
    assert ros2_keys(load_graph(CONFIG_DIR / "sim.toml")) is None


@pytest.mark.parametrize("name", SHIPPED)
def test_every_shipped_graph_has_access_control_on(name: str) -> None:
    graph = load_graph(CONFIG_DIR / name)
    assert graph.bus.access_control and graph.bus.mode == "client"
    assert router_acl(graph) is not None


def test_access_control_refuses_peers_and_plain_endpoints_under_tls() -> None:
    with pytest.raises(ValueError, match="peer would bypass"):
        BusConfig(mode="peer", access_control=True)
    with pytest.raises(ValueError, match="every endpoint is tls"):
        BusConfig(access_control=True, tls={"root_ca_certificate": "ca.pem"})


# --- credentials -------------------------------------------------------------------------------


def test_credentials_file_is_private_and_checked(tmp_path: Path) -> None:
    path = write_credentials(tmp_path / "c", ["bridge", "operator"])
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    passwords = read_credentials(path)
    assert set(passwords) == {"bridge", "operator"} and passwords["bridge"] != passwords["operator"]
    assert len(passwords["bridge"]) >= 32
    with pytest.raises(FileExistsError):
        write_credentials(path, ["bridge"])
    with pytest.raises(CredentialsError, match="no credentials for user 'logger'"):
        password_of(path, "logger")
    path.chmod(0o640)
    with pytest.raises(CredentialsError, match="readable by others"):
        read_credentials(path)
    bad = tmp_path / "bad"
    bad.write_text("bridge:x\nno separator here\n")
    bad.chmod(0o600)
    with pytest.raises(CredentialsError, match=r"bad:2: not a 'user:password' line"):
        read_credentials(bad)


def test_vbt_credentials_create(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "secrets" / "credentials"
    assert vbt(["credentials", "create", str(path), "--config", str(CONFIG_DIR / "real-robot.toml")]) == 0
    out = capsys.readouterr().out
    passwords = read_credentials(path)
    assert OPERATOR_USER in passwords and "controller" in passwords and "referee" not in passwords
    assert not any(p in out for p in passwords.values())  # never printed
    assert vbt(["credentials", "create", str(path)]) == 1  # no silent overwrite
    assert read_credentials(path) == passwords
    assert vbt(["credentials", "create", str(path), "--force"]) == 0
    assert read_credentials(path)["controller"] != passwords["controller"]


def test_vbt_up_makes_a_private_credentials_file_per_run(tmp_path: Path, monkeypatch: Any) -> None:
    monkeypatch.delenv("VBT_CREDENTIALS", raising=False)
    graph = load_graph(CONFIG_DIR / "sim.toml")
    run = with_run_credentials(graph, tmp_path / "run")
    path = Path(run.bus.credentials)
    assert path.parent == (tmp_path / "run").resolve() and stat.S_IMODE(path.stat().st_mode) == 0o600
    first = read_credentials(path)
    assert set(first) == set(users(graph.nodes))
    with_run_credentials(graph, tmp_path / "run")  # the next run: new passwords, same place
    assert read_credentials(path)["controller"] != first["controller"]
    # A graph that names its credentials (a real robot's) keeps them.
    named = GraphConfig.model_validate(
        graph.model_dump(mode="json") | {"bus": {**graph.bus.model_dump(), "credentials": str(path)}}
    )
    assert with_run_credentials(named, tmp_path / "other") is named


def test_graph_file_credentials_are_relative_to_the_file(tmp_path: Path) -> None:
    text = (CONFIG_DIR / "sim-features.toml").read_text()
    text = text.replace("access_control = true", 'access_control = true\ncredentials = "secret/creds"', 1)
    (tmp_path / "g.toml").write_text(text)
    assert load_graph(tmp_path / "g.toml").bus.credentials == str(tmp_path.resolve() / "secret/creds")


# --- the router enforces it (one process) ------------------------------------------------------


def test_router_refuses_strangers_and_drops_what_a_user_may_not_send(tmp_path: Path) -> None:
    graph = _graph(tmp_path)
    bus, robot = graph.bus, graph.robot
    wrong = tmp_path / "wrong"
    wrong.write_text("logger:guess\n")
    wrong.chmod(0o600)
    twist, safety = data_key(robot, "controller", "twist"), data_key(robot, "controller", "safety")
    resume = request_key(robot, "controller", "resume")
    with open_session(bus, "router", acl=router_acl(graph)):
        with pytest.raises(BusError, match="cannot join the bus"):
            with open_session(bus.model_copy(update={"access_control": False}), "tool"):
                pass
        with pytest.raises(BusError, match="cannot join the bus as user 'logger'"):
            with open_session(bus.model_copy(update={"credentials": str(wrong)}), "tool", user="logger"):
                pass
        inbox, asked = Inbox(), []
        with (
            open_session(bus, "service", user="bridge") as bridge,
            open_session(bus, "service", user="controller") as controller,
            open_session(bus, "service", user="logger") as logger,
            open_session(bus, "tool", user=STATUS_USER) as status,
            open_session(bus, "tool", user=OPERATOR_USER) as operator,
            open_session(bus, "tool", user=REPLAY_USER) as replay,
        ):
            subscribers = [bridge.declare_subscriber(k, inbox) for k in (twist, safety)]

            def on_resume(query: Any) -> None:
                asked.append(1)
                query.reply(resume, b"\x80")

            queryable = controller.declare_queryable(resume, on_resume)
            # The controller's own command arrives: the channel works.
            assert wait_until(lambda: (controller.put(twist, b"own"), inbox.has(b"own"))[1], 10.0)
            for session, name in ((logger, b"logger"), (status, b"status"), (replay, b"replay")):
                session.put(twist, b"forged by " + name)
                session.put(safety, b"forged by " + name)
            for session in (logger, status):
                assert list(session.get(resume, timeout=0.5)) == []
            controller.put(twist, b"last")  # after the forgeries, on the same route
            assert wait_until(lambda: inbox.has(b"last"), 10.0)
            time.sleep(0.2)
            assert not any(p.startswith(b"forged") for p in inbox.payloads), inbox.payloads
            assert asked == []
            replies = list(operator.get(resume, timeout=5.0))
            assert [r.ok.payload.to_bytes() for r in replies if r.ok is not None] == [b"\x80"] and asked == [
                1
            ]
            queryable.undeclare()
            for subscriber in subscribers:
                subscriber.undeclare()


# --- mTLS ---------------------------------------------------------------------------------------


def _openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True, timeout=60)


def make_certificates(folder: Path, names: list[str]) -> None:
    """A CA and, for each name, a key and a certificate with that common name (the router's also
    names localhost and 127.0.0.1, which the clients verify)."""
    _openssl(
        "req",
        "-x509",
        "-newkey",
        "rsa:2048",
        "-nodes",
        "-keyout",
        "ca.key",
        "-out",
        "ca.pem",
        "-days",
        "2",
        "-subj",
        "/CN=vbt-test-ca",
        cwd=folder,
    )
    for name in names:
        _openssl(
            "req",
            "-newkey",
            "rsa:2048",
            "-nodes",
            "-keyout",
            f"{name}.key",
            "-out",
            f"{name}.csr",
            "-subj",
            f"/CN={name}",
            cwd=folder,
        )
        (folder / f"{name}.ext").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n")
        _openssl(
            "x509",
            "-req",
            "-in",
            f"{name}.csr",
            "-CA",
            "ca.pem",
            "-CAkey",
            "ca.key",
            "-CAcreateserial",
            "-out",
            f"{name}.pem",
            "-days",
            "2",
            "-extfile",
            f"{name}.ext",
            cwd=folder,
        )


@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl command")
def test_mtls_names_subjects_by_certificate(tmp_path: Path) -> None:
    certs = tmp_path / "certs"
    certs.mkdir()
    make_certificates(certs, ["router", "bridge", "controller", "logger"])
    endpoint = f"tls/localhost:{free_port()}"
    tls = {
        "root_ca_certificate": str(certs / "ca.pem"),
        "certificate": str(certs / "{user}.pem"),
        "private_key": str(certs / "{user}.key"),
    }
    graph = _graph(tmp_path, connect=[endpoint], router_listen=[endpoint], tls=tls, credentials="")
    acl = router_acl(graph)
    assert acl is not None and all("cert_common_names" in s for s in acl["subjects"])
    bus, robot = graph.bus, graph.robot
    twist = data_key(robot, "controller", "twist")
    inbox = Inbox()
    with open_session(bus, "router", acl=acl):
        # A user with no certificate of the CA is refused (here: no certificate file at all).
        with pytest.raises(BusError, match="no such certificate"):
            with open_session(bus, "tool", user=STATUS_USER):
                pass
        with (
            open_session(bus, "service", user="bridge") as bridge,
            open_session(bus, "service", user="controller") as controller,
            open_session(bus, "service", user="logger") as logger,
        ):
            subscriber = bridge.declare_subscriber(twist, inbox)
            assert wait_until(lambda: (controller.put(twist, b"own"), inbox.has(b"own"))[1], 10.0)
            logger.put(twist, b"forged")
            controller.put(twist, b"last")
            assert wait_until(lambda: inbox.has(b"last"), 10.0)
            time.sleep(0.2)
            assert not inbox.has(b"forged")
            subscriber.undeclare()


@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl command")
def test_mtls_refuses_a_certificate_of_another_ca(tmp_path: Path) -> None:
    ours, theirs = tmp_path / "ours", tmp_path / "theirs"
    ours.mkdir()
    theirs.mkdir()
    make_certificates(ours, ["router"])
    make_certificates(theirs, ["bridge"])
    shutil.copy(ours / "ca.pem", theirs / "ca.pem")  # trusts our router, shows its own CA's certificate
    endpoint = f"tls/localhost:{free_port()}"

    def tls(folder: Path) -> dict[str, str]:
        return {
            "root_ca_certificate": str(folder / "ca.pem"),
            "certificate": str(folder / "{user}.pem"),
            "private_key": str(folder / "{user}.key"),
        }

    graph = _graph(tmp_path, connect=[endpoint], router_listen=[endpoint], tls=tls(ours), credentials="")
    stranger = graph.bus.model_copy(update={"tls": graph.bus.tls.model_copy(update=tls(theirs))})
    with open_session(graph.bus, "router", acl=router_acl(graph)):
        with pytest.raises(BusError, match="cannot join the bus"):
            with open_session(stranger, "service", user="bridge"):
                pass


# --- drill (f) ----------------------------------------------------------------------------------


def _drill(name: str) -> Any:
    spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_drill_rogue_clients_are_refused_and_the_arm_stays_still() -> None:
    result = _drill("drill_rogue").run(long=False)
    assert result["refused_at_open"] == {"no credentials": True, "wrong password": True}
    assert sum(result["forged_sent"].values()) > 150
    assert result["forged_delivered"] == {}
    assert result["resume_requests_delivered"] == 0 and result["resume_replies_to_rogue"] == 0
    assert result["forged_controller_token_seen"] is False
    assert result["joint_motion_rad"] == 0.0
    assert result["control_twist_delivered"] and result["passed"]


def test_drill_rogue_sees_a_forgery_that_gets_through() -> None:
    """With the controller's own credentials the router delivers the forged twists to the bridge's
    user (the witnesses see them: what the drill measures is real); the bridge's own checks, the
    next layer, still keep the arm from obeying a session it has not bound to."""
    result = _drill("drill_rogue").run(long=False, rogue_user="controller")
    assert result["forged_delivered"].get("vbt/sim/controller/twist", 0) > 0
    assert not result["passed"]
    assert result["forged_controller_token_seen"] is True  # its own token, this time


def test_feature_graph_wiring() -> None:
    wiring = graph_wiring(load_graph(FEATURE_GRAPH))
    assert "controller/twist" in wiring["bridge"].sources and not wiring["bridge"].records_all


# --- the sessions' configs ----------------------------------------------------------------------


def test_security_config_of_clients_and_router(tmp_path: Path, monkeypatch: Any) -> None:
    monkeypatch.delenv("VBT_CREDENTIALS", raising=False)
    assert security_config(BusConfig(), router=False, user=None) == {}  # access control off
    graph = _graph(tmp_path)
    client = security_config(graph.bus, router=False, user="bridge")
    usrpwd = client["transport"]["auth"]["usrpwd"]
    assert usrpwd == {"user": "bridge", "password": password_of(Path(graph.bus.credentials), "bridge")}
    assert "access_control" not in client
    router = security_config(graph.bus, router=True, user=None, acl=router_acl(graph))
    assert router["transport"]["auth"]["usrpwd"] == {"dictionary_file": graph.bus.credentials}
    assert router["access_control"]["default_permission"] == "deny"
    with pytest.raises(ValueError, match="names its user"):
        security_config(graph.bus, router=False, user=None)
    with pytest.raises(ValueError, match="needs its access-control config"):
        security_config(graph.bus, router=True, user=None)
    bare = graph.bus.model_copy(update={"credentials": ""})
    with pytest.raises(CredentialsError, match="vbt credentials create"):
        security_config(bare, router=False, user="bridge")
    monkeypatch.setenv("VBT_CREDENTIALS", graph.bus.credentials)  # the environment names it instead
    assert (
        security_config(bare, router=False, user="bridge")["transport"]["auth"]["usrpwd"]["user"] == "bridge"
    )


def test_vbt_router_without_credentials_exits_1_naming_the_fix(
    tmp_path: Path, monkeypatch: Any, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.delenv("VBT_CREDENTIALS", raising=False)
    graph = _graph(tmp_path, credentials="")
    path = tmp_path / "graph.json"
    path.write_text(graph.to_json())
    assert vbt(["router", "--config", str(path)]) == 1
    assert "vbt credentials create" in capsys.readouterr().err


def test_tools_find_the_live_runs_credentials(tmp_path: Path, monkeypatch: Any) -> None:
    """`vbt status` in another terminal reaches a `vbt up` run under access control: the run names
    its credentials in a private pointer for its robot and router, which a tool takes where it is
    given none, only while that run is alive, and which goes with the run."""
    from services.access import register_live_run, unregister_live_run, with_live_credentials

    monkeypatch.setenv("VBT_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.delenv("VBT_CREDENTIALS", raising=False)
    tool = load_graph(FEATURE_GRAPH)
    assert with_live_credentials(tool).bus.credentials == tool.bus.credentials  # no run: unchanged
    run = with_run_credentials(tool, tmp_path / "run")
    pointer = register_live_run(run)
    assert pointer is not None and stat.S_IMODE(pointer.stat().st_mode) == 0o600
    assert stat.S_IMODE(pointer.parent.stat().st_mode) == 0o700
    assert with_live_credentials(tool).bus.credentials == run.bus.credentials
    other = GraphConfig.model_validate({**tool.model_dump(mode="json"), "robot": "another"})
    assert with_live_credentials(other).bus.credentials == other.bus.credentials  # another robot's
    pointer.write_text(pointer.read_text().replace(f'"pid": {__import__("os").getpid()}', '"pid": 999999999'))
    assert with_live_credentials(tool).bus.credentials == tool.bus.credentials  # a dead run's: ignored
    unregister_live_run(pointer)
    assert pointer.exists()  # not this process's run any more: left alone
    pointer = register_live_run(run)
    unregister_live_run(pointer)
    assert not pointer.exists()
