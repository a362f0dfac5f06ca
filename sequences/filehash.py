"""The SHA-256 of a log file, in a thread: light to import, so that it can start before the run's imports."""
from __future__ import annotations

import hashlib
import os
import sys
import threading
from concurrent.futures import Future
from pathlib import Path


def _background() -> None:
    """This thread at the lowest priority (Linux schedules threads one by one): it takes what the
    run leaves of the cores (the imports, the single-threaded filter), not the parser's share."""
    if sys.platform.startswith("linux"):  # elsewhere PRIO_PROCESS would be the whole process's
        try:
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 19)
        except (AttributeError, OSError):
            pass


def file_digest(path: str | Path) -> Future:
    """Start hashing a file in a thread (hashlib releases the GIL); returns a Future of the hex digest.

    Started before the heavy imports, at the lowest priority: it runs beside the imports and the
    filter and yields to the parser's threads; a log waits for it only when its digest is asked for
    (:meth:`ImuLog.sha256`, by the result)."""
    fut: Future = Future()

    def run():
        _background()
        try:
            # one buffer, no heap growth; large pieces: each needs the GIL back, which imports hold for long
            sha, piece = hashlib.sha256(), bytearray(16 << 20)
            view = memoryview(piece)
            with open(path, "rb") as f:
                while k := f.readinto(piece):
                    sha.update(view[:k])
            fut.set_result(sha.hexdigest())
        except BaseException as e:  # noqa: BLE001 - the reader reports it, naming the file
            fut.set_exception(e)

    threading.Thread(target=run, daemon=True).start()
    return fut
