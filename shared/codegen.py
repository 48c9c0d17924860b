"""C code generation for CasADi functions, compiled once and cached on disk.

CasADi's interpreted SX virtual machine costs a few hundred microseconds a call on the MPC's
linearisation; the same function compiled to C costs a few. Two ways in:

- ``compile_functions`` generates C for a group of functions, compiles it into one shared library
  and loads the functions back with ``casadi.external`` (the controllers', through
  shared/controllers/codegen.py for HPIPM);
- ``compile_library`` generates and compiles one function and returns the library's path, which
  ``shared.compiled_function`` loads with ctypes and calls on preallocated buffers (the EKF's
  step, the kinematics, the simulated arm's step).

Libraries are cached under ``cache_dir()`` with a name keyed by a hash of the generated source,
the compiler command and CasADi's version, so building a controller many times (tuning does)
compiles once. The cache lies outside the repository.

Code generation is optional: if the compiler is missing or fails, these log one line and return
None, and the caller keeps the interpreted functions.
"""

from __future__ import annotations

import hashlib
import logging
import os
import subprocess
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path

import casadi as ca

log = logging.getLogger(__name__)

CACHE_ENV = "VBT_MPC_CACHE_DIR"
DEFAULT_FLAGS = ("-O2",)
COMPILE_TIMEOUT_S = 300.0
# Failures already reported, so that a tuning run building hundreds of controllers logs one line;
# libraries that failed to build, so that they are not tried again (a compile takes seconds).
_reported: set[tuple[str, ...]] = set()
_failed: set[Path] = set()


def cache_dir() -> Path:
    """Where compiled libraries go: $VBT_MPC_CACHE_DIR, else $XDG_CACHE_HOME/vbt-mpc, else
    ~/.cache/vbt-mpc."""
    explicit = os.environ.get(CACHE_ENV)
    if explicit:
        return Path(explicit)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "vbt-mpc"


def report_once(key: tuple[str, ...], message: str) -> None:
    if key not in _reported:
        _reported.add(key)
        log.warning(message)


def compile_functions(
    functions: Sequence[ca.Function],
    name: str,
    compiler: str = "gcc",
    flags: Sequence[str] = DEFAULT_FLAGS,
    libraries: Sequence[str] = (),
    patch: Callable[[str], str] | None = None,
    fallback: str = "interpreted CasADi functions",
) -> dict[str, ca.Function] | None:
    """The functions compiled to C and loaded back, by name; None if that failed (logged once,
    naming ``fallback``, what the caller uses instead).

    ``name`` prefixes the library's file name; the functions must not share names. ``libraries``
    go after the source on the command line (-l...), ``patch`` edits the generated source.
    """
    generator = ca.CodeGenerator(f"{name}.c", {"with_header": False})
    for fn in functions:
        generator.add(fn)
    source = generator.dump()
    if patch is not None:
        source = patch(source)
    command = [compiler, *flags, "-fPIC", "-shared"]
    key = "\0".join([ca.__version__, *command, *libraries, source])
    key = hashlib.sha256(key.encode()).hexdigest()[:20]
    directory = cache_dir()
    library = directory / f"{name}_{key}.so"
    if library in _failed:
        return None
    if not library.exists():
        try:
            directory.mkdir(parents=True, exist_ok=True)
            build_library(source, command, list(libraries), library)
        except (OSError, subprocess.SubprocessError) as exc:
            _failed.add(library)
            lines = str(exc).strip().splitlines()
            reason = lines[-1] if lines else repr(exc)
            # Keyed by the reason: a missing compiler is one line, whatever was being compiled.
            report_once((compiler, reason), f"code generation off ({compiler}: {reason}); using {fallback}")
            return None
    try:
        return {fn.name(): ca.external(fn.name(), str(library)) for fn in functions}
    except RuntimeError as exc:  # a corrupt or foreign library in the cache
        _failed.add(library)
        report_once((str(library),), f"code generation off (cannot load {library}: {exc}); using {fallback}")
        return None


def build_library(source: str, command: list[str], libraries: list[str], library: Path) -> None:
    """Compile in a private temporary folder, then move the library into place atomically, so
    that processes building the same controller at once never load a half-written file."""
    with tempfile.TemporaryDirectory(dir=library.parent) as tmp:
        src = Path(tmp) / "source.c"
        src.write_text(source)
        out = Path(tmp) / library.name
        result = subprocess.run(
            [*command, str(src), "-o", str(out), *libraries, "-lm"],
            capture_output=True,
            text=True,
            timeout=COMPILE_TIMEOUT_S,
            check=False,
        )
        if result.returncode != 0:
            raise subprocess.SubprocessError(result.stderr or f"exit status {result.returncode}")
        os.replace(out, library)


def compile_library(
    fn: ca.Function,
    compiler: str = "gcc",
    flags: Sequence[str] = DEFAULT_FLAGS,
    fallback: str = "interpreted CasADi functions",
) -> Path | None:
    """The function as C in a shared library (built once, cached), or None (logged once, naming
    ``fallback``, what the caller does instead)."""
    generator = ca.CodeGenerator(f"{fn.name()}.c", {"with_header": False})
    generator.add(fn)
    source = generator.dump()
    command = [compiler, *flags, "-fPIC", "-shared"]
    key = hashlib.sha256("\0".join([ca.__version__, *command, source]).encode()).hexdigest()[:20]
    library = cache_dir() / f"vbt_{fn.name()}_{key}.so"
    if not library.exists():
        try:
            library.parent.mkdir(parents=True, exist_ok=True)
            build_library(source, command, [], library)
        except (OSError, subprocess.SubprocessError) as exc:
            lines = str(exc).strip().splitlines()
            reason = lines[-1] if lines else repr(exc)
            report_once((compiler, reason), f"code generation off ({compiler}: {reason}); using {fallback}")
            return None
    return library
