"""Is a run to be trusted?  Its innovations (filter) or residuals (batch) against what they should be.

Each kind of update (accelerometer and gyro means of the rests, contacts)
has a mean normalised innovation squared (NIS) that is its degrees of
freedom when the model and the noise levels are right.  Far above: the data
disagree with the model or the noise given is too small; far below: the
noise given is too large, so the sigmas are too large.  Both directions are
problems; each is reported with what was measured, what is expected and
what to do, as data (``problems``) and as a warning line.

The drift check (:func:`drift_check`) reads the rests' residuals in time
order, per bias channel: a bias that drifts and that the noise model does
not carry leaves a slow trend there even when the mean NIS looks right.
"""
from __future__ import annotations

import numpy as np

from kfcal.models import params

from . import chi2

HEALTH_NIS_RATIO = 1.5  # mean NIS beyond 1.5 times (or below 1/1.5 of) its dof: the sigmas are off by more than 1.22x
HEALTH_SIGMAS = 4.0  # ... and by more than this many standard deviations of the mean (not chance on few updates)
HEALTH_WINDOW = 20  # updates in the sliding window of the health check
HEALTH_WINDOW_RATIO = 3.0  # a window's mean NIS above 3 times its dof (about 11 sigma of chi2(60)/20)
DOF = 3  # each kind's updates are 3-vectors

# what a kind's noise is called, and the [noise] key that sets it
_NOISE = {"accel": ("accelerometer noise", "accel_vrw_ug_rthz"), "gyro": ("gyro noise", "gyro_arw_deg_rth"),
          "contact": ("placement repeatability", "placement_arcsec")}


def _source(noise, kind: str) -> str:
    return {"accel": noise.accel_source, "gyro": noise.gyro_source, "contact": noise.placement_source}[kind]


def mean_nis_problem(kind: str, mean_nis: float, count: int, noise, who: str = "filter") -> dict | None:
    """A problem (dict) when the mean NIS of ``count`` ``kind`` updates is off its dof in either direction."""
    if mean_nis is None or count == 0:
        return None
    ratio = mean_nis / DOF
    if abs(ratio - 1.0) <= HEALTH_SIGMAS * np.sqrt(2.0 / (count * DOF)):
        return None  # within what chance gives on this many updates
    if 1.0 / HEALTH_NIS_RATIO <= ratio <= HEALTH_NIS_RATIO:
        return None
    what, key = _NOISE.get(kind, (f"{kind} noise", None))
    factor = float(np.sqrt(ratio))  # the noise the data show over the noise used
    src = _source(noise, kind) if kind in _NOISE else "estimated"
    high = ratio > 1.0
    if src == "floor" and not high:
        return None  # a noise-free log at kfcal's noise floor: the sigmas are upper bounds (said in the warnings)
    if src == "given":
        todo = (f"the {what} given in [noise] ({key}) is about {1 / factor:.2g}x too large: lower it"
                if not high else f"the {what} given in [noise] ({key}) is about {factor:.2g}x too small, or the "
                                 "model does not fit: raise it or check the log")
    elif kind == "contact":
        todo = ("the contacts disagree with the geometry: a badly seated position, a moved block, or the "
                "cube's model" if high else "the placement repeatability is overstated")
    else:
        todo = (f"the {what} of the rests' means is about {factor:.2g}x the white noise estimated from the "
                f"rests: not white (bias instability, vibration, the model): give {key} in [noise]" if high else
                f"the {what} estimated from the rests is about {1 / factor:.2g}x the scatter of the rests' means "
                f"(noise that averages out, e.g. dither or quantization): give {key} in [noise]")
    msg = (f"{who}: mean NIS of the {count} {kind} updates is {mean_nis:.3g} where {DOF} is expected ({todo})")
    return {"check": "nis_high" if high else "nis_low", "kind": kind, "mean_nis": float(mean_nis),
            "expected": DOF, "count": int(count), "noise_factor": factor, "message": msg}


def assess_filter(stats, noise) -> tuple[dict, list]:
    """(innovations per kind, problems) of a filter run's final pass."""
    innov, problems = {}, []
    for kind, v in stats.nis.items():
        nis = np.array([x[1] for x in v])
        innov[kind] = {"count": int(len(nis)), "dof": DOF, "mean_nis": float(nis.mean()) if len(nis) else None}
        if len(nis) >= HEALTH_WINDOW:  # a window of updates that disagrees with the data, even if the whole does not
            w = np.convolve(nis, np.ones(HEALTH_WINDOW) / HEALTH_WINDOW, mode="valid") / DOF
            k = int(np.argmax(w))
            t_w = v[k + HEALTH_WINDOW - 1][0]
            innov[kind]["worst_window_mean_nis"] = float(w[k] * DOF)
            innov[kind]["worst_window_end_s"] = None if t_w is None else float(t_w)
            if w[k] > HEALTH_WINDOW_RATIO and np.mean(nis) <= HEALTH_NIS_RATIO * DOF:
                where = f" ending at t={t_w:.1f} s" if t_w is not None else ""
                problems.append({"check": "window", "kind": kind, "mean_nis": float(w[k] * DOF), "expected": DOF,
                                 "count": HEALTH_WINDOW, "t_end": innov[kind]["worst_window_end_s"],
                                 "message": f"{HEALTH_WINDOW} consecutive {kind} updates{where} have a mean NIS of "
                                            f"{w[k] * DOF:.3g} where {DOF} is expected (a disturbance, or the model)"})
        p = mean_nis_problem(kind, innov[kind]["mean_nis"], len(nis), noise)
        if p is not None:
            problems.append(p)
    return innov, problems


def assess_batch(info: dict, noise) -> tuple[dict, list]:
    """(residuals per kind, problems) of a batch solution (``info`` of :func:`kfcal.batch.solve_batch`)."""
    problems = []
    res = info.get("residuals_by_kind", {})
    for kind, v in res.items():
        p = mean_nis_problem(kind, v["mean_nis"], v["count"], noise, who="batch")
        if p is not None:
            problems.append(p)
    if not info.get("success", True) or info.get("status", 1) <= 0:
        problems.append({"check": "solver", "status": info.get("status"),
                         "message": f"batch: the least-squares solver stopped before converging (status "
                                    f"{info.get('status')}: {info.get('solver_message', '')}) after {info.get('nfev')} "
                                    "evaluations"})
    return res, problems


UNDETERMINED_RATIO = 0.9  # posterior/prior sigma above this: the data say (almost) nothing of a sensor parameter


def undetermined_problem(pset, sigma, sigma0, fixed) -> list:
    """Sensor parameters the sequence does not determine (posterior sigma above UNDETERMINED_RATIO of the
    prior): a calibration that reports its prior for them is not to be acted on."""
    sensor = {g for g in pset.group_of.values() if g.startswith(("accel_", "gyro_"))}
    names = [n for n, s, s0, f in zip(pset.names, sigma, sigma0, fixed)
             if not f and pset.group_of[n] in sensor and s > UNDETERMINED_RATIO * s0]
    if not names:
        return []
    return [{"check": "undetermined", "parameters": names,
             "message": f"the sequence does not determine {', '.join(names)} (posterior sigma above "
                        f"{UNDETERMINED_RATIO:g} of the prior): add rests in other attitudes, or turns about other axes"}]


PRIOR_SIGMAS = 5.0  # an estimate this many prior sigmas from its prior: the prior was too narrow for the data


def prior_problem(pset, values, theta0_display, sigma0, fixed) -> list:
    """Parameters estimated more than PRIOR_SIGMAS of their prior from it: the prior (the [prior] grade)
    is too narrow for this unit, and it pulled the estimates (what the data say is not all that they show)."""
    far = [(n, abs(v - t0) / s0) for n, v, t0, s0, f in zip(pset.names, values, theta0_display, sigma0, fixed)
           if not f and s0 > 0 and abs(v - t0) > PRIOR_SIGMAS * s0]
    if not far:
        return []
    names = [n for n, _ in far]
    worst = max(far, key=lambda x: x[1])
    return [{"check": "prior_too_narrow", "parameters": names, "worst_prior_sigmas": float(worst[1]),
             "message": f"estimated beyond {PRIOR_SIGMAS:g} prior sigmas of their prior: {', '.join(names)} ({worst[0]} "
                        f"at {worst[1]:.1f}): the prior is too narrow for this unit; give [prior] grade = "
                        "\"tactical\" or \"mems\", or the group's key (e.g. accel_bias_ug)"}]


def converged_problem(passes) -> list:
    if any(p.get("kind") == "not_converged" for p in passes):
        return [{"check": "not_converged", "message": "relinearisation did not converge"}]
    return []


# The drift check: a bias that drifts over the log and that the noise model does not carry leaves a slow
# trend in the rests' residuals, taken in time order (their mean NIS can look right: the fit takes the
# drift's mean into the bias and part of the rest into the scale factors and misalignments).  A trend test
# along given directions, not a runs or lag-1 test: the fit correlates the residuals (I - H), which a
# runs test's null (independent residuals) ignores; the F test below takes that covariance exactly.
DRIFT_PROBABILITY = 1e-3  # the check's false-alarm probability per run (Bonferroni over the six channels)
# The trend: the cosines cos(pi k (t - t0) / (t1 - t0)), k = 1..K over the log (the slow modes of a
# Gauss-Markov or random-walk bias; the constant is the bias itself), K = rests // 5 up to 10.  Not only
# the first few: the fit takes the slowest part of a drift into the scale factors and misalignments (the
# 48-rotation scheme holds each face down for nine rests), a drift shows within those stretches.  On 54
# rests of 30 s with a 3 ug, 300 s drift (seeds 1-5 at 50 and 100 Hz), 10 modes flag 8 of 10 logs, 3 modes 7.
DRIFT_MODES = 10
DRIFT_RESTS_PER_MODE = 5
DRIFT_MIN_RESTS = 8  # fewer rests: no trend test (too few residuals to tell a trend from the noise)
DRIFT_KEEP = 0.01  # residual directions the fit leaves under 1 % of their noise are not used (model errors
# there would be magnified, and they say nearly nothing of a trend)
CHANNELS = ("accel_x", "accel_y", "accel_z", "gyro_x", "gyro_y", "gyro_z")
_DRIFT_UNIT = {"accel": (params.UG, "ug"), "gyro": (params.DEG_PER_H, "deg/h")}
_DRIFT_KEY = {"accel": "accel_bias_instability_ug", "gyro": "gyro_bias_instability_deg_h"}


def trend_test(r: np.ndarray, cov: np.ndarray, B: np.ndarray) -> dict | None:
    """Whether residuals ``r`` (n,) of covariance proportional to ``cov`` (n, n) carry a trend along the
    columns of ``B`` (n, k): the F test of the trend's share of the residuals' energy,
    F = (T / k) / ((Q - T) / (m - k)) with Q = r^T cov^+ r (m the rank used) and T its part along B.
    F(k, m - k) exactly when r ~ N(0, s^2 cov) whatever s: a noise level off by some factor (which the
    NIS check judges) does not make a trend.  Returns {"F", "p", "dof", "coef", "coef_cov"} (B's
    coefficients of the fitted trend, and their covariance from unit noise) or None when too few residual
    directions are left."""
    w, U = np.linalg.eigh(0.5 * (cov + cov.T))
    keep = w > DRIFT_KEEP
    m, k = int(keep.sum()), B.shape[1]
    if m - k < 2:
        return None
    z = U[:, keep].T @ r / np.sqrt(w[keep])  # white, unit variance under the model
    G = np.sqrt(w[keep])[:, None] * (U[:, keep].T @ B)  # the trend's columns in the same coordinates
    coef, *_ = np.linalg.lstsq(G, z, rcond=None)
    T = float(np.sum((G @ coef) ** 2))
    Q = float(z @ z)
    F = (T / k) / max(Q - T, 1e-300) * (m - k)
    return {"F": F, "p": chi2.f_sf(F, k, m - k), "dof": (k, m - k), "coef": coef,
            "coef_cov": np.linalg.pinv(G.T @ G)}


def drift_check(rests, who: str = "filter", probability: float = DRIFT_PROBABILITY,
                missing: str = "no batch solution at the final linearisation") -> tuple[dict, list]:
    """(what was measured, problems) of the drift check on the rests' residuals (a
    :class:`kfcal.batch.RestResiduals`, or None when there is no final batch solution: ``missing`` says
    why, in the result).

    For each bias channel, the residuals of the rests in time order are tested for a trend (the cosine
    modes 1..K over the log, see DRIFT_MODES, in the channel's physical unit: a drift adds the same to
    every rest's mean, whatever the rest's noise) against the covariance the noise model
    predicts for them (``rests.cov``: I - H for white noise; a model that carries a drift gives the
    covariance it predicts, and the drift it models is then not flagged).  A channel is flagged when its
    p-value is below ``probability`` / 6 (Bonferroni: the run's false-alarm probability is at most
    ``probability``)."""
    n = 0 if rests is None else len(rests.t)
    K = min(DRIFT_MODES, n // DRIFT_RESTS_PER_MODE)
    out = {"probability": probability, "rests": n, "modes": K}
    if rests is None or n < DRIFT_MIN_RESTS:
        out["not_run"] = (missing if rests is None else
                          f"{n} rests: at least {DRIFT_MIN_RESTS} are needed to tell a trend from the noise")
        return out, []
    t = rests.t
    P = np.cos(np.pi * np.outer((t - t[0]) / max(t[-1] - t[0], 1e-9), np.arange(1, K + 1)))
    channels, flagged = {}, []
    for c, name in enumerate(CHANNELS):
        res = trend_test(rests.r[:, c], rests.cov[c], P / rests.sigma[:, c:c + 1])
        if res is None:
            channels[name] = {"not_run": "too few residual directions left by the fit"}
            continue
        unit, uname = _DRIFT_UNIT[name.split("_")[0]]
        # the drift's trend over the rests (the part the fit took is given back), and the rms the noise
        # alone gives it
        trend = float(np.sqrt(np.mean((P @ res["coef"]) ** 2)) / unit)
        alone = float(np.sqrt(np.trace(P @ res["coef_cov"] @ P.T) / n) / unit)
        channels[name] = {"F": res["F"], "p": res["p"], "dof": list(res["dof"]), "trend_rms": trend,
                          "noise_trend_rms": alone, "unit": uname}
        if res["p"] < probability / len(CHANNELS):
            flagged.append(name)
    out["channels"] = channels
    if not flagged:
        return out, []
    sensors = sorted({f.split("_")[0] for f in flagged}, key=("accel", "gyro").index)
    what = "; ".join(f"{f.replace('_', ' ')}: trend rms {channels[f]['trend_rms']:.3g} {channels[f]['unit']} "
                     f"where the noise alone gives {channels[f]['noise_trend_rms']:.2g} (F = {channels[f]['F']:.3g}, "
                     f"p = {channels[f]['p']:.2g})" for f in flagged)
    keys = " / ".join(f"`{_DRIFT_KEY[s]}`" for s in sensors)
    msg = (f"{who}: the rests' residuals drift in time order over the {n} rests ({what}; a trend test at "
           f"false-alarm probability {probability:g}): a bias that drifts, which the noise model does not "
           f"carry, and the sigmas are too small; give {keys} with `bias_time_constant_s` in [noise], or "
           "run `kfcal noise` on a static recording of the unit")
    return out, [{"check": "drift", "channels": flagged, "rests": n, "probability": probability,
                  "measured": {f: channels[f] for f in flagged}, "message": msg}]
