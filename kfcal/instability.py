"""The unit's bias instability from its own calibration log, when ``[noise]`` does not give it.

After a calibration with constant biases, the rests' residuals (per channel, in time order, with the
covariance the white-noise model predicts for them, :class:`kfcal.batch.RestResiduals`) hold what the
fit left of a drift: r = M (e + D d), M the residual projector's rows of the channel (``rests.cov``), e
the whitened white noise, d the drift's mean over each rest and D the whitening.  So r ~ N(0, s^2 M +
M D K D M), K the drift's interval-mean covariance (:func:`kfcal.models.drift.interval_mean_covariance`):
its restricted likelihood, exact for the linearised model whatever the fit absorbed, is maximised over

- a white scale s^2 per channel, free: an excess of the rests' means that is white in time order (the
  white level understated, dither, vibration) goes there and is never taken for drift;
- what follows the attitude (:func:`attitude_terms`: the specific force's direction to second order,
  a gyro's g-sensitivity, an accelerometer's quadratic term, on a cube any function of the face down),
  coefficients free and left out: so only rests at one attitude at different times tell a drift;
- a first-order Gauss-Markov bias (1 sigma, time constant tau; one tau for both triads, as
  ``bias_time_constant_s``; pooled over a triad's three channels, each with its own white scale), or a
  random walk (its intensity).

A triad has a drift when the likelihood ratio against no drift passes a threshold whose false-alarm
probability is INSTABILITY_PROBABILITY per run (tests/test_instability.py measures it under the null).
Then the calibration is run again with those drift states (kfcal.runner.with_instability), the
result's noise saying source "log", with what was measured (the ratio, the rests' excess over their
white noise, the Allan deviation of their residuals in time order against the white prediction).
What a log can tell: a time constant between the rests' length (shorter: it averages out in a rest,
white to the rests' means) and the log's span (longer: a random walk over the log, sigma and tau not
told apart: the random-walk equivalent q = 2 sigma^2 / tau is what is estimated, with the range of
time constants the likelihood allows; often one a few times shorter than the span is not told from a
walk either, and the estimate is then the walk).  On a scheme that holds each face down for one
stretch (the presets) a drift slower than the stretch is the pattern of an attitude error, and is not
estimated: the drift check and the NIS then flag the result.  Not detected: no drift states, the
result bitwise as before, with the 95 % upper bounds of a random walk and of a Gauss-Markov bias at
each time constant the log can tell.
"""
from __future__ import annotations

import numpy as np

from kfcal.models import params
from kfcal.models.drift import ChannelDrift, interval_mean_covariance

from . import chi2

INSTABILITY_PROBABILITY = 1e-3  # the false-alarm probability per run (both triads): as the drift check's
# the likelihood ratio's threshold per triad: chi-square with 2 degrees of freedom at half the probability
# (Bonferroni over two triads).  Its null is not a textbook one (a variance at its boundary, a time
# constant searched that the null does not have): drawn from the null of a 48-rotation run's rests (1200
# triads, the white level off by 2x), its 90, 99 and 99.9 % quantiles were 2.3, 6.2 and 11.1 (the largest
# 12.8) where chi-square(2) has 4.6, 9.2 and 13.8: a tail that chi-square(2) bounds (tests/test_instability.py
# measures it again at 5 and 1 %)
LR_THRESHOLD = chi2.isf(INSTABILITY_PROBABILITY / 2, 2)
TAUS_PER_DECADE = 3  # the time constants tried (a likelihood that changes slowly with tau)
LAMBDAS = np.geomspace(1e-4, 1e5, 145)  # drift variance over white scale, over the largest eigenvalue: 16 % steps
TAU_LR = 3.841  # the two-sided 95 % profile-likelihood interval (chi-square 1)
BOUND_LR = 2.706  # the one-sided 95 % profile-likelihood bound (chi-square 1 at 10 %)
KEEP = 0.01  # residual directions the fit leaves under 1 % of their noise are not used (as the drift check)
MIN_RESTS = 8
MIN_DIRECTIONS = 4  # a channel's residual directions left (after the fit and the attitude terms) to read it
ATTITUDE_RCOND = 1e-3  # attitude columns below this share of the largest are not left out (on a cube, the
# products of the small components the face errors leave: nothing an attitude error would show in)
TRIADS = {"accel": (params.UG, "ug", "accel_bias_instability_ug", "accel_bias_rw_ug_rth"),
          "gyro": (params.DEG_PER_H, "deg/h", "gyro_bias_instability_deg_h", "gyro_bias_rw_deg_h_rth")}
SPAN_KEY = "bias_time_constant_s"
NOT_APPLIED = "log: not applied"  # a followed run's finding (it keeps no samples to run the log again)


class _Channel:
    """One channel's residuals, whitened in the directions the fit leaves (y0 ~ N(0, s^2 I) without
    drift), and the map from a rest drift (display units) into them."""

    def __init__(self, r, eig, sigma_display, X=None):
        """``eig``: (w, U) of the residuals' covariance M; ``X`` (rests, k): what follows the attitude,
        left out of the drift (its coefficients free)."""
        w, U = eig
        keep = w > KEEP
        Uk, sw = U[:, keep], np.sqrt(w[keep])
        self.y0 = Uk.T @ r / sw
        # the drift's part M D d in these coordinates (U_k^T M = diag(w_k) U_k^T): sqrt(w_k) U_k^T D d
        self.A = (sw[:, None] * Uk.T) / sigma_display[None, :]
        if X is not None and X.shape[1]:  # the residual directions an attitude-dependent error takes, out
            u, s, _ = np.linalg.svd(self.A @ X, full_matrices=True)
            k = int(np.sum(s > ATTITUDE_RCOND * max(s.max(), 1e-300)))  # a column the rests do not vary: none
            Q = u[:, k:]  # orthonormal: the white part stays white
            self.y0, self.A = Q.T @ self.y0, Q.T @ self.A
        self.m = len(self.y0)

    def spectra(self, K: np.ndarray) -> list:
        """[(mu, y^2)] per kernel: the drift's covariance per unit variance (``K``, (kernels, rests, rests))
        in these coordinates, diagonalised (eigenvalues mu), and the residuals' squares in its eigenvectors
        (one stacked eigh: a loop of small ones costs ten times as much where BLAS runs threads)."""
        G = self.A @ K @ self.A.T
        mu, V = np.linalg.eigh(0.5 * (G + np.swapaxes(G, 1, 2)))
        return list(zip(np.maximum(mu, 0.0), np.einsum("kij,i->kj", V, self.y0) ** 2))

    def profile(self, spec, lam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(s^2, lnL) at each drift variance over white scale ``lam`` (the drift's variance lam s^2), the
        white scale s^2 profiled out (lnL up to a constant; lam = 0 is no drift)."""
        mu, y2 = spec
        d = 1.0 + lam[:, None] * mu[None, :]
        s2 = (y2[None, :] / d).sum(axis=1) / self.m
        return s2, -0.5 * (np.log(d).sum(axis=1) + self.m * np.log(s2))

    def excess(self) -> dict:
        """The rests' scatter against what their white noise predicts: Q = |y0|^2 against chi-square(m)."""
        q = float(self.y0 @ self.y0)
        return {"ratio": q / self.m, "dof": self.m, "p": chi2.sf(q, self.m)}


def attitude_terms(f_b) -> np.ndarray | None:
    """What an error that follows the attitude adds to a rest's mean, as columns (rests, 9): the specific
    force direction's components and their products, a smooth function of which way is down to second
    order (a gyro's g-sensitivity, an accelerometer's quadratic term, whether the model has them or
    not; on a cube, any function of the face down).  Left out of the drift (their coefficients free): an
    excess of the rests' means that they explain is not taken for a drift, whatever the rests' order in
    time.  So only rests at the same attitude at different times tell a drift: on the presets each face
    is down for one stretch of the log, where a drift slower than the stretch and an attitude error are
    one pattern (a sequence that comes back to each face tells them apart)."""
    if f_b is None:
        return None
    u = f_b / np.maximum(np.linalg.norm(f_b, axis=1, keepdims=True), 1e-300)
    i, j = np.triu_indices(3)
    return np.column_stack([u, u[:, i] * u[:, j]])


def _allan(r_display: np.ndarray, cov_display: np.ndarray, t: np.ndarray) -> list:
    """The Allan deviation of the rests' mean residuals in time order (clusters of k = 1, 2, 4, ... rests,
    adjacent clusters' means differenced), measured and as the white noise model predicts it (from the
    residuals' covariance): a drift rises above the prediction at the longer clusters."""
    n, out, k = len(r_display), [], 1
    spacing = float(np.median(np.diff(t))) if n > 1 else 0.0
    while 2 * k <= n and n // k >= 3:
        J = n // k - 1
        a = np.zeros((J, n))
        for j in range(J):
            a[j, j * k:(j + 1) * k] = -1.0 / k
            a[j, (j + 1) * k:(j + 2) * k] = 1.0 / k
        meas = float(np.sqrt(0.5 * np.mean((a @ r_display) ** 2)))
        pred = float(np.sqrt(0.5 * np.mean(np.einsum("ji,ik,jk->j", a, cov_display, a))))
        out.append({"rests": k, "tau_s": k * spacing, "adev": meas, "white_adev": pred})
        k *= 2
    return out


def _given(noise: dict, sensor: str) -> dict | None:
    """What [noise] gives of a triad's drift (None: nothing)."""
    _, unit, k_gm, k_rw = TRIADS[sensor]
    if k_gm not in noise and k_rw not in noise:
        return None
    d = {"source": "given", "unit": unit}
    if noise.get(k_gm, 0.0) > 0:
        d.update(sigma=float(noise[k_gm]), tau_s=float(noise[SPAN_KEY]))
    if noise.get(k_rw, 0.0) > 0:
        d["random_walk"] = float(noise[k_rw])
    if len(d) == 2:
        d["source"] = "given: none"  # explicitly zero: the drift model refused; the log is still read (a check)
    return d


def estimate(rests, noise: dict, why_none: str = "", applied: bool = True) -> dict:
    """Per triad ("accel", "gyro"): the drift [noise] gives, or the log's estimate (see the module).

    ``rests``: :class:`kfcal.batch.RestResiduals` of a run without drift states for the triads to
    estimate (None: ``why_none`` says why there are none).  Each triad's dict has "source" ("given",
    "given: none", "log", "not detected", "not estimated"), the figures and what was measured;
    :func:`noise_keys` turns the "log" ones into [noise] keys.  ``applied=False`` (a followed run, which
    cannot run its log again): a drift found is "log: not applied", and a health problem."""
    out, todo = {}, []
    for sensor in TRIADS:
        g = _given(noise, sensor)
        if g is not None and g["source"] == "given":
            out[sensor] = g
        else:
            todo.append(sensor)
            out[sensor] = g or {}
    if not todo:
        return out
    n = 0 if rests is None or rests.span is None else len(rests.t)
    if n < MIN_RESTS:
        why = why_none if rests is None else f"{n} rests: at least {MIN_RESTS} are needed"
        for sensor in todo:
            out[sensor] = {**out[sensor], "source": out[sensor].get("source", "not estimated"),
                           "not_estimated": why}
        return out
    a, b = rests.span[:, 0] - rests.span[0, 0], rests.span[:, 1] - rests.span[0, 0]
    T = float(b[-1])
    rest_s = float(np.median(b - a))
    tau_fixed = float(noise[SPAN_KEY]) if noise.get(SPAN_KEY, 0.0) > 0 else None
    taus = (np.array([tau_fixed]) if tau_fixed is not None else
            np.geomspace(rest_s, T, max(2, int(np.ceil(TAUS_PER_DECADE * np.log10(T / rest_s))) + 1)))
    X = attitude_terms(rests.f_b)
    kernels = np.array([interval_mean_covariance(ChannelDrift(1.0, tau, 0.0), a, b) for tau in taus]
                       + [interval_mean_covariance(ChannelDrift(0.0, 0.0, 1.0), a, b)])  # the random walk, last
    eig = np.linalg.eigh(0.5 * (rests.cov + np.swapaxes(rests.cov, 1, 2)))  # the six channels' at once
    fits = {}
    for sensor in todo:
        unit, uname, _, _ = TRIADS[sensor]
        c0 = 0 if sensor == "accel" else 3
        chans = [_Channel(rests.r[:, c], (eig[0][c], eig[1][c]), rests.sigma[:, c] / unit, X) for c in range(c0, c0 + 3)]
        if min(ch.m for ch in chans) < MIN_DIRECTIONS:  # a short sequence: the fit and the attitude take all
            out[sensor] = {**out[sensor], "source": out[sensor].get("source", "not estimated"), "not_estimated":
                           f"{min(ch.m for ch in chans)} residual directions left by the fit and the attitude terms "
                           f"over {n} rests: at least {MIN_DIRECTIONS} are needed"}
            continue
        # one drift (variance over white scale) for the triad's three channels, each its white scale:
        # [noise] gives one figure per triad, and pooled the three channels tell it with one unknown
        prof = []  # per kernel: (lam, s2 (3, L), lnL (L,)), the lnL summed over the channels
        per_kernel = zip(*(ch.spectra(kernels) for ch in chans))
        for specs in per_kernel:
            lam = np.concatenate([[0.0], LAMBDAS / max(max(sp[0].max() for sp in specs), 1e-300)])
            s2, ll = zip(*(ch.profile(sp, lam) for ch, sp in zip(chans, specs)))
            prof.append((lam, np.array(s2), np.sum(ll, axis=0)))
        fits[sensor] = (chans, prof, unit, uname, c0)
    # the likelihood ratio against no drift (lam = 0: the same for every kernel), the best kernel's
    lr = {s: 2.0 * max(p[2].max() - p[2][0] for p in f[1]) for s, f in fits.items()}
    todo = list(fits)
    drifting = [s for s in todo if lr[s] > LR_THRESHOLD]
    # the time constant: common to the triads that drift (one bias_time_constant_s), from their joint lnL
    ll_gm = sum(np.array([p[2].max() for p in fits[s][1][:-1]]) for s in drifting) if drifting else None
    j_tau = int(np.argmax(ll_gm)) if drifting else None
    for sensor in todo:
        chans, prof, unit, uname, c0 = fits[sensor]
        names = [f"{sensor}_{x}" for x in "xyz"]
        measured = {"likelihood_ratio": lr[sensor], "threshold": LR_THRESHOLD,
                    "probability": INSTABILITY_PROBABILITY, "rests": n, "span_s": T, "rest_s": rest_s,
                    "excess": {nm: ch.excess() for nm, ch in zip(names, chans)},
                    "allan": {nm: _allan(rests.r[:, c0 + i] * rests.sigma[:, c0 + i] / unit,
                                         _display_cov(rests, c0 + i, unit), rests.t)
                              for i, nm in enumerate(names)}}
        tells = (f"a log of {T:.0f} s with rests of {rest_s:.0f} s tells a time constant between them: shorter, a "
                 "drift averages out within a rest (white to the rests' means); longer, it is a random walk over "
                 "the log (sigma and tau not told apart: its equivalent q = 2 sigma^2 / tau is what the log tells); "
                 "and only from rests at one attitude at different times (what follows the attitude is left out)")
        d = {**out[sensor], "unit": uname, "measured": measured, "can_tell": tells}
        if d.get("source") != "given: none":
            d["source"] = "not detected"
        if sensor in drifting:
            use_rw = prof[-1][2].max() >= prof[j_tau][2].max() or (tau_fixed is None and j_tau == len(taus) - 1)
            lam, s2, ll = prof[-1] if use_rw else prof[j_tau]
            j = int(np.argmax(ll))
            # each channel's drift variance lam s_c^2 (or intensity); the triad's the largest (a filter given
            # less drift than a channel has is overconfident on it), as the white levels
            per = [float(lam[j] * v) for v in s2[:, j]]
            k = int(np.argmax(per))
            # the time constants the likelihood allows (2 ln L within 3.84 of its best; the random walk is
            # tau beyond the span)
            best = max(p[2].max() for p in prof)
            ok = [float(tau) for tau, p in zip(taus, prof) if 2.0 * (best - p[2].max()) <= TAU_LR]
            unbounded = 2.0 * (best - prof[-1][2].max()) <= TAU_LR
            measured["tau_95_s"] = [min(ok) if ok else float(taus[-1]), None if unbounded else max(ok)]
            if use_rw:
                q = per[k]  # unit^2 / s
                lo = measured["tau_95_s"][0]
                est = {"model": "random walk", "random_walk": float(np.sqrt(q * 3600.0)),
                       "random_walk_unit": f"{uname}/sqrt(h)", "per_channel_random_walk":
                           dict(zip(names, (float(np.sqrt(v * 3600.0)) for v in per))),
                       "note": (f"time constant not identified: a Gauss-Markov bias of any time constant from {lo:.0f} s "
                                "up (beyond the log's span) fits as well, as this random walk over the log (q = 2 "
                                f"sigma^2 / tau: sigma {np.sqrt(q * lo / 2.0):.3g} {uname} at tau = {lo:.0f} s, more at "
                                "longer ones)")}
            else:
                est = {"model": "gauss-markov", "sigma": float(np.sqrt(per[k])), "tau_s": float(taus[j_tau]),
                       "per_channel_sigma": dict(zip(names, (float(np.sqrt(v)) for v in per)))}
                if tau_fixed is not None:
                    est["note"] = f"tau from [noise] {SPAN_KEY} ({tau_fixed:g} s)"
            d.update(est)
            if d["source"] != "given: none":
                d["source"] = "log" if applied else NOT_APPLIED
        else:
            d["upper_bound_95"] = _bounds(prof, taus)
        out[sensor] = d
    return out


def _display_cov(rests, c: int, unit: float) -> np.ndarray:
    s = rests.sigma[:, c] / unit
    return s[:, None] * rests.cov[c] * s[None, :]


def _bounds(prof, taus) -> dict:
    """The 95 % upper bounds (one-sided, profile likelihood; the largest channel's): a random walk's
    intensity (display unit / sqrt(h)) and a Gauss-Markov bias's sigma at each time constant."""
    def bound(p):
        lam, s2, ll = p
        j = int(np.flatnonzero(2.0 * (ll.max() - ll) <= BOUND_LR).max())
        return float(lam[j] * s2[:, j].max())
    return {"random_walk": float(np.sqrt(bound(prof[-1]) * 3600.0)),
            "sigma_at_tau": [[float(tau), float(np.sqrt(bound(p)))] for tau, p in zip(taus, prof)]}


def noise_keys(found: dict) -> dict:
    """The [noise] keys of the triads estimated from the log ("log"), to run the calibration again with."""
    keys = {}
    for sensor, d in found.items():
        if d.get("source") != "log":
            continue
        _, _, k_gm, k_rw = TRIADS[sensor]
        if d["model"] == "random walk":
            keys[k_rw] = d["random_walk"]
        else:
            keys[k_gm] = d["sigma"]
            keys[SPAN_KEY] = d["tau_s"]
    return keys


def problems(found: dict) -> list:
    """A drift the log shows where [noise] refuses one (its keys at zero), or that a followed run found
    and could not carry: the sigmas are too small."""
    out = []
    for sensor, d in found.items():
        if d.get("source") not in ("given: none", NOT_APPLIED) or not ("sigma" in d or "random_walk" in d):
            continue
        _, uname, k_gm, k_rw = TRIADS[sensor]
        fig = (f"a random walk of {d['random_walk']:.3g} {uname}/sqrt(h)" if d["model"] == "random walk" else
               f"a Gauss-Markov instability of {d['sigma']:.3g} {uname} (tau {d['tau_s']:.0f} s)")
        m = d["measured"]
        check = "drift_refused" if d["source"] == "given: none" else "drift_not_carried"
        out.append({"check": check, "sensor": sensor, "measured": m,
                    "message": f"the rests' residuals show {fig} of the {sensor} biases (likelihood ratio "
                               f"{m['likelihood_ratio']:.3g} over {m['rests']} rests, threshold {m['threshold']:.3g} at "
                               f"false-alarm probability {m['probability']:g}) " + (
                                   f"where [noise] gives none: the sigmas are too small; leave out {k_gm} / {k_rw} (kfcal "
                                   "then estimates it) or give it" if d["source"] == "given: none" else
                                   "that this followed run does not carry (it cannot run the log again): the sigmas are "
                                   f"too small; give {k_gm} or {k_rw} in [noise], or calibrate the whole file")})
    return out


def summary(found: dict) -> list[str]:
    """One line per triad for ``kfcal show``: where its bias instability came from and the figure."""
    out = []
    for sensor, d in found.items():
        src, u = d.get("source", "not estimated"), d.get("unit", TRIADS[sensor][1])
        if "sigma" in d or "random_walk" in d:
            fig = ", ".join(([f"Gauss-Markov {d['sigma']:.3g} {u}, tau {d['tau_s']:.0f} s"] if "sigma" in d else [])
                            + ([f"random walk {d['random_walk']:.3g} {u}/sqrt(h)"] if "random_walk" in d else []))
        elif "upper_bound_95" in d:
            fig = f"below a random walk of {d['upper_bound_95']['random_walk']:.3g} {u}/sqrt(h) (95 %)"
        else:
            fig = d.get("not_estimated", "none")
        m = d.get("measured")
        lr = f"; likelihood ratio {m['likelihood_ratio']:.3g}, threshold {m['threshold']:.3g}" if m else ""
        out.append(f"bias instability {sensor}: {src}: {fig}{lr}" + (f" ({d['note']})" if "note" in d else ""))
    return out
