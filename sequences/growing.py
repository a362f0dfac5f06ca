"""A log that is still being written (a file, or standard input): complete lines are parsed and cleaned
as they arrive, a thread reading the bytes.  Any format a [log] table describes, as for a whole file."""
from __future__ import annotations

import hashlib
import os
import queue
import stat
import sys
import threading
import time

import numpy as np

from kfcal.models.errors import KfcalError

from .clean import RowCleaner
from .csvfast import OK, parse_rows
from .formats import LogFormat
from .imulog import ImuLog
from .reader import read_preamble, row_error
from .samples import SampleBuffer, synthesize_time
from .spikes import SPIKE_STAT_SAMPLES, output_quanta

READ_PIECE = 1 << 18  # bytes read at a time
POLL_CHUNKS = 4  # pieces queued and taken at a time (1 MB): what the loop holds beyond its rests and moves
HEAD_BYTES = 4096  # a followed file's first bytes, kept to tell a file rewritten from its start


class GrowingLog:
    """A log being written: complete lines are parsed as they arrive (a thread reads the bytes).

    The sample interval is preliminary (its first rows) while the log grows, so that the filter can
    start; :meth:`finish` fits the time base over all of it and rescales the samples still held."""

    def __init__(self, path: str, resume_bytes: int = 0, fmt: LogFormat | None = None, complete: bool = False,
                 strict: bool = False):
        """``resume_bytes``: take the file's first bytes at once (a resumed run), then follow from there;
        ``fmt``: the log's format (None: kfcal's CSV, told by its header); ``complete``: the file is whole
        (its end is the end of the log, as standard input's is); ``strict``: a last line without its
        newline at the end is an error (else dropped and counted)."""
        self.path, self.complete, self.strict = path, complete or path == "-", strict
        # bounded: a log that is already long (or written faster than it is calibrated) waits in its
        # file, not in memory
        self.q: queue.Queue = queue.Queue(maxsize=POLL_CHUNKS)
        self.eof = False  # standard input closed
        self.changed: dict | None = None  # the file truncated or replaced under the reader (see _changed)
        self.head = b""  # the file's first HEAD_BYTES as read
        self.buf = b""
        self.consumed = 0  # bytes of complete lines taken
        self.lines = 0  # lines taken, preamble included
        self.sha = hashlib.sha256()
        self.fmt = fmt
        self.layout = None
        self.form = None
        self.rows = 0  # data rows parsed (the sample count of a log without a time column)
        self.cleaner: RowCleaner | None = None
        self.samples: SampleBuffer | None = None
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
            self._keep_head(piece)
            self.q.put(piece)
            self.poll()
        threading.Thread(target=self._reader, args=(src,), daemon=True).start()

    def _keep_head(self, piece: bytes) -> None:
        """The file's first HEAD_BYTES as they were read (:meth:`_changed` compares the file with them)."""
        if len(self.head) < HEAD_BYTES:
            self.head += piece[:HEAD_BYTES - len(self.head)]

    def _reader(self, src):
        # a file being written: is it still the one being read? (a pipe has no size or start to look at)
        watch = not self.complete and stat.S_ISREG(os.fstat(src.fileno()).st_mode)
        while True:
            taken = src.tell() if watch else 0
            chunk = src.read1(READ_PIECE) if hasattr(src, "read1") else src.read(READ_PIECE)
            why = self._changed(src, taken) if watch else None
            if why:  # this piece may be of the new file: left out, the loop told
                self.q.put(why)
                return
            if chunk:
                self._keep_head(chunk)
                self.q.put(chunk)
            elif self.complete:
                self.q.put(None)
                return
            else:
                time.sleep(0.01)

    def _changed(self, src, taken: int) -> dict | None:
        """The file being read truncated (its size below what was read, or its first bytes not the ones
        read: copy-truncate, a logger restarted) or replaced (another file at the path); None if not.
        Looked at after every read, so that a piece read after the change is left out; ``taken``: the
        bytes read before it."""
        st = os.fstat(src.fileno())
        kind = why = None
        if st.st_size < src.tell():
            kind, why = "truncated", f"shrank to {st.st_size} bytes, below the {src.tell()} bytes read"
        elif self.head and hasattr(os, "pread") and os.pread(src.fileno(), len(self.head), 0) != self.head:
            kind, why = "truncated", "was rewritten from its start (its first bytes changed)"
        else:
            try:
                now = os.stat(self.path)
            except OSError:  # moved away (rotated by renaming): its writer may go on in it, as this reader does
                return None
            if (now.st_dev, now.st_ino) != (st.st_dev, st.st_ino):
                kind, why = "replaced", "was replaced by another file (another inode at its path)"
        if kind is None:
            return None
        return {"kind": kind, "reason": why, "at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                "bytes_read": taken, "size": st.st_size}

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
            if isinstance(c, dict):
                self.changed = c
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
        if self.layout is None:  # the preamble may come in pieces: wait for all of it
            pre = read_preamble(body, self.fmt, self.path, final=False)
            if pre is None:
                self.buf = body + self.buf
                return 0
            self.fmt, self.layout, off, self.lines = pre
            lay = self.layout
            self.form = self.fmt.form
            self.cleaner = RowCleaner(self.path, lay.rate_mask, 0.01, self.fmt.rate_hz, lay.has_time, lay.width)
            self.samples = SampleBuffer(1 << 16, lay.width)
            self.sha.update(body[:off])
            self.consumed += off
            body = body[off:]
        self.sha.update(body)
        self.consumed += len(body)
        return self._take(body)

    def _take(self, body: bytes) -> int:
        lay = self.layout
        rows, status, line, cell, _ = parse_rows(body, lay)
        first = self.lines + 1
        if status != OK:
            raise row_error(status, body, line, cell, lay, self.fmt, self.path, first)
        if not lay.has_time and len(rows):
            synthesize_time(rows, self.rows, 1.0 / self.fmt.rate_hz)
        self.rows += len(rows)
        self.lines += body.count(b"\n")
        return self._add(self.cleaner.push(rows, first, final=self.eof))

    def flush_pending(self):
        """At the end: samples still waiting for the sample interval; a last line cut off."""
        if self.buf.strip():
            if self.strict and self.changed is None:  # a line cut by a truncation is no error of the log
                raise KfcalError(f"truncated last line {self.buf.decode('utf-8', 'replace')!r}", path=self.path,
                                 line=self.lines + 1)
            if self.cleaner is not None:
                self.cleaner.faults["truncated_last_line"] = 1
            self.buf = b""
        if self.cleaner is not None:
            self._add(self.cleaner.push(np.empty((0, self.layout.width)), self.lines + 1, final=True))
            self._quanta(True)

    def _add(self, pieces) -> int:
        n0 = self.samples.n
        for tga in pieces:
            self.samples.add(*tga)
        self._quanta(False)
        return self.samples.n - n0

    def _quanta(self, final: bool):
        """Once there are SPIKE_STAT_SAMPLES samples (before the follower derives anything from them): the
        interval refitted to their stamps (all samples are still held, so they are rescaled to it), and the
        outputs' quanta."""
        c = self.cleaner
        if c.quanta is None and (self.samples.n >= SPIKE_STAT_SAMPLES or (final and self.samples.n)):
            t = self.samples.arrays()[0]
            self.samples.rescale(c.refine(t[:SPIKE_STAT_SAMPLES]), c.rate_mask)
            c.quanta = output_quanta(*self.samples.arrays()[1:])

    def finish(self) -> float:
        """The final time base (the fit over all the log): the samples still held rescaled to it.  Returns
        the factor the rates were multiplied by (1.0: none), for what was derived from given-back samples."""
        rho = self.cleaner.finish()
        self.samples.rescale(rho, self.cleaner.rate_mask)
        return rho

    @property
    def n(self) -> int:
        return self.samples.n if self.samples is not None else 0

    @property
    def log(self) -> ImuLog:
        return ImuLog.from_buffer(self.samples, self.cleaner, self.form, self.path, self.sha.hexdigest(),
                                  self.fmt.source)
