"""The [log] table (conventions, "Logs in other formats"): how to read a unit's log.

A :class:`LogFormat` is the validated table; :meth:`LogFormat.layout` resolves it against a file's
header (or its number of cells) into a :class:`Layout`: for every input column, where the parser
stores it and by what factor (unit, ``scale``, the sign of the ``axes`` relabelling), so that one
parser (:mod:`kfcal.sequences.csvfast`) reads every text format.  kfcal's own two CSV headers are
formats too (:func:`builtin_format`), read by the same parser.
"""
from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from kfcal.models.errors import KfcalError
from kfcal.models.earth import G0_STANDARD as G0  # m/s^2 per g (conventions)
from kfcal.models.params import ARCSEC  # rad

from .samples import HEADERS

DEG = math.pi / 180.0

TIME_UNITS = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}
GYRO_RATE_UNITS = {"rad/s": 1.0, "deg/s": DEG, "deg/h": DEG / 3600.0, "arcsec/s": ARCSEC}
GYRO_INCREMENT_UNITS = {"rad": 1.0, "urad": 1e-6, "deg": DEG, "arcsec": ARCSEC}
ACCEL_RATE_UNITS = {"m/s^2": 1.0, "g": G0, "mg": 1e-3 * G0, "ug": 1e-6 * G0}
ACCEL_INCREMENT_UNITS = {"m/s": 1.0, "g*s": G0, "mg*s": 1e-3 * G0, "ug*s": 1e-6 * G0}
TEMPERATURE_UNITS = {"degC": 1.0}
WHITESPACE = 32  # the parser's delimiter code for "runs of blanks" (spaces and tabs)
DELIMITERS = {",": 44, ";": 59, "\t": 9, "whitespace": WHITESPACE}

KEYS = ("delimiter", "comment", "skip_rows", "header", "rate_hz", "time", "gyro", "accel", "temperature", "axes")
SUB_KEYS = {"time": ("column", "unit"), "gyro": ("columns", "unit", "scale", "offset"),
            "accel": ("columns", "unit", "scale", "offset"),
            "temperature": ("column", "unit", "scale")}
AXIS_NAMES = ("x", "y", "z")

# sample columns of the parsed rows: [time, 3 gyro, 3 accel] and, when the log has one, temperature
TIME_COL, GYRO_COLS, ACCEL_COLS, TEMP_COL = 0, (1, 2, 3), (4, 5, 6), 7


def unquote(cell: str) -> str:
    """A header cell's name: blanks around it and a pair of double quotes around that left out."""
    c = cell.strip()
    return c[1:-1].strip() if len(c) >= 2 and c[0] == c[-1] == '"' else c


@dataclass(frozen=True)
class Triad:
    """Three columns of one sensor triad in the log's own axes (x, y, z), their unit and scale."""

    columns: tuple  # header names (str) or 1-based column numbers (int)
    unit: str
    scale: float = 1.0
    factor: float = 1.0  # SI per unit (rates: rad/s, m/s^2; increments: rad, m/s)
    is_rate: bool = True
    offset: tuple = (0.0, 0.0, 0.0)  # raw value of the log's x, y, z subtracted before scale (raw counts)


@dataclass(frozen=True)
class Layout:
    """A format resolved against a file: per input column, the sample column it goes to (-1: skipped,
    never parsed) and the factor it is multiplied by as parsed (rates still per second)."""

    ncells: int
    dest: np.ndarray  # (ncells,) int64
    factor: np.ndarray  # (ncells,) float64
    delimiter: int  # byte, or WHITESPACE
    comment: int  # byte, or -1
    width: int  # sample columns: 7, or 8 with temperature
    has_time: bool
    rate_mask: np.ndarray  # (6,) bool: which of [gyro, accel] columns hold rates (scaled by dt to increments)
    offset: np.ndarray | None = None  # (ncells,) raw value subtracted before the factor; None: all 0

    def scaled_factor(self, dt: float) -> np.ndarray:
        """The factors with rates made increments over dt as they are parsed."""
        f = self.factor.copy()
        for c, d in enumerate(self.dest):
            if 1 <= d <= 6 and self.rate_mask[d - 1]:
                f[c] *= dt
        return f


@dataclass(frozen=True)
class LogFormat:
    """A validated [log] table (see the conventions)."""

    gyro: Triad
    accel: Triad
    delimiter: str = ","
    comment: str | None = None
    skip_rows: int = 0
    header: bool = True
    rate_hz: float | None = None
    time: tuple | None = None  # (column, unit)
    temperature: tuple | None = None  # (column, unit, scale)
    axes: tuple = AXIS_NAMES
    source: str = "built-in header"  # where the table came from (messages and the result)

    @property
    def form(self) -> str:
        """"rates", "increments", or "mixed" (gyro and accelerometers differ)."""
        if self.gyro.is_rate == self.accel.is_rate:
            return "rates" if self.gyro.is_rate else "increments"
        return "mixed"

    @property
    def time_factor(self) -> float:
        return TIME_UNITS[self.time[1]] if self.time else 1.0

    def axis_map(self):
        """[(sign, log axis index)] for sensor x, y, z."""
        return [(-1.0 if a[0] == "-" else 1.0, AXIS_NAMES.index(a[-1])) for a in self.axes]

    def layout(self, cells, path: str, line: int | None) -> Layout:
        """Resolve the columns: ``cells`` is the header's names (header = true) or the number of cells of
        the first data row (header = false).  Errors name the file and the line."""
        names = list(cells) if not isinstance(cells, int) else None
        ncells = len(names) if names is not None else cells

        def index(ref, what):
            if isinstance(ref, int):
                if ref > ncells:
                    raise KfcalError(f"[log] {what} is column {ref}, but the log has {ncells} columns", path=path,
                                     line=line)
                return ref - 1
            hits = [i for i, n in enumerate(names) if n == ref]
            if not hits:
                raise KfcalError(f"[log] {what} column {ref!r} is not in the header (its columns: "
                                 f"{', '.join(repr(n) for n in names[:20])})", path=path, line=line)
            if len(hits) > 1:
                raise KfcalError(f"[log] {what} column {ref!r} appears {len(hits)} times in the header",
                                 path=path, line=line)
            return hits[0]

        dest = np.full(ncells, -1, np.int64)
        factor = np.ones(ncells)
        offset = np.zeros(ncells)

        def put(i, d, f, what):
            if dest[i] >= 0:
                raise KfcalError(f"[log] {what} uses the same column as another quantity", path=path, line=line)
            dest[i], factor[i] = d, f

        if self.time:
            put(index(self.time[0], "time"), TIME_COL, self.time_factor, "time")
        for tri, cols, name in ((self.gyro, GYRO_COLS, "gyro"), (self.accel, ACCEL_COLS, "accel")):
            log_cols = [index(c, f"{name} {AXIS_NAMES[k]}") for k, c in enumerate(tri.columns)]
            for i, (sign, k) in enumerate(self.axis_map()):
                put(log_cols[k], cols[i], sign * tri.scale * tri.factor, f"{name} {AXIS_NAMES[k]}")
                offset[log_cols[k]] = tri.offset[k]
        if self.temperature:
            put(index(self.temperature[0], "temperature"), TEMP_COL, self.temperature[2], "temperature")
        return Layout(ncells, dest, factor, DELIMITERS[self.delimiter],
                      ord(self.comment) if self.comment else -1, 8 if self.temperature else 7, bool(self.time),
                      np.array([self.gyro.is_rate] * 3 + [self.accel.is_rate] * 3),
                      offset if offset.any() else None)

    def header_cells(self, line: str) -> list[str]:
        """The cells of a header (or any) line: blanks and a pair of double quotes around each left out;
        a delimiter inside quotes is part of its cell."""
        if self.delimiter == "whitespace":
            return [unquote(c) for c in line.split()]
        import csv  # only for a [log] table's delimited lines: kfcal's own CSV is read without it

        try:
            cells = next(csv.reader([line], delimiter=self.delimiter), [])
        except csv.Error:  # a stray carriage return or NUL: the line split as it stands
            cells = line.split(self.delimiter)
        return [unquote(c) for c in cells]

    def count_cells(self, line: str) -> int:
        return len(self.header_cells(line))

    def to_toml(self) -> str:
        """The [log] table as TOML (for sequence files and --log-format files)."""
        def q(v):
            return f'"{v}"' if isinstance(v, str) else repr(v)

        def cols(c):
            return "[" + ", ".join(q(x) for x in c) + "]"

        out = ["[log]", f"delimiter = {q(self.delimiter)}" if self.delimiter != "\t" else 'delimiter = "\\t"']
        if self.comment:
            out.append(f"comment = {q(self.comment)}")
        out += [f"skip_rows = {self.skip_rows}", f"header = {'true' if self.header else 'false'}"]
        if self.rate_hz is not None:
            out.append(f"rate_hz = {self.rate_hz!r}")
        if self.time:
            out.append(f"time = {{ column = {q(self.time[0])}, unit = {q(self.time[1])} }}")
        for name, t in (("gyro", self.gyro), ("accel", self.accel)):
            off = "" if not any(t.offset) else f", offset = [{', '.join(repr(v) for v in t.offset)}]"
            out.append(f"{name} = {{ columns = {cols(t.columns)}, unit = {q(t.unit)}, scale = {t.scale!r}{off} }}")
        if self.temperature:
            c, u, s = self.temperature
            out.append(f"temperature = {{ column = {q(c)}, unit = {q(u)}, scale = {s!r} }}")
        if tuple(self.axes) != AXIS_NAMES:
            out.append(f"axes = {cols(self.axes)}")
        return "\n".join(out) + "\n"


def builtin_format(form: str) -> LogFormat:
    """kfcal's own CSV (conventions, "Files"): the header of ``form`` names the columns, SI units."""
    h = HEADERS[form]
    rates = form == "rates"
    return LogFormat(gyro=Triad(h[1:4], "rad/s" if rates else "rad", 1.0, 1.0, rates),
                     accel=Triad(h[4:7], "m/s^2" if rates else "m/s", 1.0, 1.0, rates),
                     time=(h[0], "s"), source="built-in header")


# -- validation of a user's table ------------------------------------------------------------------

def _err(msg, path):
    raise KfcalError(f"[log] {msg}", path=path)


def _number(v, what, path, positive=False, nonzero=False):
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        _err(f"{what} must be a finite number, got {v!r}", path)
    if positive and v <= 0:
        _err(f"{what} must be > 0, got {v!r}", path)
    if nonzero and v == 0:
        _err(f"{what} must not be 0", path)
    return float(v)


def _column(v, what, header, path):
    if isinstance(v, bool) or not isinstance(v, (int, str)):
        _err(f"{what} must be a column name or a 1-based column number, got {v!r}", path)
    if isinstance(v, int):
        if v < 1:
            _err(f"{what} = {v}: columns are numbered from 1", path)
    elif not header:
        _err(f"{what} = {v!r} names a column, but header = false (give its 1-based number)", path)
    elif not v.strip():
        _err(f"{what} is an empty name", path)
    return v


def _sub(tbl, key, path):
    v = tbl[key]
    if not isinstance(v, dict):
        _err(f"{key} must be a table, e.g. {key} = {{ ... }}", path)
    for k in v:
        if k not in SUB_KEYS[key]:
            _err(f"unknown key {key}.{k} (known: {', '.join(SUB_KEYS[key])})", path)
    return v


def _units_text(rates, incs):
    return f"rates: {', '.join(rates)}; increments: {', '.join(incs)}"


def _triad(tbl, key, header, path) -> Triad:
    if key not in tbl:
        _err(f"{key} is missing ({key} = {{ columns = [...], unit = \"...\" }})", path)
    t = _sub(tbl, key, path)
    cols = t.get("columns")
    if not isinstance(cols, list) or len(cols) != 3:
        _err(f"{key}.columns must list the three columns of the log's x, y, z axes, got {cols!r}", path)
    cols = tuple(_column(c, f"{key}.columns", header, path) for c in cols)
    if "unit" not in t:
        _err(f"{key}.unit is missing", path)
    unit = t["unit"]
    rates, incs = (GYRO_RATE_UNITS, GYRO_INCREMENT_UNITS) if key == "gyro" else (ACCEL_RATE_UNITS,
                                                                                   ACCEL_INCREMENT_UNITS)
    if unit in rates:
        factor, is_rate = rates[unit], True
    elif unit in incs:
        factor, is_rate = incs[unit], False
    else:
        _err(f"{key}.unit {unit!r} is unknown ({_units_text(rates, incs)})", path)
    scale = _number(t.get("scale", 1.0), f"{key}.scale", path, nonzero=True)
    off = t.get("offset", 0.0)
    if not isinstance(off, list):
        off = [off] * 3
    elif len(off) != 3:
        _err(f"{key}.offset must be a number or three (the log's x, y, z), got {t['offset']!r}", path)
    offset = tuple(_number(v, f"{key}.offset", path) for v in off)
    return Triad(cols, unit, scale, factor, is_rate, offset)


def _one_column(tbl: dict, key: str, default_unit: str, units, header: bool, path, why_column: str = ""):
    """A one-column sub-table ({ column, unit, ... }): (the sub-table, its column, its unit), checked."""
    t = _sub(tbl, key, path)
    if "column" not in t:
        _err(f"{key}.column is missing{why_column}", path)
    unit = t.get("unit", default_unit)
    if unit not in units:
        _err(f"{key}.unit {unit!r} is unknown (known: {', '.join(units)})", path)
    return t, _column(t["column"], f"{key}.column", header, path), unit


def parse_log_table(tbl, path: str, source: str | None = None) -> LogFormat:
    """Validate a [log] table (a dict from TOML); every error names ``path`` and the key."""
    if not isinstance(tbl, dict):
        _err("must be a table", path)
    for k in tbl:
        if k not in KEYS:
            _err(f"unknown key {k!r} (known: {', '.join(KEYS)})", path)
    delim = tbl.get("delimiter", ",")
    if delim == " ":
        delim = "whitespace"
    if delim not in DELIMITERS:
        _err(f"delimiter {delim!r} is unknown (known: \",\", \";\", \"\\t\", \"whitespace\")", path)
    comment = tbl.get("comment")
    if comment is not None:
        if not isinstance(comment, str) or len(comment) != 1 or not comment.isascii() or comment.isspace() \
                or comment in "0123456789+-.eE,;" or comment.lower() in "nai":
            _err(f"comment must be one character that cannot start a number or a cell, got {comment!r}", path)
    skip = tbl.get("skip_rows", 0)
    if isinstance(skip, bool) or not isinstance(skip, int) or skip < 0:
        _err(f"skip_rows must be a whole number >= 0, got {skip!r}", path)
    header = tbl.get("header", True)
    if not isinstance(header, bool):
        _err(f"header must be true or false, got {header!r}", path)
    rate = _number(tbl["rate_hz"], "rate_hz", path, positive=True) if "rate_hz" in tbl else None
    time = None
    if "time" in tbl:
        t, col, unit = _one_column(tbl, "time", "s", TIME_UNITS, header, path,
                                   " (leave time out when the log has no time column)")
        time = (col, unit)
    elif rate is None:
        _err("rate_hz is required when the log has no time column (time = { column = ..., unit = ... })", path)
    gyro = _triad(tbl, "gyro", header, path)
    accel = _triad(tbl, "accel", header, path)
    temp = None
    if "temperature" in tbl:
        t, col, unit = _one_column(tbl, "temperature", "degC", TEMPERATURE_UNITS, header, path)
        temp = (col, unit, _number(t.get("scale", 1.0), "temperature.scale", path, nonzero=True))
    axes = tbl.get("axes", list(AXIS_NAMES))
    if not (isinstance(axes, list) and len(axes) == 3 and all(isinstance(a, str) for a in axes)):
        _err(f"axes must list three axes of the log, e.g. [\"-y\", \"x\", \"z\"], got {axes!r}", path)
    norm = []
    for a in axes:
        s = a.strip().lower()
        if s.startswith("+"):
            s = s[1:]
        if s.lstrip("-") not in AXIS_NAMES or s.count("-") > 1:
            _err(f"axes: {a!r} is not an axis of the log (x, y or z with an optional sign)", path)
        norm.append(s)
    if sorted(s.lstrip("-") for s in norm) != list(AXIS_NAMES):
        _err(f"axes {axes!r} must use each of the log's x, y and z once", path)
    refs = [r for r in ([time[0]] if time else []) + list(gyro.columns) + list(accel.columns)
            + ([temp[0]] if temp else [])]
    seen = set()
    for r in refs:
        if r in seen:
            _err(f"column {r!r} is given for two quantities", path)
        seen.add(r)
    return LogFormat(gyro=gyro, accel=accel, delimiter=delim, comment=comment, skip_rows=skip, header=header,
                     rate_hz=rate, time=time, temperature=temp, axes=tuple(norm),
                     source=source or f"[log] of {path}")


def load_log_format(path: str | Path) -> LogFormat:
    """A --log-format file: a TOML file holding one [log] table (one per IMU model)."""
    p = str(path)
    try:
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise KfcalError("no such file", path=p) from None
    except (OSError, UnicodeDecodeError) as e:
        raise KfcalError(f"cannot read: {e}", path=p) from None
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise KfcalError(f"not valid TOML: {e}", path=p) from None
    for k in doc:
        if k != "log":
            raise KfcalError(f"unknown table or key {k!r}: a log-format file holds one [log] table", path=p)
    if "log" not in doc:
        raise KfcalError("no [log] table", path=p)
    return parse_log_table(doc["log"], p, source=f"--log-format {p}")
