"""A run's estimate made into the result file, with what a reader needs to trust it."""
from __future__ import annotations

import numpy as np

from kfcal.models import params

from . import __version__
from .result import CalibrationResult
from .runner import WEAK_RATIO, prior

HEALTH_NIS_RATIO = 2.0  # mean NIS above twice its degrees of freedom: the filter disagrees with its data
HEALTH_WINDOW = 20  # updates in the sliding window of the health check
HEALTH_WINDOW_RATIO = 3.0  # a window's mean NIS above 3 times its dof (about 11 sigma of chi2(60)/20)


def make_result(prep, theta, cov, stats, passes, model: str, method: str, warnings=(), extra=None,
                complete: bool = True) -> CalibrationResult:
    """The result file of a run: estimates, covariance, and what a reader needs to trust them."""
    theta0, sigma0, fixed = prior(model)
    values = params.from_si(theta)
    sig = np.sqrt(np.maximum(np.diag(cov), 0))
    weak = [n for n, s, s0, f in zip(params.NAMES, sig, sigma0, fixed) if not f and s > WEAK_RATIO * s0]
    innov, rejected = {}, {}
    if stats is not None:
        for kind, v in stats.nis.items():
            nis = np.array([x[1] for x in v])
            innov[kind] = {"count": int(len(nis)), "dof": 3, "mean_nis": float(nis.mean()) if len(nis) else None}
        rejected = {f"gated_{k}_blocks": c for k, c in stats.rejected.items()}
    rejected["spike_samples"] = prep.plan.spikes
    rejected["samples_outside_positions"] = prep.plan.unused_samples
    for k, v in prep.log.faults.items():
        rejected[k] = v
    warnings = list(warnings)
    if prep.plan.reanchored:
        warnings.append("attitude chain re-anchored at position(s) "
                        + ", ".join(str(p + 1) for p in prep.plan.reanchored) + " after a gap while moving")
    if stats is not None:  # a window of updates that disagrees with the data, even if the whole does not
        for kind, v in stats.nis.items():
            nis = np.array([x[1] for x in v])
            if len(nis) >= HEALTH_WINDOW:
                w = np.convolve(nis, np.ones(HEALTH_WINDOW) / HEALTH_WINDOW, mode="valid") / 3.0
                k = int(np.argmax(w))
                innov[kind]["worst_window_mean_nis"] = float(w[k] * 3.0)
                t_w = v[k + HEALTH_WINDOW - 1][0]
                innov[kind]["worst_window_end_s"] = None if t_w is None else float(t_w)
                if w[k] > HEALTH_WINDOW_RATIO and np.mean(nis) <= HEALTH_NIS_RATIO * 3:
                    where = f" ending at t={t_w:.1f} s" if t_w is not None else ""
                    warnings.append(f"NOT TO BE TRUSTED: {HEALTH_WINDOW} consecutive {kind} updates{where} have a "
                                    f"mean NIS of {w[k] * 3:.3g} where 3 is expected (a disturbance, or the model)")
    for kind, v in innov.items():
        if v["mean_nis"] is not None and v["mean_nis"] > HEALTH_NIS_RATIO * v["dof"]:
            warnings.append(f"NOT TO BE TRUSTED: the filter disagrees with its data: mean NIS of the {kind} updates "
                            f"is {v['mean_nis']:.3g} where {v['dof']} is expected (wrong model or noise levels)")
    if passes and passes[-1].get("kind") == "interrupted":
        complete = False
        ip = passes[-1]
        warnings.append(f"INCOMPLETE: interrupted at t={ip['t_reached']:.1f} s of {prep.log.t[-1]:.1f} s; "
                        "the result holds the data up to there")
    if any(p.get("kind") == "not_converged" for p in passes):
        warnings.append("NOT TO BE TRUSTED: relinearisation did not converge")
    if weak:
        warnings.append("weakly observable (posterior sigma > 0.3 prior sigma): " + ", ".join(weak))
    s = prep.seq
    log_ = prep.log
    return CalibrationResult(
        values=values, covariance=cov, model=model, method=method, scheme=s.scheme,
        site={"latitude_deg": s.site.latitude_deg, "gravity_mps2": s.site.gravity_mps2,
              "height_m": s.site.height_m, "slab_heading_deg": s.site.slab_heading_deg},
        positions=[
            {"index": i + 1, "face_on_slab": a, "face_on_block": b, "t_start": iv.t0, "t_end": iv.t1}
            for i, ((a, b), iv) in enumerate(zip(s.positions, prep.intervals))],
        log={"path": log_.path, "sha256": log_.digest, "samples": len(log_), "rate_hz": log_.rate_hz,
             "form": log_.form},
        noise={"source": prep.noise.source if prep.noise.source != "placement estimated" else
               "estimated from the rests; placement repeatability from the contact innovations",
               "gyro_arw_deg_rth": (np.sqrt(prep.noise.gyro_psd) * 180 / np.pi * 60).tolist(),
               "accel_vrw_ug_rthz": (np.sqrt(prep.noise.accel_psd) / params.UG).tolist(),
               "placement_arcsec": prep.noise.placement_arcsec},
        rejected=rejected, innovations=innov, weak=weak, linearization=passes, complete=complete,
        warnings=warnings, kfcal_version=__version__, extra=dict(extra or {}))
