"""Writing logs (CSV, the conventions' two headers) and files in general (atomically)."""
from __future__ import annotations

import os
import tempfile
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from .imulog import HEADERS, ImuLog


@contextmanager
def atomic_open(path: str | Path, mode: str = "w"):
    """Open ``path`` for writing atomically: a temporary file in the same folder, renamed over ``path``
    when the block ends without an error (removed if it fails), so that an interrupted run never leaves
    a half-written file where a good one was.  ``mode``: "w" (text, UTF-8) or "wb"."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".part", dir=path.parent or ".")
    try:
        with os.fdopen(fd, mode, **({} if "b" in mode else {"encoding": "utf-8"})) as f:
            yield f
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_log(path: str | Path, log: ImuLog, form: str | None = None) -> None:
    """Write a log as CSV in ``form`` ("rates" or "increments"), full double precision."""
    form = form or log.form
    g, a = log.dtheta, log.dvel
    if form == "rates":
        g, a = g / log.dt, a / log.dt
    write_rows(path, form, log.t, g, a)


def write_rows(path: str | Path, form: str, t, gyro, accel, flags: np.ndarray | None = None,
               verbatim: dict | None = None) -> None:
    """Write rows as CSV under ``form``'s header, values as given (full double precision); ``flags``: an
    extra last column ``flag`` (1 marks a row, 0 the others); ``verbatim``: {row: text} rows written as
    that text (a row passed through exactly as it came)."""
    data = np.column_stack([t, gyro, accel] + ([np.asarray(flags, float)] if flags is not None else []))
    header = ",".join(HEADERS[form] + (("flag",) if flags is not None else ()))
    with atomic_open(path) as f:
        f.write(header + "\n")
        a = 0
        for k in sorted(verbatim or {}):
            np.savetxt(f, data[a:k], fmt="%.17g", delimiter=",")
            f.write(verbatim[k] + (",1" if flags is not None else "") + "\n")
            a = k + 1
        np.savetxt(f, data[a:], fmt="%.17g", delimiter=",")
