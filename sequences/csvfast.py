"""The one parser of every text log (numba): delimited or blank-separated cells, comment and blank lines
skipped, each input column stored where its format says (or skipped unparsed), errors located by line
and cell.  The format is a runtime argument, so one compiled kernel serves every format.

Numbers are parsed as an integer mantissa (up to 19 significant digits)
and a power of ten, to within one unit in the last place of the correctly
rounded double (17 significant digits written by ``%.17g`` round-trip to
within 1 ulp); ``nan``, ``inf`` and ``infinity`` (any case, signed) are read.
"""
from __future__ import annotations

import threading

import numpy as np

from kfcal.models.jit import kernel

OK, BAD_CELL, BAD_COUNT = 0, 1, 2

_POW10 = np.array([10.0**k for k in range(23)])


# "nan" is [0:3], "infinity" [3:11] ("inf" its start); writable, as kfcal.aot's build types it (a
# read-only one is another signature to numba: the build would compile the parser once more)
_WORDS = np.frombuffer(b"naninfinity", dtype=np.uint8).copy()


@kernel("u1[::1] f8[:, ::1] f8[::1] u1[::1] i8 i8 i8[::1] f8[::1]", cache=True, nogil=True)
def _parse(buf, out, pow10, words, delim, comment, dest, factor):
    """Parse rows of buf into out: input cell c of a row goes to out[row, dest[c]] times factor[c], or is
    skipped unparsed when dest[c] < 0 (a text column).  ``delim``: the delimiter byte, or 32 for runs of
    blanks; lines whose first non-blank byte is ``comment`` (-1: none) and blank lines are skipped.
    Every row must have len(dest) cells.  Returns (rows, status, line, cell, byte offset).

    Written for a short compile (numba's compile time grows with the operations it types): each byte
    is read once into ``c``, and the end of buf reads as a line end (10)."""
    n = buf.shape[0]
    ncells = dest.shape[0]
    ws = delim == 32
    tab = 9 if delim != 9 else 32  # a tab is a blank unless it is the delimiter
    i = 0
    row = 0
    line = 0
    while i < n:
        line += 1
        j = i  # blank lines (and \r) and comment lines are skipped
        c = buf[j]
        while c == 32 or c == 9 or c == 13:
            j += 1
            c = buf[j] if j < n else 10
        if c == 10 or c == comment:
            while c != 10:
                j += 1
                c = buf[j] if j < n else 10
            i = j + 1
            continue
        c = buf[i]
        col = 0
        while True:
            while c == 32 or c == tab:  # one cell: leading blanks
                i += 1
                c = buf[i] if i < n else 10
            start = i
            if col >= ncells:
                return row, BAD_COUNT, line, col + 1, start
            d = dest[col]
            quoted = c == 34  # some tools put every field in double quotes (34)
            if quoted:
                i += 1
                c = buf[i] if i < n else 10
            if d < 0:  # a text column: skipped, never parsed; a quoted one to its closing quote
                while c != 10 and (c != 34 if quoted else (c != 32 and c != 9 and c != 13 if ws else c != delim)):
                    i += 1
                    c = buf[i] if i < n else 10
                if quoted and c == 34:
                    i += 1
                    c = buf[i] if i < n else 10
            else:
                neg = c == 45
                if neg or c == 43:
                    i += 1
                    c = buf[i] if i < n else 10
                m = 0
                nd = 0  # significant digits kept in m
                e10 = 0
                seen = False
                while 48 <= c <= 57:  # the digits: the hot loop
                    seen = True
                    if nd < 19:
                        if m or c != 48:
                            m = m * 10 + (c - 48)
                            nd += 1
                    else:
                        e10 += 1
                    i += 1
                    if i >= n:
                        break
                    c = buf[i]
                c = buf[i] if i < n else 10
                if c == 46:
                    i += 1
                    c = buf[i] if i < n else 10
                    while 48 <= c <= 57:
                        seen = True
                        if nd < 19:
                            m = m * 10 + (c - 48)
                            if m:
                                nd += 1
                            e10 -= 1
                        i += 1
                        if i >= n:
                            break
                        c = buf[i]
                    c = buf[i] if i < n else 10
                val = 0.0
                if seen:
                    if c == 101 or c == 69:
                        i += 1
                        c = buf[i] if i < n else 10
                        eneg = c == 45
                        if eneg or c == 43:
                            i += 1
                            c = buf[i] if i < n else 10
                        ex = 0
                        eseen = False
                        while 48 <= c <= 57:
                            eseen = True
                            if ex < 100000:
                                ex = ex * 10 + (c - 48)
                            i += 1
                            c = buf[i] if i < n else 10
                        if not eseen:
                            return row, BAD_CELL, line, col + 1, start
                        e10 += -ex if eneg else ex
                    val = float(m)
                    if m != 0:
                        if 0 <= e10 <= 22:
                            val = val * pow10[e10]
                        elif -22 <= e10 < 0:
                            val = val / pow10[-e10]
                        elif e10 > 0:
                            val = val * 10.0 ** e10
                        else:
                            val = (val / 1e22) * 10.0 ** (e10 + 22)
                else:  # nan, inf or infinity, in any case ((c | 32) lowers a letter, and no other byte to one)
                    a = 0 if (c | 32) == 110 else 3
                    w = 0
                    while w < 8 - 5 * (a == 0) and (c | 32) == words[a + w]:
                        w += 1
                        c = buf[i + w] if i + w < n else 10
                    if w != 3 and w != 8:
                        return row, BAD_CELL, line, col + 1, start
                    val = np.nan if a == 0 else np.inf
                    i += w
                out[row, d] = (-val if neg else val) * factor[col]
            col += 1
            k = i  # the cell's end: trailing blanks and a quote, then the delimiter or the line's end
            while c == 32 or c == 13 or c == 34 or c == tab:
                i += 1
                c = buf[i] if i < n else 10
            if c == 10:
                i += 1
                break
            if ws:
                if i == k:  # a number runs into other characters
                    return row, BAD_CELL, line, col, start
            elif c != delim:
                return row, BAD_CELL, line, col, start
            else:
                i += 1
                c = buf[i] if i < n else 10
        if col != ncells:
            return row, BAD_COUNT, line, col, i
        row += 1
    return row, OK, line, 0, i


PARALLEL_BYTES = 8 << 20  # above this, two threads parse the two halves (the parser releases the GIL)


def max_rows(nbytes: int, ncells: int = 7) -> int:
    """The most rows (complete or partly written) that nbytes can hold: a cell takes at least one
    character and its delimiter or line end ("0,0,0,0,0,0,0\n")."""
    return nbytes // (2 * ncells) + 2


_DEFAULT = (44, -1, np.arange(7, dtype=np.int64), np.ones(7), 7)  # kfcal's CSV: 7 cells, in order


def parse_rows(body, layout=None, out: np.ndarray | None = None, factor: np.ndarray | None = None):
    """Parse rows (no header) from bytes, a memoryview or a uint8 array.

    ``layout``: a :class:`kfcal.sequences.formats.Layout` (default: 7 comma-separated cells stored in
    order).  ``out``: where to write the rows, at least ``max_rows(len(body), ncells)`` of them; by
    default a new array (its pages beyond the rows parsed are never touched, so they cost no memory).
    ``factor``: per input cell, applied as it is stored (default the layout's: units, scale, axis signs;
    the reader's includes dt for rates, so that they become increments without another pass).
    Returns (data, status, line, cell, offset): data is a view of out; line is that of the error
    (from 1 in body), or the number of lines parsed.
    """
    if layout is None:
        delim, comment, dest, fac, width = _DEFAULT
    else:
        delim, comment, dest, fac, width = layout.delimiter, layout.comment, layout.dest, layout.factor, layout.width
    fac = np.asarray(fac if factor is None else factor, dtype=np.float64)
    res = _parse_all(body, delim, comment, dest, fac, width, out)
    if layout is not None and layout.offset is not None:  # raw counts: (raw - offset) x factor
        for c in np.flatnonzero(layout.offset):
            res[0][:, dest[c]] -= layout.offset[c] * fac[c]
    return res


def _parse_all(body, delim, comment, dest, fac, width, out):
    """:func:`parse_rows` without the offsets: one parser call, or two threads on a large body."""
    buf = np.frombuffer(body, dtype=np.uint8)
    if not buf.flags.writeable:  # bytes (a followed log's poll): one array type for the parser, not two
        buf = buf.copy()
    n = buf.shape[0]
    if out is None:
        out = np.empty((max_rows(n, dest.shape[0]), width))
    args = (_POW10, _WORDS, delim, comment, dest, fac)
    if n < PARALLEL_BYTES:
        rows, status, line, cell, off = _parse(buf, out, *args)
        return out[:rows], status, line, cell, off
    nl = np.flatnonzero(buf[n // 2:n // 2 + (1 << 20)] == 10)
    cut = n // 2 + int(nl[0]) + 1 if nl.size else n
    # the first half has at most as many rows as line ends: the second's go after (counted by numpy in
    # 1 MB pieces, whose temporaries are reused: as fast as a kernel, and no compile)
    b_at = sum(int(np.count_nonzero(buf[i:min(i + (1 << 20), cut)] == 10)) for i in range(0, cut, 1 << 20))
    res = [None, None]

    def run(k, b, o):
        res[k] = _parse(b, o, *args)

    th = threading.Thread(target=run, args=(1, buf[cut:], out[b_at:]))
    th.start()
    run(0, buf[:cut], out[:b_at])
    th.join()
    rows_a, status, line, cell, off = res[0]
    if status != OK:
        return out[:rows_a], status, line, cell, off
    lines_a = line
    rows_b, status, line, cell, off = res[1]
    if rows_a != b_at:  # blank or comment lines in the first half: close the hole
        out[rows_a:rows_a + rows_b] = out[b_at:b_at + rows_b]
    return out[:rows_a + rows_b], status, line + lines_a, cell, off + cut
