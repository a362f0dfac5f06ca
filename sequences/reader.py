"""Reading a raw log file: its preamble (comments, skipped rows, header), then chunked parsing straight
into the sample array, cleaned as it comes; the time base fitted at the end."""
from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from kfcal.models.errors import KfcalError

from .clean import RowCleaner
from .csvfast import BAD_COUNT, OK, max_rows, parse_rows
from .filehash import file_digest
from .formats import LogFormat, builtin_format, unquote
from .imulog import ImuLog, finish_log
from .samples import HEADERS, SampleBuffer, synthesize_time
from .spikes import output_quanta


def _fail(msg, path, line=None):
    raise KfcalError(msg, path=path, line=line)


READ_CHUNK = 16 << 20  # bytes parsed at a time: memory holds the samples, not the whole file
PREAMBLE_BYTES = 1 << 20  # the comments, skipped rows and header must lie in the file's first MB
BOM = b"\xef\xbb\xbf"


def _last_newline(buf: np.ndarray, n: int) -> int:
    """Index of the last newline in buf[:n], or -1."""
    lo = n
    while lo > 0:
        lo2 = max(0, lo - 65536)
        w = np.flatnonzero(buf[lo2:lo] == 10)
        if w.size:
            return lo2 + int(w[-1])
        lo = lo2
    return -1


def read_preamble(data: bytes, fmt: LogFormat | None, path: str, final: bool):
    """The lines before the data: blank lines, comment lines, ``skip_rows`` further lines, the header.

    Returns None when ``data`` (the file's first bytes) does not hold them all yet (and not ``final``),
    else (format, layout, offset of the first data byte, lines before it).  Without a format the header
    must be one of kfcal's two (conventions, "Files")."""
    pos = len(BOM) if data.startswith(BOM) else 0
    line = skipped = 0
    comment = fmt.comment if fmt is not None else None
    skip = fmt.skip_rows if fmt is not None else 0
    while True:
        nl = data.find(b"\n", pos)
        if nl < 0 and not final:
            return None
        end = len(data) if nl < 0 else nl + 1
        text = data[pos:end].decode("utf-8", "replace").strip()
        if not text:
            if nl < 0:
                if fmt is None or fmt.header:
                    _fail("no header row" if fmt is None else "no header row (the file ends before it)", path,
                          line + 1)
                _fail("the file has no samples", path)
            pos = end
            line += 1
            continue
        line += 1
        if comment and text.startswith(comment):
            pos = end
            continue
        if skipped < skip:
            skipped += 1
            pos = end
            continue
        if fmt is None:
            cols = tuple(unquote(c) for c in text.split(","))
            form = next((fm for fm, h in HEADERS.items() if cols == h), None)
            if form is None:
                if all(_is_number(c) for c in cols):
                    _fail("no header row (expected " + ",".join(HEADERS["rates"]) + " or the increments header;"
                          " other formats need a [log] table: docs/your-log.md)", path, line)
                _fail(f"unknown columns {text!r} (expected " + " or ".join(",".join(h) for h in HEADERS.values())
                      + "; other formats need a [log] table: docs/your-log.md)", path, line)
            fmt = builtin_format(form)
            return fmt, fmt.layout(list(cols), path, line), end, line
        if fmt.header:
            return fmt, fmt.layout(fmt.header_cells(text), path, line), end, line
        return fmt, fmt.layout(fmt.count_cells(text), path, line), pos, line - 1


def row_error(status, body: bytes, line: int, cell: int, layout, fmt, path, first_line: int):
    """The KfcalError of a parse failure at ``line`` of ``body`` (file line first_line + line - 1)."""
    bad = body.split(b"\n", line)[line - 1].decode("utf-8", "replace").strip()
    cells = fmt.header_cells(bad)
    where = first_line + line - 1
    if status == BAD_COUNT:
        return KfcalError(f"wrong number of cells: {len(cells)} where {layout.ncells} are expected", path=path,
                          line=where)
    shown = cells[cell - 1].strip() if 0 < cell <= len(cells) else ""
    return KfcalError(f"non-numeric cell {cell} {shown!r}", path=path, line=where)


def read_log(path: str | Path, strict: bool = False, max_bad_fraction: float = 0.01, digest=None,
             fmt: LogFormat | None = None, raw: bool = False) -> ImuLog:
    """Read a log file, chunk by chunk: kfcal's CSV of either form (told apart by the header), or any text
    format a [log] table describes (``fmt``).

    Non-finite rows and exact duplicate rows are dropped and counted; a
    truncated last line is dropped and counted unless ``strict``; time
    running backwards, unknown columns or non-numeric cells raise KfcalError
    naming the file and line.  Each chunk is parsed straight into the one
    sample array and cleaned there, so peak memory is the samples (seven
    doubles each, eight with temperature) plus one chunk.  The sample interval
    is the fit of the stamps over the whole log (or the format's rate).
    ``digest``: a Future of the file's SHA-256 (:func:`file_digest`) when the
    caller started it early.  ``raw``: every data row as it is, one sample each,
    in SI but rates left rates (in ``dtheta``/``dvel``; :class:`RowCleaner`),
    for compensating a log row for row.
    """
    p = Path(path)
    spath = str(p)
    try:
        f = open(p, "rb")
        size = os.fstat(f.fileno()).st_size
    except FileNotFoundError:
        _fail("no such file", spath)
    except OSError as e:
        _fail(f"cannot read: {e.strerror}", spath)
    with f:
        if digest is None:
            digest = file_digest(p)
        buf = np.empty(READ_CHUNK, np.uint8)
        mv = memoryview(buf)
        fill = f.readinto(mv)
        head = bytes(mv[:min(fill, 1 << 16)])
        if not fill or re.search(rb"\S", head) is None and size <= len(head):
            _fail("the file is empty", spath)
        n_pre = min(fill, PREAMBLE_BYTES)
        pre = read_preamble(bytes(mv[:n_pre]), fmt, spath, final=n_pre == fill < len(buf))
        if pre is None:
            _fail(f"the lines before the data (comments, skipped rows, header) run past the first "
                  f"{PREAMBLE_BYTES >> 20} MB", spath, 1)
        fmt, layout, off, lines = pre
        cleaner = RowCleaner(spath, np.zeros(6, bool) if raw else layout.rate_mask, max_bad_fraction, fmt.rate_hz,
                             layout.has_time, layout.width, raw=raw)
        factor = (lambda: None) if raw else (lambda: cleaner.scaled_factor(layout))  # raw: rates stay rates
        dt_given = 1.0 / fmt.rate_hz if fmt.rate_hz else None
        nl_head = max(1, head.count(b"\n", off) - 1)
        rows_est = size / max(1.0, (len(head) - off) / nl_head)
        # rows are only backed by memory when written: a generous estimate costs nothing
        out = SampleBuffer(int(rows_est * 1.1) + max_rows(READ_CHUNK, layout.ncells), layout.width)
        row0 = 0  # data rows so far (the sample count of a log without a time column)
        start, eof = off, False  # the data not parsed yet are buf[start:fill]
        while True:
            if not eof and fill < len(buf):
                r = f.readinto(mv[fill:])
                eof = r == 0
                fill += r
            last = _last_newline(buf, fill)
            if last < start:
                if eof:
                    break
                if start:  # room for the rest of the line: the data to the front
                    buf[:fill - start] = buf[start:fill].copy()
                    fill, start = fill - start, 0
                elif fill == len(buf):
                    _fail(f"a line longer than {READ_CHUNK >> 20} MB", spath, lines + 1)
                continue
            body = buf[start:last + 1]  # whole lines (the first chunk's after the lines before the data)
            dest = out.reserve(max_rows(len(body), layout.ncells))
            parsed, status, line, cell, _ = parse_rows(body, layout, dest, factor())
            nrows = len(parsed)
            if status != OK:
                raise row_error(status, body.tobytes(), line, cell, layout, fmt, spath, lines + 1)
            if nrows:
                if not layout.has_time:
                    synthesize_time(parsed, row0, dt_given)
                    row0 += nrows
                out.commit(cleaner.clean_into(parsed, lines + 1, out))
            lines += line
            keep = fill - (last + 1)
            buf[:keep] = buf[last + 1:fill].copy()
            fill, start = keep, 0
            if eof and fill == 0:
                break
        if fill > start and bytes(mv[start:fill]).strip():  # a last line without its newline: cut while written?
            last_line = bytes(mv[start:fill])
            dest = out.reserve(1)
            parsed, status, _, _, _ = parse_rows(last_line + b"\n", layout, dest, factor())
            if status == OK and len(parsed) == 1:
                if not layout.has_time:
                    synthesize_time(parsed, row0, dt_given)
                out.commit(cleaner.clean_into(parsed, lines + 1, out))
            elif strict:
                _fail(f"truncated last line {last_line.decode('utf-8', 'replace')!r}", spath, lines + 1)
            else:
                cleaner.faults["truncated_last_line"] = 1
        out.commit(cleaner.clean_into(out.reserve(0)[:0], lines + 1, out, final=True))
    if out.n == 0:
        _fail("the file has a header but no samples" if fmt.header else "the file has no samples", spath,
              lines + 1)
    if out.n < 2:
        _fail("fewer than two valid samples", spath)
    log = finish_log(out, cleaner, fmt.form, spath, digest, fmt.source)  # the hash may still run: ImuLog.sha256
    log.quanta = cleaner.quanta = output_quanta(log.dtheta, log.dvel)  # of the samples in the final time base
    return log


def _is_number(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


def data_lines(path: str | Path, rows, fmt: LogFormat | None = None) -> dict:
    """{row: its text} of data rows (counted from 0 after the preamble; blank and comment lines not
    counted): a row passed through exactly as it came (one pass over the file's lines)."""
    want, out, k = set(int(r) for r in rows), {}, -1
    with open(path, "rb") as f:
        fmt, _, off, _ = read_preamble(f.read(PREAMBLE_BYTES), fmt, str(path), final=True)
        comment = fmt.comment.encode() if fmt.comment else None
        f.seek(off)
        for line in f:
            s = line.strip()
            if not s or (comment and s.startswith(comment)):
                continue
            k += 1
            if k in want:
                out[k] = line.decode("utf-8", "replace").rstrip("\r\n")
                if len(out) == len(want):
                    break
    return out


# "S/N 0042", "serial=A1234", "Serial number: X-17": the word, then the serial (letters, digits, . _ / -)
_SERIAL = re.compile(r"(?:\bserial(?:[ _-]?(?:no|number))?\b|\bs/n\b)\s*[:=#]?\s*([A-Za-z0-9][A-Za-z0-9._/-]*)",
                     re.IGNORECASE)


def log_serial(path: str | Path, fmt: LogFormat | None = None) -> dict | None:
    """The unit's serial number as the lines before a log's data state it (a vendor's banner, a comment):
    ``{"serial", "line", "text"}`` of the first match, None when no such line says one (or the file
    cannot be read again: a stream).  A guess about the log, so the result reports where it came from."""
    try:
        with open(path, "rb") as f:
            head = f.read(PREAMBLE_BYTES)
        _, _, off, _ = read_preamble(head, fmt, str(path), final=True)
    except (OSError, KfcalError):
        return None
    for k, line in enumerate(head[:off].decode("utf-8", "replace").splitlines(), start=1):
        m = _SERIAL.search(line)
        if m:
            return {"serial": m.group(1), "line": k, "text": line.strip()}
    return None
