"""deploy/ and docker-compose.yml stay consistent with the repository (no Docker engine needed).

The compose file is read through `docker-compose config` (Debian's docker-compose validates a
file without an engine; .ci/run installs it), so these checks see what compose itself sees.
"""

from __future__ import annotations

import argparse
import fnmatch
import json
import re
import shutil
import subprocess
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCKERFILE = ROOT / "deploy" / "Dockerfile"
COMPOSE = ROOT / "docker-compose.yml"
GRAPH = "config/compose.toml"
ROUTER_ENDPOINT = "tcp/router:7447"
# The graph's services that compose runs: the README's demo (six services and the referee).
GRAPH_SERVICES = ("bridge", "sensor", "segmenter", "estimator", "controller", "logger", "referee")
CODE = ("shared", "services", "config")
HEALTHCHECK = ["CMD", "vbt-healthcheck", "5"]  # deploy/healthcheck.sh: the heartbeat file's age
NEEDS_COMPOSE = pytest.mark.skipif(
    shutil.which("docker-compose") is None,
    reason="Debian's docker-compose is not installed (apt-get install -y docker-compose, as .ci/run does)",
)


# --- Dockerfile ------------------------------------------------------------------------------------


def instructions() -> list[tuple[int, str, str]]:
    """(line number, INSTRUCTION, arguments) of the Dockerfile, continuation lines joined."""
    out: list[tuple[int, str, str]] = []
    pending: tuple[int, str] | None = None
    for number, line in enumerate(DOCKERFILE.read_text().splitlines(), start=1):
        if pending is None and (not line.strip() or line.lstrip().startswith("#")):
            continue
        start, text = pending or (number, "")
        text += line.rstrip("\\").rstrip() + " " if line.endswith("\\") else line
        if line.endswith("\\"):
            pending = (start, text)
            continue
        pending = None
        keyword, _, args = text.strip().partition(" ")
        out.append((start, keyword.upper(), args.strip()))
    return out


def copies() -> list[tuple[int, list[str]]]:
    """(line number, sources) of each COPY from the build context (not ``--from`` a stage)."""
    return [
        (n, args.split()[:-1])
        for n, kw, args in instructions()
        if kw == "COPY" and not args.startswith("--from")
    ]


def build_args() -> dict[str, str]:
    """The Dockerfile's ARGs and their defaults (the last of each name)."""
    out = {}
    for _, kw, args in instructions():
        if kw == "ARG":
            name, _, default = args.partition("=")
            out[name] = default
    return out


def test_dockerfile_takes_the_base_and_compiles_in_a_stage_of_its_own() -> None:
    steps = instructions()
    froms = [args for _, kw, args in steps if kw == "FROM"]
    assert build_args()["BASE"] == "python:3.11-slim" and froms[0].startswith("${BASE}")
    assert froms[-1] == "${BASE}", "the runtime image starts from the base again: no compiler in it"
    runs = [args for _, kw, args in steps if kw == "RUN"]
    compiler = [r for r in runs if "gcc" in r]
    assert compiler and "services.tools.codegen_cache" in " ".join(runs)
    last_stage = max(n for n, kw, _ in steps if kw == "FROM")
    runtime_runs = [r for n, kw, r in steps if kw == "RUN" and n > last_stage]
    assert not [r for r in runtime_runs if "apt-get" in r or "gcc" in r], "no compiler in the runtime image"
    runtime_copies = [a for n, kw, a in steps if kw == "COPY" and n > last_stage and a.startswith("--from")]
    assert any("/opt/vbt/cache" in a for a in runtime_copies), (
        "the compiled cache goes into the runtime image"
    )
    env = " ".join(a for n, kw, a in steps if kw == "ENV" and n > last_stage)
    assert "VBT_MPC_CACHE_DIR=/opt/vbt/cache" in env and "VBT_HEARTBEAT_FILE=" in env
    assert "VBT_GIT_COMMIT=${VBT_GIT_COMMIT}" in env


def dockerignored(source: str) -> bool:
    patterns = [line.strip() for line in (ROOT / ".dockerignore").read_text().splitlines() if line.strip()]
    patterns = [p for p in patterns if not p.startswith("#")]
    return any(fnmatch.fnmatch(source, p) or fnmatch.fnmatch(source.split("/")[0], p) for p in patterns)


def test_dockerfile_copies_what_exists() -> None:
    assert copies()
    for _, sources in copies():
        for source in sources:
            assert (ROOT / source).exists(), f"Dockerfile copies {source}, which the repo lacks"
            assert not dockerignored(source), f"Dockerfile copies {source}, which .dockerignore leaves out"
    copied = {s for _, sources in copies() for s in sources}
    for needed in ("pyproject.toml", "README.md", *CODE):  # README.md: pyproject's readme
        assert needed in copied, f"Dockerfile does not copy {needed}"
    entrypoint = [args for _, kw, args in instructions() if kw == "ENTRYPOINT"]
    assert entrypoint and json.loads(entrypoint[-1]) == ["vbt"]


def test_dockerfile_installs_dependencies_before_the_code() -> None:
    steps = instructions()
    runs = [(n, args) for n, kw, args in steps if kw == "RUN"]
    deps = [(n, args) for n, args in runs if "pyproject.toml" in args and "pip install" in args]
    assert deps, "no RUN installs the dependencies read from pyproject.toml"
    deps_line, deps_run = deps[0]
    # torch from the CPU wheel index by default (a build argument), or from a wheel in the context.
    assert "https://download.pytorch.org/whl/cpu" in build_args()["TORCH_INDEX_URL"]
    assert '--index-url "$TORCH_INDEX_URL"' in deps_run and "/tmp/wheels/torch-" in deps_run
    assert "['project']['dependencies']" in deps_run
    code_lines = [n for n, sources in copies() if set(sources) & set(CODE)]
    assert code_lines and deps_line < min(code_lines), "the code is copied before the dependencies install"
    before = {s for n, sources in copies() if n < deps_line for s in sources}
    assert before == {"pyproject.toml", "deploy/wheels"}, (
        f"only pyproject.toml and the wheel folder may precede the dependency layer, got {before}"
    )
    installs = [(n, args) for n, args in runs if re.search(r"pip install --no-deps \.(\s|$)", args)]
    package_lines = [n for n, sources in copies() if set(sources) & {"shared", "services"}]
    assert len(installs) == 2, "the code is installed in the build stage and in the runtime image"
    for (line, install), before_line in zip(installs, sorted(package_lines)[1::2], strict=True):
        assert line > before_line, "the code must be installed (--no-deps) after its COPY"
        assert not re.search(r"pip install[^&]*\s-e\s", install), "an editable install leaves out config/"


def test_dockerfile_pins_torch_as_pyproject_does() -> None:
    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    assert "torch==2.13.0" in deps  # the image's CPU wheel index has this build
    # The Dockerfile reads the list rather than repeating it, so the two cannot drift apart.
    assert "2.13.0" not in DOCKERFILE.read_text().split("COPY pyproject.toml")[1].split("COPY README.md")[0]


# --- docker-compose.yml ----------------------------------------------------------------------------


@NEEDS_COMPOSE
def test_compose_file_validates() -> None:
    out = subprocess.run(
        ["docker-compose", "-f", str(COMPOSE), "config", "--quiet"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        check=False,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr


@pytest.fixture(scope="module")
def compose() -> dict:
    """The compose file as compose resolves it (anchors merged), as a dict."""
    exe = shutil.which("docker-compose")
    if exe is None:
        pytest.skip("Debian's docker-compose is not installed (apt-get install -y docker-compose)")
    resolved = subprocess.run(
        [exe, "-f", str(COMPOSE), "config"], capture_output=True, text=True, cwd=ROOT, timeout=60, check=False
    )
    assert resolved.returncode == 0, resolved.stderr
    # docker-compose 1.x is Python with PyYAML: its own interpreter reads the YAML (the venv has none).
    with open(exe, "rb") as f:
        shebang = f.readline().decode(errors="replace")
    if not shebang.startswith("#!"):
        pytest.skip(f"{exe} is not Debian's Python docker-compose")
    to_json = subprocess.run(
        [
            *shebang[2:].split(),
            "-c",
            "import sys, json, yaml; json.dump(yaml.safe_load(sys.stdin), sys.stdout)",
        ],
        input=resolved.stdout,
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert to_json.returncode == 0, to_json.stderr
    return json.loads(to_json.stdout)


def vbt_subcommands() -> set[str]:
    from services.cli import build_parser

    actions = [a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction)]
    return {name for a in actions for name in a.choices}


def test_every_compose_command_is_a_vbt_subcommand(compose: dict) -> None:
    known = vbt_subcommands()
    used: dict[str, list[str]] = {}
    for name, service in compose["services"].items():
        used.setdefault(service["command"][0], []).append(name)
        health = service["healthcheck"]["test"]
        assert "vbt" not in health and "python" not in health, f"{name}'s health check starts Python"
    missing = {sub: ", ".join(where[:2]) + (", ..." if len(where) > 2 else "") for sub, where in used.items()}
    missing = {sub: where for sub, where in missing.items() if sub not in known}
    assert not missing, (
        f"compose runs `vbt` subcommands that do not exist: {missing}; vbt has {sorted(known)}"
    )


def test_compose_runs_the_graph_through_the_router(compose: dict) -> None:
    services = compose["services"]
    assert services["router"]["command"] == ["router", "--config", GRAPH]
    runs = {}
    for name, service in services.items():
        if name == "router":
            continue
        command = service["command"]
        assert command[0] == "service" and command[2:] == ["--config", GRAPH], f"{name}: {command}"
        assert command[1] not in runs, f"{command[1]} runs twice"
        runs[command[1]] = name
        assert command[1] in GRAPH_SERVICES, f"`vbt service {command[1]}` is not a service of the graph"
        assert "router" in service["depends_on"], f"{name} does not depend on the router"
        assert service["healthcheck"]["test"] == HEALTHCHECK, f"{name}'s health check"
        # A service that ends cleanly (the run is over) stays down; the referee's status is the verdict.
        expected = "no" if command[1] == "referee" else "on-failure:3"
        assert service["restart"] == expected, f"{name} restarts {service['restart']!r}, not {expected!r}"
        assert service["image"] == services["router"]["image"], "one image for every program"
    assert sorted(runs) == sorted(GRAPH_SERVICES), "compose must run the six services and the referee"
    assert services["router"]["restart"] == "on-failure:3"
    assert services["router"]["healthcheck"]["test"] == HEALTHCHECK
    # Short syntax SOURCE:TARGET[:MODE] (docker-compose config makes SOURCE absolute) or long syntax.
    mounts = [
        tuple(v.split(":")[:2]) if isinstance(v, str) else (v["source"], v["target"])
        for v in services["logger"].get("volumes", [])
    ]
    assert any(Path(src) == ROOT / "runs" and dst == "/opt/vbt/runs" for src, dst in mounts), (
        f"the logger must record to ./runs:/opt/vbt/runs, its volumes: {mounts}"
    )
    assert services["router"]["build"]["dockerfile"] == "deploy/Dockerfile"


def test_compose_graph_connects_to_the_router(compose: dict) -> None:
    path = ROOT / GRAPH
    if not path.is_file():
        pytest.skip(f"{GRAPH} is not written yet (the lead adds it); compose's --config names it")
    graph = tomllib.loads(path.read_text())
    bus = graph.get("bus", {})
    assert bus.get("connect") == [ROUTER_ENDPOINT], f"{GRAPH}: [bus] connect must be [{ROUTER_ENDPOINT!r}]"
    assert bus.get("mode", "client") == "client", (
        f"{GRAPH}: containers reach each other as the router's clients"
    )
    listen = bus.get("router_listen", [])
    assert any(e.endswith(":7447") and not re.search(r"127\.0\.0\.1|localhost", e) for e in listen), (
        f"{GRAPH}: the router must listen on 7447 beyond loopback, got router_listen = {listen}"
    )
    assert graph.get("end_with_referee") is True, f"{GRAPH}: compose ends when the referee reports"
    in_compose = {s["command"][1] for n, s in compose["services"].items() if n != "router"}
    assert set(graph["nodes"]) == in_compose, f"{GRAPH}'s nodes differ from compose's services"
