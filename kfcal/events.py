"""A log's events, as data: each knows the measurement it gives (or, for a move, how it is propagated).

A plan (:mod:`kfcal.plan`) is a list of these, in time order; the engines (:mod:`kfcal.filter`), the
reference engine, the batch solver and the outlier tests read them through their attributes and the
measurement objects they give (:mod:`kfcal.measurements`), never by position in a tuple.

- :class:`Anchor`: the attitude chain (re)starts at a position, from the fixture's attitude alone;
- :class:`Move`: the gyro samples [i0, i1) between two rests propagate the attitude;
- :class:`Contact`: at a position the fixture ties the attitude to its parameters;
- :class:`RestBlock`: the mean outputs of a block of a rest's samples.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from .measurements import ContactMeasurement, RestMeasurement, TriadRestMeasurement


@dataclass(frozen=True)
class Model:
    """What turns an event into a measurement: the state layout, the fixture and the site's references
    (g_n: gravity [0, 0, g] m/s^2, omega_ie_n: Earth rate rad/s, both in n)."""

    layout: object
    fixture: object
    g_n: np.ndarray
    omega_ie_n: np.ndarray


@dataclass(frozen=True)
class Anchor:
    position: int  # 0-based
    t: float | None = None  # s, the rest's start
    kind: ClassVar[str] = "anchor"

    def measurement(self, model: Model, theta_nom, placement_arcsec: float) -> ContactMeasurement:
        """The contact at the linearisation point (where its residual is zero): the anchor's relation."""
        q = model.fixture.positions[self.position]
        C = model.fixture.attitude(theta_nom, q)
        return ContactMeasurement(model.layout, model.fixture, C, theta_nom, q, placement_arcsec)

    def to_data(self) -> list:
        return ["anchor", int(self.position), None if self.t is None else float(self.t)]


@dataclass(frozen=True)
class Move:
    i0: int  # first sample of the move
    i1: int  # one past its last
    position: int  # the position it arrives at (0-based)
    kind: ClassVar[str] = "move"

    def to_data(self) -> list:
        return ["move", int(self.i0), int(self.i1), int(self.position)]


@dataclass(frozen=True)
class Contact:
    position: int  # 0-based
    t: float  # s, the rest's start
    kind: ClassVar[str] = "contact"

    def measurement(self, model: Model, C_nom, theta_nom, placement_arcsec: float) -> ContactMeasurement:
        q = model.fixture.positions[self.position]
        return ContactMeasurement(model.layout, model.fixture, C_nom, theta_nom, q, placement_arcsec)

    def to_data(self) -> list:
        return ["contact", int(self.position), float(self.t)]


@dataclass(frozen=True)
class RestBlock:
    position: int
    i0: int
    i1: int
    t_end: float
    n: int  # samples used (spikes removed)
    accel_mean: np.ndarray  # m/s^2, mean output
    gyro_mean: np.ndarray  # rad/s, mean output
    kind: ClassVar[str] = "rest"

    def measurement(self, model: Model, C_nom, theta_nom, var_a, var_g) -> RestMeasurement:
        """The rest update; ``var_a``, ``var_g``: the variances of its mean outputs per axis (SI)."""
        return RestMeasurement(
            TriadRestMeasurement(model.layout, "accel", model.g_n, C_nom, theta_nom, self.accel_mean, np.diag(var_a)),
            TriadRestMeasurement(model.layout, "gyro", model.omega_ie_n, C_nom, theta_nom, self.gyro_mean,
                                 np.diag(var_g), g_n=model.g_n))

    def to_data(self) -> list:
        return ["rest", int(self.position), int(self.i0), int(self.i1), float(self.t_end), int(self.n),
                [float(v) for v in self.accel_mean], [float(v) for v in self.gyro_mean]]


def merged(a: RestBlock, b: RestBlock) -> RestBlock:
    """Two consecutive blocks of one rest as one (their means weighted by length)."""
    n = a.n + b.n
    return RestBlock(b.position, a.i0, b.i1, b.t_end, n, (a.accel_mean * a.n + b.accel_mean * b.n) / n,
                     (a.gyro_mean * a.n + b.gyro_mean * b.n) / n)


def time_of(ev, t: np.ndarray) -> float | None:
    """The time an event ends at (s), from the log's stamps ``t``; None for an anchor."""
    if isinstance(ev, RestBlock):
        return float(ev.t_end)
    if isinstance(ev, Move):
        return float(t[ev.i1 - 1])
    if isinstance(ev, (Contact, Anchor)):
        return None if ev.t is None else float(ev.t)
    return None


# -- as data (checkpoints): plain lists, numbers and strings, no code -----------------------------------

def to_data(events: list) -> list:
    return [ev.to_data() for ev in events]


def from_data(data: list) -> list:
    out = []
    for ev in data:
        kind = ev[0]
        if kind in ("rest", "static"):  # "static": a checkpoint written before the events had one name
            p, i0, i1, t, n, a, g = ev[1:]
            out.append(RestBlock(int(p), int(i0), int(i1), float(t), int(n), np.array(a, float), np.array(g, float)))
        elif kind == "contact":
            out.append(Contact(int(ev[1]), float(ev[2])))
        elif kind == "anchor":
            out.append(Anchor(int(ev[1]), None if len(ev) < 3 or ev[2] is None else float(ev[2])))
        elif kind == "move":
            out.append(Move(*(int(v) for v in ev[1:])))
        else:
            raise ValueError(f"unknown event {kind!r}")
    return out
