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

import numba
import numpy as np

OK, BAD_CELL, BAD_COUNT = 0, 1, 2

_POW10 = np.array([10.0**k for k in range(23)])


@numba.njit(cache=True, nogil=True, inline="always")  # inlined: no compile of its own per literal argument
def _lower(c):
    return c + 32 if 65 <= c <= 90 else c


_WORDS = np.frombuffer(b"naninfinity", dtype=np.uint8)  # "nan" is [0:3], "inf" [3:6], "infinity" [3:11]


@numba.njit(cache=True, nogil=True, inline="always")  # inlined: its literal bounds would compile it thrice
def _word(buf, i, n, words, a, b):
    """Does buf[i:] start with the lower-case ASCII word words[a:b] (case-insensitive)?"""
    if i + b - a > n:
        return False
    for k in range(b - a):
        if _lower(buf[i + k]) != words[a + k]:
            return False
    return True


@numba.njit(cache=True, nogil=True)
def _parse(buf, out, pow10, words, delim, comment, dest, factor):
    """Parse rows of buf into out: input cell c of a row goes to out[row, dest[c]] times factor[c], or is
    skipped unparsed when dest[c] < 0 (a text column).  ``delim``: the delimiter byte, or 32 for runs of
    blanks; lines whose first non-blank byte is ``comment`` (-1: none) and blank lines are skipped.
    Every row must have len(dest) cells.  Returns (rows, status, line, cell, byte offset)."""
    n = buf.shape[0]
    ncells = dest.shape[0]
    ws = delim == 32
    i = 0
    row = 0
    line = 0
    while i < n:
        line += 1
        j = i  # blank lines (and \r) and comment lines are skipped
        while j < n and (buf[j] == 32 or buf[j] == 9 or buf[j] == 13):
            j += 1
        if j >= n or buf[j] == 10:
            i = j + 1
            continue
        if buf[j] == comment:
            while j < n and buf[j] != 10:
                j += 1
            i = j + 1
            continue
        col = 0
        while True:
            # one cell: leading blanks (a tab is a blank unless it is the delimiter)
            while i < n and (buf[i] == 32 or (buf[i] == 9 and delim != 9)):
                i += 1
            start = i
            if col >= ncells:
                return row, BAD_COUNT, line, col + 1, start
            d = dest[col]
            quoted = i < n and buf[i] == 34  # some tools put every field in double quotes (34)
            if quoted:
                i += 1
            if d < 0 and quoted:  # a quoted text cell: to its closing quote (a delimiter inside is text)
                while i < n and buf[i] != 34 and buf[i] != 10:
                    i += 1
                if i < n and buf[i] == 34:
                    i += 1
            elif d < 0:  # an ignored column: skipped to its end, never parsed (text is fine)
                if ws:
                    while i < n and buf[i] != 32 and buf[i] != 9 and buf[i] != 10 and buf[i] != 13:
                        i += 1
                else:
                    while i < n and buf[i] != delim and buf[i] != 10:
                        i += 1
            else:
                neg = False
                if i < n and (buf[i] == 45 or buf[i] == 43):
                    neg = buf[i] == 45
                    i += 1
                m = 0
                nd = 0  # significant digits kept in m
                e10 = 0
                seen = False
                while i < n and 48 <= buf[i] <= 57:
                    seen = True
                    if nd < 19:
                        if m or buf[i] != 48:
                            m = m * 10 + (buf[i] - 48)
                            nd += 1 if m else 0
                    else:
                        e10 += 1
                    i += 1
                if i < n and buf[i] == 46:
                    i += 1
                    while i < n and 48 <= buf[i] <= 57:
                        seen = True
                        if nd < 19:
                            m = m * 10 + (buf[i] - 48)
                            if m:
                                nd += 1
                            e10 -= 1
                        i += 1
                val = 0.0
                if seen:
                    if i < n and (buf[i] == 101 or buf[i] == 69):
                        i += 1
                        eneg = False
                        if i < n and (buf[i] == 45 or buf[i] == 43):
                            eneg = buf[i] == 45
                            i += 1
                        ex = 0
                        eseen = False
                        while i < n and 48 <= buf[i] <= 57:
                            eseen = True
                            if ex < 100000:
                                ex = ex * 10 + (buf[i] - 48)
                            i += 1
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
                elif _word(buf, i, n, words, 0, 3):
                    val = np.nan
                    i += 3
                elif _word(buf, i, n, words, 3, 11):
                    val = np.inf
                    i += 8
                elif _word(buf, i, n, words, 3, 6):
                    val = np.inf
                    i += 3
                else:
                    return row, BAD_CELL, line, col + 1, start
                out[row, d] = (-val if neg else val) * factor[col]
            col += 1
            k = i  # the cell's end: trailing blanks and a quote, then the delimiter or the line's end
            while i < n and (buf[i] == 32 or buf[i] == 13 or buf[i] == 34 or (buf[i] == 9 and delim != 9)):
                i += 1
            if i >= n or buf[i] == 10:
                i += 1
                break
            if ws:
                if i == k:  # a number runs into other characters
                    return row, BAD_CELL, line, col, start
            elif buf[i] != delim:
                return row, BAD_CELL, line, col, start
            else:
                i += 1
        if col != ncells:
            return row, BAD_COUNT, line, col, i
        row += 1
    return row, OK, line, 0, i


PARALLEL_BYTES = 8 << 20  # above this, two threads parse the two halves (the parser releases the GIL)


@numba.njit(cache=True, nogil=True)
def _count_nl(buf):
    n = 0
    for c in buf:
        if c == 10:
            n += 1
    return n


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
    b_at = _count_nl(buf[:cut])  # the first half has at most this many rows: the second's go after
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
