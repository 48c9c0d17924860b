"""A CasADi function compiled to C and called through ctypes on preallocated buffers.

Calling a CasADi function with numpy arguments converts every argument and result to and from
CasADi's DM, some 20-40 us an argument, which is most of the cost of a small function (the
simulated arm's step: ~200 us a call, ~5 us here; the EKF's RK4 step likewise). Here the function
is generated as C by CasADi and compiled once with gcc into a library cached on disk
(``shared.codegen.compile_library``: keyed by the source, the compiler command and CasADi's
version), loaded with ctypes, and called on buffers allocated once: arguments are copied in
(column-major, as CasADi stores matrices), results copied out as new numpy arrays of the function's
output shapes (2-D, like ``np.asarray`` of a DM), sparse outputs filled in dense.

``CompiledFunction.build(fn)`` is None (logged once) where no library can be built or loaded:
the caller keeps the CasADi function. Not thread-safe (one set of buffers): one per thread.
"""

from __future__ import annotations

import ctypes
import functools
from collections.abc import Sequence
from pathlib import Path

import casadi as ca
import numpy as np

from shared.codegen import DEFAULT_FLAGS, compile_library, report_once

_Doubles = ctypes.POINTER(ctypes.c_double)
_Pointers = ctypes.POINTER(_Doubles)
_Ints = ctypes.POINTER(ctypes.c_longlong)  # casadi_int: long long int in CasADi's generated code


@functools.cache
def load_library(path: Path, name: str, fallback: str = "interpreted CasADi functions") -> ctypes.CDLL | None:
    """The library at ``path`` with its function ``name`` ready to call (once per process), or None."""
    try:
        lib = ctypes.CDLL(str(path))
        entry = getattr(lib, name)
    except (OSError, AttributeError) as exc:  # a corrupt or foreign library in the cache
        report_once((str(path),), f"code generation off (cannot load {path}: {exc}); using {fallback}")
        return None
    entry.argtypes = [_Pointers, _Pointers, _Ints, ctypes.c_void_p, ctypes.c_int]
    entry.restype = ctypes.c_int
    return lib


class CompiledFunction:
    """``fn`` compiled; ``f(*args)`` returns a tuple of numpy arrays, one per output."""

    def __init__(self, fn: ca.Function, lib: ctypes.CDLL) -> None:
        self.name = fn.name()
        self._entry = getattr(lib, self.name)
        sizes = [ctypes.c_longlong() for _ in range(4)]
        getattr(lib, f"{self.name}_work")(*(ctypes.byref(s) for s in sizes))
        n_arg, n_res, n_iw, n_w = (max(int(s.value), 1) for s in sizes)
        self._in: list[np.ndarray] = []  # the buffers CasADi reads, flat, column-major
        self._targets: list[np.ndarray] = []  # what an argument is assigned to: a view of a buffer
        self.shapes_in: list[tuple[int, int]] = []
        for i in range(fn.n_in()):
            sp = fn.sparsity_in(i)
            if not sp.is_dense():
                raise ValueError(f"{self.name}: input {i} is sparse; only dense inputs are supported")
            buf = np.zeros(sp.numel())
            self._in.append(buf)
            rows, cols = sp.shape
            self._targets.append(buf if cols == 1 else buf.reshape((rows, cols), order="F"))
            self.shapes_in.append(sp.shape)
        self._out: list[np.ndarray] = []  # the nonzeros CasADi writes
        # Per output: its dense column-major view to copy out, and for a sparse one the dense
        # scratch (its structural zeros stay zero) with the flat index of each stored nonzero.
        self._results: list[tuple[np.ndarray, np.ndarray | None, np.ndarray | None]] = []
        for i in range(fn.n_out()):
            sp = fn.sparsity_out(i)
            rows, cols = sp.shape
            buf = np.zeros(max(sp.nnz(), 1))
            self._out.append(buf)
            if sp.is_dense():
                self._results.append((buf.reshape((rows, cols), order="F"), None, None))
            else:
                scratch = np.zeros(rows * cols)
                index = np.asarray(sp.row(), dtype=np.intp) + rows * np.asarray(sp.get_col(), dtype=np.intp)
                self._results.append((scratch.reshape((rows, cols), order="F"), scratch, index))
        self._iw = np.zeros(n_iw, dtype=np.int64)
        self._w = np.zeros(n_w)
        args = (_Doubles * n_arg)()
        for i, buf in enumerate(self._in):
            args[i] = buf.ctypes.data_as(_Doubles)
        res = (_Doubles * n_res)()
        for i, buf in enumerate(self._out):
            res[i] = buf.ctypes.data_as(_Doubles)
        self._call = (
            ctypes.cast(args, _Pointers),
            ctypes.cast(res, _Pointers),
            self._iw.ctypes.data_as(_Ints),
            self._w.ctypes.data,
            0,
        )
        self._pointers = (args, res)  # alive as long as the buffers are used

    @classmethod
    def build(
        cls, fn: ca.Function, compiler: str = "gcc", flags: Sequence[str] = DEFAULT_FLAGS
    ) -> CompiledFunction | None:
        """``flags``: the compiler's (a large function compiles in half the time at -O1, and
        runs as fast)."""
        path = compile_library(fn, compiler, flags)
        lib = None if path is None else load_library(path, fn.name())
        return None if lib is None else cls(fn, lib)

    def __call__(self, *args: float | np.ndarray | Sequence[float]) -> tuple[np.ndarray, ...]:
        """The outputs as new C-ordered arrays of their shapes (2-D, like ``np.asarray`` of a DM)."""
        if len(args) != len(self._in):
            raise ValueError(f"{self.name} takes {len(self._in)} arguments, got {len(args)}")
        for target, value, shape in zip(self._targets, args, self.shapes_in, strict=True):
            try:
                target[...] = value
            except (ValueError, TypeError):
                a = np.asarray(value, dtype=float)
                if a.size != target.size:
                    raise ValueError(f"{self.name}: an argument of shape {shape} got {a.shape}") from None
                target[...] = a.reshape(target.shape, order="F") if a.ndim > 1 else a.reshape(target.shape)
        if self._entry(*self._call) != 0:
            raise RuntimeError(f"the compiled {self.name} failed")
        out = []
        for (view, scratch, index), buf in zip(self._results, self._out, strict=True):
            if scratch is not None:
                scratch[index] = buf[: len(index)]
            out.append(view.copy())
        return tuple(out)
