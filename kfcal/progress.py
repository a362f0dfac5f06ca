"""Terminal progress and machine-readable events: viewers in the sense of :func:`kfcal.api.calibrate`."""
from __future__ import annotations

import json
import sys
import time

import numpy as np

from kfcal.models import params
from kfcal.models.contact import position_attitude


class NullViewer:
    """The viewer interface that :func:`kfcal.api.calibrate` and the follower call; does nothing."""

    def position(self, t0, t1, index, face_on_slab, face_on_block, C_b_n, heading_rad=0.0):
        pass

    def update(self, t, position, values, sigmas, kind, nis, gate, accepted):
        pass

    def event(self, t, position, text, level="INFO"):
        pass

    def final(self, t, position, values, sigmas, text):
        pass


class Tee:
    """Several viewers as one."""

    def __init__(self, *viewers):
        self.viewers = [v for v in viewers if v is not None]

    def __getattr__(self, name):
        def call(*a, **k):
            for v in self.viewers:
                getattr(v, name)(*a, **k)
        return call


class Progress(NullViewer):
    """A bar on standard error: samples, positions, time left (redrawn at most 5 times a second)."""

    def __init__(self, n_samples: int, n_positions: int, stream=sys.stderr):
        self.n, self.P, self.stream = n_samples, n_positions, stream
        self.t0 = time.monotonic()
        self.last = 0.0
        self.dt = None

    def update(self, t, position, *a):
        now = time.monotonic()
        if now - self.last < 0.2 or t is None:
            return
        self.last = now
        frac = min(1.0, (position + 1) / self.P)
        el = now - self.t0
        left = el * (1 - frac) / frac if frac > 0 else float("nan")
        bar = "#" * int(30 * frac) + "." * (30 - int(30 * frac))
        self.stream.write(f"\r[{bar}] position {position + 1}/{self.P}, t={t:.0f} s, ~{left:.0f} s left ")
        self.stream.flush()

    def final(self, *a):
        self.stream.write("\r" + " " * 78 + "\r")
        self.stream.flush()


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
        viewer.update(t, p, params.from_si(eng.theta), eng.sigma, kind, parts, gate, ok)

    def on_note(t, text):
        viewer.event(last["t"] if t is None else t, last["p"], text)

    return on_update, on_note


def show_position(viewer, seq, intervals, i):
    a, b = seq.positions[i]
    iv = intervals[i]
    C = position_attitude(np.zeros(params.N_PARAMS), seq.site.heading_rad, a, b)
    viewer.position(iv.t0, iv.t1, i, a, b, C, seq.site.heading_rad)
