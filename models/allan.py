"""The Allan deviation of a rate series and the noise terms it shows (IEEE Std 952-1997, Annex C).

Pure numpy; a rate series of any unit in (a gyro in rad/s, an accelerometer in m/s^2), figures in the
same unit out.  Used by ``kfcal noise`` on a static recording, and meant for any other record of a
unit at rest (a calibration log's rests, up to their length).

- :func:`allan_deviation`: the fully overlapping Allan deviation at log-spaced cluster times
  (``per_octave`` points per octave, m = 1, 2, 4, ... samples by default), each with its equivalent
  degrees of freedom and its 68.3 % (one-sigma) chi-square band.  The degrees of freedom are the
  simple approximations for overlapping estimates of NIST SP 1065 (Riley 2008), Table 5 (after
  Howe, Allan and Barnes 1981), for the noise that dominates at that cluster time; the chi-square
  quantiles are Wilson-Hilferty's, refined to the exact ones by Newton's method (numpy only).
- :func:`fit_noise`: the Allan variance fitted as the sum of the terms' closed forms (IEEE 952,
  C.1-C.4), by weighted least squares with non-negative coefficients, iterated so that each point's
  weight is the inverse variance of its estimate under the fitted model (var = 2 sigma^4 / edf);
  each term with its sigma and whether the record resolves it, or the level below which the record
  cannot tell it.

  ====================  =========  =====================  ==========================  ==========
  term                  symbol     Allan variance         unit (gyro / accel)         slope
  ====================  =========  =====================  ==========================  ==========
  quantization          Q          3 Q^2 / tau^2          rad / (m/s)                 -1
  angle/velocity RW     N          N^2 / tau              rad/sqrt(s) / m/s/sqrt(s)   -1/2
  bias instability      B          (2 ln2 / pi) B^2       rad/s / m/s^2               0
  rate random walk      K          K^2 tau / 3            rad/s/sqrt(s) / ...         +1/2
  ====================  =========  =====================  ==========================  ==========

  (``slope``: of the Allan deviation against tau on log-log axes; N is the deviation's value on its
  -1/2 line at tau = 1 s, K on its +1/2 line at tau = 3 s, B the floor over 0.664.)

The sigmas of the fit: weighted least squares takes the points as independent, and they are not
(neighbouring cluster times' overlapping estimates share the data): Monte Carlos of white, flicker
and random-walk series (octave points, 2^17-2^19 samples, two mixes) found the least-squares
sigmas' z-scores 0.6-1.3 rms for N, 1.0-1.4 for B, 1.2-1.7 for K.  The sigmas reported are the
least-squares ones times :data:`SIGMA_OVERLAP` (1, 1, 1.3, 1.5 for Q, N, B, K), and times sqrt(chi2
per degree of freedom) where the model fits the curve worse than its band says: true within a
factor of about 1.5 (N's can be overstated up to 1.6 times); ``tests/test_allan.py`` checks them
by a Monte Carlo of its own.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

LN2 = math.log(2.0)
B_FLOOR = math.sqrt(2.0 * LN2 / math.pi)  # the Allan deviation's floor over the bias instability, 0.664
ONE_SIGMA = 0.6826894921370859  # the band's coverage
Z_ONE_SIGMA = 1.0  # its normal quantile (both edges)

TERMS = ("quantization", "random_walk", "bias_instability", "rate_random_walk")
POWERS = np.array([-2.0, -1.0, 0.0, 1.0])  # the Allan variance of each term goes as tau**power
FACTORS = np.array([3.0, 1.0, 2.0 * LN2 / math.pi, 1.0 / 3.0])  # avar = FACTOR * value**2 * tau**power
ALPHAS = np.array([2, 0, -1, -2])  # each term's noise type for the degrees of freedom (SP 1065, f**alpha)
# the least-squares sigmas' correction for the points' correlation, per term (module docstring)
SIGMA_OVERLAP = np.array([1.0, 1.0, 1.3, 1.5])
RESOLVED_Z = 2.0
CHI2_OK = 3.0  # a fit whose chi2 per degree of freedom is at most this describes its points  # a term is told when its coefficient is this many sigmas above zero (and it dominates)


@dataclass
class AllanCurve:
    """The overlapping Allan deviation of a rate series.

    tau: (k,) cluster times, s; m: (k,) cluster sizes, samples; adev: (k,) the deviation, the series'
    rate unit; edf: (k,) equivalent degrees of freedom; lo, hi: (k,) the 68.3 % band's edges;
    alpha: (k,) the noise type (SP 1065's exponent of f) the degrees of freedom assume; n: the
    number of rate samples; dt: the sample interval, s.
    """

    tau: np.ndarray
    m: np.ndarray
    adev: np.ndarray
    edf: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    alpha: np.ndarray
    n: int
    dt: float

    @property
    def avar(self) -> np.ndarray:
        return self.adev ** 2

    @property
    def duration_s(self) -> float:
        return self.n * self.dt

    def with_alpha(self, alpha) -> "AllanCurve":
        """The same curve with its degrees of freedom and band for other noise types per point."""
        alpha = np.asarray(alpha, dtype=int)
        edf = edf_overlapping(self.n + 1, self.m, alpha)
        lo, hi = band(self.adev, edf)
        return AllanCurve(self.tau, self.m, self.adev, edf, lo, hi, alpha, self.n, self.dt)

    def to_dict(self, scale: float = 1.0) -> dict:
        """Plain lists for JSON; ``scale`` multiplies the deviation and its band (a display unit)."""
        return {"tau_s": self.tau.tolist(), "m": self.m.tolist(), "adev": (self.adev * scale).tolist(),
                "lo": (self.lo * scale).tolist(), "hi": (self.hi * scale).tolist(), "edf": self.edf.tolist(),
                "alpha": self.alpha.tolist()}


def cluster_sizes(n: int, per_octave: int = 1) -> np.ndarray:
    """Cluster sizes m (samples) for n rate samples: ``per_octave`` log-spaced per octave from 1 up to
    n // 2 (the largest an overlapping estimate takes: one second difference)."""
    if per_octave < 1:
        raise ValueError("per_octave must be at least 1")
    top = n // 2
    if top < 1:
        return np.zeros(0, dtype=np.int64)
    k = np.arange(0, int(math.floor(math.log2(top) * per_octave)) + 1)
    m = np.unique(np.round(2.0 ** (k / per_octave)).astype(np.int64))
    return m[m <= top]


def overlapping_avar(rate: np.ndarray, dt: float, m: np.ndarray) -> np.ndarray:
    """The fully overlapping Allan variance of ``rate`` (N,) (any unit; dt its interval, s) at cluster
    sizes ``m``: the phase x (N+1 points, the rate's running integral from 0) gives
    avar(m) = sum_i (x[i+2m] - 2 x[i+m] + x[i])^2 / (2 (m dt)^2 (N + 1 - 2m))."""
    y = np.asarray(rate, dtype=np.float64)
    x = np.empty(len(y) + 1)
    x[0] = 0.0
    np.cumsum(y - y.mean(), out=x[1:])  # the mean out first: the second differences do not see it,
    x[1:] *= dt                         # and the running sum keeps its digits
    M = len(x)
    out = np.empty(len(m))
    d = np.empty(M)
    for j, mm in enumerate(np.asarray(m, dtype=np.int64)):
        k = M - 2 * mm
        dj = d[:k]
        np.subtract(x[2 * mm:], x[mm:M - mm], out=dj)
        dj -= x[mm:M - mm]
        dj += x[:k]
        out[j] = float(dj @ dj) / (2.0 * (mm * dt) ** 2 * k)
    return out


def edf_overlapping(n_phase: int, m, alpha) -> np.ndarray:
    """Equivalent degrees of freedom of the overlapping Allan variance (NIST SP 1065, Table 5):
    ``n_phase`` phase points (rate samples + 1), cluster sizes ``m``, noise type ``alpha`` per point
    (the rate's power law f**alpha: 2 white phase, i.e. quantization; 0 white rate, i.e. angle random
    walk; -1 flicker rate, i.e. bias instability; -2 random-walk rate)."""
    N = float(n_phase)
    m = np.asarray(m, dtype=float)
    alpha = np.broadcast_to(np.asarray(alpha), m.shape)
    out = np.empty(m.shape)
    wp, wf, ff, rf = (alpha == 2), (alpha == 0), (alpha == -1), (alpha == -2)
    if not (wp | wf | ff | rf).all():
        raise ValueError("alpha must be 2, 0, -1 or -2")
    mm = m[wp]
    out[wp] = (N + 1) * (N - 2 * mm) / (2 * (N - mm))
    mm = m[wf]
    out[wf] = (3 * (N - 1) / (2 * mm) - 2 * (N - 2) / N) * 4 * mm ** 2 / (4 * mm ** 2 + 5)
    mm = m[ff]
    out[ff] = np.where(mm == 1, 2 * (N - 2) / (2.3 * N - 4.9), 5 * N ** 2 / (4 * mm * (N + 3 * mm)))
    mm = m[rf]
    out[rf] = (N - 2) / (mm * (N - 3) ** 2) * ((N - 1) ** 2 - 3 * mm * (N - 1) + 4 * mm ** 2)
    return out


def _gamma_p(a, x):
    """The regularized lower incomplete gamma function P(a, x) by its series (a, x arrays; x up to a few
    hundred), numpy only."""
    from math import lgamma

    lg = np.vectorize(lgamma)(a + 1.0)
    term = np.ones_like(x)
    total = np.ones_like(x)
    for k in range(1, 2000):
        term = term * x / (a + k)
        total = total + term
        if (term < 1e-17 * total).all():
            break
    return np.exp(a * np.log(np.maximum(x, 1e-300)) - x - lg) * total


def chi2_quantile(p_z: float, nu) -> np.ndarray:
    """The chi-square quantile of ``nu`` degrees of freedom (array, >= 0.5) at the normal quantile ``p_z``:
    the Wilson-Hilferty approximation, nu (1 - 2/(9 nu) + z sqrt(2/(9 nu)))^3, refined by Newton's
    method on the chi-square distribution function (within 1e-7 of the exact quantile; numpy
    only)."""
    nu = np.asarray(nu, dtype=float)
    p = 0.5 * (1.0 + math.erf(p_z / math.sqrt(2.0)))
    c = 2.0 / (9.0 * nu)
    x = nu * np.maximum(1.0 - c + p_z * np.sqrt(c), 0.1) ** 3
    a = nu / 2.0
    big = nu > 1e4  # Wilson-Hilferty is exact enough there, and the series too long
    from math import lgamma

    lg = np.vectorize(lgamma)(a)
    for _ in range(50):
        xs = np.where(big, 1.0, x)
        f = _gamma_p(a, xs / 2.0) - p
        pdf = np.exp((a - 1.0) * np.log(xs / 2.0) - xs / 2.0 - lg) / 2.0
        step = np.where(big, 0.0, f / np.maximum(pdf, 1e-300))
        x = np.maximum(x - step, x / 4.0)
        if (np.abs(step) <= 1e-12 * x).all():
            break
    return x


def band(adev, edf, z: float = Z_ONE_SIGMA):
    """The chi-square band of Allan deviations with ``edf`` degrees of freedom: avar * edf / chi2 at the
    upper and lower quantiles (``z`` normal sigmas; 1: the 68.3 % band)."""
    adev = np.asarray(adev, dtype=float)
    lo = adev * np.sqrt(edf / chi2_quantile(z, edf))
    hi = adev * np.sqrt(edf / chi2_quantile(-z, edf))
    return lo, hi


def _slope_alpha(tau, avar) -> np.ndarray:
    """A noise type per point from the curve's own local slope (before any fit): the Allan variance
    goes as tau**mu, alpha = -mu - 1 rounded to the types the fit knows (2, 0, -1, -2)."""
    lt, la = np.log(tau), np.log(np.maximum(avar, 1e-300))
    if len(tau) < 2:
        return np.zeros(len(tau), dtype=int)
    mu = np.gradient(la, lt)
    a = -mu - 1.0
    known = np.array([2, 0, -1, -2])
    return known[np.argmin(np.abs(a[:, None] - known[None, :]), axis=1)]


def allan_deviation(rate, dt: float, per_octave: int = 1, max_m: int | None = None) -> AllanCurve:
    """The overlapping Allan deviation of a rate series (N,) in any unit, sample interval ``dt`` (s), at
    ``per_octave`` cluster sizes per octave (up to ``max_m`` samples, default N // 2), with a band whose
    degrees of freedom assume the noise type of the curve's local slope (:func:`fit_noise` gives the
    curve again with the fitted model's types)."""
    rate = np.asarray(rate, dtype=float)
    if rate.ndim != 1:
        raise ValueError("rate must be one channel, shape (N,)")
    if not np.isfinite(rate).all():
        raise ValueError("rate holds NaN or infinite values")
    if not dt > 0:
        raise ValueError("dt must be positive")
    m = cluster_sizes(len(rate), per_octave)
    if max_m is not None:
        m = m[m <= max_m]
    if len(m) == 0:
        raise ValueError(f"{len(rate)} samples: an Allan deviation needs at least 2")
    avar = overlapping_avar(rate, dt, m)
    tau = m * dt
    alpha = _slope_alpha(tau, avar)
    edf = edf_overlapping(len(rate) + 1, m, alpha)
    adev = np.sqrt(avar)
    lo, hi = band(adev, edf)
    return AllanCurve(tau, m, adev, edf, lo, hi, alpha, len(rate), float(dt))


@dataclass
class Term:
    """One noise term of a fit: ``value`` and ``sigma`` in the term's unit (module docstring), or,
    where the record does not resolve it, ``upper`` (the level below which it cannot be told) and
    ``note`` saying why; ``dominant_tau_s``: the cluster times (s) where it is the largest term."""

    name: str
    value: float
    sigma: float
    resolved: bool
    upper: float | None = None
    note: str = ""
    dominant_tau_s: tuple = ()

    def to_dict(self, scale: float = 1.0) -> dict:
        d = {"value": self.value * scale, "sigma": self.sigma * scale, "resolved": self.resolved}
        if self.upper is not None:
            d["upper"] = self.upper * scale
        if self.note:
            d["note"] = self.note
        if self.dominant_tau_s:
            d["dominant_tau_s"] = [float(self.dominant_tau_s[0]), float(self.dominant_tau_s[1])]
        return d


@dataclass
class NoiseFit:
    """The noise terms of an Allan curve (:func:`fit_noise`).

    terms: {name: Term} for the four of :data:`TERMS`; coef, coef_cov: the Allan-variance coefficients
    c (avar = sum c_j tau**POWERS[j]) and their covariance; curve: the curve with the fitted model's
    noise types in its degrees of freedom; chi2_dof: the weighted residual per degree of freedom
    (about 1 where the model describes the curve); tau_min_s: where the fitted deviation is lowest
    within the fitted range (the floor's centre), s; fit_tau_s: that range; floor_read: the classic
    reading (the curve's lowest point over 0.664).
    """

    terms: dict
    coef: np.ndarray
    coef_cov: np.ndarray
    curve: AllanCurve
    chi2_dof: float
    tau_min_s: float
    fit_tau_s: tuple = ()  # the cluster times fitted (s): from the first the terms describe
    floor_read: dict = field(default_factory=dict)

    @property
    def describes(self) -> bool:
        """Whether the terms describe the fitted points (chi2 per degree of freedom at most CHI2_OK);
        where not, the sigmas carry the misfit (times sqrt(chi2_dof)) and the figures are a reading only."""
        return self.chi2_dof <= CHI2_OK

    def model_adev(self, tau) -> np.ndarray:
        """The fitted Allan deviation at ``tau`` (s)."""
        tau = np.asarray(tau, dtype=float)
        return np.sqrt(np.maximum(_design(tau) @ self.coef, 0.0))

    def term_adev(self, name: str, tau) -> np.ndarray:
        """One term's Allan deviation line at ``tau`` (s): its closed form with the fitted value."""
        j = TERMS.index(name)
        return np.sqrt(FACTORS[j] * self.terms[name].value ** 2 * np.asarray(tau, dtype=float) ** POWERS[j])


def _design(tau) -> np.ndarray:
    return np.asarray(tau, dtype=float)[:, None] ** POWERS[None, :]


def _nnls_wls(A, y, w):
    """Weighted least squares with non-negative coefficients, by trying every set of free terms (four
    terms: sixteen small solves): the feasible solution of least cost."""
    k = A.shape[1]
    best = (np.inf, np.zeros(k))
    sw = np.sqrt(w)
    for mask in range(1, 1 << k):
        free = [j for j in range(k) if mask >> j & 1]
        if len(free) > len(y):
            continue
        c_f, *_ = np.linalg.lstsq(A[:, free] * sw[:, None], y * sw, rcond=None)
        if (c_f < 0).any():
            continue
        c = np.zeros(k)
        c[free] = c_f
        cost = float(w @ (y - A @ c) ** 2)
        if cost < best[0]:
            best = (cost, c)
    return best[1], best[0]


def _wls_fixed_point(curve: AllanCurve, use, iterations: int):
    """The iterated non-negative weighted fit of one set of points: (c, cov, alpha, chi2_dof)."""
    tau, avar = curve.tau, curve.avar
    A = _design(tau)
    A[:, ~use] = 0.0
    # columns scaled to unit size at the curve's values, so that the solves stay conditioned
    col = np.where(use, np.abs(A).max(axis=0) / max(avar.max(), 1e-300), 1.0)
    As = A / col
    model, alpha = avar.copy(), curve.alpha
    c = np.zeros(len(TERMS))
    for _ in range(iterations):
        edf = edf_overlapping(curve.n + 1, curve.m, alpha)
        w = edf / (2.0 * np.maximum(model, 1e-300 * avar.max()) ** 2)
        cs, _cost = _nnls_wls(As[:, use], avar, w)
        c = np.zeros(len(TERMS))
        c[use] = cs / col[use]
        new_model = A @ c
        parts = A * c[None, :]
        new_alpha = np.where(parts.max(axis=1) > 0, ALPHAS[np.argmax(parts, axis=1)], alpha)
        done = np.allclose(new_model, model, rtol=1e-9) and (new_alpha == alpha).all()
        model, alpha = new_model, new_alpha
        if done:
            break
    edf = edf_overlapping(curve.n + 1, curve.m, alpha)
    w = edf / (2.0 * np.maximum(model, 1e-300 * avar.max()) ** 2)
    # the covariance of every used coefficient (the unconstrained one: a term held at zero by the
    # constraint still has the sigma its data give it)
    Au = As[:, use]
    cov = np.zeros((len(TERMS), len(TERMS)))
    iu = np.flatnonzero(use)
    cov[np.ix_(iu, iu)] = np.linalg.pinv(Au.T @ (Au * w[:, None])) / np.outer(col[use], col[use])
    chi2_dof = float(w @ (avar - model) ** 2) / max(len(tau) - int(use.sum()), 1)
    return c, cov, alpha, chi2_dof


def _points(curve: AllanCurve, keep) -> AllanCurve:
    return AllanCurve(*(getattr(curve, k)[keep] for k in ("tau", "m", "adev", "edf", "lo", "hi", "alpha")),
                      curve.n, curve.dt)


def fit_noise(curve: AllanCurve, terms=TERMS, iterations: int = 20) -> NoiseFit:
    """Fit the Allan variance of ``curve`` as the sum of the closed forms of ``terms`` (a subset of
    :data:`TERMS`; the others held at zero): weighted least squares, non-negative, on the octave
    points (m = 1, 2, 4, ...), each weighted by edf / (2 model^2) with the degrees of freedom of the
    noise type the model says dominates there, iterated to a fixed point.

    Where the shortest cluster times hold what no term describes (a ring-laser gyro's dither, a
    sensor's anti-alias filter, a vibration) the fit starts at the first octave from which the model
    describes the curve (chi2 per degree of freedom at most :data:`CHI2_OK`; else the start where it
    is least), and says so (``fit_tau_s``).  Each term's sigma is the fit's (the delta method from
    its coefficient, corrected as the module docstring says); a term is resolved when its
    coefficient is at least 2 sigma and it is the largest term at one fitted cluster time or more;
    otherwise its ``upper`` is the value of coefficient + 2 sigma, what this record cannot tell apart
    from nothing."""
    use = np.array([t in terms for t in TERMS])
    full = curve
    octave = _points(curve, (curve.m & (curve.m - 1)) == 0)  # SIGMA_OVERLAP is the octave points'
    need = int(use.sum()) + 1
    tried = []
    for start in range(max(len(octave.tau) - need, 0) + 1):
        fit = _wls_fixed_point(_points(octave, slice(start, None)), use, iterations)
        tried.append((fit[3], start, fit))
        if fit[3] <= CHI2_OK:
            break
    chi2_dof, start, (c, cov, alpha, _) = min(tried, key=lambda x: x[0]) if tried[-1][0] > CHI2_OK else tried[-1]
    curve = _points(octave, slice(start, None))
    tau = curve.tau
    cov = cov * np.outer(SIGMA_OVERLAP, SIGMA_OVERLAP) * max(1.0, chi2_dof)

    dominant = np.argmax(_design(tau) * c[None, :], axis=1)
    # where the fitted deviation is lowest within the fitted range
    grid = np.geomspace(tau[0], tau[-1], 400)
    tau_min = float(grid[np.argmin(_design(grid) @ c)])
    out = {}
    span = f"a record of {curve.duration_s:.6g} s (cluster times fitted {tau[0]:.3g}-{tau[-1]:.3g} s)"
    for j, name in enumerate(TERMS):
        if not use[j]:
            out[name] = Term(name, 0.0, 0.0, False, note="not fitted")
            continue
        s_c = math.sqrt(max(cov[j, j], 0.0))
        where = tau[dominant == j]
        dom = (float(where.min()), float(where.max())) if len(where) and c[j] > 0 else ()
        value = math.sqrt(c[j] / FACTORS[j])
        sigma = s_c / (2.0 * FACTORS[j] * value) if value > 0 else math.sqrt(s_c / FACTORS[j])
        if c[j] >= RESOLVED_Z * s_c and dom:
            out[name] = Term(name, value, sigma, True, dominant_tau_s=dom)
            continue
        upper = math.sqrt((c[j] + RESOLVED_Z * s_c) / FACTORS[j])
        what = {"quantization": "quantization is not seen",
                "random_walk": "the white noise is not seen",
                "bias_instability": "the bias instability's floor is not reached",
                "rate_random_walk": "the rate random walk is beyond the record"}[name]
        out[name] = Term(name, value, sigma, False, upper=upper, dominant_tau_s=dom,
                         note=f"{what}: {span} cannot tell it below {upper:.3g}")
    # the classic reading of the floor, for comparison: the curve's lowest point over 0.664
    i = int(np.argmin(curve.adev))
    floor = {"tau_s": float(tau[i]), "adev": float(curve.adev[i]), "bias_instability": float(curve.adev[i] / B_FLOOR),
             "at_end": bool(i == len(tau) - 1)}
    # the whole curve's degrees of freedom from the noise type the model says dominates at each point
    alpha_full = ALPHAS[np.argmax(_design(full.tau) * c[None, :], axis=1)] if c.any() else full.alpha
    return NoiseFit(out, c, cov, full.with_alpha(alpha_full), chi2_dof, tau_min, (float(tau[0]), float(tau[-1])),
                    floor)


def analyse(rate, dt: float, per_octave: int = 1, terms=TERMS) -> NoiseFit:
    """:func:`allan_deviation` then :func:`fit_noise`: a rate series (N,) in, its noise terms out."""
    return fit_noise(allan_deviation(rate, dt, per_octave), terms)


def gauss_markov_avar(tau, sigma: float, T: float) -> np.ndarray:
    """The Allan variance of a first-order Gauss-Markov process of one-sigma ``sigma`` and correlation
    time ``T`` (s) at ``tau`` (s): sigma^2 (2 / x) (1 - (3 - 4 e^-x + e^-2x) / (2 x)), x = tau / T."""
    x = np.asarray(tau, dtype=float) / T
    return sigma ** 2 * (2.0 / x) * (1.0 - (3.0 - 4.0 * np.exp(-x) + np.exp(-2.0 * x)) / (2.0 * x))


def _gm_peak():
    x = np.geomspace(0.1, 10.0, 20001)
    a = gauss_markov_avar(x, 1.0, 1.0)
    i = int(np.argmax(a))
    return float(x[i]), float(math.sqrt(a[i]))


GM_PEAK_X, GM_PEAK_ADEV = _gm_peak()  # a Gauss-Markov deviation peaks at tau = 1.89 T at 0.62 sigma


def gauss_markov_equivalent(bias_instability: float, tau_floor_s: float) -> tuple[float, float]:
    """A first-order Gauss-Markov bias whose Allan deviation peaks at the floor of a bias instability B
    (0.664 B) at the floor's cluster time: (sigma, T) with T = tau_floor / 1.89, sigma = 0.664 B / 0.62.
    The filter's drift state for a measured floor (a Gauss-Markov process has a bump where flicker
    noise has a floor: they agree at the floor's centre, the bump falls off on either side)."""
    return B_FLOOR * bias_instability / GM_PEAK_ADEV, tau_floor_s / GM_PEAK_X
