"""numba's start without scipy: at its first compile or cache load in a process, numba imports
``numba.np.arraymath``, which imports ``scipy.linalg`` (0.1 s, a tenth of a warm run) only to learn
whether ``np.dot`` may call a BLAS.  No kfcal kernel calls one, and kfcal's run imports no scipy
otherwise, so that one check is answered from whether scipy is installed (found, not imported).
numba's own checks where a kernel does use BLAS or LAPACK (at its compile) are left as they are.
Installed by ``import kfcal``; if numba's modules change, the hook does nothing."""
from __future__ import annotations

import importlib
import importlib.util
import sys

_TARGET = "numba.np.arraymath"


def _blas_found() -> None:
    """numba's ``ensure_blas`` for that one check: ImportError when scipy is not installed."""
    if importlib.util.find_spec("scipy") is None:
        raise ImportError("scipy is required for linear algebra")


class _Hook:  # a meta path finder (importlib.abc itself costs 9 ms to import)
    """Runs ``numba.np.arraymath``'s module code with ``numba.np.linalg.ensure_blas`` swapped for
    :func:`_blas_found` (arraymath binds it at import and calls it once there)."""

    def find_spec(self, name, path, target=None):
        if name != _TARGET:
            return None
        sys.meta_path.remove(self)  # once, and the real finders below
        spec = importlib.util.find_spec(name)
        loader = getattr(spec, "loader", None)
        if loader is None or not hasattr(loader, "exec_module"):
            return spec
        real = loader.exec_module

        def exec_module(module):
            linalg = importlib.import_module("numba.np.linalg")
            ensure_blas = getattr(linalg, "ensure_blas", None)
            if ensure_blas is None:
                return real(module)
            linalg.ensure_blas = _blas_found
            try:
                real(module)
            finally:
                linalg.ensure_blas = ensure_blas

        loader.exec_module = exec_module  # this spec's own loader object
        return spec


def install() -> None:
    """Before numba's first compile or cache load in this process (numba itself may be imported)."""
    if _TARGET not in sys.modules and not any(isinstance(f, _Hook) for f in sys.meta_path):
        sys.meta_path.insert(0, _Hook())
