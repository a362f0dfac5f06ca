"""Terminal progress and machine-readable events: viewers in the sense of :func:`kfcal.api.calibrate`."""
from __future__ import annotations

import json
import shutil
import sys
import time



class NullViewer:
    """The viewer interface that :func:`kfcal.api.calibrate` and the follower call; does nothing.

    ``guided``: the viewer shows :meth:`guidance` (a whole-file run computes it only then)."""

    guided = False

    def position(self, t0, t1, index, what, C_b_w=None):
        pass

    def update(self, t, position, values, sigmas, kind, nis, gate, accepted):
        pass

    def event(self, t, position, text, level="INFO"):
        pass

    def final(self, t, position, values, sigmas, text):
        pass

    def guidance(self, g):
        """``g``: a :class:`kfcal.follow.guidance.Guidance` (the operator's guidance at log time g.t)."""
        pass


class Tee:
    """Several viewers as one."""

    def __init__(self, *viewers):
        self.viewers = [v for v in viewers if v is not None]

    @property
    def guided(self) -> bool:
        return any(getattr(v, "guided", hasattr(v, "guidance")) for v in self.viewers)

    def __getattr__(self, name):
        def call(*a, **k):
            for v in self.viewers:
                getattr(v, name)(*a, **k)
        return call


REDRAW_S = 0.2  # a line rewritten in place is redrawn at most this often, s (5 times a second)
PLAIN_STEP = 0.1  # a bar on a stream that is not a terminal prints a line every tenth of the work


def _is_tty(stream) -> bool:
    return bool(getattr(stream, "isatty", lambda: False)())


def _width(stream) -> int:
    return max(20, shutil.get_terminal_size((100, 24)).columns - 1)


class StatusLine:
    """One status line at the bottom of a terminal, rewritten in place; plain lines elsewhere.

    :meth:`show` rewrites the line (a terminal: at most every REDRAW_S unless
    ``lasting``); elsewhere only ``lasting`` texts are printed, one a line
    (the refreshes would flood a log file).  :meth:`print` writes an ordinary
    line, above the status line on a terminal.  :meth:`close` ends it.
    """

    def __init__(self, stream=None, tty: bool | None = None):
        self.stream = stream or sys.stdout
        self.tty = _is_tty(self.stream) if tty is None else tty
        self.text = ""
        self.drawn = 0.0

    def _draw(self):
        self.stream.write("\r\033[K" + self.text[:_width(self.stream)])
        self.stream.flush()
        self.drawn = time.monotonic()

    def show(self, text: str, lasting: bool = False):
        self.text = text
        if not self.tty:
            if lasting:
                self.stream.write(text + "\n")
                self.stream.flush()
        elif lasting or time.monotonic() - self.drawn >= REDRAW_S:
            self._draw()

    def print(self, text: str):
        if self.tty and self.text:
            self.stream.write("\r\033[K")
        self.stream.write(text + "\n")
        if self.tty and self.text:
            self._draw()
        self.stream.flush()

    def close(self):
        if self.tty and self.text:
            self._draw()
            self.stream.write("\n")
            self.stream.flush()
        self.text = ""


class ProgressBar:
    """Work of ``total`` items (positions, Monte Carlo runs) as a bar with the time left, e.g.
    ``[##########....................] 18/54 positions, 7 s left``.

    On a terminal the bar is redrawn in place (at most every REDRAW_S); on
    any other stream a plain line is printed every PLAIN_STEP of the work.
    ``detail`` is appended (e.g. the log time reached, a failed run).
    """

    WIDTH = 30

    def __init__(self, total: int, unit: str = "", stream=None, tty: bool | None = None):
        self.total, self.unit = max(1, int(total)), unit
        self.line = StatusLine(stream or sys.stderr, tty)
        self.t0 = time.monotonic()
        self.step = -1

    def text(self, done: int, detail: str = "") -> str:
        frac = min(1.0, max(0.0, done / self.total))
        el = time.monotonic() - self.t0
        left = f", {el * (1 - frac) / frac:.0f} s left" if 0 < frac < 1 else ""
        bar = "#" * int(self.WIDTH * frac) + "." * (self.WIDTH - int(self.WIDTH * frac))
        unit = f" {self.unit}" if self.unit else ""
        return f"[{bar}] {done}/{self.total}{unit}{left}" + (f", {detail}" if detail else "")

    def update(self, done: int, detail: str = ""):
        step = int(min(done, self.total) / self.total / PLAIN_STEP)
        lasting = not self.line.tty and step != self.step
        if lasting:
            self.step = step
        self.line.show(self.text(done, detail), lasting=lasting or done >= self.total)

    def close(self, summary: str | None = None):
        """End the bar: on a terminal it is replaced by ``summary`` (or cleared)."""
        if self.line.tty:
            self.line.stream.write("\r\033[K" + (summary + "\n" if summary else ""))
            self.line.stream.flush()
            self.line.text = ""
        elif summary:
            self.line.print(summary)


class Progress(NullViewer):
    """A whole-file run as a :class:`ProgressBar` of positions on standard error."""

    def __init__(self, n_samples: int, n_positions: int, stream=sys.stderr):
        self.bar = ProgressBar(n_positions, "positions", stream)

    def update(self, t, position, *a):
        if t is not None:
            self.bar.update(position, f"t={t:.0f} s")

    def final(self, *a):
        self.bar.close()


def json_emitter(stream=sys.stdout):
    def emit(d: dict):
        stream.write(json.dumps(d) + "\n")
        stream.flush()
    return emit


def viewer_hooks(viewer):
    """(on_update, on_note) callbacks of the filter that tell ``viewer`` (None: no hooks)."""
    if viewer is None:
        return None, None
    last = {"t": 0.0, "p": 0}

    def on_update(t, p, eng, kind, parts, ok, gate):
        last["t"], last["p"] = t, p
        viewer.update(t, p, eng.layout.params.from_si(eng.theta), eng.sigma, kind, parts, gate, ok)

    def on_note(t, text):
        viewer.event(last["t"] if t is None else t, last["p"], text)

    return on_update, on_note


def show_position(viewer, seq, intervals, i):
    """Position i to the viewer: what it is and the attitude to draw (the fixture's, ideal)."""
    iv, q, fx = intervals[i], seq.positions[i], seq.fixture()
    viewer.position(iv.t0, iv.t1, i, fx.label(q), fx.drawn(q))
