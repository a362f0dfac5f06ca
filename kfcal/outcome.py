"""A run's estimate made into the result file, with what a reader needs to trust it."""
from __future__ import annotations

from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from kfcal.models import params
from kfcal.sequences.reader import log_serial
from kfcal.models.fixtures import FIXTURES

from . import __version__, instability
from .diagnostics import diagnostics
from .filter import PLACEMENT_FLOOR_ARCSEC
from .health import (assess_batch, assess_filter, converged_problem, drift_check, prior_problem,
                     undetermined_problem)
from .result import CalibrationResult
from .runner import NOISE_FLOOR, WEAK_RATIO, prior


def _no_rests(model: str, passes) -> str:
    """Why a run has no rests' residuals for the drift check (said in the result)."""
    why = "no outlier decisions at the final linearisation, whose batch solution gives the rests' residuals"
    if passes and passes[-1].get("kind") == "interrupted":
        return f"the run was interrupted: {why}"
    if model == "traditional":  # the ideal cube's misfit follows the faces down, slow in time: a trend
        return "the traditional model's misfit (its ideal cube) would show as a trend: the NIS judges it"
    return f"{why} (a run without them)"


def make_result(prep, theta, cov, stats, passes, model: str, method: str, warnings=(), extra=None,
                complete: bool = True, batch: dict | None = None, fixture=None, rests=None,
                targets: dict | None = None) -> CalibrationResult:
    """The result file of a run: estimates (SI ``theta``), covariance (display units), and what a reader
    needs to trust them.  ``stats``: the filter's (innovations, outlier decisions, and the rests' residuals
    of the batch solution those were decided on); ``batch``: the batch solver's info, whose residuals then
    judge the result, with ``rests`` (:class:`kfcal.batch.RestResiduals`) its rests'; ``fixture``: the
    :class:`kfcal.fixture.FixturePrior` the run started from (recorded as ``prior``: file, sha256,
    groups, sigmas); ``targets``: the early-stop targets in force (a run with --early-stop), else the
    sequence file's ``[early_stop]``."""
    pset = prep.layout.params
    theta0, sigma0, fixed = prior(model, layout=prep.layout, seq=prep.seq)  # weakly observable: against the prior
    values = pset.from_si(theta)
    sig = np.sqrt(np.maximum(np.diag(cov), 0))
    weak = [n for n, s, s0, f in zip(pset.names, sig, sigma0, fixed) if not f and s > WEAK_RATIO * s0]
    innov, problems, rejected = {}, [], {}
    if stats is not None:
        innov, problems = assess_filter(stats, prep.noise)
        rejected = {f"gated_{k}{'_blocks' if k == 'rest' else 's'}": c for k, c in stats.rejected.items()}
    residuals = None
    if batch is not None:
        residuals, problems = assess_batch(batch, prep.noise)  # a batch result is judged by its own residuals
    else:
        rests = None if stats is None else stats.outliers.rests
    if model == "traditional":
        rests = None
    drift, p_drift = drift_check(rests, "filter" if batch is None else "batch", missing=_no_rests(model, passes))
    problems += p_drift + instability.problems(prep.noise.instability)
    problems += (converged_problem(passes) + undetermined_problem(pset, sig, sigma0, fixed)
                 + prior_problem(pset, values, pset.from_si(theta0), sigma0, fixed))
    rejected["spike_samples"] = prep.plan.spikes
    rejected["samples_outside_positions"] = prep.plan.unused_samples
    for k, v in prep.log.faults.items():
        rejected[k] = v
    warnings = list(warnings) + [f"NOT TO BE TRUSTED: {p['message']}" for p in problems]
    if prep.log.pauses:
        warnings.append("rests at no position of the cube, taken as pauses in their moves: " + ", ".join(
            f"{t0:.1f}-{t1:.1f} s ({ang:.0f} deg from the nearest position)" for t0, t1, ang in prep.log.pauses))
    if prep.log.short_rests:
        warnings.append("rests too short to be positions, left out: " + ", ".join(
            f"{t0:.1f}-{t1:.1f} s" for t0, t1 in prep.log.short_rests))
    if prep.plan.reanchored:
        warnings.append("attitude chain re-anchored at position(s) "
                        + ", ".join(str(p + 1) for p in prep.plan.reanchored) + " after a gap while moving")
    if passes and passes[-1].get("kind") == "interrupted":
        complete = False
        ip = passes[-1]
        warnings.append(f"INCOMPLETE: interrupted at t={ip['t_reached']:.1f} s of {prep.log.t[-1]:.1f} s; "
                        "the result holds the data up to there")
    if fixture is not None:
        warnings.append(f"prior of {', '.join(fixture.groups)} from {fixture.path} (sha256 {fixture.sha256[:12]}...)")
    if weak:
        warnings.append("weakly observable (posterior sigma > 0.3 prior sigma): " + ", ".join(weak))
    floored = [k for k in ("gyro", "accel") if getattr(prep.noise, f"{k}_source") == "floor"]
    if floored:
        levels = {"gyro": f"{np.sqrt(NOISE_FLOOR['gyro']) * 180 / np.pi * 60:g} deg/rt(h)",
                  "accel": f"{np.sqrt(NOISE_FLOOR['accel']) / params.UG:g} ug/rt(Hz)"}
        warnings.append("noise: the rests show less " + " and ".join(floored) + " noise than kfcal's floor ("
                        + ", ".join(levels[k] for k in floored) + "): a noise-free log (another tool's simulation?); "
                        "its sigmas are those of the floor, upper bounds")
    held = FIXTURES[prep.seq.fixture_name].held
    if held:
        warnings.append(f"held at zero by the frame of fixture = \"{prep.seq.fixture_name}\" (b is the accelerometer "
                        f"frame): {', '.join(held)}")
    s = prep.seq
    fx = s.fixture(pset)
    log_ = prep.log
    if log_.time_base.get("warning"):
        warnings.append("time base: " + log_.time_base["warning"])
    log_info = {"path": log_.path, "sha256": log_.sha256(), "samples": len(log_), "rate_hz": log_.rate_hz,
                "form": log_.form, "format": log_.log_format or "in memory", "time_base": log_.time_base}
    trange = log_.temperature_range()
    if trange is not None:
        log_info["temperature_degC"] = trange
    if len(log_):
        log_info["duration_s"] = float(log_.t[-1] - log_.t[0] + log_.dt)
    serial = log_serial(log_.path, s.log_format) if log_.path and Path(log_.path).is_file() else None
    if serial is not None:  # a guess about the log: where it came from goes with it
        log_info["serial"] = serial
    return CalibrationResult(
        values=values, covariance=cov, model=model, method=method, scheme=s.scheme, fixture=s.fixture_name,
        site={"latitude_deg": s.site.latitude_deg, "gravity_mps2": s.site.gravity_mps2,
              "height_m": s.site.height_m, "slab_heading_deg": s.site.slab_heading_deg},
        positions=[
            {"index": i + 1, **fx.describe(q), "t_start": iv.t0, "t_end": iv.t1,
             **({"temperature_degC": log_.temperature_of(iv.i0, iv.i1)} if trange is not None else {})}
            for i, (q, iv) in enumerate(zip(s.positions, prep.intervals))],
        log=log_info,
        noise={"source": {"gyro": prep.noise.gyro_source, "accel": prep.noise.accel_source,
                          "placement": prep.noise.placement_source},
               "gyro_arw_deg_rth": (np.sqrt(prep.noise.gyro_psd) * 180 / np.pi * 60).tolist(),
               "accel_vrw_ug_rthz": (np.sqrt(prep.noise.accel_psd) / params.UG).tolist(),
               "placement_arcsec": max(prep.noise.placement_arcsec, PLACEMENT_FLOOR_ARCSEC),
               **({"move_arcsec": prep.noise.move_arcsec, "move_source": prep.noise.move_source}
                  if prep.noise.move_source != "none" else {}),
               **({"rest_floor_ug": (np.sqrt(prep.noise.rest_floor_var[:3]) / params.UG).tolist(),
                   "rest_floor_deg_h": (np.sqrt(prep.noise.rest_floor_var[3:]) / params.DEG_PER_H).tolist(),
                   "rest_floor_source": "estimated"} if prep.noise.rest_floor_var is not None else {}),
               **({"estimate": prep.noise.detail} if prep.noise.detail else {}),
               "bias_instability": prep.noise.instability or instability.estimate(
                   None, prep.seq.noise, why_none="not estimated by this run")},
        rejected=rejected, innovations=innov, weak=weak, linearization=list(passes), complete=complete,
        health={"trusted": not problems, "problems": problems, "drift": drift}, residuals=residuals,
        outliers=[] if stats is None else [dict(f) for f in stats.outliers.found],
        prior=None if fixture is None else fixture.record(),
        warnings=warnings, kfcal_version=__version__, extra=dict(extra or {}), pset=pset, held=list(fx.held),
        created_utc=datetime.now(timezone.utc).isoformat(timespec="seconds"),
        targets=dict(prep.seq.early_stop if targets is None else targets),
        diagnostics=diagnostics(prep, theta, stats, model))
