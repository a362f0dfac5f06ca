"""The SHA-256 of a log file, in a thread: light to import, so that it can start before numba loads."""
from __future__ import annotations

import hashlib
import threading
from concurrent.futures import Future
from pathlib import Path


def file_digest(path: str | Path) -> Future:
    """Start hashing a file in a thread (hashlib releases the GIL); returns a Future of the hex digest.

    Started before the heavy imports, it runs beside numba's start-up instead of beside the parser."""
    fut: Future = Future()

    def run():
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
