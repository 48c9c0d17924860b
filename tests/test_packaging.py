"""A non-editable install carries everything the programs read: packages, config, weights, data.

An installed copy once ran without the tuned gains, because config/ was not package data. These
tests build the wheel from what the Dockerfile copies (no network: setuptools' own backend) and
run from it, and keep the package list and the in-code paths honest.
"""

from __future__ import annotations

import ast
import importlib.util
import os
import re
import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest
from setuptools import find_packages

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
SOURCES = ("pyproject.toml", "README.md", "shared", "services", "config")  # what a wheel is built from
# Files a program reads at run time, by suffix (tests/test_packaging.py checks they are all shipped).
DATA_SUFFIXES = {".toml", ".csv", ".json", ".json5", ".npz", ".pt", ".onnx", ".png", ".md"}


def test_package_list_is_complete() -> None:
    listed = PYPROJECT["tool"]["setuptools"]["packages"]
    assert len(listed) == len(set(listed)), f"pyproject lists a package twice: {listed}"
    found = set(find_packages(where=str(ROOT), include=["shared*", "services*"]))
    missing, extra = found - set(listed), set(listed) - found - {"vbt_config"}
    assert not missing, f"pyproject.toml's [tool.setuptools] packages lacks {sorted(missing)}"
    assert not extra, f"pyproject.toml lists {sorted(extra)}, which are not packages (no __init__.py?)"
    assert "vbt_config" in listed
    assert PYPROJECT["tool"]["setuptools"]["package-dir"]["vbt_config"] == "config"
    assert (ROOT / "config" / "__init__.py").is_file()


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> zipfile.ZipFile:
    if importlib.util.find_spec("setuptools.build_meta") is None:
        pytest.skip("setuptools' build backend (setuptools.build_meta) is not installed")
    # Built from a copy, so that the build's own build/ and egg-info never land in the working tree.
    src = tmp_path_factory.mktemp("src")
    for name in SOURCES:
        if (ROOT / name).is_dir():
            shutil.copytree(ROOT / name, src / name, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
        else:
            shutil.copy2(ROOT / name, src / name)
    out = tmp_path_factory.mktemp("wheel")
    build = subprocess.run(
        [sys.executable, "-c", f"from setuptools import build_meta; build_meta.build_wheel({str(out)!r})"],
        cwd=src,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    if build.returncode != 0 and "bdist_wheel" in build.stderr and "invalid command" in build.stderr:
        pytest.skip("this setuptools cannot build wheels (no bdist_wheel: setuptools < 70.1 without `wheel`)")
    assert build.returncode == 0, f"the wheel did not build:\n{build.stderr[-3000:]}"
    (path,) = out.glob("*.whl")
    return zipfile.ZipFile(path)


def test_wheel_carries_config_weights_and_data(wheel: zipfile.ZipFile) -> None:
    names = set(wheel.namelist())
    for required in (
        "vbt_config/__init__.py",
        "vbt_config/scenarios/s-shape.toml",
        "vbt_config/controllers/vbt-mpc.toml",
        "shared/perception/weights/nnalf.pt",
        "shared/perception/weights/nnalf-int8.onnx",
    ):
        assert required in names, f"the wheel lacks {required}"
    assert any(re.fullmatch(r"vbt_config/contours/[^/]+\.csv", n) for n in names), (
        "no contour CSV in the wheel"
    )
    assert any(re.fullmatch(r"shared/perception/data/[^/]+\.npz", n) for n in names), "no .npz in the wheel"
    # Everything in config/ ships, and every data file of shared/ and services/.
    for folder, prefix in (("config", "vbt_config"), ("shared", "shared"), ("services", "services")):
        for file in (ROOT / folder).rglob("*"):
            if not file.is_file() or "__pycache__" in file.parts:
                continue
            if folder != "config" and file.suffix not in DATA_SUFFIXES | {".py"}:
                continue
            inside = f"{prefix}/{file.relative_to(ROOT / folder).as_posix()}"
            assert inside in names, f"{file.relative_to(ROOT)} is not in the wheel (as {inside})"
    entry_points = wheel.read("vbt_mpc-0.1.0.dist-info/entry_points.txt").decode()
    assert re.search(r"^vbt\s*=\s*services\.cli:main$", entry_points, flags=re.MULTILINE)


def test_an_installed_copy_finds_its_config(wheel: zipfile.ZipFile, tmp_path: Path) -> None:
    """Run from the unpacked wheel, away from the checkout: the shipped files are found there."""
    site = tmp_path / "site"
    wheel.extractall(site)
    probe = (
        "import vbt_config, shared\n"
        "from shared.sim.scenarios import load_scenario\n"
        "from services.tools.tune import load_tuned_overrides\n"
        f"assert vbt_config.__file__.startswith({str(site)!r}), vbt_config.__file__\n"
        f"assert shared.__file__.startswith({str(site)!r}), shared.__file__\n"
        "assert load_scenario('s-shape').name == 's-shape'\n"
        "assert load_tuned_overrides('vbt-mpc'), 'the tuned gains are missing'\n"
        "from shared.perception import nnalf\n"
        "assert nnalf.DEFAULT_WEIGHTS.is_file(), nnalf.DEFAULT_WEIGHTS\n"
    )
    # The installed copy comes first on the path; the venv still provides numpy, torch, ...
    env = {**os.environ, "PYTHONPATH": str(site)}
    run = subprocess.run(
        [sys.executable, "-c", probe], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120
    )
    assert run.returncode == 0, run.stderr[-3000:]


def _reads_from_the_repository(node: ast.AST) -> bool:
    """An expression like Path(__file__).parents[2] or Path(__file__).parent.parent."""
    text = ast.unparse(node)
    if "__file__" not in text:
        return False
    return ".parents[" in text or ".parent.parent" in text or text.count("dirname(") >= 2


def test_no_code_reads_paths_relative_to_the_repository() -> None:
    offenders = []
    for folder in ("shared", "services"):
        for file in sorted((ROOT / folder).rglob("*.py")):
            tree = ast.parse(file.read_text(encoding="utf-8"), filename=str(file))
            for node in ast.walk(tree):
                if isinstance(node, ast.Subscript | ast.Attribute | ast.Call) and _reads_from_the_repository(
                    node
                ):
                    offenders.append(f"{file.relative_to(ROOT)}:{node.lineno}: {ast.unparse(node)}")
                # A path into the checkout by name resolves against the working directory.
                if (
                    isinstance(node, ast.Call)
                    and ast.unparse(node.func) in ("Path", "pathlib.Path")
                    and node.args
                    and isinstance(node.args[0], ast.Constant)
                    and isinstance(node.args[0].value, str)
                    and re.match(r"(\./)?(config|shared|services)(/|$)", node.args[0].value)
                ):
                    offenders.append(f"{file.relative_to(ROOT)}:{node.lineno}: {ast.unparse(node)}")
    assert not offenders, (
        "code that reads files from the checkout, which an installed copy lacks (use vbt_config.CONFIG_DIR "
        "or a path next to the module):\n  " + "\n  ".join(sorted(set(offenders)))
    )


def test_the_repository_check_catches_what_it_should() -> None:
    caught = [
        "Path(__file__).resolve().parents[2] / 'config'",
        "Path(__file__).parent.parent / 'config'",
        "os.path.dirname(os.path.dirname(__file__))",
    ]
    allowed = ["Path(__file__).parent / 'weights' / 'nnalf.pt'", "CONFIG_DIR / 'scenarios'"]
    assert all(_reads_from_the_repository(ast.parse(s, mode="eval").body) for s in caught)
    assert not any(_reads_from_the_repository(ast.parse(s, mode="eval").body) for s in allowed)
