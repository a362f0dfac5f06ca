"""User-facing errors: one line naming the file, line or time, and what is wrong."""
from __future__ import annotations


class KfcalError(Exception):
    """A user's mistake or unusable input; the CLI prints it on one line and exits 2."""

    def __init__(self, message: str, path: str | None = None, line: int | None = None, time: float | None = None):
        self.path, self.line, self.time = path, line, time
        where = []
        if path is not None:
            where.append(str(path))
        if line is not None:
            where.append(f"line {line}")
        if time is not None:
            where.append(f"t={time:.3f} s")
        super().__init__((": ".join([", ".join(where), message])) if where else message)
