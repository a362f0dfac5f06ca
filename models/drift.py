"""Biases that drift: a first-order Gauss-Markov bias instability and a random walk, per channel, with
the running integral of the drift (conventions "Bias instability").

A channel's bias is b(t) = B + g(t) + w(t): B a constant (the calibration's parameter), g a stationary
first-order Gauss-Markov process (1 sigma ``sigma``, correlation time ``tau``), w a random walk of
intensity ``q`` (variance q t after t, starting at zero).  The state of a channel is [g, w, s] with
s(t) = integral of g + w from the start: the mean bias over a log of length T is B + s(T) / T, which a
filter's final state gives exactly (s(T) is a function of the whole path).  All in one unit (the
bias's display unit, e.g. ug; s in that unit times seconds).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ChannelDrift:
    """One channel's drift: Gauss-Markov 1 sigma and correlation time (s), random-walk intensity
    (unit^2 / s); a zero leaves that part out."""

    sigma: float = 0.0
    tau: float = 0.0
    q: float = 0.0

    @property
    def parts(self) -> tuple[str, ...]:
        """The channel's states: "gm", "rw" where present, then "s" (the integral)."""
        return tuple(p for p, on in (("gm", self.sigma > 0), ("rw", self.q > 0)) if on) + ("s",)


def transition(ch: ChannelDrift, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """(F, Q) of a channel's states (:attr:`ChannelDrift.parts`) over ``dt`` seconds, exact."""
    k = len(ch.parts)
    F, Q = np.eye(k), np.zeros((k, k))
    i = 0
    if ch.sigma > 0:
        b = 1.0 / ch.tau
        e = np.exp(-b * dt)
        s2 = ch.sigma**2
        F[i, i] = e
        F[-1, i] = (1.0 - e) / b
        Q[i, i] = s2 * (1.0 - e * e)
        Q[i, -1] = Q[-1, i] = s2 / b * (1.0 - e) ** 2
        Q[-1, -1] += 2.0 * s2 / b * (dt - 2.0 * (1.0 - e) / b + (1.0 - e * e) / (2.0 * b))
        i += 1
    if ch.q > 0:
        F[-1, i] = dt
        Q[i, i] = ch.q * dt
        Q[i, -1] = Q[-1, i] = ch.q * dt * dt / 2.0
        Q[-1, -1] += ch.q * dt**3 / 3.0
    return F, Q


def initial_covariance(ch: ChannelDrift) -> np.ndarray:
    """The states' covariance at the start: the Gauss-Markov part stationary, the walk and the integral
    zero (the constant B carries the bias at the start)."""
    P = np.zeros((len(ch.parts),) * 2)
    if ch.sigma > 0:
        P[0, 0] = ch.sigma**2
    return P


def interval_mean_covariance(ch: ChannelDrift, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Covariance of the drift's means over the intervals [a_i, b_i] (s, from the start), (n, n): the
    rests' correlated noise (a Gauss-Markov part stationary; a walk from zero at t = 0)."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    L = b - a
    C = np.zeros((len(a), len(a)))
    if ch.sigma > 0:
        be = 1.0 / ch.tau
        s2 = ch.sigma**2
        # the double integral of exp(-be |t - u|) over [a1, b1] x [a2, b2] from I, whose second derivative it
        # is: I(b1 - a2) + I(a1 - b2) - I(a1 - a2) - I(b1 - b2)
        def I(x):
            x = np.abs(x)
            return (be * x - 1.0 + np.exp(-be * x)) / be**2
        a1, b1, a2, b2 = a[:, None], b[:, None], a[None, :], b[None, :]
        C += s2 * (I(b1 - a2) + I(a1 - b2) - I(a1 - a2) - I(b1 - b2)) / (L[:, None] * L[None, :])
    if ch.q > 0:
        # E[w(t) w(u)] = q min(t, u): the double integral of min over two intervals, in closed form
        def M(x1, x2, y1, y2):
            # integral over [x1,x2] x [y1,y2] of min(t, u) dt du, via the antiderivative H(t, u)
            def H(t, u):
                lo, hi = np.minimum(t, u), np.maximum(t, u)
                return lo**2 * hi / 2.0 - lo**3 / 6.0
            return H(x2, y2) - H(x1, y2) - H(x2, y1) + H(x1, y1)
        C += ch.q * M(a[:, None], b[:, None], a[None, :], b[None, :]) / (L[:, None] * L[None, :])
    return C
