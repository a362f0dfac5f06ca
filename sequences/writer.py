"""Writing logs (kfcal's CSV with the conventions' two headers, or any format a [log] table describes) and
files in general (atomically)."""
from __future__ import annotations

import os
import stat
import tempfile
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from kfcal.models.errors import KfcalError

from .imulog import ImuLog
from .samples import HEADERS


class WriteError(KfcalError, OSError):
    """A file that cannot be written: a :class:`KfcalError` (one line, exit 2) and an OSError, for
    callers that skip a file they cannot write (the kernels' stamp)."""


def _umask() -> int:
    """The process's umask: read where Linux shows it (setting it to read it back would change it, for an
    instant, for every thread of the process)."""
    try:
        with open("/proc/self/status", encoding="ascii", errors="replace") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _failed(e: OSError, path: Path, where: str = "") -> WriteError:
    return WriteError(f"cannot write{where}: {e.strerror or e}", path=str(path))


@contextmanager
def atomic_open(path: str | Path, mode: str = "w"):
    """Open ``path`` for writing atomically: a temporary file in the same folder, renamed over ``path``
    when the block ends without an error (removed if it fails), so that an interrupted run never leaves
    a half-written file where a good one was.  ``mode``: "w" (text, UTF-8) or "wb".

    The file gets the permissions a plain ``open`` would give it: those of the file it replaces, else
    0666 less the umask (not the temporary file's 0600).  A symbolic link is followed (its target is
    replaced, the link stays); a device or a pipe (/dev/null) is written into.  A file that cannot be
    written raises :class:`WriteError` naming it."""
    path = Path(os.path.realpath(path)) if os.path.islink(path) else Path(path)
    kw = {} if "b" in mode else {"encoding": "utf-8"}
    try:
        st = os.stat(path)
    except FileNotFoundError:
        st = None
    except OSError as e:
        raise _failed(e, path) from None
    if st is not None and not stat.S_ISREG(st.st_mode) and not stat.S_ISDIR(st.st_mode):
        try:
            f = open(path, mode, **kw)  # nothing to replace atomically
        except OSError as e:
            raise _failed(e, path) from None
        with f:
            yield f
        return
    perm = stat.S_IMODE(st.st_mode) & 0o777 if st is not None else 0o666 & ~_umask()
    try:
        fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".part", dir=path.parent or ".")
    except OSError as e:
        raise _failed(e, path, f" in {path.parent}") from None
    try:
        os.chmod(tmp, perm)
        with os.fdopen(fd, mode, **kw) as f:
            yield f
        os.replace(tmp, path)
    except BaseException as e:
        Path(tmp).unlink(missing_ok=True)
        if isinstance(e, OSError) and not isinstance(e, KfcalError):  # a full disk, a folder put there
            raise _failed(e, path) from None
        raise


def write_log(path: str | Path, log: ImuLog, form: str | None = None) -> None:
    """Write a log as CSV in ``form`` ("rates" or "increments"), full double precision."""
    form = form or log.form
    if form not in HEADERS:  # a mixed log (gyro and accelerometers of different forms) is written as increments
        form = "increments"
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


def write_formatted(path: str | Path, log: ImuLog, fmt, *, columns=None, extra=None, comments=(), preamble=(),
                    number_formats=None) -> None:
    """Write a log as a unit would have, in the format a [log] table describes (``fmt``, a
    :class:`kfcal.sequences.formats.LogFormat`): so that tests read files exactly as real units write them.

    ``columns``: with ``header = true``, the file's column names in order (each either one of the
    format's or a key of ``extra``); with ``header = false`` the columns are numbered 1.. and ``extra``
    is keyed by number.  ``extra``: other columns, an array (numbers) or a str (the same text on every
    row, e.g. a status).  ``comments``: lines written first, after the format's comment character;
    ``preamble``: the ``skip_rows`` lines of a vendor's header block.  ``number_formats``: printf
    formats per quantity ("time", "gyro", "accel", "temperature"; default "%.17g"); an integer format
    ("%d") rounds the values, and a time stamp is truncated (a counter's reading)."""
    extra = dict(extra or {})
    nf = {"time": "%.17g", "gyro": "%.17g", "accel": "%.17g", "temperature": "%.17g", **(number_formats or {})}
    if len(preamble) != fmt.skip_rows:
        raise ValueError(f"the format skips {fmt.skip_rows} rows, {len(preamble)} preamble lines given")
    vals: dict = {}  # column ref -> (numbers, printf format)
    if fmt.time:
        x = log.t / fmt.time_factor
        if nf["time"].endswith("d"):
            x = np.floor(x + 1e-6)  # a clock counter reads the whole ticks elapsed
        vals[fmt.time[0]] = (x, nf["time"])
    for name, tri, data in (("gyro", fmt.gyro, log.dtheta), ("accel", fmt.accel, log.dvel)):
        si = data / log.dt if tri.is_rate else data
        raw = si / (tri.factor * tri.scale)
        for i, (sign, k) in enumerate(fmt.axis_map()):  # sensor i = sign * (log axis k)
            x = sign * raw[:, i]
            if nf[name].endswith("d"):
                x = np.rint(x)
            vals[tri.columns[k]] = (x, nf[name])
    if fmt.temperature:
        if log.temperature is None:
            raise ValueError("the format has a temperature column but the log has no temperature")
        x = log.temperature / fmt.temperature[2]
        vals[fmt.temperature[0]] = (np.rint(x) if nf["temperature"].endswith("d") else x, nf["temperature"])
    if fmt.header:
        order = list(columns) if columns is not None else [c for c in vals]
    else:
        order = list(range(1, max([c for c in vals] + [c for c in extra]) + 1))
    numeric, parts = [], []
    for c in order:
        if c in vals:
            numeric.append(vals[c][0])
            parts.append(vals[c][1])
        elif c in extra and isinstance(extra[c], str):
            parts.append(extra[c].replace("%", "%%"))
        elif c in extra:
            numeric.append(np.asarray(extra[c], dtype=float))
            parts.append("%.6g")
        else:
            raise ValueError(f"column {c!r} has no values")
    sep = {"whitespace": " "}.get(fmt.delimiter, fmt.delimiter)
    row_fmt = sep.join(parts)
    with atomic_open(path) as f:
        for line in comments:
            f.write(f"{fmt.comment}{line}\n")
        for line in preamble:
            f.write(line + "\n")
        if fmt.header:
            f.write(sep.join(str(c) for c in order) + "\n")
        np.savetxt(f, np.column_stack(numeric), fmt=row_fmt)
