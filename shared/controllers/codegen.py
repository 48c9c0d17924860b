"""The controllers' part of code generation: CasADi's HPIPM solver compiled to C.

The generic part (generate, compile, cache) is shared/codegen.py; here the QP solver call is
compiled against the HPIPM and BLASFEO that ship with CasADi, with a fix to CasADi's generated
option setup.
"""

from __future__ import annotations

import re
from pathlib import Path

import casadi as ca

from shared.codegen import DEFAULT_FLAGS, compile_functions, report_once


def compile_hpipm_function(fn: ca.Function, compiler: str = "gcc") -> ca.Function | None:
    """A function that calls CasADi's HPIPM solver, compiled against the HPIPM and BLASFEO that
    ship with CasADi (headers and libraries in its package folder); None if that failed.

    The compiled function fails (raises when called) when HPIPM's status is not success.
    """
    casadi_dir = Path(ca.__file__).resolve().parent
    include = casadi_dir / "include"
    if not (include / "hpipm_d_ocp_qp_ipm.h").exists() or not list(casadi_dir.glob("libhpipm.*")):
        report_once(
            ("hpipm", str(casadi_dir)),
            f"compiled HPIPM off: no HPIPM headers or library in {casadi_dir}",
        )
        return None
    compiled = compile_functions(
        [fn],
        fn.name(),
        compiler=compiler,
        flags=[*DEFAULT_FLAGS, f"-I{include}"],
        libraries=[f"-L{casadi_dir}", "-lhpipm", "-lblasfeo", f"-Wl,-rpath,{casadi_dir}"],
        patch=_init_hpipm_options,
        fallback="CasADi's HPIPM interface",
    )
    return None if compiled is None else compiled[fn.name()]


_HPIPM_PROB = re.compile(r"^(\s*)struct casadi_hpipm_prob p;$", re.MULTILINE)
_HPIPM_MODE = re.compile(r"p\.hpipm_options\.mode = (\d+);")


def _init_hpipm_options(source: str) -> str:
    """Start HPIPM's options from its defaults for the mode.

    CasADi's generated code (3.8) declares the options on the stack and sets the fields it knows,
    leaving others (dual_gap_max, lam0_min, t0_min, t0_init, update_fact_exit) uninitialised:
    with garbage in dual_gap_max HPIPM never meets its exit test and runs to its iteration
    limit. Setting HPIPM's defaults first, the generated assignments then override the rest.
    Left as it is if the code has another shape (the caller checks the result).
    """
    mode = _HPIPM_MODE.search(source)
    if mode is None:
        return source
    call = f"d_ocp_qp_ipm_arg_set_default((enum hpipm_mode) {mode.group(1)}, &p.hpipm_options);"
    init = f"\\1struct casadi_hpipm_prob p;\n\\1{call}"
    return _HPIPM_PROB.sub(init, source)
