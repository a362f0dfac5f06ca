"""Is a run to be trusted?  Its innovations (filter) or residuals (batch) against what they should be.

Each kind of update (accelerometer and gyro means of the rests, contacts)
has a mean normalised innovation squared (NIS) that is its degrees of
freedom when the model and the noise levels are right.  Far above: the data
disagree with the model or the noise given is too small; far below: the
noise given is too large, so the sigmas are too large.  Both directions are
problems; each is reported with what was measured, what is expected and
what to do, as data (``problems``) and as a warning line.
"""
from __future__ import annotations

import numpy as np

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


def converged_problem(passes) -> list:
    if any(p.get("kind") == "not_converged" for p in passes):
        return [{"check": "not_converged", "message": "relinearisation did not converge"}]
    return []
