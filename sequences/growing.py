"""A log that is still being written (a file, or standard input): complete lines are parsed and cleaned
as they arrive, a thread reading the bytes."""
from __future__ import annotations

import hashlib
import queue
import sys
import threading
import time

import numpy as np

from kfcal.models.errors import KfcalError

from .clean import RowCleaner
from .csvfast import BAD_COUNT, OK, parse_rows
from .imulog import HEADERS, ImuLog, SampleBuffer

READ_PIECE = 1 << 18  # bytes read at a time
POLL_CHUNKS = 4  # pieces queued and taken at a time (1 MB): what the loop holds beyond its rests and moves


class GrowingLog:
    """A CSV log being written: complete lines are parsed as they arrive (a thread reads the bytes)."""

    def __init__(self, path: str, resume_bytes: int = 0, complete: bool = False, strict: bool = False):
        """``resume_bytes``: take the file's first bytes at once (a resumed run), then follow from there;
        ``complete``: the file is whole (its end is the end of the log, as standard input's is);
        ``strict``: a last line without its newline at the end is an error (else dropped and counted)."""
        self.path, self.complete, self.strict = path, complete or path == "-", strict
        # bounded: a log that is already long (or written faster than it is calibrated) waits in its
        # file, not in memory
        self.q: queue.Queue = queue.Queue(maxsize=POLL_CHUNKS)
        self.eof = False  # standard input closed
        self.buf = b""
        self.consumed = 0  # bytes of complete lines taken
        self.lines = 0  # lines taken, header included
        self.sha = hashlib.sha256()
        self.form = None
        self.cleaner: RowCleaner | None = None
        self.samples = SampleBuffer(1 << 16)
        if path == "-":
            src = sys.stdin.buffer
        else:
            try:
                src = open(path, "rb")
            except FileNotFoundError:
                raise KfcalError("no such file", path=path) from None
            except OSError as e:
                raise KfcalError(f"cannot read: {e.strerror}", path=path) from None
        while resume_bytes > 0:  # in pieces, so that the bytes are never all held at once
            piece = src.read(min(resume_bytes, READ_PIECE * POLL_CHUNKS))
            if not piece:
                break
            resume_bytes -= len(piece)
            self.q.put(piece)
            self.poll()
        threading.Thread(target=self._reader, args=(src,), daemon=True).start()

    def _reader(self, src):
        while True:
            chunk = src.read1(READ_PIECE) if hasattr(src, "read1") else src.read(READ_PIECE)
            if chunk:
                self.q.put(chunk)
            elif self.complete:
                self.q.put(None)
                return
            else:
                time.sleep(0.01)

    def poll(self) -> int:
        """Take the bytes that arrived; returns the number of new samples."""
        chunks = []
        while len(chunks) < POLL_CHUNKS:  # at most this much a poll: the caller frees finished rests between
            try:
                c = self.q.get_nowait()
            except queue.Empty:
                break
            if c is None:
                self.eof = True
                break
            chunks.append(c)
        if not chunks:
            return 0
        data = self.buf + b"".join(chunks)
        last = data.rfind(b"\n")
        if last < 0:
            self.buf = data
            return 0
        body, self.buf = data[:last + 1], data[last + 1:]
        self.sha.update(body)
        self.consumed += len(body)
        if self.form is None:
            nl = body.find(b"\n")
            header = body[:nl].decode("utf-8", "replace").strip().lstrip("\ufeff")
            cols = tuple(c.strip() for c in header.split(","))
            self.form = next((f for f, h in HEADERS.items() if cols == h), None)
            if self.form is None:
                raise KfcalError(f"unknown columns {header!r}", path=self.path, line=1)
            self.cleaner = RowCleaner(self.path, self.form)
            self.lines = 1
            body = body[nl + 1:]
        return self._take(body)

    def _take(self, body: bytes) -> int:
        rows, status, line, cell, _ = parse_rows(body, 7)
        first = self.lines + 1
        if status != OK:
            what = "wrong number of cells" if status == BAD_COUNT else f"non-numeric cell {cell}"
            raise KfcalError(what, path=self.path, line=first + line - 1)
        self.lines += body.count(b"\n")
        return self._add(self.cleaner.push(rows, first, final=self.eof))

    def flush_pending(self):
        """At the end: samples still waiting for the sample interval; a last line cut off."""
        if self.buf.strip():
            if self.strict:
                raise KfcalError(f"truncated last line {self.buf.decode('utf-8', 'replace')!r}", path=self.path,
                                 line=self.lines + 1)
            if self.cleaner is not None:
                self.cleaner.faults["truncated_last_line"] = 1
            self.buf = b""
        if self.cleaner is not None:
            self._add(self.cleaner.push(np.empty((0, 7)), self.lines + 1, final=True))

    def _add(self, pieces) -> int:
        n0 = self.samples.n
        for tga in pieces:
            self.samples.add(*tga)
        return self.samples.n - n0

    @property
    def n(self) -> int:
        return self.samples.n

    @property
    def log(self) -> ImuLog:
        c = self.cleaner
        return ImuLog(*self.samples.arrays()[:1], c.dt, *self.samples.arrays()[1:], self.form, self.path,
                      self.sha.hexdigest(), c.faults, c.gaps)
