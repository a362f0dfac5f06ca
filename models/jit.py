"""The compiled kernels' decorators: numba's just-in-time compile, or the same kernels built ahead of
time into one extension module (numba's ``pycc``) that loads without numba.

A warm run spent 0.4-0.5 s of its 1.3-1.5 s in numba's start (its import and typing registries)
before it could load a cached kernel; the ahead-of-time module loads in a millisecond.  kfcal builds
it once, in the background after a run that had to start numba (:mod:`kfcal.aot`), and tells this
module where it is (:data:`AOT_PATH`) before any kernel module is imported.

- ``@kernel("f8[:, ::1] f8 i8 ...", **njit_options)`` marks a function called from Python.  The
  string gives the types of its arguments in the run: ``f8``/``i8`` scalars, ``f8[::1]`` a
  C-contiguous array, ``f8[:, :]`` any layout (``f8``, ``i8``, ``u1`` element types).  With the
  module built, the decorated name is a function (:func:`aot_caller`) that checks each call's arguments against
  those types (the built code trusts them: a float32 array would be read as float64) and calls the
  built function, or, for other types, numba's compile of the same source.  Without it, it is
  ``numba.njit(**njit_options)(f)``, as before.
- ``helper(f, **njit_options)`` marks a function called only from kernels (numba compiles it into
  them).  With the module built it stays a plain function until a kernel needs numba.

Both forms run the same source through the same compiler (LLVM, no fast-math): results agree to
the last bit (``tests/test_aot.py``).
"""
from __future__ import annotations

import importlib.machinery
import importlib.util

AOT_PATH: str | None = None  # the built module's file; set by kfcal (kfcal.aot.select) before kernels load
AOT_NAME = "kfcal_kernels"  # its module name (its init function's)
_module = None  # the loaded module, False when it cannot be loaded
KERNELS: list = []  # every kernel's definition, in import order (the build exports them all)


def symbol(module: str, name: str) -> str:
    """The kernel's name in the built module."""
    return module.replace(".", "_") + "__" + name


def parse_types(spec: str) -> tuple:
    """``"f8[:, ::1] i8"`` -> (("f8", 2, True), ("i8", 0, False)): element type, dimensions (0: a
    scalar), C-contiguous."""
    out, depth, word = [], 0, ""
    for ch in spec + " ":  # split at blanks outside brackets
        depth += (ch == "[") - (ch == "]")
        if ch == " " and depth == 0:
            if word:
                base, _, dims = word.partition("[")
                if base not in ("f8", "i8", "u1") or (dims == "" and base == "u1"):
                    raise ValueError(f"kernel argument type {word!r}: f8, i8 or an f8/i8/u1 array")
                ndim = dims.count(":") - dims.count("::1") if dims else 0
                out.append((base, ndim, dims.replace(" ", "").endswith("::1]")))
            word = ""
        elif ch != " ":
            word += ch
    return tuple(out)


def _load():
    global _module
    if _module is None:
        _module = False
        if AOT_PATH:
            try:
                loader = importlib.machinery.ExtensionFileLoader(AOT_NAME, AOT_PATH)
                spec = importlib.util.spec_from_file_location(AOT_NAME, AOT_PATH, loader=loader)
                mod = importlib.util.module_from_spec(spec)
                loader.exec_module(mod)
                _module = mod
            except (ImportError, OSError):
                _module = False  # a damaged or foreign file: numba compiles as without one
    return _module or None


def aot_loaded() -> bool:
    """Do this process's kernels come from the built module?"""
    return bool(_module)


class KernelDef:
    """One kernel: its source, numba's options and its argument types."""

    def __init__(self, f, types: tuple, opts: dict):
        self.py_func, self.types, self.opts = f, types, opts
        self.module, self.name = f.__module__, f.__name__
        self._jit = None

    def jit(self):
        """numba's dispatcher of this kernel (imports numba; helpers it calls compiled first)."""
        if self._jit is None:
            import numba  # numba's kernels only: a run with the built ones never imports it (0.4 s)

            _jit_helpers(self.py_func.__globals__)
            self._jit = numba.njit(**self.opts)(self.py_func)
        return self._jit


class Helper:
    """A function called only from kernels, while numba is not loaded: plain Python when called."""

    def __init__(self, f, opts: dict):
        self.py_func, self.opts = f, opts

    def __call__(self, *args):
        return self.py_func(*args)


def _jit_helpers(g: dict) -> None:
    import numba  # numba's kernels only (as above)

    for k, v in list(g.items()):
        if isinstance(v, Helper):
            _jit_helpers(v.py_func.__globals__)
            g[k] = numba.njit(**v.opts)(v.py_func)


_CHECKS = {"f8": "(type({a}) is float or type({a}) is _f8 or type({a}) is int)",  # numba's float64 takes ints
           "i8": "(type({a}) is int or type({a}) is _i8)"}
_ARRAY = ("(isinstance({a}, _nd) and {a}.dtype is _dt_{t} and {a}.ndim == {n} and {a}.flags.aligned"
          "{c})")


def aot_caller(d: KernelDef, built):
    """The kernel from the built module: a function that passes arguments of the built types to it
    and others to numba (generated, so that a call costs one test per argument)."""
    import numpy as np  # ``import kfcal`` imports this module, without numpy

    args = [f"a{i}" for i in range(len(d.types))]
    conds = []
    for a, (t, ndim, c) in zip(args, d.types):
        if ndim == 0:
            conds.append(_CHECKS[t].format(a=a))
        else:
            conds.append(_ARRAY.format(a=a, t=t, n=ndim, c=f" and {a}.flags.c_contiguous" if c else ""))
    sig = ", ".join(args)
    src = (f"def {d.name}({sig}):\n    if {' and '.join(conds)}:\n        return built({sig})\n"
           f"    return definition.jit()({sig})\n")
    env = {"built": built, "definition": d, "_nd": np.ndarray, "_f8": np.float64, "_i8": np.int64,
           "_dt_f8": np.dtype(np.float64), "_dt_i8": np.dtype(np.int64), "_dt_u1": np.dtype(np.uint8)}
    exec(compile(src, f"<kernel {d.module}.{d.name}>", "exec"), env)
    call = env[d.name]
    call.definition, call.py_func, call.__doc__, call.__module__ = d, d.py_func, d.py_func.__doc__, d.module
    return call


def kernel(types: str, **opts):
    """Decorate a kernel called from Python; ``types`` its arguments' (see the module's docstring)."""
    def deco(f):
        d = KernelDef(f, parse_types(types), opts)
        KERNELS.append(d)
        mod = _load()
        built = getattr(mod, symbol(d.module, d.name), None) if mod is not None else None
        return aot_caller(d, built) if built is not None else d.jit()
    return deco


def helper(f=None, **opts):
    """``f`` for calls from kernels (``helper(f, **opts)`` or ``@helper(**opts)``): numba's compile of
    it, or (the built module loaded) ``f`` kept until a kernel compiles."""
    if f is None:
        return lambda g: helper(g, **opts)
    return Helper(f, opts) if _load() is not None else _njit(f, opts)


def _njit(f, opts):
    import numba  # numba's kernels only (as above)

    return numba.njit(**opts)(f)
