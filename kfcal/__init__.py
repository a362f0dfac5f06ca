"""kfcal: sequential calibration of a SINS tumbled in an imperfect cube on a slab.

The library API (imported lazily, so that ``import kfcal`` stays light):
``calibrate`` and ``simulate`` (:mod:`kfcal.api`), ``load_result`` (:mod:`kfcal.result`),
``KfcalError`` (the one user-facing error type), ``report`` (a unit's certificate,
:mod:`kfcal.certificate`); a log being written: :mod:`kfcal.follow` (``Follower``, ``follow``).
"""
import importlib

from . import aot, blascheck
from .cachedir import CACHE_ENV, kernel_cache_dir, set_kernel_cache

__version__ = "0.1.0"

set_kernel_cache()  # before numba is first imported: every module with kernels is under kfcal
blascheck.install()  # numba's start without importing scipy (0.1 s)
aot.select()  # the kernels built ahead of time, when current: numba is then not imported at all

_LAZY = {"calibrate": "kfcal.api", "simulate": "kfcal.api", "report": "kfcal.certificate",
         "load_result": "kfcal.result", "CalibrationResult": "kfcal.result", "KfcalError": "kfcal.models.errors"}

__all__ = ["__version__", "CACHE_ENV", "kernel_cache_dir", *_LAZY]


def __getattr__(name):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'kfcal' has no attribute {name!r}")
