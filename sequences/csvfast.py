"""A fast CSV parser for the logs (numba): 7 numeric cells a row, errors located by line and cell.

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


@numba.njit(cache=True, nogil=True)
def _lower(c):
    return c + 32 if 65 <= c <= 90 else c


@numba.njit(cache=True, nogil=True)
def _word(buf, i, n, w):
    """Does buf[i:] start with the lower-case ASCII word w (case-insensitive)?"""
    if i + len(w) > n:
        return False
    for k in range(len(w)):
        if _lower(buf[i + k]) != w[k]:
            return False
    return True


@numba.njit(cache=True, nogil=True)
def _parse(buf, ncols, out, pow10, scale):
    """Parse rows of buf into out (rows, ncols), each cell times scale[col].
    Returns (rows, status, line, cell, byte offset)."""
    n = buf.shape[0]
    i = 0
    row = 0
    line = 0
    nan_w = np.array([110, 97, 110], dtype=np.uint8)
    inf_w = np.array([105, 110, 102], dtype=np.uint8)
    infinity_w = np.array([105, 110, 102, 105, 110, 105, 116, 121], dtype=np.uint8)
    while i < n:
        line += 1
        # skip blank lines and \r
        if buf[i] == 10:
            i += 1
            continue
        if buf[i] == 13 and i + 1 < n and buf[i + 1] == 10:
            i += 2
            continue
        col = 0
        while True:
            # one cell
            while i < n and (buf[i] == 32 or buf[i] == 9):
                i += 1
            start = i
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
            elif _word(buf, i, n, nan_w):
                val = np.nan
                i += 3
            elif _word(buf, i, n, infinity_w):
                val = np.inf
                i += 8
            elif _word(buf, i, n, inf_w):
                val = np.inf
                i += 3
            else:
                return row, BAD_CELL, line, col + 1, start
            while i < n and (buf[i] == 32 or buf[i] == 9 or buf[i] == 13):
                i += 1
            if col >= ncols:
                return row, BAD_COUNT, line, col + 1, start
            out[row, col] = (-val if neg else val) * scale[col]
            col += 1
            if i >= n or buf[i] == 10:
                i += 1
                break
            if buf[i] != 44:
                return row, BAD_CELL, line, col, start
            i += 1
        if col != ncols:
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


MIN_ROW_BYTES = 14  # "0,0,0,0,0,0,0\n": no row of 7 cells is shorter


def max_rows(nbytes: int) -> int:
    """The most rows (complete or partly written) that nbytes of CSV can hold."""
    return nbytes // MIN_ROW_BYTES + 2


def parse_rows(body, ncols: int = 7, out: np.ndarray | None = None, scale: np.ndarray | None = None):
    """Parse CSV rows (no header) from bytes, a memoryview or a uint8 array.

    ``out``: where to write the rows, at least ``max_rows(len(body))`` of them; by default a new array
    (its pages beyond the rows parsed are never touched, so they cost no memory).  ``scale``: a factor
    per column applied as the cells are stored (rates to increments, without another pass).
    Returns (data, status, line, cell, offset): data is a view of out; line is that of the error
    (from 1 in body), or the number of lines parsed.
    """
    buf = np.frombuffer(body, dtype=np.uint8)
    n = buf.shape[0]
    scale = np.ones(ncols) if scale is None else np.asarray(scale, dtype=np.float64)
    if out is None:
        out = np.empty((max_rows(n), ncols))
    if n < PARALLEL_BYTES:
        rows, status, line, cell, off = _parse(buf, ncols, out, _POW10, scale)
        return out[:rows], status, line, cell, off
    nl = np.flatnonzero(buf[n // 2:n // 2 + (1 << 20)] == 10)
    cut = n // 2 + int(nl[0]) + 1 if nl.size else n
    b_at = _count_nl(buf[:cut])  # the first half has at most this many rows: the second's go after
    res = [None, None]

    def run(k, b, o):
        res[k] = _parse(b, ncols, o, _POW10, scale)

    th = threading.Thread(target=run, args=(1, buf[cut:], out[b_at:]))
    th.start()
    run(0, buf[:cut], out[:b_at])
    th.join()
    rows_a, status, line, cell, off = res[0]
    if status != OK:
        return out[:rows_a], status, line, cell, off
    lines_a = line
    rows_b, status, line, cell, off = res[1]
    if rows_a != b_at:  # blank lines in the first half: close the hole
        out[rows_a:rows_a + rows_b] = out[b_at:b_at + rows_b]
    return out[:rows_a + rows_b], status, line + lines_a, cell, off + cut
