"""Compile generated C with the system compiler and drive it from Python through ctypes (tests,
benchmarks). Not needed on the target: the C files stand alone."""
from __future__ import annotations

import ctypes
import shutil
import subprocess
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

__all__ = ["find_cc", "STRICT_FLAGS", "compile_c", "CFilter"]

#: the warning flags every generated file must pass
STRICT_FLAGS = ("-std=c99", "-Wall", "-Wextra", "-Werror")


def find_cc() -> Optional[str]:
    """The system C compiler (``cc``, else ``gcc``/``clang``), or None."""
    for name in ("cc", "gcc", "clang"):
        p = shutil.which(name)
        if p:
            return p
    return None


def compile_c(sources: Sequence, out, opt: str = "-O2", shared: bool = True, extra: Sequence[str] = (),
              cc: Optional[str] = None) -> Path:
    """``cc -std=c99 -Wall -Wextra -Werror <opt> [-shared -fPIC] sources -o out -lm``; raises
    RuntimeError with the compiler's message on failure."""
    cc = cc or find_cc()
    if cc is None:
        raise RuntimeError("no C compiler (cc, gcc or clang) on PATH")
    out = Path(out)
    cmd = [cc, *STRICT_FLAGS, opt, *(["-shared", "-fPIC"] if shared else []), *map(str, sources),
           "-o", str(out), *extra, "-lm"]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{r.stderr}")
    return out


class CFilter:
    """ctypes view of one generated filter (``gen``: :class:`~evloc_drake.codegen.cgen.GeneratedC`)."""

    def __init__(self, lib_path, gen):
        self.gen = gen
        self.lib = ctypes.CDLL(str(lib_path))
        self.real = ctypes.c_float if gen.single else ctypes.c_double
        self.dtype = np.float32 if gen.single else np.float64
        self._state = (self.real * gen.state_reals)()
        p = gen.prefix
        ptr = ctypes.c_void_p
        self._init = self._fn(f"{p}_init", None, [ptr, ptr, ptr])
        self._local = self._fn(f"{p}_local_step", ctypes.c_int, [ptr, ptr, ptr])
        self._ra = self._fn(f"{p}_ra", self.real, [ptr, self.real])
        self._event = self._fn(f"{p}_event", ctypes.c_int, [ptr, self.real, self.real])
        self._global = self._fn(f"{p}_global_correct", ctypes.c_int, [ptr, ptr, ptr])
        self._cov = self._fn(f"{p}_covariance", None, [ptr, ptr])
        self._P = np.zeros(gen.n * gen.n, self.dtype)

    def _fn(self, name, restype, argtypes):
        f = getattr(self.lib, name)
        f.restype, f.argtypes = restype, argtypes
        return f

    def _arr(self, v):
        if v is None:
            return None
        a = np.ascontiguousarray(v, dtype=self.dtype)
        return a

    def _ptr(self, a):
        return None if a is None else a.ctypes.data

    def init(self, x0=None, P0=None):
        x0, P0 = self._arr(x0), self._arr(None if P0 is None else np.asarray(P0).reshape(-1))
        self._init(ctypes.addressof(self._state), self._ptr(x0), self._ptr(P0))

    def local_step(self, u, z_v) -> int:
        u, z = self._arr(u), self._arr(z_v)
        return self._local(ctypes.addressof(self._state), self._ptr(u), self._ptr(z))

    def ra(self, robot_area) -> float:
        return float(self._ra(ctypes.addressof(self._state), robot_area))

    def event(self, robot_area, ra_lim) -> bool:
        return bool(self._event(ctypes.addressof(self._state), robot_area, ra_lim))

    def global_correct(self, z_p, R_p_diag=None) -> int:
        z, r = self._arr(z_p), self._arr(R_p_diag)
        return self._global(ctypes.addressof(self._state), self._ptr(z), self._ptr(r))

    @property
    def x(self) -> np.ndarray:
        return np.array(self._state[: self.gen.n], dtype=float)

    @property
    def P(self) -> np.ndarray:
        self._cov(ctypes.addressof(self._state), self._P.ctypes.data)
        return self._P.astype(float).reshape(self.gen.n, self.gen.n)
