"""Reading a raw log file: chunked parsing straight into the sample array, cleaned as it comes."""
from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from kfcal.models.errors import KfcalError

from .clean import RowCleaner
from .csvfast import BAD_COUNT, OK, max_rows, parse_rows
from .filehash import file_digest
from .imulog import HEADERS, ImuLog, SampleBuffer

def _fail(msg, path, line=None):
    raise KfcalError(msg, path=path, line=line)


READ_CHUNK = 16 << 20  # bytes parsed at a time: memory holds the samples, not the whole file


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


def read_log(path: str | Path, strict: bool = False, max_bad_fraction: float = 0.01, digest=None,
             raw: bool = False) -> ImuLog:
    """Read a CSV log of either form (told apart by the header), chunk by chunk.

    Non-finite rows and exact duplicate rows are dropped and counted; a
    truncated last line is dropped and counted unless ``strict``; time
    running backwards, unknown columns or non-numeric cells raise KfcalError
    naming the file and line.  Each chunk is parsed straight into the one
    (N, 7) sample array and cleaned there, so peak memory is the samples
    (seven doubles each) plus one chunk.  ``digest``: a Future of the file's
    SHA-256 (:func:`file_digest`) when the caller started it early.  ``raw``: every data row as it
    is, one sample each, in the file's units (rates stay rates in ``dtheta``/``dvel``: see
    :class:`RowCleaner`).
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
        nl = head.find(b"\n")
        header = (head if nl < 0 else head[:nl]).decode("utf-8", "replace").strip().lstrip("\ufeff")
        cols = tuple(c.strip() for c in header.split(","))
        form = next((fm for fm, h in HEADERS.items() if cols == h), None)
        if form is None:
            if all(_is_number(c) for c in cols):
                _fail("no header row (expected " + ",".join(HEADERS["rates"]) + " or the increments header)", spath, 1)
            _fail(f"unknown columns {header!r} (expected " + " or ".join(",".join(h) for h in HEADERS.values())
                  + ")", spath, 1)
        cleaner = RowCleaner(spath, form, max_bad_fraction, raw=raw)
        nl_head = max(1, head.count(b"\n") - 1)
        rows_est = size / max(1.0, (len(head) - nl) / nl_head)
        # rows are only backed by memory when written: a generous estimate costs nothing
        out = SampleBuffer(int(rows_est * 1.1) + max_rows(READ_CHUNK))
        lines = 1  # lines taken so far (the header)
        keep = fill - (nl + 1)
        buf[:keep] = buf[nl + 1:fill].copy()
        fill, eof = keep, False
        while True:
            if not eof and fill < len(buf):
                r = f.readinto(mv[fill:])
                eof = r == 0
                fill += r
            last = _last_newline(buf, fill)
            if last < 0:
                if eof:
                    break
                if fill == len(buf):
                    _fail(f"a line longer than {READ_CHUNK >> 20} MB", spath, lines + 1)
                continue
            body = buf[:last + 1]
            dest = out.reserve(max_rows(len(body)))
            parsed, status, line, cell, _ = parse_rows(body, 7, dest, cleaner.parse_scale)
            nrows = len(parsed)
            if status != OK:
                bad_line = body.tobytes().split(b"\n", line)[line - 1].decode("utf-8", "replace").strip()
                if status == BAD_COUNT:
                    _fail(f"wrong number of cells: {len(bad_line.split(','))} where 7 are expected", spath,
                          lines + line)
                cells = bad_line.split(",")
                _fail(f"non-numeric cell {cell} {cells[cell - 1].strip() if cell - 1 < len(cells) else ''!r}",
                      spath, lines + line)
            if nrows:
                out.commit(cleaner.clean_into(dest[:nrows], lines + 1, out))
            lines += line
            keep = fill - (last + 1)
            buf[:keep] = buf[last + 1:fill].copy()
            fill = keep
            if eof and fill == 0:
                break
        if fill and bytes(mv[:fill]).strip():  # a last line without its newline may have been cut while written
            last_line = bytes(mv[:fill]).decode("utf-8", "replace")
            fields = last_line.split(",")
            if len(fields) == 7 and all(_is_number(x) for x in fields):
                dest = out.reserve(1)
                dest[0] = np.array([float(x) for x in fields]) * (1.0 if cleaner.parse_scale is None
                                                                   else cleaner.parse_scale)
                out.commit(cleaner.clean_into(dest[:1], lines + 1, out))
            elif strict:
                _fail(f"truncated last line {last_line!r}", spath, lines + 1)
            else:
                cleaner.faults["truncated_last_line"] = 1
        out.commit(cleaner.clean_into(out.reserve(0)[:0], lines + 1, out, final=True))
        try:
            sha = digest.result()
        except OSError as e:
            _fail(f"cannot read: {e.strerror}", spath)
    if out.n == 0:
        _fail("the file has a header but no samples", spath, 2)
    if out.n < 2:
        _fail("fewer than two valid samples", spath)
    t, g, a = out.arrays()
    return ImuLog(t, cleaner.dt, g, a, form, spath, sha, cleaner.faults, cleaner.gaps)


def _is_number(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


def data_lines(path: str | Path, rows) -> dict:
    """{row: its text} of data rows (counted from 0 after the header, blank lines not counted): a row
    passed through exactly as it came (one pass over the file's lines)."""
    want, out, k = set(int(r) for r in rows), {}, -1
    with open(path, "rb") as f:
        next(f, None)  # the header
        for line in f:
            if not line.strip():
                continue
            k += 1
            if k in want:
                out[k] = line.decode("utf-8", "replace").rstrip("\r\n")
                if len(out) == len(want):
                    break
    return out
