"""kfcal: sequential calibration of a SINS tumbled in an imperfect cube on a slab.

``calibrate`` and ``simulate`` are the library API (see :mod:`kfcal.api`);
they are imported lazily so that ``import kfcal`` stays light.
"""
__version__ = "0.1.0"


def calibrate(*args, **kwargs):
    from .api import calibrate as _c

    return _c(*args, **kwargs)


def simulate(*args, **kwargs):
    from .api import simulate as _s

    return _s(*args, **kwargs)
